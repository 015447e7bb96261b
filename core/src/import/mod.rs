//! Importers: scenes from other tools' formats, mapped onto [`SceneDesc`](crate::scene::SceneDesc) so
//! that nothing renders differently because of the format it came from.
//! Every file an importer reads besides the main one goes through a
//! resolver, so a caller decides where references may point (a bundle, a
//! directory) and paths cannot escape it.

mod budget;
mod bundle;
pub mod gltf;
mod gltf_spec;
mod limits;
mod load;
pub mod obj;
mod obj_scan;
mod texture;
mod usd;
mod usda_scan;
mod usdc_scan;

use thiserror::Error;

pub use budget::ImportBudget;
pub use limits::{ImportLimits, Limit, MAX_DEPTH};
pub use load::{LoadedFile, SceneFormat, load, load_file, load_with};

/// Stack of a thread that imports scenes. The readers recurse once per
/// nesting level (our USD walk, the USD parser's prim blocks, its
/// composition), bounded by [`ImportLimits::max_depth`] ≤ [`MAX_DEPTH`]; a
/// runtime's default 2 MiB does not hold that, and a thread that
/// overflows its stack aborts the whole process. Only the pages touched
/// are ever committed.
pub const IMPORT_STACK_BYTES: usize = 64 << 20;

/// A builder for a thread that runs imports: named `name`, with
/// [`IMPORT_STACK_BYTES`] of stack. Every caller of [`load`] on untrusted
/// bytes (the coordinator, a worker, `render`) runs it on one.
pub fn import_thread(name: &str) -> std::thread::Builder {
    std::thread::Builder::new()
        .name(name.to_string())
        .stack_size(IMPORT_STACK_BYTES)
}

/// Why a scene file could not be imported. Every variant names the file
/// (inside a bundle: its path there) and the element at fault.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum ImportError {
    #[error("{file}: {message}")]
    Malformed { file: String, message: String },
    /// The scene exceeds one of the [`ImportLimits`].
    #[error("{file}: {message} (limit `{limit}`)")]
    Limit {
        file: String,
        limit: Limit,
        message: String,
    },
    #[error("{file} refers to `{reference}`, which {reason}")]
    Reference {
        file: String,
        reference: String,
        reason: String,
    },
    #[error("{file}: {0}", file = .1)]
    Scene(crate::scene::SceneError, String),
}

/// Why a reference did not resolve: said the same way by every importer.
pub(crate) const NOT_FOUND: &str = "was not found next to it (only regular files inside the upload's bundle, or below the scene's directory, count; symlinks are not followed)";

/// A reference inside a scene file is allowed only as a plain relative path
/// below the scene's own directory: no absolute paths, no `..`, no URLs.
pub fn check_relative_reference(reference: &str) -> Result<(), String> {
    if reference.contains("://") {
        return Err("is a URL; only files next to the scene can be referenced".into());
    }
    let path = std::path::Path::new(reference);
    if path.is_absolute() || reference.starts_with('/') || reference.starts_with('\\') {
        return Err("is an absolute path; only relative paths are allowed".into());
    }
    if path
        .components()
        .any(|c| matches!(c, std::path::Component::ParentDir))
    {
        return Err("leaves the scene's directory (`..`)".into());
    }
    Ok(())
}

/// A camera that frames the axis-aligned box `[min, max]` from +z with a
/// 40° vertical field of view: the default for formats without cameras.
pub(crate) fn framing_camera(min: glam::Vec3, max: glam::Vec3) -> crate::scene::CameraDesc {
    let center = (min + max) * 0.5;
    let radius = ((max - min).length() * 0.5).max(1e-3);
    let fov = 40.0f32;
    let distance = radius / libm::sinf(fov.to_radians() * 0.5);
    crate::scene::CameraDesc::pinhole(
        (center + glam::Vec3::new(0.0, 0.0, distance)).to_array(),
        center.to_array(),
        fov,
    )
}

