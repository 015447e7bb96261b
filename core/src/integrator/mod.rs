//! Estimators of the rendering equation. All four integrators are one path
//! loop ([`path::radiance`]) with a different [`Strategy`] for direct light:
//! sharing the loop is what makes `direct` bit-identical to `path` at
//! max_depth 2 on non-specular scenes, and keeps dimension use identical.

mod path;

pub(crate) use path::radiance;
#[cfg(target_arch = "x86_64")]
pub(crate) use path::{Path, step_lanes};

use crate::settings::{IntegratorKind, RectLightSampling, RenderSettings};

/// How light reaching a vertex is estimated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Strategy {
    /// Emitters count only when a BSDF sample hits them (delta lights are
    /// still sampled explicitly: no BSDF sample can hit them).
    Bsdf,
    /// Light sampling only for direct light; BSDF-sampled hits on emitters
    /// count only after specular bounces (which light sampling cannot do).
    Nee,
    /// Both, weighted by the power heuristic (Veach & Guibas 1995).
    Mis,
}

#[derive(Clone, Copy, Debug)]
pub(crate) struct Params {
    pub strategy: Strategy,
    /// Stop after the first non-specular vertex (the `direct` integrator).
    pub first_vertex_only: bool,
    pub max_depth: u32,
    pub rr_depth: u32,
    pub rect: RectLightSampling,
}

impl Params {
    pub(crate) fn new(s: &RenderSettings) -> Params {
        let (strategy, first_vertex_only) = match s.integrator {
            IntegratorKind::Direct => (Strategy::Mis, true),
            IntegratorKind::PathBsdf => (Strategy::Bsdf, false),
            IntegratorKind::PathNee => (Strategy::Nee, false),
            IntegratorKind::Path => (Strategy::Mis, false),
        };
        Params {
            strategy,
            first_vertex_only,
            max_depth: s.max_depth,
            rr_depth: s.rr_depth,
            rect: s.rect_light_sampling,
        }
    }
}
