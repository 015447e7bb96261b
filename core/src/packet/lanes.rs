//! Eight `f32` lanes in one AVX register. Every operation is one AVX
//! instruction computing, lane by lane, exactly the IEEE operation the
//! scalar code computes (no FMA), so a lane's results are the scalar
//! code's bits.
//!
//! The operations are `#[inline(always)]` functions around AVX intrinsics
//! and compile to single instructions only once inlined into a function
//! compiled for AVX (the render loop's AVX2 copy). They are reachable only
//! through an [`Avx2`] token, which exists only on a CPU that has AVX2.

use std::arch::x86_64::*;
use std::ops::{Add, BitAnd, BitOr, Div, Mul, Neg, Not, Sub};

use crate::real::Real;

pub(crate) const LANES: usize = 8;

/// Proof that the CPU runs AVX and AVX2 instructions.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Avx2 {
    /// Whether it runs AVX-512 F, VL, BW and DQ too: the packet tests then
    /// run in a copy compiled for them ([`crate::packet`]).
    avx512: bool,
}

impl Avx2 {
    #[inline]
    pub(crate) fn detect() -> Option<Avx2> {
        (is_x86_feature_detected!("avx") && is_x86_feature_detected!("avx2")).then(|| Avx2 {
            avx512: is_x86_feature_detected!("avx512f")
                && is_x86_feature_detected!("avx512vl")
                && is_x86_feature_detected!("avx512bw")
                && is_x86_feature_detected!("avx512dq"),
        })
    }

    /// Whether the CPU has the AVX-512 subsets [`Avx2::avx512`] names.
    #[inline(always)]
    pub(crate) fn has_avx512(self) -> bool {
        self.avx512
    }

    /// The same token, its AVX-512 unused: for tests and benchmarks of the
    /// AVX2 copies on a CPU that has both.
    #[cfg(any(test, feature = "kernels"))]
    pub(crate) fn without_avx512(self) -> Avx2 {
        Avx2 { avx512: false }
    }
}

#[derive(Clone, Copy, Debug)]
pub(crate) struct F8(__m256);

/// A lane mask: all bits set where true.
#[derive(Clone, Copy, Debug)]
pub(crate) struct M8(__m256);

// SAFETY (every `unsafe` block below): an `F8` or `M8` is only made from an
// `Avx2` token's methods or from another one, so the CPU has AVX and AVX2.
impl Avx2 {
    #[inline(always)]
    pub(crate) fn splat(self, x: f32) -> F8 {
        F8(unsafe { _mm256_set1_ps(x) })
    }

    #[inline(always)]
    pub(crate) fn load(self, x: &[f32; LANES]) -> F8 {
        F8(unsafe { _mm256_loadu_ps(x.as_ptr()) })
    }

    #[inline(always)]
    pub(crate) fn mask(self, bits: u32) -> M8 {
        let lane = |l: u32| if bits >> l & 1 != 0 { -1 } else { 0 };
        M8(unsafe {
            _mm256_castsi256_ps(_mm256_setr_epi32(
                lane(0),
                lane(1),
                lane(2),
                lane(3),
                lane(4),
                lane(5),
                lane(6),
                lane(7),
            ))
        })
    }
}

impl Avx2 {
    /// Clears the upper halves of the AVX registers (`vzeroupper`). Call
    /// when the packet work is done. It was needed while glam took its
    /// square roots from libm, an inline-asm legacy `sqrtss` out of LLVM's
    /// sight that, with the upper halves dirty, paid a state transition
    /// each time (14 % of the render's time before this call). glam no
    /// longer does (core/Cargo.toml); the call stays as a guard for libm
    /// code inlined into the scalar steps, whose own `sqrt` is the same
    /// assembly.
    #[inline(always)]
    pub(crate) fn zero_upper(self) {
        unsafe { _mm256_zeroupper() }
    }
}

impl F8 {
    /// The register, for the AVX-512 tests ([`super::wide`]).
    #[inline(always)]
    pub(super) fn raw(self) -> __m256 {
        self.0
    }

    /// Lanes from a register.
    ///
    /// # Safety
    /// The CPU must have AVX and AVX2 (what an `F8` proves).
    #[inline(always)]
    pub(super) unsafe fn from_raw(x: __m256) -> F8 {
        F8(x)
    }

