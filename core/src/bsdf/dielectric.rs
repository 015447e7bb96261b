//! Glass: smooth (delta) or rough (GGX) dielectric interface, two-sided,
//! with reflection and refraction chosen by Fresnel. Rough transmission is
//! Walter et al. 2007, eqs. 21 and 17 (generalised half vector); the code
//! follows pbrt-v4's `DielectricBxDF`. Radiance is scaled by 1/η² when it
//! crosses the interface (Veach 1997, §5.2), since we trace from the camera.

use glam::{Vec2, Vec3};

use super::BsdfSample;
use super::microfacet::{Ggx, fresnel_dielectric, reflect, refract};

#[derive(Clone, Copy, Debug)]
pub(crate) struct Dielectric {
    /// Index inside relative to outside (the normal points outside).
    pub eta: f32,
    pub ggx: Ggx,
}

impl Dielectric {
    pub(crate) fn is_delta(&self) -> bool {
        self.eta == 1.0 || self.ggx.is_smooth()
    }

    /// The generalised half vector of (ωo, ωi), facing +z, and the relative
    /// index for transmission; `None` for degenerate or back-facing configurations.
    #[inline]
    fn half_vector(&self, wo: Vec3, wi: Vec3) -> Option<(Vec3, f32, bool)> {
        let (cos_o, cos_i) = (wo.z, wi.z);
        let reflect = cos_o * cos_i > 0.0;
        let etap = if reflect {
            1.0
        } else if cos_o > 0.0 {
            self.eta
        } else {
            1.0 / self.eta
        };
        let wm = wi * etap + wo;
        if cos_i == 0.0 || cos_o == 0.0 || wm.length_squared() == 0.0 {
            return None;
        }
        let mut wm = wm.normalize();
        if wm.z < 0.0 {
            wm = -wm;
        }
        // Discard back-facing microfacets.
        if wm.dot(wi) * cos_i < 0.0 || wm.dot(wo) * cos_o < 0.0 {
            return None;
        }
        Some((wm, etap, reflect))
    }

    #[inline]
    pub(crate) fn eval(&self, wo: Vec3, wi: Vec3) -> Vec3 {
        if self.is_delta() {
            return Vec3::ZERO;
        }
        let Some((wm, etap, is_reflect)) = self.half_vector(wo, wi) else {
            return Vec3::ZERO;
        };
        let f = fresnel_dielectric(wo.dot(wm), self.eta);
        let v = if is_reflect {
            self.ggx.d(wm) * self.ggx.g(wo, wi) * f / (4.0 * wi.z * wo.z).abs()
        } else {
            let denom = wi.dot(wm) + wo.dot(wm) / etap;
            let denom = denom * denom * wi.z * wo.z;
            self.ggx.d(wm)
                * (1.0 - f)
                * self.ggx.g(wo, wi)
                * (wi.dot(wm) * wo.dot(wm) / denom).abs()
                / (etap * etap)
        };
        Vec3::splat(v)
    }

    #[inline]
    pub(crate) fn pdf(&self, wo: Vec3, wi: Vec3) -> f32 {
        if self.is_delta() {
            return 0.0;
        }
        let Some((wm, etap, is_reflect)) = self.half_vector(wo, wi) else {
            return 0.0;
        };
        let r = fresnel_dielectric(wo.dot(wm), self.eta);
        if is_reflect {
            self.ggx.pdf(wo, wm) / (4.0 * wo.dot(wm).abs()) * r
        } else {
            let denom = wi.dot(wm) + wo.dot(wm) / etap;
            self.ggx.pdf(wo, wm) * wi.dot(wm).abs() / (denom * denom) * (1.0 - r)
        }
    }

    // Inlined: see `Conductor::sample`.
    #[inline(always)]
    pub(crate) fn sample(&self, wo: Vec3, uc: f32, u: Vec2) -> Option<BsdfSample> {
        if self.is_delta() {
            let r = fresnel_dielectric(wo.z, self.eta);
            if uc < r {
                let wi = Vec3::new(-wo.x, -wo.y, wo.z);
                return Some(BsdfSample {
                    wi,
                    f: Vec3::splat(r / wi.z.abs()),
                    pdf: r,
                    delta: true,
                    eta: 1.0,
                });
            }
            let (wi, etap) = refract(wo, Vec3::Z, self.eta)?;
            return Some(BsdfSample {
                wi,
                f: Vec3::splat((1.0 - r) / wi.z.abs() / (etap * etap)),
                pdf: 1.0 - r,
                delta: true,
                eta: etap,
            });
        }
        let wm = self.ggx.sample_wm(wo, u);
        let r = fresnel_dielectric(wo.dot(wm), self.eta);
        if uc < r {
            let wi = reflect(wo, wm);
            if wo.z * wi.z <= 0.0 {
                return None;
            }
            let pdf = self.ggx.pdf(wo, wm) / (4.0 * wo.dot(wm).abs()) * r;
            let f = self.ggx.d(wm) * self.ggx.g(wo, wi) * r / (4.0 * wi.z * wo.z).abs();
            Some(BsdfSample {
                wi,
                f: Vec3::splat(f),
                pdf,
                delta: false,
                eta: 1.0,
            })
        } else {
            let (wi, etap) = refract(wo, wm, self.eta)?;
            if wo.z * wi.z >= 0.0 || wi.z == 0.0 {
                return None;
            }
            let denom = wi.dot(wm) + wo.dot(wm) / etap;
            let denom2 = denom * denom;
            let pdf = self.ggx.pdf(wo, wm) * wi.dot(wm).abs() / denom2 * (1.0 - r);
            let f = (1.0 - r)
                * self.ggx.d(wm)
                * self.ggx.g(wo, wi)
                * (wi.dot(wm) * wo.dot(wm) / (wi.z * wo.z * denom2)).abs()
                / (etap * etap);
            Some(BsdfSample {
                wi,
                f: Vec3::splat(f),
                pdf,
                delta: false,
                eta: etap,
            })
        }
    }
}
