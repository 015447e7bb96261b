//! A rectangle sampled uniformly in the solid angle it subtends: the
//! spherical rectangle of Ureña, Fajardo & King 2013 ("An Area-Preserving
//! Parametrization for Spherical Rectangles"), written once over [`Real`]
//! so that [`Light::sample`](super::Light::sample) (one `f32`) and the
//! lane step's light samples (eight lanes) compute the same bits.
//!
//! In `f32`, as pbrt-v4 does (§6.5.4), with the paper's two cancellations
//! taken out of its formulas:
//! - The solid angle is the spherical excess Σγᵢ − 2π of the four interior
//!   angles γᵢ. Each γᵢ = atan2(|z₀|·|vᵢ|, cᵢ) = π/2 − hᵢ with
//!   hᵢ = atan(cᵢ / (|z₀|·|vᵢ|)) (vᵢ the corner, cᵢ the unnormalised
//!   −nᵢ·nᵢ₊₁ of the paper's edge normals), so the excess is −Σhᵢ, summed
//!   without 2π, and no `acos` meets an argument near ±1.
//! - The paper's angle au = u·S + k, k = 2π − γ₂ − γ₃, is π + φ with
//!   φ = h₂ + h₃ + u·S, so sin au = −sin φ is taken where it is small,
//!   near φ = 0, with its relative precision; and 1 − c² is (1 − c)(1 + c).
//!
//! An earlier `f32` port of the paper's formulas sampled a rectangle seen at
//! a grazing angle ~0.6 % too bright, and the code went to `f64` and libm;
//! this form is within 10⁻⁵ of the analytic solid angle and irradiance
//! there (the tests below).

use crate::real::{Real, atan_ratio, sin_cos};

type V3<R> = [R; 3];