    #[inline(always)]
    pub(crate) fn store(self, out: &mut [f32; LANES]) {
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), self.0) }
    }

    #[inline(always)]
    pub(crate) fn sqrt(self) -> F8 {
        F8(unsafe { _mm256_sqrt_ps(self.0) })
    }

    #[inline(always)]
    pub(crate) fn abs(self) -> F8 {
        F8(unsafe { _mm256_andnot_ps(_mm256_set1_ps(-0.0), self.0) })
    }

    /// `f32::signum` for every lane that is not NaN: 1 with the lane's sign.
    #[inline(always)]
    pub(crate) fn sign(self) -> F8 {
        unsafe {
            let sign = _mm256_and_ps(_mm256_set1_ps(-0.0), self.0);
            F8(_mm256_or_ps(sign, _mm256_set1_ps(1.0)))
        }
    }

    /// `if self > o { self } else { o }` in each lane (`maxps`), which is
    /// what glam's `max_element` computes, NaNs included.
    #[inline(always)]
    pub(crate) fn max(self, o: F8) -> F8 {
        F8(unsafe { _mm256_max_ps(self.0, o.0) })
    }

    /// `if self < o { self } else { o }` in each lane (`minps`): `f32::min`
    /// wherever `self` is not NaN and the two are not zeros of opposite
    /// signs (of which `f32::min` may return either).
    #[inline(always)]
    pub(crate) fn min(self, o: F8) -> F8 {
        F8(unsafe { _mm256_min_ps(self.0, o.0) })
    }

    /// `f32::is_finite` in each lane.
    #[inline(always)]
    pub(crate) fn is_finite(self) -> M8 {
        self.abs().lt(F8(unsafe { _mm256_set1_ps(f32::INFINITY) }))
    }

    #[inline(always)]
    fn cmp<const OP: i32>(self, o: F8) -> M8 {
        M8(unsafe { _mm256_cmp_ps::<OP>(self.0, o.0) })
    }

    // Ordered, non-signalling compares: false where either lane is NaN,
    // as Rust's `<`, `<=`, `>`, `>=`, `==` are.
    #[inline(always)]
    pub(crate) fn lt(self, o: F8) -> M8 {
        self.cmp::<_CMP_LT_OQ>(o)
    }

    #[inline(always)]
    pub(crate) fn le(self, o: F8) -> M8 {
        self.cmp::<_CMP_LE_OQ>(o)
    }

    #[inline(always)]
    pub(crate) fn gt(self, o: F8) -> M8 {
        self.cmp::<_CMP_GT_OQ>(o)
    }

    #[inline(always)]
    pub(crate) fn ge(self, o: F8) -> M8 {
        self.cmp::<_CMP_GE_OQ>(o)
    }

    #[inline(always)]
    pub(crate) fn eq(self, o: F8) -> M8 {
        self.cmp::<_CMP_EQ_OQ>(o)
    }
}

macro_rules! binary {
    ($trait:ident, $method:ident, $intrinsic:ident) => {
        impl $trait for F8 {
            type Output = F8;
            #[inline(always)]
            fn $method(self, o: F8) -> F8 {
                F8(unsafe { $intrinsic(self.0, o.0) })
            }
        }
    };
}
binary!(Add, add, _mm256_add_ps);
binary!(Sub, sub, _mm256_sub_ps);
binary!(Mul, mul, _mm256_mul_ps);
binary!(Div, div, _mm256_div_ps);

impl Neg for F8 {
    type Output = F8;
    #[inline(always)]
    fn neg(self) -> F8 {
        F8(unsafe { _mm256_xor_ps(_mm256_set1_ps(-0.0), self.0) })
    }
}

impl M8 {
    /// The mask of an AVX-512 mask register's eight bits.
    ///
    /// # Safety
    /// The CPU must have AVX-512 DQ and VL.
    #[inline(always)]
    pub(super) unsafe fn from_bits(bits: u8) -> M8 {
        M8(unsafe { _mm256_castsi256_ps(_mm256_movm_epi32(bits)) })
    }

    /// `a` where set, else `b`.
    #[inline(always)]
    pub(crate) fn select(self, a: F8, b: F8) -> F8 {
        F8(unsafe { _mm256_blendv_ps(b.0, a.0, self.0) })
    }

    /// `a` where set, else `b`, for eight `u32` lanes held in an `F8`.
    #[inline(always)]
    pub(crate) fn select_bits(self, a: u32, b: F8) -> F8 {
        F8(unsafe {
            _mm256_blendv_ps(
                b.0,
                _mm256_castsi256_ps(_mm256_set1_epi32(a as i32)),
                self.0,
            )
        })
    }

