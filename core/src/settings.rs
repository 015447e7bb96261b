//! Render settings: everything besides the scene that a sample's value depends on.
//!
//! Target spp, pass size and tile size are deliberately *not* here: by the
//! determinism contract a pixel's samples depend only on (scene, these
//! settings, pixel, sample index), never on how the work was split.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::scene::CameraDesc;

/// Which estimator of the rendering equation to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum IntegratorKind {
    /// Direct lighting at the first non-specular hit (specular chains followed).
    Direct,
    /// BSDF sampling only (delta lights, which no BSDF sample can hit, are sampled explicitly).
    PathBsdf,
    /// Light sampling for direct light, BSDF sampling for indirect light.
    PathNee,
    /// Light and BSDF sampling combined by multiple importance sampling (power heuristic).
    #[default]
    Path,
}

impl IntegratorKind {
    pub const ALL: [IntegratorKind; 4] = [
        IntegratorKind::Direct,
        IntegratorKind::PathBsdf,
        IntegratorKind::PathNee,
        IntegratorKind::Path,
    ];

    pub fn name(self) -> &'static str {
        match self {
            IntegratorKind::Direct => "direct",
            IntegratorKind::PathBsdf => "path-bsdf",
            IntegratorKind::PathNee => "path-nee",
            IntegratorKind::Path => "path",
        }
    }
}

impl std::str::FromStr for IntegratorKind {
    type Err = SettingsError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        IntegratorKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| SettingsError::UnknownIntegrator(s.to_string()))
    }
}

impl std::fmt::Display for IntegratorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How rectangular area lights are sampled for next-event estimation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RectLightSampling {
    /// Uniform in solid angle (spherical rectangle, Ureña et al. 2013). Lower variance near the light.
    #[default]
    SolidAngle,
    /// Uniform in area, `pdf = 1/A` converted by `r² / cos θ'` (the seed's estimator).
    Area,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderSettings {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Maximum path segments from the camera (Mitsuba's convention: 1 = emitters only, 2 = direct light).
    #[serde(default = "default_max_depth")]
    pub max_depth: u32,
    /// Segments after which Russian roulette may end a path (unbiased: survivors are reweighted).
    #[serde(default = "default_rr_depth")]
    pub rr_depth: u32,
    #[serde(default)]
    pub integrator: IntegratorKind,
    /// Seed of every random number of the render (with pixel, sample index and dimension).
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub rect_light_sampling: RectLightSampling,
    /// Replaces the scene's camera when set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraDesc>,
}

fn default_max_depth() -> u32 {
    8
}
fn default_rr_depth() -> u32 {
    5
}

/// Bounds on what a render may ask for; a service can tighten them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Limits {
    pub max_width: u32,
    pub max_height: u32,
    pub max_pixels: u64,
    pub max_depth: u32,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_width: 16384,
            max_height: 16384,
            max_pixels: 64 * 1024 * 1024,
            max_depth: 1024,
        }
    }
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum SettingsError {
    #[error("unknown integrator `{0}`: expected one of direct, path-bsdf, path-nee, path")]
    UnknownIntegrator(String),
    #[error("{field} must be between {min} and {max}, got {got}")]
    OutOfRange {
        field: &'static str,
        min: u64,
        max: u64,
        got: u64,
    },
    #[error("image of {pixels} pixels exceeds the limit of {max} pixels")]
    TooManyPixels { pixels: u64, max: u64 },
    #[error("camera: {0}")]
    Camera(String),
}

impl RenderSettings {
    /// Defaults for an image size: max_depth 8, rr_depth 5, `path`, seed 0.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            max_depth: default_max_depth(),
            rr_depth: default_rr_depth(),
            integrator: IntegratorKind::default(),
            seed: 0,
            rect_light_sampling: RectLightSampling::default(),
            camera: None,
        }
    }

    pub fn validate(&self, limits: &Limits) -> Result<(), SettingsError> {
        let range = |field, min: u64, max: u64, got: u64| {
            if got < min || got > max {
                Err(SettingsError::OutOfRange {
                    field,
                    min,
                    max,
                    got,
                })
            } else {
                Ok(())
            }
        };
        range("width", 1, limits.max_width as u64, self.width as u64)?;
        range("height", 1, limits.max_height as u64, self.height as u64)?;
        let pixels = self.width as u64 * self.height as u64;
        if pixels > limits.max_pixels {
            return Err(SettingsError::TooManyPixels {
                pixels,
                max: limits.max_pixels,
            });
        }
        range(
            "max_depth",
            1,
            limits.max_depth as u64,
            self.max_depth as u64,
        )?;
        range("rr_depth", 1, u32::MAX as u64, self.rr_depth as u64)?;
        if let Some(camera) = &self.camera {
            camera.validate().map_err(SettingsError::Camera)?;
        }
        Ok(())
    }
}
