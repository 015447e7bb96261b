//! Metal: GGX microfacet reflection with complex Fresnel (Walter et al. 2007,
//! "Microfacet Models for Refraction through Rough Surfaces", eq. 20), one-sided;
//! a perfect mirror below [`super::microfacet::SMOOTH_ALPHA`].

use glam::{Vec2, Vec3};

use super::BsdfSample;
use super::microfacet::{Ggx, fresnel_conductor, reflect};

#[derive(Clone, Copy, Debug)]
pub(crate) struct Conductor {
    pub eta: Vec3,
    pub k: Vec3,
    pub ggx: Ggx,
}

impl Conductor {
    pub(crate) fn is_delta(&self) -> bool {
        self.ggx.is_smooth()
    }

    #[inline]
    pub(crate) fn eval(&self, wo: Vec3, wi: Vec3) -> Vec3 {
        if self.is_delta() || wo.z <= 0.0 || wi.z <= 0.0 {
            return Vec3::ZERO;
        }
        let wm = wo + wi;
        if wm.length_squared() == 0.0 {
            return Vec3::ZERO;
        }
        let wm = wm.normalize();
        let f = fresnel_conductor(wo.dot(wm).abs(), self.eta, self.k);
        f * (self.ggx.d(wm) * self.ggx.g(wo, wi) / (4.0 * wo.z * wi.z))
    }

    #[inline]
    pub(crate) fn pdf(&self, wo: Vec3, wi: Vec3) -> f32 {
        if self.is_delta() || wo.z <= 0.0 || wi.z <= 0.0 {
            return 0.0;
        }
        let wm = wo + wi;
        if wm.length_squared() == 0.0 {
            return 0.0;
        }
        let wm = wm.normalize();
        self.ggx.pdf(wo, wm) / (4.0 * wo.dot(wm).abs())
    }

    // Inlined like the other BSDFs' samplers: called out of line, it
    // returned its sample through memory, and the diffuse arm's sample,
    // merged with it, went through the same stack slot, where an 8-byte
    // load across a 16-byte store's halves missed store forwarding (3 % of
    // the render loop's perf samples on that load).
    #[inline(always)]
    pub(crate) fn sample(&self, wo: Vec3, u: Vec2) -> Option<BsdfSample> {
        if wo.z <= 0.0 {
            return None;
        }
        if self.is_delta() {
            let wi = Vec3::new(-wo.x, -wo.y, wo.z);
            return Some(BsdfSample {
                wi,
                f: fresnel_conductor(wi.z, self.eta, self.k) / wi.z,
                pdf: 1.0,
                delta: true,
                eta: 1.0,
            });
        }
        let wm = self.ggx.sample_wm(wo, u);
        let wi = reflect(wo, wm);
        if wi.z <= 0.0 {
            return None;
        }
        let pdf = self.ggx.pdf(wo, wm) / (4.0 * wo.dot(wm).abs());
        let f = fresnel_conductor(wo.dot(wm).abs(), self.eta, self.k)
            * (self.ggx.d(wm) * self.ggx.g(wo, wi) / (4.0 * wo.z * wi.z));
        Some(BsdfSample {
            wi,
            f,
            pdf,
            delta: false,
            eta: 1.0,
        })
    }
}
