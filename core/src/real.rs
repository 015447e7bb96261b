//! A number type the scalar code and the integrator's lane step share:
//! `f32`, and on x86-64 eight `f32` lanes ([`crate::packet::F8`]). Code
//! written once over [`Real`] computes the same IEEE operations in the same
//! order for either, so a lane's results are the scalar code's bits by
//! construction rather than by a restated formula. Branches are written as
//! [`Real::select`]s of both sides, which the scalar type takes as `if`s.
//!
//! With it come the two elementary functions the spherical rectangle needs
//! ([`atan_ratio`], [`sin_cos`]) as fixed polynomials: libm's are scalar
//! only, and the platform's may round differently per CPU (clippy.toml).

use std::ops::{Add, BitAnd, BitOr, Div, Mul, Neg, Not, Sub};

use std::f32::consts::{FRAC_PI_2, FRAC_PI_4};

pub(crate) trait Real:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    /// A truth value per lane.
    type Mask: Copy
        + BitAnd<Output = Self::Mask>
        + BitOr<Output = Self::Mask>
        + Not<Output = Self::Mask>;

    /// `x` in every lane. Taken from a value of the type: for lanes that
    /// value is the proof that the CPU runs them.
    fn constant(self, x: f32) -> Self;
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    /// `f32::copysign`: the magnitude of `self`, the sign of `sign`.
    fn copysign(self, sign: Self) -> Self;
    /// Rust's `<` and `>`: false where either side is NaN.
    fn lt(self, o: Self) -> Self::Mask;
    fn gt(self, o: Self) -> Self::Mask;
    /// `a` where `m`, else `b`.
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;

    /// `f32::clamp`, NaN kept.
    #[inline(always)]
    fn clamp(self, lo: Self, hi: Self) -> Self {
        Self::select(self.lt(lo), lo, Self::select(self.gt(hi), hi, self))
    }

    /// `self` where it exceeds `lo`, else `lo` (NaN included).
    #[inline(always)]
    fn at_least(self, lo: Self) -> Self {
        Self::select(self.gt(lo), self, lo)
    }
}

impl Real for f32 {
    type Mask = bool;

    #[inline(always)]
    fn constant(self, x: f32) -> f32 {
        x
    }

    #[inline(always)]
    fn sqrt(self) -> f32 {
        f32::sqrt(self)
    }

    #[inline(always)]
    fn abs(self) -> f32 {
        f32::abs(self)
    }

    #[inline(always)]
    fn copysign(self, sign: f32) -> f32 {
        f32::copysign(self, sign)
    }

    #[inline(always)]
    fn lt(self, o: f32) -> bool {
        self < o
    }

    #[inline(always)]
    fn gt(self, o: f32) -> bool {
        self > o
    }

    #[inline(always)]
    fn select(m: bool, a: f32, b: f32) -> f32 {
        if m { a } else { b }
    }
}

/// atan(n / d) for d ≥ 0, n any, in (−π/2, π/2]: Cephes' `atanf`
/// (S. L. Moshier, Cephes Math Library 2.2): reduced by tan(3π/8) and
/// tan(π/8) to |x| ≤ tan(π/8), then an odd polynomial of degree 9, relative
/// error ≲ 2·10⁻⁷. The reduced argument is one division of the ratio's own
/// terms, so the ratio is never formed. NaN where n = d = 0.
#[inline(always)]
pub(crate) fn atan_ratio<R: Real>(n: R, d: R) -> R {
    // Constants as `n.constant(…)`, not a closure: closures are functions of
    // their own, which LLVM did not always inline into the AVX2 copies.
    let a = n.abs();
    // tan(3π/8) and tan(π/8).
    let big = a.gt(d * n.constant(2.414_213_5));
    let mid = a.gt(d * n.constant(0.414_213_57)) & !big;
    // atan t = π/2 − atan(1/t) = π/4 + atan((t − 1)/(t + 1)).
    let num = R::select(big, -d, R::select(mid, a - d, a));
    let den = R::select(big, a, R::select(mid, a + d, d));
    let x = num / den;
    let base = R::select(
        big,
        n.constant(FRAC_PI_2),
        R::select(mid, n.constant(FRAC_PI_4), n.constant(0.0)),
    );
    let z = x * x;
    let p = ((n.constant(8.053_744_5e-2) * z - n.constant(1.387_768_6e-1)) * z
        + n.constant(1.997_771_1e-1))
        * z
        - n.constant(3.333_295e-1);
    (base + (p * z * x + x)).copysign(n)
}