/// GGX roughness for a Blinn–Phong exponent: α = √(2/(n+2)), roughness = √α.
pub(crate) fn roughness_from_shininess(ns: Option<f32>) -> f32 {
    match ns {
        Some(ns) if ns.is_finite() && ns >= 0.0 => (2.0 / (ns + 2.0)).sqrt().sqrt().clamp(0.0, 1.0),
        _ => 1.0,
    }
}

/// (η, κ) of a conductor with normal-incidence reflectance `r` and edge tint `g`.
pub(crate) fn artist_friendly_conductor(r: f32, g: f32) -> (f32, f32) {
    let r = r.clamp(0.0, 0.99);
    let n_min = (1.0 - r) / (1.0 + r);
    let n_max = (1.0 + r.sqrt()) / (1.0 - r.sqrt());
    let n = g * n_min + (1.0 - g) * n_max;
    let k2 = ((n + 1.0) * (n + 1.0) * r - (n - 1.0) * (n - 1.0)) / (1.0 - r);
    (n, k2.max(0.0).sqrt())
}

/// A conductor whose complex index reproduces reflectance `rgb` at normal
/// incidence, with edge tint = `rgb` (for formats that give metals a colour).
pub(crate) fn conductor_with_reflectance(
    rgb: [f32; 3],
    roughness: f32,
) -> crate::scene::MaterialDesc {
    let (mut eta, mut k) = ([0.0; 3], [0.0; 3]);
    for c in 0..3 {
        (eta[c], k[c]) = artist_friendly_conductor(rgb[c], rgb[c]);
    }
    crate::scene::MaterialDesc::Conductor { eta, k, roughness }
}

/// A diffuse material of albedo `factor ×` the texture `texture` (when
/// there is one): what every format's textured diffuse surface becomes.
pub(crate) fn diffuse(factor: [f32; 3], texture: Option<String>) -> crate::scene::MaterialDesc {
    let factor = factor.map(|c| {
        if c.is_finite() {
            c.clamp(0.0, 1.0)
        } else {
            0.8
        }
    });
    match texture {
        Some(texture) => crate::scene::MaterialDesc::DiffuseTexture {
            texture,
            scale: factor,
        },
        None => crate::scene::MaterialDesc::Diffuse { albedo: factor },
    }
}

/// Normals transformed by `m`'s inverse transpose (pbrt-v4 §3.10.3) and
/// normalised; zero where they degenerate (the core then shades flat).
pub(crate) fn transform_normals(m: glam::Mat4, normals: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let nm = glam::Mat3::from_mat4(m).inverse().transpose();
    normals
        .iter()
        .map(|&n| {
            let v = (nm * glam::Vec3::from(n)).normalize_or_zero();
            if v.is_finite() {
                v.to_array()
            } else {
                [0.0; 3]
            }
        })
        .collect()
}

/// Assembles and validates an imported scene: the camera defaults to one
/// framing the geometry's bounds, and a scene without any light or emitter
/// gets a white environment of radiance 1 so that it is not black.
pub(crate) fn finish(
    file_name: &str,
    camera: Option<crate::scene::CameraDesc>,
    bounds: (glam::Vec3, glam::Vec3),
    materials: std::collections::BTreeMap<String, crate::scene::MaterialDesc>,
    shapes: Vec<crate::scene::ShapeDesc>,
    mut lights: Vec<crate::scene::LightDesc>,
    textures: std::collections::BTreeMap<String, crate::scene::TextureDesc>,
) -> Result<crate::scene::SceneDesc, ImportError> {
    if shapes.is_empty() {
        return Err(ImportError::Malformed {
            file: file_name.to_string(),
            message: "no faces".into(),
        });
    }
    if lights.is_empty() && !shapes.iter().any(|s| s.emission().is_some()) {
        lights.push(crate::scene::LightDesc::Environment { radiance: [1.0; 3] });
    }
    let desc = crate::scene::SceneDesc {
        format: crate::scene::FORMAT,
        camera: camera.unwrap_or_else(|| framing_camera(bounds.0, bounds.1)),
        materials,
        shapes,
        lights,
        textures,
    };
    desc.validate()
        .map_err(|e| ImportError::Scene(e, file_name.to_string()))?;
    Ok(desc)
}