    /// Bit l set where lane l is.
    #[inline(always)]
    pub(crate) fn bits(self) -> u32 {
        unsafe { _mm256_movemask_ps(self.0) as u32 }
    }
}

macro_rules! logic {
    ($trait:ident, $method:ident, $intrinsic:ident) => {
        impl $trait for M8 {
            type Output = M8;
            #[inline(always)]
            fn $method(self, o: M8) -> M8 {
                M8(unsafe { $intrinsic(self.0, o.0) })
            }
        }
    };
}
logic!(BitAnd, bitand, _mm256_and_ps);
logic!(BitOr, bitor, _mm256_or_ps);

impl Not for M8 {
    type Output = M8;
    #[inline(always)]
    fn not(self) -> M8 {
        M8(unsafe { _mm256_xor_ps(self.0, _mm256_castsi256_ps(_mm256_set1_epi32(-1))) })
    }
}

/// Eight lanes as a [`Real`]: code written over it computes, lane by lane,
/// what it computes for one `f32`.
impl Real for F8 {
    type Mask = M8;

    #[inline(always)]
    fn constant(self, x: f32) -> F8 {
        F8(unsafe { _mm256_set1_ps(x) })
    }

    #[inline(always)]
    fn sqrt(self) -> F8 {
        F8::sqrt(self)
    }

    #[inline(always)]
    fn abs(self) -> F8 {
        F8::abs(self)
    }

    #[inline(always)]
    fn copysign(self, sign: F8) -> F8 {
        unsafe {
            let bit = _mm256_set1_ps(-0.0);
            F8(_mm256_or_ps(
                _mm256_andnot_ps(bit, self.0),
                _mm256_and_ps(bit, sign.0),
            ))
        }
    }

    #[inline(always)]
    fn lt(self, o: F8) -> M8 {
        F8::lt(self, o)
    }

    #[inline(always)]
    fn gt(self, o: F8) -> M8 {
        F8::gt(self, o)
    }

    #[inline(always)]
    fn select(m: M8, a: F8, b: F8) -> F8 {
        m.select(a, b)
    }
}

/// Three coordinates of eight lanes, in memory.
pub(crate) type Lanes3 = [[f32; LANES]; 3];

/// Eight 3-vectors, one per lane, with glam's `Vec3` operations in its
/// order of IEEE operations. Methods, not closures or `array::map`: those
/// are functions of their own, which LLVM did not always inline into the
/// AVX2 copy of the loop, leaving each intrinsic a call (the first draft
/// of the integrator's lane step ran at 60 % of the speed of the scalar one).
#[derive(Clone, Copy)]
pub(crate) struct F8x3(pub(crate) [F8; 3]);

impl F8x3 {
    #[inline(always)]
    pub(crate) fn load(avx: Avx2, v: &Lanes3) -> F8x3 {
        F8x3([avx.load(&v[0]), avx.load(&v[1]), avx.load(&v[2])])
    }

    #[inline(always)]
    pub(crate) fn store(self, out: &mut Lanes3) {
        self.0[0].store(&mut out[0]);
        self.0[1].store(&mut out[1]);
        self.0[2].store(&mut out[2]);
    }

    #[inline(always)]
    pub(crate) fn x(self) -> F8 {
        self.0[0]
    }

    #[inline(always)]
    pub(crate) fn y(self) -> F8 {
        self.0[1]
    }

    #[inline(always)]
    pub(crate) fn z(self) -> F8 {
        self.0[2]
    }

    /// `Vec3::dot`: (x·x' + y·y') + z·z'.
    #[inline(always)]
    pub(crate) fn dot(self, o: F8x3) -> F8 {
        self.x() * o.x() + self.y() * o.y() + self.z() * o.z()
    }

    /// glam's `max_element`: max(max(x, y), z), `if a > b { a } else { b }`.
    #[inline(always)]
    pub(crate) fn max_element(self) -> F8 {
        self.x().max(self.y()).max(self.z())
    }

    #[inline(always)]
    pub(crate) fn abs(self) -> F8x3 {
        F8x3([self.x().abs(), self.y().abs(), self.z().abs()])
    }

    #[inline(always)]
    pub(crate) fn is_finite(self) -> M8 {
        self.x().is_finite() & self.y().is_finite() & self.z().is_finite()
    }

