//! Warping functions from [0,1)² to directions and shapes (pbrt-v4, ch. A.5).

use std::f32::consts::{FRAC_PI_4, PI};

use glam::{Vec2, Vec3};

#[cfg(target_arch = "x86_64")]
use crate::packet::{Avx2, F8};

/// Shirley–Chiu concentric map of the square onto the unit disk.
#[inline]
pub(crate) fn concentric_disk(u: Vec2) -> Vec2 {
    let o = 2.0 * u - Vec2::ONE;
    if o.x == 0.0 && o.y == 0.0 {
        return Vec2::ZERO;
    }
    // θ = π/4·(y/x), or π/2 − π/4·(x/y): the sine and cosine of π/4 times
    // a ratio in [−1, 1], swapped in the second case.
    if o.x.abs() > o.y.abs() {
        let (sin, cos) = sin_cos_quarter_pi(o.y / o.x);
        o.x * Vec2::new(cos, sin)
    } else {
        let (sin, cos) = sin_cos_quarter_pi(o.x / o.y);
        o.y * Vec2::new(sin, cos)
    }
}

/// The Taylor coefficients of sin (x³ … x⁹) and cos (x² … x¹⁰).
const QUARTER_PI_SIN: [f32; 4] = [-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362_880.0];
const QUARTER_PI_COS: [f32; 5] = [
    -1.0 / 2.0,
    1.0 / 24.0,
    -1.0 / 720.0,
    1.0 / 40_320.0,
    -1.0 / 3_628_800.0,
];

/// (sin, cos) of π/4·x for x ∈ [−1, 1], by their Taylor series to x⁹ and
/// x¹⁰: the first omitted terms are below 2·10⁻⁹, under f32's rounding.
/// Plain multiplies and adds, so the same bits on every CPU, for a fifth of
/// `sincosf`'s time (which reduces any argument and was 3 % of a
/// cornell-box render's time here).
#[inline]
fn sin_cos_quarter_pi(x: f32) -> (f32, f32) {
    let a = FRAC_PI_4 * x;
    let a2 = a * a;
    const S: [f32; 4] = QUARTER_PI_SIN;
    const C: [f32; 5] = QUARTER_PI_COS;
    let sin = a * (1.0 + a2 * (S[0] + a2 * (S[1] + a2 * (S[2] + a2 * S[3]))));
    let cos = 1.0 + a2 * (C[0] + a2 * (C[1] + a2 * (C[2] + a2 * (C[3] + a2 * C[4]))));
    (sin, cos)
}

/// Cosine-weighted hemisphere about +z (Malley's method); pdf = cosθ/π.
#[inline]
pub(crate) fn cosine_hemisphere(u: Vec2) -> Vec3 {
    let d = concentric_disk(u);
    let z = (1.0 - d.length_squared()).max(0.0).sqrt();
    Vec3::new(d.x, d.y, z)
}

/// [`cosine_hemisphere`] for eight points at once, one per AVX lane: both
/// branches of the concentric map computed and blended, each with the
/// scalar code's exact operations, so every lane is the scalar bits (and
/// the branch on the octant, which incoherent samples mispredict half the
/// time, is gone).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn cosine_hemisphere_lanes(avx: Avx2, ux: F8, uy: F8) -> [F8; 3] {
    let (zero, one, two) = (avx.splat(0.0), avx.splat(1.0), avx.splat(2.0));
    let (ox, oy) = (two * ux - one, two * uy - one);
    let x_major = ox.abs().gt(oy.abs());
    // The ratio's denominator is also the radius the map scales by.
    let (num, den) = (x_major.select(oy, ox), x_major.select(ox, oy));
    let a = avx.splat(FRAC_PI_4) * (num / den);
    let a2 = a * a;
    let [s0, s1, s2, s3] = QUARTER_PI_SIN.map(|c| avx.splat(c));
    let [c0, c1, c2, c3, c4] = QUARTER_PI_COS.map(|c| avx.splat(c));
    let sin = a * (one + a2 * (s0 + a2 * (s1 + a2 * (s2 + a2 * s3))));
    let cos = one + a2 * (c0 + a2 * (c1 + a2 * (c2 + a2 * (c3 + a2 * c4))));
    // The centre maps to itself (there the ratio is 0/0).
    let centre = ox.eq(zero) & oy.eq(zero);
    let dx = centre.select(zero, den * x_major.select(cos, sin));
    let dy = centre.select(zero, den * x_major.select(sin, cos));
    let r2 = one - (dx * dx + dy * dy);
    [dx, dy, r2.ge(zero).select(r2, zero).sqrt()]
}

/// Uniform direction on the unit sphere; pdf = 1/(4π).
#[inline]
pub(crate) fn uniform_sphere(u: Vec2) -> Vec3 {
    let z = 1.0 - 2.0 * u.x;
    let r = (1.0 - z * z).max(0.0).sqrt();
    let phi = 2.0 * PI * u.y;
    let (sin, cos) = libm::sincosf(phi);
    Vec3::new(r * cos, r * sin, z)
}

/// Uniform direction in the cone of half-angle acos(cos_max) about +z;
/// pdf = 1 / (2π(1 − cos_max)).
#[inline]
pub(crate) fn uniform_cone(u: Vec2, cos_max: f32) -> Vec3 {
    let cos = (1.0 - u.x) + u.x * cos_max;
    let sin = (1.0 - cos * cos).max(0.0).sqrt();
    let phi = 2.0 * PI * u.y;
    let (sin_phi, cos_phi) = libm::sincosf(phi);
    Vec3::new(sin * cos_phi, sin * sin_phi, cos)
}