#[inline(always)]
fn dot<R: Real>(a: V3<R>, b: V3<R>) -> R {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
fn sub<R: Real>(a: V3<R>, b: V3<R>) -> V3<R> {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
fn div<R: Real>(a: V3<R>, k: R) -> V3<R> {
    [a[0] / k, a[1] / k, a[2] / k]
}

#[inline(always)]
fn cross<R: Real>(a: V3<R>, b: V3<R>) -> V3<R> {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// hᵢ = atan(c / (|z₀|·|(a, b, z₀)|)) at the corner (a, b) (module docs).
#[inline(always)]
fn corner_h<R: Real>(c: R, a: R, b: R, az: R, z02: R) -> R {
    atan_ratio(c, az * (a * a + b * b + z02).sqrt())
}

/// The rectangle `corner + s·ex + t·ey` (ex ⟂ ey), s, t ∈ [0, 1], seen
/// from `o`, in the paper's local frame: x along ex, y along ey, z away
/// from the rectangle, which lies in the plane z = z0 < 0 over
/// [x0, x1] × [y0, y1].
pub(crate) struct SphericalRect<R> {
    o: V3<R>,
    x: V3<R>,
    y: V3<R>,
    z: V3<R>,
    z0: R,
    x0: R,
    y0: R,
    x1: R,
    y1: R,
    /// The z components of the paper's unit edge normals n₀ and n₂.
    b0: R,
    b1: R,
    /// h₂ + h₃ (module docs): where φ starts.
    h23: R,
    /// The solid angle; NaN when `o` is in the rectangle's plane.
    pub s: R,
}

impl<R: Real> SphericalRect<R> {
    #[inline(always)]
    pub(crate) fn new(corner: V3<R>, ex: V3<R>, ey: V3<R>, o: V3<R>) -> SphericalRect<R> {
        let zero = o[0].constant(0.0);
        let exl = dot(ex, ex).sqrt();
        let eyl = dot(ey, ey).sqrt();
        let x = div(ex, exl);
        let y = div(ey, eyl);
        let z = cross(x, y);
        let d = sub(corner, o);
        let z0 = dot(d, z);
        let flip = z0.gt(zero);
        let z = [
            R::select(flip, -z[0], z[0]),
            R::select(flip, -z[1], z[1]),
            R::select(flip, -z[2], z[2]),
        ];
        let z0 = R::select(flip, -z0, z0);
        let x0 = dot(d, x);
        let y0 = dot(d, y);
        let x1 = x0 + exl;
        let y1 = y0 + eyl;
        let z02 = z0 * z0;
        let az = z0.abs();
        // hᵢ at the corners (x1, y0), (x1, y1), (x0, y1), (x0, y0).
        let h0 = corner_h(x1 * y0, x1, y0, az, z02);
        let h1 = corner_h(-(x1 * y1), x1, y1, az, z02);
        let h2 = corner_h(x0 * y1, x0, y1, az, z02);
        let h3 = corner_h(-(x0 * y0), x0, y0, az, z02);
        let h23 = h2 + h3;
        SphericalRect {
            o,
            x,
            y,
            z,
            z0,
            x0,
            y0,
            x1,
            y1,
            b0: -y0 / (z02 + y0 * y0).sqrt(),
            b1: y1 / (z02 + y1 * y1).sqrt(),
            h23,
            s: -((h0 + h1) + h23),
        }
    }

    /// The point of the rectangle that `(u, v)` ∈ [0, 1)² maps to,
    /// uniformly distributed in solid angle seen from `o`.
    #[inline(always)]
    pub(crate) fn sample(&self, u: R, v: R) -> V3<R> {
        let one = u.constant(1.0);
        // Not zero: the square roots below stay finite, the clamps decide.
        let tiny = u.constant(1e-30);
        let (sin, cos) = sin_cos(self.h23 + u * self.s);
        // The paper's (cos au · b0 − b1) / sin au, with au = π + φ.
        let fu = (cos * self.b0 + self.b1) / sin;
        let cu = (one / (fu * fu + self.b0 * self.b0).sqrt())
            .copysign(fu)
            .clamp(-one, one);
        let xu = (-(cu * self.z0) / ((one - cu) * (one + cu)).at_least(tiny).sqrt())
            .clamp(self.x0, self.x1);
        let d2 = xu * xu + self.z0 * self.z0;
        let d = d2.sqrt();
        let h0 = self.y0 / (d2 + self.y0 * self.y0).sqrt();
        let h1 = self.y1 / (d2 + self.y1 * self.y1).sqrt();
        let hv = h0 + v * (h1 - h0);
        let yv = (hv * d / ((one - hv) * (one + hv)).at_least(tiny).sqrt()).clamp(self.y0, self.y1);
        [self.at(0, xu, yv), self.at(1, xu, yv), self.at(2, xu, yv)]
    }

    /// Coordinate `i` of the point (xu, yv, z0) of the local frame.
    #[inline(always)]
    fn at(&self, i: usize, xu: R, yv: R) -> R {
        self.o[i] + self.x[i] * xu + self.y[i] * yv + self.z[i] * self.z0
    }
}

#[cfg(test)]
// The references are the platform's maths library (clippy.toml).
#[allow(clippy::disallowed_methods)]
mod tests {
    use glam::DVec3;

    use super::*;
    use crate::stats_test::TestRng;

    /// The solid angle of the rectangle from `o`, as two triangles
    /// (Van Oosterom & Strackee 1983), in f64: an independent reference.
    fn solid_angle(corner: DVec3, ex: DVec3, ey: DVec3, o: DVec3) -> f64 {
        let tri = |a: DVec3, b: DVec3, c: DVec3| {
            let (a, b, c) = (a - o, b - o, c - o);
            let (la, lb, lc) = (a.length(), b.length(), c.length());
            let num = a.dot(b.cross(c));
            let den = la * lb * lc + a.dot(b) * lc + a.dot(c) * lb + b.dot(c) * la;
            2.0 * num.atan2(den)
        };
        let (p0, p1, p2, p3) = (corner, corner + ex, corner + ex + ey, corner + ey);
        (tri(p0, p1, p2) + tri(p0, p2, p3)).abs()
    }

    /// The irradiance at `o` (normal `n`) from the rectangle of unit
    /// radiance: Lambert's polygon formula, Σ γ_e (n · unit(vₑ × vₑ₊₁)) / 2,
    /// in f64.
    fn irradiance(corner: DVec3, ex: DVec3, ey: DVec3, o: DVec3, n: DVec3) -> f64 {
        let v = [corner, corner + ex, corner + ex + ey, corner + ey].map(|p| (p - o).normalize());
        (0..4)
            .map(|i| {
                let (a, b) = (v[i], v[(i + 1) % 4]);
                let c = a.cross(b);
                a.dot(b).clamp(-1.0, 1.0).acos() * n.dot(c.normalize())
            })
            .sum::<f64>()
            .abs()
            / 2.0
    }

    fn v3(v: DVec3) -> [f32; 3] {
        v.as_vec3().to_array()
    }

    /// Rectangles and points: some under the rectangle, some beside it,
    /// some seen at grazing angles, in a frame turned off the axes.
    fn cases() -> Vec<(DVec3, DVec3, DVec3, DVec3)> {
        let (ex, ey) = (
            DVec3::new(1.3, 0.4, -0.2).normalize() * 1.3,
            DVec3::new(-0.4, 1.3, 0.0).normalize(),
        );
        let ey = (ey - ex.normalize() * ey.dot(ex.normalize())).normalize() * 0.9;
        let n = ex.cross(ey).normalize();
        let corner = DVec3::new(0.2, -0.3, 2.0);
        let mut out = Vec::new();
        for (s, t, h) in [
            (0.5, 0.5, 1.0),
            (0.5, 0.5, 0.05),
            (0.1, 0.8, 0.3),
            (-0.4, 0.5, 0.4),
            (1.6, 1.7, 0.8),
            (-0.05, 0.5, 0.02),
            (1.2, -0.3, 0.15),
        ] {
            out.push((corner, ex, ey, corner + s * ex + t * ey - h * n));
        }
        out
    }

    #[test]
    fn solid_angle_matches_two_triangles_in_f64() {
        for (corner, ex, ey, o) in cases() {
            let s = SphericalRect::new(v3(corner), v3(ex), v3(ey), v3(o)).s as f64;
            let want = solid_angle(corner, ex, ey, o);
            assert!(
                (s - want).abs() < 2e-6 * want.max(0.1),
                "{s} vs {want} from {o}"
            );
        }
    }

    #[test]
    fn samples_integrate_the_analytic_irradiance() {
        // E = ∫ L cos θ dω = S · mean(cos θ) over the map's uniform
        // samples; on a 512² midpoint grid of (u, v) the smooth integrand's
        // quadrature error is ~10⁻⁶, so a map off by 10⁻⁴ fails.
        let grid = 512;
        for (corner, ex, ey, o) in cases() {
            let n = ex.cross(ey).normalize();
            let sph = SphericalRect::new(v3(corner), v3(ex), v3(ey), v3(o));
            let mut sum = 0.0f64;
            for i in 0..grid {
                for j in 0..grid {
                    let (u, v) = (
                        (i as f32 + 0.5) / grid as f32,
                        (j as f32 + 0.5) / grid as f32,
                    );
                    let q = DVec3::from_array(sph.sample(u, v).map(f64::from));
                    sum += n.dot((q - o).normalize());
                }
            }
            let got = sph.s as f64 * sum / (grid * grid) as f64;
            let want = irradiance(corner, ex, ey, o, n);
            assert!((got - want).abs() < 5e-5 * want, "{got} vs {want} from {o}");
        }
    }

    #[test]
    fn samples_lie_on_the_rectangle() {
        for (corner, ex, ey, o) in cases() {
            let sph = SphericalRect::new(v3(corner), v3(ex), v3(ey), v3(o));
            let mut rng = TestRng::new(3);
            for _ in 0..10_000 {
                let u = rng.next2();
                let q = DVec3::from_array(sph.sample(u.x, u.y).map(f64::from)) - corner;
                let (s, t) = (
                    q.dot(ex) / ex.length_squared(),
                    q.dot(ey) / ey.length_squared(),
                );
                let off = q.dot(ex.cross(ey).normalize());
                assert!(
                    (-1e-5..=1.0 + 1e-5).contains(&s)
                        && (-1e-5..=1.0 + 1e-5).contains(&t)
                        && off.abs() < 1e-5,
                    "({s}, {t}, {off}) from {o}"
                );
            }
        }
    }
}
