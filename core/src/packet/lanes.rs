//! Eight `f32` lanes as two glam `Vec4`s (SSE registers on x86-64, NEON on
//! AArch64, plain floats elsewhere): every operation is one IEEE operation
//! per lane, exactly what the scalar code computes, and each is a SIMD
//! instruction on every x86-64 CPU, so a packet costs the same bits on any
//! machine. (Plain `[f32; 8]` arrays left to the auto-vectoriser compiled to
//! ~5 instructions per operation, most of them spills.)

use std::ops::{Add, BitAnd, BitOr, Div, Mul, Neg, Not, Sub};

use glam::{BVec4A, Vec4};

pub(crate) const LANES: usize = 8;

#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct F8([Vec4; 2]);

/// A lane mask.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct M8([BVec4A; 2]);

impl F8 {
    #[inline(always)]
    pub(crate) fn splat(x: f32) -> F8 {
        F8([Vec4::splat(x); 2])
    }

    #[inline(always)]
    pub(crate) fn lane(&self, l: usize) -> f32 {
        self.0[l / 4][l % 4]
    }

    #[inline(always)]
    pub(crate) fn set_lane(&mut self, l: usize, x: f32) {
        self.0[l / 4][l % 4] = x;
    }

    #[inline(always)]
    pub(crate) fn sqrt(self) -> F8 {
        F8(self.0.map(Vec4::sqrt))
    }

    #[inline(always)]
    pub(crate) fn abs(self) -> F8 {
        F8([self.0[0].abs(), self.0[1].abs()])
    }

    /// `f32::signum` for every lane that is not NaN.
    #[inline(always)]
    pub(crate) fn sign(self) -> F8 {
        F8([Vec4::ONE.copysign(self.0[0]), Vec4::ONE.copysign(self.0[1])])
    }

    #[inline(always)]
    pub(crate) fn lt(self, o: F8) -> M8 {
        M8([self.0[0].cmplt(o.0[0]), self.0[1].cmplt(o.0[1])])
    }

    #[inline(always)]
    pub(crate) fn gt(self, o: F8) -> M8 {
        M8([self.0[0].cmpgt(o.0[0]), self.0[1].cmpgt(o.0[1])])
    }

    #[inline(always)]
    pub(crate) fn le(self, o: F8) -> M8 {
        M8([self.0[0].cmple(o.0[0]), self.0[1].cmple(o.0[1])])
    }

    #[inline(always)]
    pub(crate) fn ge(self, o: F8) -> M8 {
        M8([self.0[0].cmpge(o.0[0]), self.0[1].cmpge(o.0[1])])
    }

    #[inline(always)]
    pub(crate) fn eq(self, o: F8) -> M8 {
        M8([self.0[0].cmpeq(o.0[0]), self.0[1].cmpeq(o.0[1])])
    }
}

macro_rules! binary {
    ($trait:ident, $method:ident) => {
        impl $trait for F8 {
            type Output = F8;
            #[inline(always)]
            fn $method(self, o: F8) -> F8 {
                F8([self.0[0].$method(o.0[0]), self.0[1].$method(o.0[1])])
            }
        }
    };
}
binary!(Add, add);
binary!(Sub, sub);
binary!(Mul, mul);
binary!(Div, div);

impl Neg for F8 {
    type Output = F8;
    #[inline(always)]
    fn neg(self) -> F8 {
        F8([-self.0[0], -self.0[1]])
    }
}

impl M8 {
    #[inline(always)]
    pub(crate) fn from_bits(bits: u32) -> M8 {
        M8([
            BVec4A::from_array([0, 1, 2, 3].map(|l| bits >> l & 1 != 0)),
            BVec4A::from_array([4, 5, 6, 7].map(|l| bits >> l & 1 != 0)),
        ])
    }

    /// `a` where set, else `b`.
    #[inline(always)]
    pub(crate) fn select(self, a: F8, b: F8) -> F8 {
        F8([
            Vec4::select(self.0[0], a.0[0], b.0[0]),
            Vec4::select(self.0[1], a.0[1], b.0[1]),
        ])
    }

    /// Bit l set where lane l is.
    #[inline(always)]
    pub(crate) fn bits(self) -> u32 {
        self.0[0].bitmask() | (self.0[1].bitmask() << 4)
    }
}

macro_rules! logic {
    ($trait:ident, $method:ident) => {
        impl $trait for M8 {
            type Output = M8;
            #[inline(always)]
            fn $method(self, o: M8) -> M8 {
                M8([self.0[0].$method(o.0[0]), self.0[1].$method(o.0[1])])
            }
        }
    };
}
logic!(BitAnd, bitand);
logic!(BitOr, bitor);

impl Not for M8 {
    type Output = M8;
    #[inline(always)]
    fn not(self) -> M8 {
        M8([!self.0[0], !self.0[1]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f8(x: [f32; LANES]) -> F8 {
        let mut v = F8::splat(0.0);
        for (l, &x) in x.iter().enumerate() {
            v.set_lane(l, x);
        }
        v
    }

    #[test]
    fn lanes_compute_what_scalars_compute() {
        let a = f8([1.0, -2.0, 0.0, -0.0, 3.5, f32::INFINITY, f32::NAN, 1e-30]);
        let b = f8([3.0, 7.0, -0.0, 0.0, 0.1, 2.0, 1.0, 1e30]);
        let same = |v: f32, w: f32| v.to_bits() == w.to_bits() || (v.is_nan() && w.is_nan());
        for l in 0..LANES {
            let (x, y) = (a.lane(l), b.lane(l));
            assert!(same((a / b).lane(l), x / y));
            assert!(same((a * b - a).lane(l), x * y - x));
            assert!(same((a + b).lane(l), x + y));
            assert!(same(a.abs().sqrt().lane(l), x.abs().sqrt()));
            assert_eq!(a.lt(b).bits() >> l & 1 == 1, x < y);
            assert_eq!(a.le(b).bits() >> l & 1 == 1, x <= y);
            assert_eq!(a.gt(b).bits() >> l & 1 == 1, x > y);
            assert_eq!(a.ge(b).bits() >> l & 1 == 1, x >= y);
            assert_eq!(a.eq(b).bits() >> l & 1 == 1, x == y);
            if !x.is_nan() {
                assert_eq!(a.sign().lane(l), x.signum());
            }
            let m = a.lt(b);
            assert!(same(m.select(a, b).lane(l), if x < y { x } else { y }));
        }
        assert_eq!(M8::from_bits(0b1010_0101).bits(), 0b1010_0101);
    }
}