    /// `self == Vec3::ZERO` (−0 included).
    #[inline(always)]
    pub(crate) fn is_zero(self, zero: F8) -> M8 {
        self.x().eq(zero) & self.y().eq(zero) & self.z().eq(zero)
    }

    /// `self * k`.
    #[inline(always)]
    pub(crate) fn scale(self, k: F8) -> F8x3 {
        F8x3([self.x() * k, self.y() * k, self.z() * k])
    }

    /// `self / k`.
    #[inline(always)]
    pub(crate) fn div(self, k: F8) -> F8x3 {
        F8x3([self.x() / k, self.y() / k, self.z() / k])
    }

    /// `a` where `m`, else `b`.
    #[inline(always)]
    pub(crate) fn select(m: M8, a: F8x3, b: F8x3) -> F8x3 {
        F8x3([
            m.select(a.x(), b.x()),
            m.select(a.y(), b.y()),
            m.select(a.z(), b.z()),
        ])
    }
}

impl Add for F8x3 {
    type Output = F8x3;
    #[inline(always)]
    fn add(self, o: F8x3) -> F8x3 {
        F8x3([self.x() + o.x(), self.y() + o.y(), self.z() + o.z()])
    }
}

impl Sub for F8x3 {
    type Output = F8x3;
    #[inline(always)]
    fn sub(self, o: F8x3) -> F8x3 {
        F8x3([self.x() - o.x(), self.y() - o.y(), self.z() - o.z()])
    }
}

/// Component by component.
impl Mul for F8x3 {
    type Output = F8x3;
    #[inline(always)]
    fn mul(self, o: F8x3) -> F8x3 {
        F8x3([self.x() * o.x(), self.y() * o.y(), self.z() * o.z()])
    }
}

impl Neg for F8x3 {
    type Output = F8x3;
    #[inline(always)]
    fn neg(self) -> F8x3 {
        F8x3([-self.x(), -self.y(), -self.z()])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanes_compute_what_scalars_compute() {
        let Some(avx) = super::super::tests::avx2_or_say_why_not() else {
            return;
        };
        let xs = [1.0, -2.0, 0.0, -0.0, 3.5, f32::INFINITY, f32::NAN, 1e-30];
        let ys = [3.0, 7.0, -0.0, 0.0, 0.1, 2.0, 1.0, 1e30];
        let (a, b) = (avx.load(&xs), avx.load(&ys));
        let out = |v: F8| {
            let mut o = [0.0; LANES];
            v.store(&mut o);
            o
        };
        let same = |v: f32, w: f32| v.to_bits() == w.to_bits() || (v.is_nan() && w.is_nan());
        for l in 0..LANES {
            let (x, y) = (xs[l], ys[l]);
            assert!(same(out(a / b)[l], x / y));
            assert!(same(out(a * b - a)[l], x * y - x));
            assert!(same(out(a + b)[l], x + y));
            assert!(same(out(a.max(b))[l], if x > y { x } else { y }));
            assert!(same(out(a.min(b))[l], if x < y { x } else { y }));
            if !x.is_nan() && x != 0.0 {
                assert!(same(out(a.min(b))[l], x.min(y)));
            }
            assert_eq!(a.is_finite().bits() >> l & 1 == 1, x.is_finite());
            assert!(same(out(-a)[l], -x));
            assert!(same(out(a.abs().sqrt())[l], x.abs().sqrt()));
            assert_eq!(a.lt(b).bits() >> l & 1 == 1, x < y);
            assert_eq!(a.le(b).bits() >> l & 1 == 1, x <= y);
            assert_eq!(a.gt(b).bits() >> l & 1 == 1, x > y);
            assert_eq!(a.ge(b).bits() >> l & 1 == 1, x >= y);
            assert_eq!(a.eq(b).bits() >> l & 1 == 1, x == y);
            assert_eq!(
                (!a.lt(b)).bits() >> l & 1 == 1,
                x.partial_cmp(&y) != Some(std::cmp::Ordering::Less)
            );
            if !x.is_nan() {
                assert_eq!(out(a.sign())[l].to_bits(), x.signum().to_bits());
            }
            assert!(same(
                out(a.lt(b).select(a, b))[l],
                if x < y { x } else { y }
            ));
        }
        assert_eq!(avx.mask(0b1010_0101).bits(), 0b1010_0101);
    }
}
