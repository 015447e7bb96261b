//! Lambertian reflection, f = albedo/π, one-sided, cosine-weighted sampling.

use std::f32::consts::FRAC_1_PI;

use glam::{Vec2, Vec3};

use super::BsdfSample;
use crate::sampling::cosine_hemisphere;

#[derive(Clone, Copy, Debug)]
pub(crate) struct Diffuse {
    pub albedo: Vec3,
}

impl Diffuse {
    #[inline]
    pub(crate) fn eval(&self, wo: Vec3, wi: Vec3) -> Vec3 {
        if wo.z > 0.0 && wi.z > 0.0 {
            self.albedo * FRAC_1_PI
        } else {
            Vec3::ZERO
        }
    }
    #[inline]
    pub(crate) fn pdf(&self, wo: Vec3, wi: Vec3) -> f32 {
        if wo.z > 0.0 && wi.z > 0.0 {
            wi.z * FRAC_1_PI
        } else {
            0.0
        }
    }
    /// `cosine` is `cosine_hemisphere(u)` where the caller computed it
    /// already (the packet loop, eight lanes at once).
    #[inline]
    pub(crate) fn sample(&self, wo: Vec3, u: Vec2, cosine: Option<Vec3>) -> Option<BsdfSample> {
        if wo.z <= 0.0 {
            return None;
        }
        debug_assert!(
            cosine.is_none_or(|c| c.to_array().map(f32::to_bits)
                == cosine_hemisphere(u).to_array().map(f32::to_bits))
        );
        let wi = cosine.unwrap_or_else(|| cosine_hemisphere(u));
        Some(BsdfSample {
            wi,
            f: self.albedo * FRAC_1_PI,
            pdf: wi.z * FRAC_1_PI,
            delta: false,
            eta: 1.0,
        })
    }
}