/// Uniform barycentrics on a triangle (Heitz's low-distortion map, 2019).
#[inline]
pub(crate) fn uniform_triangle(u: Vec2) -> (f32, f32, f32) {
    let (b0, b1) = if u.x < u.y {
        let b0 = u.x / 2.0;
        (b0, u.y - b0)
    } else {
        let b1 = u.y / 2.0;
        (u.x - b1, b1)
    };
    (b0, b1, 1.0 - b0 - b1)
}

/// Power heuristic with β = 2 (Veach 1997, §9.2.4), for one sample of each strategy.
#[inline]
pub(crate) fn power_heuristic(pdf_a: f32, pdf_b: f32) -> f32 {
    let a = pdf_a * pdf_a;
    let b = pdf_b * pdf_b;
    if a == 0.0 {
        return 0.0;
    }
    if !a.is_finite() {
        return 1.0;
    }
    a / (a + b)
}

/// An orthonormal basis around a unit normal (Duff et al. 2017, "Building an
/// Orthonormal Basis, Revisited").
#[derive(Clone, Copy, Debug)]
pub(crate) struct Frame {
    pub s: Vec3,
    pub t: Vec3,
    pub n: Vec3,
}

impl Frame {
    #[inline]
    pub(crate) fn new(n: Vec3) -> Frame {
        let sign = 1.0f32.copysign(n.z);
        let a = -1.0 / (sign + n.z);
        let b = n.x * n.y * a;
        Frame {
            s: Vec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
            t: Vec3::new(b, sign + n.y * n.y * a, -n.y),
            n,
        }
    }
    #[inline]
    pub(crate) fn to_local(self, v: Vec3) -> Vec3 {
        Vec3::new(v.dot(self.s), v.dot(self.t), v.dot(self.n))
    }
    #[inline]
    pub(crate) fn to_world(self, v: Vec3) -> Vec3 {
        self.s * v.x + self.t * v.y + self.n * v.z
    }
}

#[cfg(test)]
// Tests may take the platform's maths library (clippy.toml).
#[allow(clippy::disallowed_methods)]
mod tests {
    use super::*;

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn eight_lanes_of_the_cosine_map_give_the_scalar_bits() {
        use crate::packet::LANES;
        let Some(avx) = crate::packet::tests::avx2_or_say_why_not() else {
            return;
        };
        // The centre, the diagonals (|x| = |y|: the branch's tie), the
        // edges and their neighbours, then pseudo-random points.
        let mut points: Vec<Vec2> = Vec::new();
        let special = [
            0.0,
            0.25,
            0.5,
            0.75,
            1.0 - f32::EPSILON / 2.0,
            0.5f32.next_up(),
            0.5f32.next_down(),
        ];
        for &x in &special {
            for &y in &special {
                points.push(Vec2::new(x, y));
            }
        }
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..200_000 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let (a, b) = ((state >> 40) as u32, (state >> 16) as u32 & 0xff_ffff);
            points.push(Vec2::new(
                a as f32 / (1 << 24) as f32,
                b as f32 / (1 << 24) as f32,
            ));
        }
        for chunk in points.chunks(LANES) {
            let (mut ux, mut uy) = ([0.0; LANES], [0.0; LANES]);
            for (l, u) in chunk.iter().enumerate() {
                (ux[l], uy[l]) = (u.x, u.y);
            }
            let lanes = cosine_hemisphere_lanes(avx, avx.load(&ux), avx.load(&uy));
            let mut out = [[0.0; LANES]; 3];
            for (d, v) in lanes.iter().enumerate() {
                v.store(&mut out[d]);
            }
            for (l, &u) in chunk.iter().enumerate() {
                let scalar = cosine_hemisphere(u).to_array().map(f32::to_bits);
                let lane = [out[0][l], out[1][l], out[2][l]].map(f32::to_bits);
                assert_eq!(lane, scalar, "u = {u:?}");
            }
        }
    }

    #[test]
    fn quarter_pi_sine_and_cosine_are_within_f32_rounding() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -1.0 + i as f32 / 100_000.0;
            let (s, c) = sin_cos_quarter_pi(x);
            let a = std::f64::consts::FRAC_PI_4 * x as f64;
            worst = worst
                .max((s as f64 - a.sin()).abs())
                .max((c as f64 - a.cos()).abs());
        }
        // 2⁻²³ ≈ 1.2e-7 is f32's spacing just below 1.
        assert!(worst < 2.5e-7, "worst error {worst:e}");
    }

    #[test]
    fn the_concentric_map_lands_on_the_unit_disk_and_keeps_the_axes() {
        for i in 0..=64 {
            for j in 0..=64 {
                let d = concentric_disk(Vec2::new(i as f32 / 64.0, j as f32 / 64.0));
                assert!(d.length() <= 1.0 + 1e-6, "{d}");
            }
        }
        let right = concentric_disk(Vec2::new(1.0, 0.5));
        let top = concentric_disk(Vec2::new(0.5, 1.0));
        assert!((right - Vec2::X).length() < 1e-7 && (top - Vec2::Y).length() < 1e-7);
    }
}
