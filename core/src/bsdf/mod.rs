//! Materials as BSDFs. Each has `eval`, `pdf` and `sample` that agree (the
//! χ² tests in `tests.rs` hold them to it). All directions are in the local
//! shading frame, z = the surface normal, both pointing away from the surface.

mod conductor;
mod dielectric;
mod diffuse;
pub(crate) mod microfacet;
#[cfg(test)]
mod tests;

use glam::{Vec2, Vec3};

pub(crate) use conductor::Conductor;
pub(crate) use dielectric::Dielectric;
pub(crate) use diffuse::Diffuse;

/// One sampled scattering direction.
#[derive(Clone, Copy, Debug)]
pub(crate) struct BsdfSample {
    pub wi: Vec3,
    /// BSDF value f(ωo, ωi) (for delta lobes: the delta's weight divided by |cos|).
    pub f: Vec3,
    /// Solid-angle density (for delta lobes: the lobe's discrete probability).
    pub pdf: f32,
    pub delta: bool,
    /// Relative index crossed (1 for reflection): radiance scales by 1/η² through it.
    pub eta: f32,
}

impl BsdfSample {
    /// f·|cos θi| / pdf: the path-throughput factor.
    #[inline]
    pub(crate) fn weight(&self) -> Vec3 {
        self.f * (self.wi.z.abs() / self.pdf)
    }
}

#[derive(Clone, Copy, Debug)]
pub(crate) enum Material {
    Diffuse(Diffuse),
    Conductor(Conductor),
    Dielectric(Dielectric),
}

impl Material {
    /// Only delta lobes: light sampling is useless there.
    #[inline]
    pub(crate) fn is_delta(&self) -> bool {
        match self {
            Material::Diffuse(_) => false,
            Material::Conductor(c) => c.is_delta(),
            Material::Dielectric(d) => d.is_delta(),
        }
    }

    /// Whether a surface seen from behind its normal is a black absorber.
    #[inline]
    pub(crate) fn one_sided(&self) -> bool {
        !matches!(self, Material::Dielectric(_))
    }

    /// Diffuse, the common case and a few instructions, inline; the
    /// glossy materials out of line ([`eval_glossy`](Self::eval_glossy)).
    /// With the whole match merely `#[inline]`, LLVM kept it a call,
    /// compiled for the baseline CPU rather than into the render loop's
    /// copy (cornell-box: −2.6 % instructions this way).
    #[inline(always)]
    pub(crate) fn eval(&self, wo: Vec3, wi: Vec3) -> Vec3 {
        match self {
            Material::Diffuse(m) => m.eval(wo, wi),
            _ => self.eval_glossy(wo, wi),
        }
    }

    #[inline(never)]
    fn eval_glossy(&self, wo: Vec3, wi: Vec3) -> Vec3 {
        match self {
            Material::Diffuse(m) => m.eval(wo, wi),
            Material::Conductor(m) => m.eval(wo, wi),
            Material::Dielectric(m) => m.eval(wo, wi),
        }
    }

    /// As [`eval`](Self::eval): diffuse inline, the rest out of line.
    #[inline(always)]
    pub(crate) fn pdf(&self, wo: Vec3, wi: Vec3) -> f32 {
        match self {
            Material::Diffuse(m) => m.pdf(wo, wi),
            _ => self.pdf_glossy(wo, wi),
        }
    }

    #[inline(never)]
    fn pdf_glossy(&self, wo: Vec3, wi: Vec3) -> f32 {
        match self {
            Material::Diffuse(m) => m.pdf(wo, wi),
            Material::Conductor(m) => m.pdf(wo, wi),
            Material::Dielectric(m) => m.pdf(wo, wi),
        }
    }

    /// `uc` picks a lobe, `u` the direction within it.
    #[cfg(any(test, feature = "kernels"))]
    #[inline(always)]
    pub(crate) fn sample(&self, wo: Vec3, uc: f32, u: Vec2) -> Option<BsdfSample> {
        self.sample_with(wo, || uc, u, None)
    }

    /// [`sample`](Self::sample) that draws the lobe choice only from
    /// materials with more than one lobe: the integrator then skips
    /// computing a sample group nothing reads. `cosine` is
    /// `cosine_hemisphere(u)` where the caller computed it already (the
    /// packet loop, eight lanes at once); only a diffuse BSDF uses it.
    #[inline(always)]
    pub(crate) fn sample_with(
        &self,
        wo: Vec3,
        uc: impl FnOnce() -> f32,
        u: Vec2,
        cosine: Option<Vec3>,
    ) -> Option<BsdfSample> {
        let s = match self {
            Material::Diffuse(m) => m.sample(wo, u, cosine),
            Material::Conductor(m) => m.sample(wo, u),
            Material::Dielectric(m) => m.sample(wo, uc(), u),
        }?;
        // Guard every estimator downstream: no zero or non-finite pdfs or values leave here.
        (s.pdf > 0.0 && s.pdf.is_finite() && s.f.is_finite() && s.wi.is_finite() && s.wi.z != 0.0)
            .then_some(s)
    }
}