/// (sin φ, cos φ) for |φ| ≤ π: reduced by the nearest multiple of π/2 in
/// three parts (Cody & Waite), then Cephes' `sinf` and `cosf` polynomials
/// on [−π/4, π/4], absolute error ≲ 10⁻⁷.
#[inline(always)]
pub(crate) fn sin_cos<R: Real>(phi: R) -> (R, R) {
    let (one, zero) = (phi.constant(1.0), phi.constant(0.0));
    let (up1, up2) = (
        phi.gt(phi.constant(FRAC_PI_4)),
        phi.gt(phi.constant(3.0 * FRAC_PI_4)),
    );
    let (down1, down2) = (
        phi.lt(phi.constant(-FRAC_PI_4)),
        phi.lt(phi.constant(-3.0 * FRAC_PI_4)),
    );
    // The quadrant q ∈ {−2, …, 2}; q × each part is exact.
    let q = R::select(up1, one, zero) + R::select(up2, one, zero)
        - R::select(down1, one, zero)
        - R::select(down2, one, zero);
    let r = phi
        - q * phi.constant(1.570_312_5)
        - q * phi.constant(4.837_513e-4)
        - q * phi.constant(7.549_79e-8);
    let z = r * r;
    let s = ((phi.constant(-1.951_529_6e-4) * z + phi.constant(8.332_161e-3)) * z
        - phi.constant(1.666_665_5e-1))
        * z
        * r
        + r;
    let c = ((phi.constant(2.443_315_7e-5) * z - phi.constant(1.388_731_6e-3)) * z
        + phi.constant(4.166_664_6e-2))
        * z
        * z
        - phi.constant(0.5) * z
        + one;
    // sin and cos of r + q·π/2.
    let swap = (up1 & !up2) | (down1 & !down2);
    let (sin, cos) = (R::select(swap, c, s), R::select(swap, s, c));
    (
        R::select(up2 | down1, -sin, sin),
        R::select(up1 | down2, -cos, cos),
    )
}

#[cfg(test)]
// The references are the platform's maths library (clippy.toml).
#[allow(clippy::disallowed_methods)]
mod tests {
    use super::*;

    #[test]
    fn atan_ratio_is_within_three_ulps_of_atan2() {
        let mut worst = 0.0f64;
        for i in -2000..=2000 {
            for d in [0.0f32, 1e-3, 0.3, 1.0, 7.0] {
                let n = i as f32 * 1.37e-3 * (1.0 + d);
                let got = atan_ratio(n, d) as f64;
                let want = (n as f64).atan2(d as f64);
                worst = worst.max((got - want).abs() / want.abs().max(1e-30));
            }
        }
        assert!(worst < 3.0 * f32::EPSILON as f64, "relative error {worst}");
        assert!(atan_ratio(0.0f32, 0.0).is_nan());
    }

    #[test]
    fn sin_cos_is_within_two_hundred_nanos_over_minus_pi_to_pi() {
        let mut worst = 0.0f64;
        for i in -10_000..=10_000 {
            let phi = i as f32 * (std::f32::consts::PI / 10_000.0);
            let (s, c) = sin_cos(phi);
            let (ws, wc) = (phi as f64).sin_cos();
            worst = worst.max((s as f64 - ws).abs()).max((c as f64 - wc).abs());
        }
        assert!(worst < 2e-7, "absolute error {worst}");
    }
}
