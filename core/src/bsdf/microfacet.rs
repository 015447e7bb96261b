//! The Trowbridge–Reitz (GGX) microfacet distribution, isotropic, with
//! height-correlated masking–shadowing and visible-normal sampling
//! (Heitz 2014, "Understanding the Masking-Shadowing Function"; Heitz 2018,
//! "Sampling the GGX Distribution of Visible Normals", JCGT 7(4)).
//! Follows pbrt-v4 §9.6; all vectors in the local frame (z = normal).

use std::f32::consts::PI;

use glam::{Vec2, Vec3};

use crate::sampling::concentric_disk;

#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Ggx {
    pub alpha: f32,
}

/// Below this α a surface is treated as perfectly smooth (a delta BSDF).
pub(crate) const SMOOTH_ALPHA: f32 = 1e-3;

#[inline]
fn tan2_theta(w: Vec3) -> f32 {
    let cos2 = w.z * w.z;
    (1.0 - cos2).max(0.0) / cos2
}

impl Ggx {
    /// GGX α from perceptual roughness: α = roughness² (Burley 2012).
    pub(crate) fn from_roughness(roughness: f32) -> Ggx {
        Ggx {
            alpha: roughness * roughness,
        }
    }

    pub(crate) fn is_smooth(&self) -> bool {
        self.alpha < SMOOTH_ALPHA
    }

    /// D(ωm), normalised so that ∫ D(ωm) cosθm dωm = 1.
    #[inline]
    pub(crate) fn d(&self, wm: Vec3) -> f32 {
        let tan2 = tan2_theta(wm);
        if !tan2.is_finite() {
            return 0.0;
        }
        let cos4 = (wm.z * wm.z) * (wm.z * wm.z);
        let a2 = self.alpha * self.alpha;
        let e = 1.0 + tan2 / a2;
        1.0 / (PI * a2 * cos4 * e * e)
    }

    #[inline]
    pub(crate) fn lambda(&self, w: Vec3) -> f32 {
        let tan2 = tan2_theta(w);
        if !tan2.is_finite() {
            return 0.0;
        }
        ((1.0 + self.alpha * self.alpha * tan2).sqrt() - 1.0) * 0.5
    }

    #[inline]
    pub(crate) fn g1(&self, w: Vec3) -> f32 {
        1.0 / (1.0 + self.lambda(w))
    }

    /// Height-correlated masking–shadowing G(ωo, ωi).
    #[inline]
    pub(crate) fn g(&self, wo: Vec3, wi: Vec3) -> f32 {
        1.0 / (1.0 + self.lambda(wo) + self.lambda(wi))
    }

    /// Density of visible normals seen from `w`: G1(w)/|cos w| · D(ωm) · |w·ωm|.
    #[inline]
    pub(crate) fn pdf(&self, w: Vec3, wm: Vec3) -> f32 {
        let cos = w.z.abs();
        if cos == 0.0 {
            return 0.0;
        }
        self.g1(w) / cos * self.d(wm) * w.dot(wm).abs()
    }

    /// A visible normal for `w` (always in the upper hemisphere).
    #[inline]
    pub(crate) fn sample_wm(&self, w: Vec3, u: Vec2) -> Vec3 {
        let mut wh = Vec3::new(self.alpha * w.x, self.alpha * w.y, w.z).normalize();
        if wh.z < 0.0 {
            wh = -wh;
        }
        let t1 = if wh.z < 0.99999 {
            Vec3::Z.cross(wh).normalize()
        } else {
            Vec3::X
        };
        let t2 = wh.cross(t1);
        let mut p = concentric_disk(u);
        let h = (1.0 - p.x * p.x).max(0.0).sqrt();
        let s = (1.0 + wh.z) * 0.5;
        p.y = (1.0 - s) * h + s * p.y;
        let pz = (1.0 - p.length_squared()).max(0.0).sqrt();
        let nh = p.x * t1 + p.y * t2 + pz * wh;
        Vec3::new(self.alpha * nh.x, self.alpha * nh.y, nh.z.max(1e-6)).normalize()
    }
}

/// Unpolarised Fresnel reflectance of a dielectric interface; `eta` is the
/// relative index (inside / outside) and `cos_i` is signed (negative = from inside).
#[inline]
pub(crate) fn fresnel_dielectric(cos_i: f32, eta: f32) -> f32 {
    let mut cos_i = cos_i.clamp(-1.0, 1.0);
    let mut eta = eta;
    if cos_i < 0.0 {
        eta = 1.0 / eta;
        cos_i = -cos_i;
    }
    let sin2_i = 1.0 - cos_i * cos_i;
    let sin2_t = sin2_i / (eta * eta);
    if sin2_t >= 1.0 {
        return 1.0;
    }
    let cos_t = (1.0 - sin2_t).max(0.0).sqrt();
    let r_parl = (eta * cos_i - cos_t) / (eta * cos_i + cos_t);
    let r_perp = (cos_i - eta * cos_t) / (cos_i + eta * cos_t);
    (r_parl * r_parl + r_perp * r_perp) * 0.5
}

/// Fresnel reflectance of a conductor with complex index η + iκ (pbrt-v3's
/// closed form of the complex Fresnel equations), per channel.
#[inline]
pub(crate) fn fresnel_conductor(cos_i: f32, eta: Vec3, k: Vec3) -> Vec3 {
    let c = cos_i.clamp(0.0, 1.0);
    let c2 = Vec3::splat(c * c);
    let s2 = Vec3::splat(1.0 - c * c);
    let eta2 = eta * eta;
    let k2 = k * k;
    let t0 = eta2 - k2 - s2;
    let a2b2 = (t0 * t0 + 4.0 * eta2 * k2).max(Vec3::ZERO).map(f32::sqrt);
    let t1 = a2b2 + c2;
    let a = (0.5 * (a2b2 + t0)).max(Vec3::ZERO).map(f32::sqrt);
    let t2 = 2.0 * c * a;
    let rs = (t1 - t2) / (t1 + t2).max(Vec3::splat(1e-12));
    let t3 = c2 * a2b2 + s2 * s2;
    let t4 = t2 * s2;
    let rp = rs * (t3 - t4) / (t3 + t4).max(Vec3::splat(1e-12));
    (0.5 * (rp + rs)).clamp(Vec3::ZERO, Vec3::ONE)
}

/// Refraction of `wi` about normal `n` with relative index `eta`; returns the
/// transmitted direction and the relative index actually crossed, `None` on
/// total internal reflection.
#[inline]
pub(crate) fn refract(wi: Vec3, n: Vec3, eta: f32) -> Option<(Vec3, f32)> {
    let mut cos_i = n.dot(wi);
    let mut eta = eta;
    let mut n = n;
    if cos_i < 0.0 {
        eta = 1.0 / eta;
        cos_i = -cos_i;
        n = -n;
    }
    let sin2_i = (1.0 - cos_i * cos_i).max(0.0);
    let sin2_t = sin2_i / (eta * eta);
    if sin2_t >= 1.0 {
        return None;
    }
    let cos_t = (1.0 - sin2_t).max(0.0).sqrt();
    Some((-wi / eta + (cos_i / eta - cos_t) * n, eta))
}

#[inline]
pub(crate) fn reflect(wo: Vec3, n: Vec3) -> Vec3 {
    -wo + 2.0 * wo.dot(n) * n
}
