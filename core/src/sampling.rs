//! Warping functions from [0,1)² to directions and shapes (pbrt-v4, ch. A.5).

use std::f32::consts::{FRAC_PI_2, FRAC_PI_4, PI};

use glam::{Vec2, Vec3};

/// Shirley–Chiu concentric map of the square onto the unit disk.
#[inline]
pub(crate) fn concentric_disk(u: Vec2) -> Vec2 {
    let o = 2.0 * u - Vec2::ONE;
    if o.x == 0.0 && o.y == 0.0 {
        return Vec2::ZERO;
    }
    let (r, theta) = if o.x.abs() > o.y.abs() {
        (o.x, FRAC_PI_4 * (o.y / o.x))
    } else {
        (o.y, FRAC_PI_2 - FRAC_PI_4 * (o.x / o.y))
    };
    let (sin, cos) = libm::sincosf(theta);
    r * Vec2::new(cos, sin)
}

/// Cosine-weighted hemisphere about +z (Malley's method); pdf = cosθ/π.
#[inline]
pub(crate) fn cosine_hemisphere(u: Vec2) -> Vec3 {
    let d = concentric_disk(u);
    let z = (1.0 - d.length_squared()).max(0.0).sqrt();
    Vec3::new(d.x, d.y, z)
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
