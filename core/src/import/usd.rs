//! USD stages (`.usda`, `.usdc`, and `.usdz` through [`super::Bundle`])
//! through the pure-Rust `openusd` reader, which composes the stage
//! (sublayers, references, payloads, variants); this module maps the
//! composed prims onto [`SceneDesc`].
//!
//! - `Mesh`: points, faceVertexCounts/Indices (n-gons fan-triangulated),
//!   `orientation`; authored `normals` (vertex, faceVarying, uniform,
//!   constant, with `:indices`) decide which side of each triangle faces
//!   out, because the core's materials are one-sided, and vertex or
//!   faceVarying ones become shading normals; `primvars:st` gives textured
//!   meshes their texture coordinates (one vertex per face corner then).
//!   `GeomSubset`s of faces with their own `material:binding` split the mesh
//!   by material.
//! - `Sphere` (uniformly scaled) and `Cube` (`size`) as analytic shapes.
//! - `xformOp:*` stacks (through `openusd`'s `Xformable`), inherited down the
//!   namespace, `!resetXformStack!`, the stage's `upAxis` (Z-up is turned to
//!   our Y-up) and `metersPerUnit` (scenes are in metres). References,
//!   payloads and instances compose through `openusd`; inactive, abstract
//!   (`class`), invisible, guide and proxy prims are skipped.
//! - `UsdPreviewSurface` via `material:binding` (inherited): `opacity` < 1 →
//!   dielectric of `ior`; `metallic` ≥ 0.5 → conductor reproducing
//!   `diffuseColor`; else diffuse. `emissiveColor` makes the mesh an area
//!   light. A `UsdUVTexture` on `diffuseColor` makes a textured diffuse
//!   material read through `st` (a metal takes its mean linear colour). An unbound gprim takes
//!   its `primvars:displayColor` (mean) as a diffuse colour.
//! - `UsdLux` with radiance `intensity × color × 2^exposure` (÷ area when
//!   `normalize`): `RectLight` and `DiskLight` → emissive quad / disk facing
//!   −Z; `SphereLight` → emissive sphere, or for radius 0 / `treatAsPoint` a
//!   point light of intensity L/4 (the limit of a normalised sphere light),
//!   a spot along −Z when `shaping:cone:angle` < 90° (inner angle
//!   angle × (1 − softness));
//!   `DistantLight` → distant light of irradiance L (× the cone's solid
//!   angle unless `normalize`); `DomeLight` → constant environment, or an
//!   environment map from its latlong `texture:file`.
//! - The first `Camera`: focalLength and verticalAperture give the field
//!   of view; fStop/focusDistance a thin lens; an authored `clippingRange`
//!   clips camera rays. An orthographic one views a window
//!   verticalAperture tenths of a unit tall.
//!
//! Every file the stage opens goes through [`BundleResolver`]: only plain
//! relative paths inside the upload resolve.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::io::Cursor;
use std::rc::Rc;

use glam::{DMat4, DVec3, Mat4, Vec3};
use openusd::sdf::Value;
use openusd::usd::{Prim, SchemaBase, SchemaKind, Stage, TimeCode};
use openusd::{ar, gf, sdf};

use super::load::SceneFiles;
use super::{
    ImportBudget, ImportError, Limit, check_relative_reference, conductor_with_reflectance, finish,
};
use crate::scene::{CameraDesc, LightDesc, MaterialDesc, SceneDesc, ShapeDesc, TransformDesc};

/// Segments of a `DiskLight`'s polygon.
const DISK_SEGMENTS: u32 = 32;
/// UsdPreviewSurface's default `diffuseColor`.
const DEFAULT_DIFFUSE: [f32; 3] = [0.18; 3];
/// The material of light geometry: black, so the light only emits.
const LIGHT_MATERIAL: &str = "usd:light";
const DEFAULT_MATERIAL: &str = "usd:default";

/// Imports the USD layer `name` (a path inside the upload, `bytes` its
/// content); other layers and textures come from `files`.
pub(crate) fn import(
    name: &str,
    bytes: &[u8],
    files: Rc<dyn SceneFiles>,
    budget: Rc<ImportBudget>,
) -> Result<SceneDesc, ImportError> {
    // `openusd` is young; a parser panic on a hostile file must become an
    // error for this one upload, not take down the coordinator or a worker.
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        import_stage(name, bytes, files, &budget)
    }));
    outcome.unwrap_or_else(|_| {
        Err(malformed(
            name,
            "the USD reader failed on this file (it is malformed or uses a feature it does not support)",
        ))
    })
}

fn malformed(file: &str, message: impl Into<String>) -> ImportError {
    ImportError::Malformed {
        file: file.to_string(),
        message: message.into(),
    }
}

/// Serves layers and assets from the upload only; remembers what it refused.
struct BundleResolver {
    /// The root layer's path inside the upload.
    root: String,
    /// The root layer's bytes (not among `files` for a single-file upload).
    root_bytes: Vec<u8>,
    /// The rest of the upload.
    files: Rc<dyn SceneFiles>,
    /// References refused (outside the upload), with why.
    refused: Rc<RefCell<Vec<(String, String)>>>,
    /// A layer refused as malformed before `openusd` parsed it (a name or
    /// path its composition would loop on), with why.
    malformed: Rc<RefCell<Option<ImportError>>>,
    /// Charged for every layer opened, and the keeper of the depth limit
    /// that every layer is checked against before `openusd` parses it.
    budget: Rc<ImportBudget>,
}

impl BundleResolver {
    /// A layer's bytes, refused (with the reason kept in the budget) when
    /// the USD parser could not be trusted with them: USDA nested deeper
    /// than the depth limit, whose recursive parse would overflow the
    /// stack, or a zip (a `.usdz` referenced from a layer, which `openusd`
    /// would unpack itself, outside our bundle limits).
    fn bytes(&self, id: &str) -> Option<Vec<u8>> {
        let bytes = if id == self.root {
            self.root_bytes.clone()
        } else {
            self.files.read(id)?
        };
        if bytes.starts_with(super::bundle::ZIP_MAGIC) {
            self.refused.borrow_mut().push((
                id.to_string(),
                "is a zip (.usdz); a package inside an upload is not supported, unpack it into the bundle".into(),
            ));
            return None;
        }
        let limits = self.budget.limits();
        if bytes.starts_with(b"PXR-USDC") {
            use super::usdc_scan::{Refusal, check};
            let (limit, message) = match check(&bytes, limits.max_depth, limits.max_nodes) {
                // Unreadable: the parser says what is wrong.
                Ok(()) | Err(Refusal::Unreadable(_)) => return Some(bytes),
                Err(Refusal::Deep) => (
                    Limit::Depth,
                    format!(
                        "dictionary or time-sample values nested deeper than {} (or in a cycle)",
                        limits.max_depth
                    ),
                ),
                Err(Refusal::Many(n)) => (
                    Limit::Nodes,
                    format!(
                        "a field's nested values expand to {n}, more than {}",
                        limits.max_nodes
                    ),
                ),
            };
            self.budget.refuse(id, limit, message);
            return None;
        }
        let text = bytes.strip_prefix("\u{feff}".as_bytes()).unwrap_or(&bytes);
        if text.trim_ascii_start().starts_with(b"#usda") {
            let max = limits.max_depth;
            if let Err(deep) = super::usda_scan::check_nesting(text, max) {
                let place = if deep.in_expression {
                    "an expression's brackets"
                } else {
                    "blocks ({ }, ( ), [ ])"
                };
                let _ = self
                    .budget
                    .depth(id, max + 1, &format!("line {}: {place} are", deep.line));
                return None;
            }
            if let Err(bad) = super::usda_scan::check_names(text) {
                self.malformed.borrow_mut().get_or_insert(malformed(
                    id,
                    format!("line {}: `{}`: {}", bad.line, bad.text, bad.why),
                ));
                return None;
            }
        }
        Some(bytes)
    }
}

impl ar::Resolver for BundleResolver {
    fn create_identifier(&self, asset_path: &str, anchor: Option<&ar::ResolvedPath>) -> String {
        if asset_path.is_empty() || check_relative_reference(asset_path).is_err() {
            // Left as written: `resolve` refuses it and records why.
            return asset_path.to_string();
        }
        let dir = anchor
            .map(|a| super::bundle::parent(&a.to_string_lossy()).to_string())
            .unwrap_or_default();
        super::bundle::join(&dir, asset_path).unwrap_or_else(|| asset_path.to_string())
    }

    fn resolve(&self, asset_path: &str) -> Option<ar::ResolvedPath> {
        if let Err(reason) = check_relative_reference(asset_path) {
            self.refused
                .borrow_mut()
                .push((asset_path.to_string(), reason));
            return None;
        }
        let id = super::bundle::normalise(asset_path);
        (id == self.root || self.files.len(&id).is_some()).then(|| ar::ResolvedPath::new(id))
    }

    fn resolve_for_new_asset(&self, _asset_path: &str) -> Option<ar::ResolvedPath> {
        None // importing never writes
    }

    fn open_asset(&self, resolved: &ar::ResolvedPath) -> std::io::Result<Box<dyn ar::Asset>> {
        let id = resolved.to_string_lossy().to_string();
        self.bytes(&id)
            .map(|b| Box::new(Cursor::new(b)) as Box<dyn ar::Asset>)
            .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::NotFound, id))
    }

    fn get_modification_timestamp(
        &self,
        _asset_path: &str,
        _resolved: &ar::ResolvedPath,
    ) -> Option<std::time::SystemTime> {
        None
    }

    fn identity(&self) -> String {
        "farm-bundle".into()
    }
}

/// Any prim viewed as `Xformable`, so its `xformOp` stack composes the
/// same way whatever its type.
struct AnyXformable(Prim);

impl SchemaBase for AnyXformable {
    const KIND: SchemaKind = SchemaKind::ConcreteTyped;
    fn prim(&self) -> &Prim {
        &self.0
    }
}
impl openusd::schemas::geom::Imageable for AnyXformable {}
impl openusd::schemas::geom::Xformable for AnyXformable {}

/// A USD matrix (row vectors, translation in the last row) as glam's
/// column-vector matrix: the same 16 numbers read as columns.
fn to_dmat4(m: &gf::Matrix4d) -> DMat4 {
    DMat4::from_cols_array(&m.0)
}

fn f64_of(v: &Value) -> Option<f64> {
    match v {
        Value::Float(f) => Some(*f as f64),
        Value::Double(d) => Some(*d),
        Value::Half(h) => Some(h.to_f64()),
        Value::Int(i) => Some(*i as f64),
        _ => None,
    }
}

fn vec3_of(v: &Value) -> Option<DVec3> {
    match v {
        Value::Vec3f(v) => Some(DVec3::new(v.x as f64, v.y as f64, v.z as f64)),
        Value::Vec3d(v) => Some(DVec3::new(v.x, v.y, v.z)),
        Value::Vec3h(v) => Some(DVec3::new(v.x.to_f64(), v.y.to_f64(), v.z.to_f64())),
        _ => None,
    }
}

fn vec3_array_of(v: &Value) -> Option<Vec<DVec3>> {
    Some(match v {
        Value::Vec3fVec(a) => a
            .iter()
            .map(|v| DVec3::new(v.x as f64, v.y as f64, v.z as f64))
            .collect(),
        Value::Vec3dVec(a) => a.iter().map(|v| DVec3::new(v.x, v.y, v.z)).collect(),
        Value::Vec3hVec(a) => a
            .iter()
            .map(|v| DVec3::new(v.x.to_f64(), v.y.to_f64(), v.z.to_f64()))
            .collect(),
        _ => return None,
    })
}

fn vec2_array_of(v: &Value) -> Option<Vec<glam::DVec2>> {
    use glam::DVec2;
    Some(match v {
        Value::Vec2fVec(a) => a
            .iter()
            .map(|v| DVec2::new(v.x as f64, v.y as f64))
            .collect(),
        Value::Vec2dVec(a) => a.iter().map(|v| DVec2::new(v.x, v.y)).collect(),
        Value::Vec2hVec(a) => a
            .iter()
            .map(|v| DVec2::new(v.x.to_f64(), v.y.to_f64()))
            .collect(),
        _ => return None,
    })
}

/// The first index (position and value) outside `0..len`.
fn out_of_range(indices: &[i64], len: usize) -> Option<(usize, i64)> {
    indices
        .iter()
        .copied()
        .enumerate()
        .find(|&(_, x)| x < 0 || x as usize >= len)
}

fn int_array_of(v: &Value) -> Option<Vec<i64>> {
    Some(match v {
        Value::IntVec(a) => a.iter().map(|&i| i as i64).collect(),
        Value::Int64Vec(a) => a.clone(),
        Value::UintVec(a) => a.iter().map(|&i| i as i64).collect(),
        _ => return None,
    })
}

fn token_of(v: &Value) -> Option<&str> {
    match v {
        Value::Token(t) => Some(t.as_str()),
        Value::String(s) => Some(s.as_str()),
        _ => None,
    }
}

/// Reads prims of one stage; errors name the layer and the prim.
struct Reader<'a> {
    file: &'a str,
    stage: &'a Stage,
    files: Rc<dyn SceneFiles>,
    budget: &'a ImportBudget,
    time: TimeCode,
    materials: BTreeMap<String, MaterialDesc>,
    /// Decoded diffuse textures by their path inside the upload.
    textures: BTreeMap<String, crate::scene::TextureDesc>,
    /// Bound material path → (material name, emission).
    bound: BTreeMap<String, (String, Option<[f32; 3]>)>,
    shapes: Vec<ShapeDesc>,
    lights: Vec<LightDesc>,
    camera: Option<CameraDesc>,
    min: Vec3,
    max: Vec3,
}

impl Reader<'_> {
    fn err(&self, prim: &Prim, message: impl std::fmt::Display) -> ImportError {
        malformed(
            self.file,
            format!("prim {}: {message}", prim.path().as_str()),
        )
    }

    fn value(&self, prim: &Prim, attr: &str) -> Result<Option<Value>, ImportError> {
        let a = prim.attribute(attr);
        let v = a
            .get_at::<Value>(self.time)
            .map_err(|e| self.err(prim, format!("attribute `{attr}`: {e}")))?;
        Ok(v)
    }

    fn scalar(&self, prim: &Prim, attrs: &[&str], default: f64) -> Result<f64, ImportError> {
        for attr in attrs {
            if let Some(v) = self.value(prim, attr)? {
                let x = f64_of(&v)
                    .ok_or_else(|| self.err(prim, format!("`{attr}` is not a number: {v:?}")))?;
                if !x.is_finite() {
                    return Err(self.err(prim, format!("`{attr}` is not finite ({x})")));
                }
                return Ok(x);
            }
        }
        Ok(default)
    }

    fn vec3(&self, prim: &Prim, attrs: &[&str], default: DVec3) -> Result<DVec3, ImportError> {
        for attr in attrs {
            if let Some(v) = self.value(prim, attr)? {
                let x = vec3_of(&v)
                    .ok_or_else(|| self.err(prim, format!("`{attr}` is not a 3-vector: {v:?}")))?;
                if !x.is_finite() {
                    return Err(self.err(prim, format!("`{attr}` is not finite ({x})")));
                }
                return Ok(x);
            }
        }
        Ok(default)
    }

    fn token(&self, prim: &Prim, attr: &str) -> Result<Option<String>, ImportError> {
        Ok(self
            .value(prim, attr)?
            .as_ref()
            .and_then(token_of)
            .map(str::to_string))
    }

    fn local_transform(&self, prim: &Prim) -> Result<(DMat4, bool), ImportError> {
        use openusd::schemas::geom::Xformable;
        let x = AnyXformable(prim.clone());
        let m = x
            .local_to_parent_transform(self.time)
            .map_err(|e| self.err(prim, format!("xformOp stack: {e}")))?;
        let resets = x
            .resets_xform_stack()
            .map_err(|e| self.err(prim, format!("xformOpOrder: {e}")))?;
        let m = to_dmat4(&m);
        if !m.is_finite() {
            return Err(self.err(prim, "xformOp stack is not finite (NaN or infinity)"));
        }
        Ok((m, resets))
    }

    fn grow(&mut self, p: Vec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }

    /// Walks `prim` and its descendants. `root` is the stage correction
    /// (up axis, units) that `!resetXformStack!` falls back to.
    fn walk(
        &mut self,
        prim: &Prim,
        parent: DMat4,
        root: DMat4,
        binding: Option<String>,
        depth: usize,
    ) -> Result<(), ImportError> {
        let at = format!("prim {}: the namespace is", prim.path().as_str());
        self.budget.depth(self.file, depth, &at)?;
        // Composition (references, instances) can multiply prims far
        // beyond what the layers hold: every one composed is counted.
        self.budget.visit(self.file, 1)?;
        let active = prim.is_active().map_err(|e| self.err(prim, e))?;
        let defined = prim.is_defined().map_err(|e| self.err(prim, e))?;
        // `class` prims are templates for others to inherit or reference, not geometry.
        let abstract_ = prim.is_abstract().map_err(|e| self.err(prim, e))?;
        if !active || !defined || abstract_ {
            return Ok(());
        }
        if self.token(prim, "visibility")?.as_deref() == Some("invisible")
            || matches!(
                self.token(prim, "purpose")?.as_deref(),
                Some("guide" | "proxy")
            )
        {
            return Ok(());
        }
        let type_name = prim
            .type_name()
            .map_err(|e| self.err(prim, e))?
            .map(|t| t.as_str().to_string())
            .unwrap_or_default();
        if matches!(type_name.as_str(), "Material" | "Shader" | "NodeGraph") {
            return Ok(()); // shading networks are read through bindings
        }
        let (local, resets) = self.local_transform(prim)?;
        let world = if resets { root * local } else { parent * local };
        let binding = match prim
            .relationship("material:binding")
            .targets()
            .map_err(|e| self.err(prim, format!("material:binding: {e}")))?
            .first()
        {
            Some(t) => Some(t.as_str().to_string()),
            None => binding,
        };
        match type_name.as_str() {
            "Mesh" => self.mesh(prim, &world, binding.as_deref())?,
            "Sphere" => self.sphere(prim, &world, binding.as_deref())?,
            "Cube" => self.cube(prim, &world, binding.as_deref())?,
            "Camera" => self.camera(prim, &world)?,
            "RectLight" | "DiskLight" | "SphereLight" | "DistantLight" | "DomeLight" => {
                self.light(prim, &type_name, &world, &root)?
            }
            _ => {}
        }
        for child in prim.children().map_err(|e| self.err(prim, e))? {
            self.walk(&child, world, root, binding.clone(), depth + 1)?;
        }
        Ok(())
    }

    /// The material (and emission) bound at `path`, converted once.
    fn material(
        &mut self,
        prim: &Prim,
        path: Option<&str>,
    ) -> Result<(String, Option<[f32; 3]>), ImportError> {
        let Some(path) = path else {
            // Unbound: the prim's displayColor (its mean), as USD viewers show it.
            if let Some(colors) = self
                .value(prim, "primvars:displayColor")?
                .as_ref()
                .and_then(vec3_array_of)
                .filter(|c| !c.is_empty() && c.iter().all(|v| v.is_finite()))
            {
                let mean = colors.iter().sum::<DVec3>() / colors.len() as f64;
                let albedo = mean.clamp(DVec3::ZERO, DVec3::ONE).as_vec3().to_array();
                let name = format!("usd:displayColor{albedo:?}");
                self.materials
                    .entry(name.clone())
                    .or_insert(MaterialDesc::Diffuse { albedo });
                return Ok((name, None));
            }
            self.materials
                .entry(DEFAULT_MATERIAL.into())
                .or_insert(MaterialDesc::Diffuse {
                    albedo: DEFAULT_DIFFUSE,
                });
            return Ok((DEFAULT_MATERIAL.into(), None));
        };
        if let Some(m) = self.bound.get(path) {
            return Ok(m.clone());
        }
        let sdf_path =
            sdf::Path::new(path).map_err(|e| self.err(prim, format!("binding {path}: {e}")))?;
        let surface = openusd::schemas::shade::read_preview_surface(self.stage, &sdf_path)
            .map_err(|e| self.err(prim, format!("material {path}: {e}")))?;
        use openusd::schemas::shade::Channel;
        let (desc, emission) = match surface {
            None => (
                MaterialDesc::Diffuse {
                    albedo: DEFAULT_DIFFUSE,
                },
                None,
            ),
            Some(s) => {
                let scalar = |c: &Channel<f32>, default: f32| match c {
                    Channel::Value(v) if v.is_finite() => *v,
                    _ => default,
                };
                let color = |c: &Channel<gf::Vec3f>| match c {
                    Channel::Value(v) if v.x.is_finite() && v.y.is_finite() && v.z.is_finite() => {
                        Some([v.x, v.y, v.z])
                    }
                    _ => None,
                };
                let mut texture = None;
                let diffuse = match &s.diffuse_color {
                    Channel::Texture(file) => {
                        let (resolved, decoded) = self.read_texture(prim, file)?;
                        let mean = super::texture::mean_linear_rgb(&decoded);
                        texture = Some((resolved, decoded));
                        mean
                    }
                    c => color(c).unwrap_or(DEFAULT_DIFFUSE),
                }
                .map(|c| c.clamp(0.0, 1.0));
                let roughness = scalar(&s.roughness, 0.5).clamp(0.0, 1.0);
                let metallic = scalar(&s.metallic, 0.0);
                let opacity = scalar(&s.opacity, 1.0);
                let desc = if opacity < 1.0 {
                    let ior = scalar(&s.ior, 1.5);
                    let ior = if (1.0 / 8.0..=8.0).contains(&ior) {
                        ior
                    } else {
                        1.5
                    };
                    MaterialDesc::Dielectric { ior, roughness }
                } else if metallic >= 0.5 {
                    conductor_with_reflectance(diffuse, roughness)
                } else if let Some((name, decoded)) = texture {
                    // The texture replaces diffuseColor, read through `st`.
                    self.textures.insert(name.clone(), decoded);
                    super::diffuse([1.0; 3], Some(name))
                } else {
                    MaterialDesc::Diffuse { albedo: diffuse }
                };
                let emission = color(&s.emissive_color)
                    .map(|e| e.map(|c| c.max(0.0)))
                    .filter(|e| e.iter().any(|&c| c > 0.0));
                (desc, emission)
            }
        };
        let name = format!("usd:{path}");
        self.materials.insert(name.clone(), desc);
        self.bound
            .insert(path.to_string(), (name.clone(), emission));
        Ok((name, emission))
    }

    /// A DomeLight of radiance `radiance`: constant, or its latlong
    /// `texture:file` turned by `local` (its transform below the stage's
    /// up-axis and unit conversion, so the pole follows the stage's up axis
    /// as DomeLight_1's `poleAxis = "scene"` has it).
    fn dome(
        &mut self,
        prim: &Prim,
        radiance: DVec3,
        local: &DMat4,
    ) -> Result<LightDesc, ImportError> {
        let file = match self
            .value(prim, "inputs:texture:file")?
            .or(self.value(prim, "texture:file")?)
        {
            Some(Value::AssetPath(a)) => a.authored_path,
            Some(Value::String(s)) => s,
            _ => String::new(),
        };
        if file.is_empty() {
            return Ok(LightDesc::Environment {
                radiance: radiance.as_vec3().to_array(),
            });
        }
        let format = self
            .token(prim, "inputs:texture:format")?
            .or(self.token(prim, "texture:format")?);
        if let Some(f) = format.filter(|f| f != "latlong" && f != "automatic") {
            return Err(self.err(
                prim,
                format!("texture:format `{f}` is not supported; give the dome a latlong image"),
            ));
        }
        let (resolved, decoded) = self.read_texture(prim, &file)?;
        self.textures.insert(resolved.clone(), decoded);
        // The rotation part only (Gram–Schmidt; scale and mirroring dropped).
        let x = local.x_axis.truncate().normalize_or_zero();
        let y = local.y_axis.truncate();
        let y = (y - x * y.dot(x)).normalize_or_zero();
        let z = x.cross(y);
        let rotation = glam::DMat3::from_cols(x, y, z);
        let transform = (rotation.is_finite()
            && z != DVec3::ZERO
            && !rotation.abs_diff_eq(glam::DMat3::IDENTITY, 1e-9))
        .then(|| transform_desc(&Mat4::from_mat3(rotation.as_mat3())));
        Ok(LightDesc::EnvironmentMap {
            texture: resolved,
            scale: radiance.as_vec3().to_array(),
            transform,
        })
    }

    /// The texture an asset path names: its path inside the upload and
    /// its decoded texels.
    fn read_texture(
        &self,
        prim: &Prim,
        file: &str,
    ) -> Result<(String, crate::scene::TextureDesc), ImportError> {
        let resolved = self.texture_path(prim, file)?;
        let bytes = self
            .files
            .read(&resolved)
            .ok_or_else(|| ImportError::Reference {
                file: self.file.to_string(),
                reference: file.to_string(),
                reason: super::NOT_FOUND.into(),
            })?;
        let decoded = super::texture::decode(&resolved, &bytes, self.budget)?;
        Ok((resolved, decoded))
    }

    /// A texture's authored asset path, relative to the root layer.
    fn texture_path(&self, prim: &Prim, file: &str) -> Result<String, ImportError> {
        check_relative_reference(file).map_err(|reason| ImportError::Reference {
            file: self.file.to_string(),
            reference: file.to_string(),
            reason,
        })?;
        super::bundle::join(super::bundle::parent(self.file), file)
            .ok_or_else(|| self.err(prim, format!("texture `{file}` leaves the upload")))
    }

    fn mesh(
        &mut self,
        prim: &Prim,
        world: &DMat4,
        binding: Option<&str>,
    ) -> Result<(), ImportError> {
        let counts = self
            .value(prim, "faceVertexCounts")?
            .map(|v| {
                int_array_of(&v)
                    .ok_or_else(|| self.err(prim, "`faceVertexCounts` is not an int array"))
            })
            .transpose()?
            .unwrap_or_default();
        let indices = self
            .value(prim, "faceVertexIndices")?
            .map(|v| {
                int_array_of(&v)
                    .ok_or_else(|| self.err(prim, "`faceVertexIndices` is not an int array"))
            })
            .transpose()?
            .unwrap_or_default();
        let total: i64 = counts.iter().map(|&c| c.max(0)).sum();
        if total != indices.len() as i64 {
            return Err(self.err(
                prim,
                format!(
                    "faceVertexCounts sum to {total} but faceVertexIndices has {} entries",
                    indices.len()
                ),
            ));
        }
        let points = match self.value(prim, "points")? {
            Some(v) => {
                vec3_array_of(&v).ok_or_else(|| self.err(prim, "`points` is not a point3 array"))?
            }
            None => return Ok(()), // an empty mesh
        };
        // Charged before anything is built: an instanced mesh costs its
        // triangles at every instance.
        let triangles: u64 = counts.iter().map(|&c| (c.max(2) - 2) as u64).sum();
        self.budget.triangles(self.file, triangles)?;
        if let Some((i, bad)) = out_of_range(&indices, points.len()) {
            return Err(self.err(
                prim,
                format!(
                    "faceVertexIndices[{i}] = {bad} is out of range: the mesh has {} points",
                    points.len()
                ),
            ));
        }
        if let Some((i, p)) = points.iter().enumerate().find(|(_, p)| !p.is_finite()) {
            return Err(self.err(prim, format!("points[{i}] = {p} is not finite")));
        }
        let left_handed = self.token(prim, "orientation")?.as_deref() == Some("leftHanded");
        let shape = MeshShape {
            faces: counts.len(),
            points: points.len(),
            face_vertices: indices.len(),
        };
        let normals = self.primvar(
            prim,
            &["primvars:normals", "normals"],
            &shape,
            vec3_array_of,
        )?;
        let uvs = self.primvar(
            prim,
            &["primvars:st", "primvars:UVMap", "st"],
            &shape,
            vec2_array_of,
        )?;
        let normal_matrix = world.inverse().transpose();

        let positions: Vec<[f32; 3]> = points
            .iter()
            .map(|&p| world.transform_point3(p).as_vec3().to_array())
            .collect();
        for p in &positions {
            self.grow(Vec3::from(*p));
        }
        let (subset_bindings, face_group) = self.subsets(prim, counts.len())?;
        // Triangles per material (the mesh's own binding, then each
        // subset's), each corner as (face, face-vertex slot, point).
        let mut groups: Vec<Vec<[Corner; 3]>> = vec![Vec::new(); subset_bindings.len() + 1];
        let mut start = 0usize;
        for (face, &count) in counts.iter().enumerate() {
            let count = count as usize;
            if count < 3 {
                return Err(self.err(
                    prim,
                    format!("face {face} has {count} vertices (at least 3 needed)"),
                ));
            }
            let corner = |k: usize| Corner {
                face,
                slot: start + k,
                point: indices[start + k] as u32,
            };
            for k in 1..count - 1 {
                let (a, mut b, mut c) = (0, k, k + 1);
                if left_handed {
                    std::mem::swap(&mut b, &mut c);
                }
                let mut t = [corner(a), corner(b), corner(c)];
                if let Some(normals) = &normals {
                    // The authored normals decide which side faces out.
                    let authored: DVec3 = t.iter().map(|c| normals.corner(c)).sum();
                    let authored = normal_matrix.transform_vector3(authored);
                    let p = t.map(|c| Vec3::from(positions[c.point as usize]));
                    let geometric = (p[1] - p[0]).cross(p[2] - p[0]).as_dvec3();
                    if geometric.dot(authored) < 0.0 {
                        t.swap(1, 2);
                    }
                }
                groups[face_group[face]].push(t);
            }
            start += count;
        }
        // Only normals that vary over a face shade smoothly.
        let smooth = normals
            .as_ref()
            .filter(|n| matches!(n.kind, Interpolation::Vertex | Interpolation::FaceVarying));
        let bindings = std::iter::once(binding.map(str::to_string))
            .chain(subset_bindings.into_iter().map(Some));
        for (triangles, binding) in groups.into_iter().zip(bindings) {
            if triangles.is_empty() {
                continue;
            }
            let (material, emission) = self.material(prim, binding.as_deref())?;
            let textured = matches!(
                self.materials.get(&material),
                Some(MaterialDesc::DiffuseTexture { .. })
            );
            let uvs = uvs.as_ref().filter(|_| textured);
            if smooth.is_none() && uvs.is_none() {
                self.shapes.push(ShapeDesc::Mesh {
                    positions: positions.clone(),
                    triangles: triangles.iter().map(|t| t.map(|c| c.point)).collect(),
                    normals: None,
                    uvs: None,
                    material,
                    emission,
                    transform: None,
                });
                continue;
            }
            // Attributes may differ per face-vertex: one vertex per corner.
            let corners = || triangles.iter().flatten();
            let normal_of = |c: &Corner, n: &FaceData<DVec3>| {
                let v = normal_matrix
                    .transform_vector3(n.corner(c))
                    .normalize_or_zero();
                v.as_vec3().to_array()
            };
            self.shapes.push(ShapeDesc::Mesh {
                positions: corners().map(|c| positions[c.point as usize]).collect(),
                triangles: (0..triangles.len() as u32)
                    .map(|i| [3 * i, 3 * i + 1, 3 * i + 2])
                    .collect(),
                normals: smooth.map(|n| corners().map(|c| normal_of(c, n)).collect()),
                uvs: uvs.map(|uv| {
                    corners()
                        .map(|c| {
                            let t = uv.corner(c);
                            [t.x as f32, t.y as f32]
                        })
                        .collect()
                }),
                material,
                emission,
                transform: None,
            });
        }
        Ok(())
    }

    /// The mesh's `GeomSubset` children that bind a material to some of its
    /// faces: their material paths, and for each face the group it renders
    /// with (0 = the mesh's own binding, i + 1 = subset i).
    fn subsets(&self, prim: &Prim, faces: usize) -> Result<(Vec<String>, Vec<usize>), ImportError> {
        let mut bindings = Vec::new();
        let mut face_group = vec![0usize; faces];
        for child in prim.children().map_err(|e| self.err(prim, e))? {
            let is_subset = child
                .type_name()
                .map_err(|e| self.err(&child, e))?
                .is_some_and(|t| t.as_str() == "GeomSubset");
            if !is_subset
                || self
                    .token(&child, "elementType")?
                    .is_some_and(|t| t != "face")
            {
                continue;
            }
            let Some(target) = child
                .relationship("material:binding")
                .targets()
                .map_err(|e| self.err(&child, format!("material:binding: {e}")))?
                .first()
                .map(|t| t.as_str().to_string())
            else {
                continue;
            };
            let indices = self
                .value(&child, "indices")?
                .map(|v| {
                    int_array_of(&v)
                        .ok_or_else(|| self.err(&child, "`indices` is not an int array"))
                })
                .transpose()?
                .unwrap_or_default();
            bindings.push(target);
            for (i, &f) in indices.iter().enumerate() {
                let slot = usize::try_from(f)
                    .ok()
                    .and_then(|f| face_group.get_mut(f))
                    .ok_or_else(|| {
                        self.err(
                            &child,
                            format!(
                                "indices[{i}] = {f} is out of range: the mesh has {faces} faces"
                            ),
                        )
                    })?;
                *slot = bindings.len();
            }
        }
        Ok((bindings, face_group))
    }

    /// A mesh primitive variable (normals, texture coordinates): the first
    /// of `attrs` that is authored, with its interpolation and indices,
    /// checked to cover every face, point or face-vertex it must.
    fn primvar<T: Copy>(
        &self,
        prim: &Prim,
        attrs: &[&str],
        shape: &MeshShape,
        values_of: fn(&Value) -> Option<Vec<T>>,
    ) -> Result<Option<FaceData<T>>, ImportError> {
        for &attr in attrs {
            let Some(v) = self.value(prim, attr)? else {
                continue;
            };
            let values = values_of(&v).ok_or_else(|| {
                self.err(
                    prim,
                    format!("`{attr}` is not an array of the expected type"),
                )
            })?;
            let interpolation = prim
                .attribute(attr)
                .get_metadata::<Value>("interpolation")
                .map_err(|e| self.err(prim, format!("`{attr}` interpolation: {e}")))?
                .as_ref()
                .and_then(token_of)
                .unwrap_or("vertex")
                .to_string();
            let (kind, expected) = match interpolation.as_str() {
                "constant" => (Interpolation::Constant, 1),
                "uniform" => (Interpolation::Uniform, shape.faces),
                "vertex" | "varying" => (Interpolation::Vertex, shape.points),
                "faceVarying" => (Interpolation::FaceVarying, shape.face_vertices),
                other => {
                    return Err(self.err(
                        prim,
                        format!("`{attr}` has unknown interpolation `{other}`"),
                    ));
                }
            };
            let indices = match self.value(prim, &format!("{attr}:indices"))? {
                None => None,
                Some(v) => {
                    let raw = int_array_of(&v).ok_or_else(|| {
                        self.err(prim, format!("`{attr}:indices` is not an int array"))
                    })?;
                    if let Some((i, bad)) = out_of_range(&raw, values.len()) {
                        return Err(self.err(
                            prim,
                            format!(
                                "`{attr}:indices`[{i}] = {bad} is out of range: `{attr}` has {} values",
                                values.len()
                            ),
                        ));
                    }
                    Some(raw.into_iter().map(|x| x as usize).collect::<Vec<_>>())
                }
            };
            let available = indices.as_ref().map_or(values.len(), Vec::len);
            if available < expected {
                return Err(self.err(
                    prim,
                    format!(
                        "`{attr}` ({interpolation}) has {available} {}, {expected} needed",
                        if indices.is_some() {
                            "indices"
                        } else {
                            "values"
                        }
                    ),
                ));
            }
            return Ok(Some(FaceData {
                kind,
                values,
                indices,
            }));
        }
        Ok(None)
    }

    fn sphere(
        &mut self,
        prim: &Prim,
        world: &DMat4,
        binding: Option<&str>,
    ) -> Result<(), ImportError> {
        let radius = self.scalar(prim, &["radius"], 1.0)?;
        let scale = uniform_scale(world).ok_or_else(|| {
            self.err(prim, "a Sphere under a non-uniform scale is not supported (the core's spheres are round)")
        })?;
        let center = world.transform_point3(DVec3::ZERO).as_vec3();
        let radius = (radius * scale) as f32;
        if !(radius > 0.0 && radius.is_finite()) {
            return Err(self.err(prim, format!("radius {radius} must be > 0")));
        }
        self.grow(center - Vec3::splat(radius));
        self.grow(center + Vec3::splat(radius));
        let (material, emission) = self.material(prim, binding)?;
        self.shapes.push(ShapeDesc::Sphere {
            center: center.to_array(),
            radius,
            material,
            emission,
        });
        Ok(())
    }

    fn cube(
        &mut self,
        prim: &Prim,
        world: &DMat4,
        binding: Option<&str>,
    ) -> Result<(), ImportError> {
        let size = self.scalar(prim, &["size"], 2.0)?;
        let m = (*world * DMat4::from_scale(DVec3::splat(size * 0.5))).as_mat4();
        for i in 0..8 {
            let s = |bit: usize| if i & bit != 0 { 1.0 } else { -1.0 };
            let c = m.transform_point3(Vec3::new(s(4), s(2), s(1)));
            self.grow(c);
        }
        self.budget.triangles(self.file, 12)?;
        let (material, emission) = self.material(prim, binding)?;
        self.shapes.push(ShapeDesc::Cube {
            material,
            emission,
            transform: Some(transform_desc(&m)),
        });
        Ok(())
    }

    fn camera(&mut self, prim: &Prim, world: &DMat4) -> Result<(), ImportError> {
        if self.camera.is_some() {
            return Ok(());
        }
        let orthographic = self.token(prim, "projection")?.as_deref() == Some("orthographic");
        let focal = self.scalar(prim, &["focalLength"], 50.0)?;
        let vertical = self.scalar(prim, &["verticalAperture"], 15.2908)?;
        if !(focal > 0.0 && vertical > 0.0) {
            return Err(self.err(prim, "focalLength and verticalAperture must be > 0"));
        }
        let fov = (2.0 * libm::atan(vertical / (2.0 * focal))).to_degrees() as f32;
        // An orthographic camera's aperture is its view window, in tenths
        // of a scene unit like every filmback size (GfCamera::GetFrustum).
        let orthographic_height = orthographic.then(|| {
            let scale = world.transform_vector3(DVec3::Y).length();
            (vertical * 0.1 * scale) as f32
        });
        let eye = world.transform_point3(DVec3::ZERO);
        let forward = world.transform_vector3(DVec3::NEG_Z).normalize_or_zero();
        let up = world.transform_vector3(DVec3::Y).normalize_or_zero();
        let f_stop = self.scalar(prim, &["fStop"], 0.0)?;
        let focus = self.scalar(prim, &["focusDistance"], 0.0)?;
        // Lens sizes are in tenths of a scene unit (USD's camera convention).
        let (aperture_radius, focus_distance) = if f_stop > 0.0 && focus > 0.0 && !orthographic {
            let scale = uniform_scale(world).unwrap_or(1.0);
            (
                (focal * 0.1 * scale / (2.0 * f_stop)) as f32,
                Some((focus * scale) as f32),
            )
        } else {
            (0.0, None)
        };
        // Honoured where authored (USD's fallback, 1 to 10⁶ units, would
        // clip scenes that never meant to be clipped).
        let clip = match self.value(prim, "clippingRange")? {
            None => None,
            Some(v) => {
                let [near, far] = match v {
                    Value::Vec2f(r) => [r.x as f64, r.y as f64],
                    Value::Vec2d(r) => [r.x, r.y],
                    other => {
                        return Err(
                            self.err(prim, format!("clippingRange {other:?} is not a float2"))
                        );
                    }
                };
                let scale = world.transform_vector3(DVec3::NEG_Z).length();
                let clip = [(near * scale) as f32, (far * scale) as f32];
                if !(clip[0] >= 0.0 && clip[0] < clip[1] && clip[1].is_finite()) {
                    return Err(self.err(
                        prim,
                        format!("clippingRange ({near}, {far}) must have 0 ≤ near < far"),
                    ));
                }
                Some(clip)
            }
        };
        self.camera = Some(CameraDesc {
            position: eye.as_vec3().to_array(),
            look_at: (eye + forward).as_vec3().to_array(),
            up: up.as_vec3().to_array(),
            fov_y_degrees: if orthographic { 0.0 } else { fov },
            orthographic_height,
            aperture_radius,
            focus_distance,
            clip,
        });
        Ok(())
    }

    fn light(
        &mut self,
        prim: &Prim,
        kind: &str,
        world: &DMat4,
        root: &DMat4,
    ) -> Result<(), ImportError> {
        let intensity = self.scalar(prim, &["inputs:intensity", "intensity"], 1.0)?;
        let exposure = self.scalar(prim, &["inputs:exposure", "exposure"], 0.0)?;
        let color = self.vec3(prim, &["inputs:color", "color"], DVec3::ONE)?;
        let normalize = matches!(
            self.value(prim, "inputs:normalize")?
                .or(self.value(prim, "normalize")?),
            Some(Value::Bool(true))
        );
        let radiance = color * intensity * libm::pow(2.0, exposure);
        if radiance.min_element() < 0.0 || !radiance.is_finite() {
            return Err(self.err(
                prim,
                format!("light radiance {radiance} must be finite and ≥ 0"),
            ));
        }
        let emitter = |r: DVec3, area: f64| {
            let r = if normalize && area > 0.0 { r / area } else { r };
            r.as_vec3().to_array()
        };
        match kind {
            "RectLight" => {
                let w = self.scalar(prim, &["inputs:width", "width"], 1.0)?;
                let h = self.scalar(prim, &["inputs:height", "height"], 1.0)?;
                // Counter-clockwise about −Z: the side a RectLight lights.
                let local = [
                    DVec3::new(-w / 2.0, -h / 2.0, 0.0),
                    DVec3::new(-w / 2.0, h / 2.0, 0.0),
                    DVec3::new(w / 2.0, h / 2.0, 0.0),
                    DVec3::new(w / 2.0, -h / 2.0, 0.0),
                ];
                let c = local.map(|p| world.transform_point3(p));
                let area = (c[1] - c[0]).cross(c[3] - c[0]).length();
                for p in c {
                    self.grow(p.as_vec3());
                }
                self.light_material();
                self.shapes.push(ShapeDesc::Quad {
                    corners: c.map(|p| p.as_vec3().to_array()),
                    material: LIGHT_MATERIAL.into(),
                    emission: Some(emitter(radiance, area)),
                });
            }
            "DiskLight" => {
                let r = self.scalar(prim, &["inputs:radius", "radius"], 0.5)?;
                let mut positions = vec![world.transform_point3(DVec3::ZERO)];
                for i in 0..DISK_SEGMENTS {
                    // Clockwise seen from +Z, so the disk faces −Z.
                    let a = -(i as f64) * std::f64::consts::TAU / DISK_SEGMENTS as f64;
                    positions.push(world.transform_point3(DVec3::new(
                        r * libm::cos(a),
                        r * libm::sin(a),
                        0.0,
                    )));
                }
                let triangles: Vec<[u32; 3]> = (0..DISK_SEGMENTS)
                    .map(|i| [0, 1 + i, 1 + (i + 1) % DISK_SEGMENTS])
                    .collect();
                let area: f64 = triangles
                    .iter()
                    .map(|t| {
                        let p = t.map(|i| positions[i as usize]);
                        (p[1] - p[0]).cross(p[2] - p[0]).length() * 0.5
                    })
                    .sum();
                for p in &positions {
                    self.grow(p.as_vec3());
                }
                self.light_material();
                self.shapes.push(ShapeDesc::Mesh {
                    normals: None,
                    uvs: None,
                    positions: positions.iter().map(|p| p.as_vec3().to_array()).collect(),
                    triangles,
                    material: LIGHT_MATERIAL.into(),
                    emission: Some(emitter(radiance, area)),
                    transform: None,
                });
            }
            "SphereLight" => {
                let r = self.scalar(prim, &["inputs:radius", "radius"], 0.5)?;
                let point = matches!(self.value(prim, "treatAsPoint")?, Some(Value::Bool(true)));
                let center = world.transform_point3(DVec3::ZERO);
                let radius = r * uniform_scale(world).unwrap_or(1.0);
                // ShapingAPI: a cone narrower than the hemisphere makes a spot.
                let cone = self.scalar(prim, &["inputs:shaping:cone:angle"], 90.0)?;
                let softness = self.scalar(prim, &["inputs:shaping:cone:softness"], 0.0)?;
                if (point || radius <= 0.0) && cone > 0.0 && cone < 90.0 {
                    self.lights.push(LightDesc::Spot {
                        position: center.as_vec3().to_array(),
                        direction: world
                            .transform_vector3(DVec3::NEG_Z)
                            .normalize_or_zero()
                            .as_vec3()
                            .to_array(),
                        intensity: (radiance / 4.0).as_vec3().to_array(),
                        inner_angle_degrees: (cone * (1.0 - softness.clamp(0.0, 1.0))) as f32,
                        outer_angle_degrees: cone as f32,
                    });
                } else if point || radius <= 0.0 {
                    self.lights.push(LightDesc::Point {
                        position: center.as_vec3().to_array(),
                        intensity: (radiance / 4.0).as_vec3().to_array(),
                    });
                } else {
                    let area = 4.0 * std::f64::consts::PI * radius * radius;
                    self.light_material();
                    self.grow((center - DVec3::splat(radius)).as_vec3());
                    self.grow((center + DVec3::splat(radius)).as_vec3());
                    self.shapes.push(ShapeDesc::Sphere {
                        center: center.as_vec3().to_array(),
                        radius: radius as f32,
                        material: LIGHT_MATERIAL.into(),
                        emission: Some(emitter(radiance, area)),
                    });
                }
            }
            "DistantLight" => {
                let angle = self.scalar(prim, &["inputs:angle", "angle"], 0.53)?;
                let direction = world.transform_vector3(DVec3::NEG_Z).normalize_or_zero();
                if direction == DVec3::ZERO {
                    return Err(self.err(prim, "DistantLight transform is singular"));
                }
                let solid_angle =
                    std::f64::consts::TAU * (1.0 - libm::cos(angle.to_radians() * 0.5));
                let irradiance = if normalize {
                    radiance
                } else {
                    radiance * solid_angle
                };
                self.lights.push(LightDesc::Distant {
                    direction: direction.as_vec3().to_array(),
                    irradiance: irradiance.as_vec3().to_array(),
                });
            }
            _ => {
                let light = self.dome(prim, radiance, &(root.inverse() * *world))?;
                self.lights.push(light)
            }
        }
        Ok(())
    }

    fn light_material(&mut self) {
        self.materials
            .entry(LIGHT_MATERIAL.into())
            .or_insert(MaterialDesc::Diffuse { albedo: [0.0; 3] });
    }
}

/// How a primitive variable's values spread over a mesh (USD's `interpolation`).
#[derive(Clone, Copy)]
enum Interpolation {
    Constant,
    Uniform,
    Vertex,
    FaceVarying,
}

/// Counts a mesh's primitive variables are checked against.
struct MeshShape {
    faces: usize,
    points: usize,
    face_vertices: usize,
}

/// One triangle corner of a mesh: its face, face-vertex slot and point.
#[derive(Clone, Copy)]
struct Corner {
    face: usize,
    slot: usize,
    point: u32,
}

/// An authored primitive variable of a mesh, in the mesh's local space.
struct FaceData<T> {
    kind: Interpolation,
    values: Vec<T>,
    /// `<name>:indices`: values are looked up through these when present.
    indices: Option<Vec<usize>>,
}

impl<T: Copy> FaceData<T> {
    /// The value at one corner (every index was range-checked on reading).
    fn corner(&self, c: &Corner) -> T {
        let element = match self.kind {
            Interpolation::Constant => 0,
            Interpolation::Uniform => c.face,
            Interpolation::Vertex => c.point as usize,
            Interpolation::FaceVarying => c.slot,
        };
        let i = self.indices.as_ref().map_or(element, |ix| ix[element]);
        self.values[i]
    }
}

/// A stage may hold several DomeLights; the core renders one environment.
/// Constant domes add up exactly into one; a textured dome must be alone.
fn merge_domes(file: &str, lights: Vec<LightDesc>) -> Result<Vec<LightDesc>, ImportError> {
    let (domes, mut rest): (Vec<LightDesc>, Vec<LightDesc>) = lights.into_iter().partition(|l| {
        matches!(
            l,
            LightDesc::Environment { .. } | LightDesc::EnvironmentMap { .. }
        )
    });
    if domes.len() > 1 {
        let mut sum = [0f32; 3];
        for d in &domes {
            let LightDesc::Environment { radiance } = d else {
                return Err(malformed(
                    file,
                    format!(
                        "{} DomeLights, one of them textured: the renderer takes one environment \
                         map, so keep one textured dome (or only untextured ones, which add up)",
                        domes.len()
                    ),
                ));
            };
            for c in 0..3 {
                sum[c] += radiance[c];
            }
        }
        rest.push(LightDesc::Environment { radiance: sum });
    } else {
        rest.extend(domes);
    }
    Ok(rest)
}

/// The scale of a similarity transform, `None` when the axes scale differently.
fn uniform_scale(m: &DMat4) -> Option<f64> {
    let s = [m.x_axis, m.y_axis, m.z_axis].map(|c| c.truncate().length());
    let mean = (s[0] + s[1] + s[2]) / 3.0;
    (mean > 0.0 && s.iter().all(|x| (x - mean).abs() <= 1e-4 * mean)).then_some(mean)
}

/// A row-major matrix for the JSON format, its last row exactly affine.
fn transform_desc(m: &Mat4) -> TransformDesc {
    let mut rows = m.transpose().to_cols_array_2d();
    rows[3] = [0.0, 0.0, 0.0, 1.0];
    TransformDesc {
        matrix: Some(rows),
        ..TransformDesc::default()
    }
}

fn import_stage(
    name: &str,
    bytes: &[u8],
    files: Rc<dyn SceneFiles>,
    budget: &Rc<ImportBudget>,
) -> Result<SceneDesc, ImportError> {
    let refused = Rc::new(RefCell::new(Vec::new()));
    let bad_layer = Rc::new(RefCell::new(None));
    let resolver = BundleResolver {
        root: name.to_string(),
        root_bytes: bytes.to_vec(),
        files: files.clone(),
        refused: refused.clone(),
        malformed: bad_layer.clone(),
        budget: budget.clone(),
    };
    let stage = Stage::builder().resolver(resolver).open(name);
    let check_refused = || match refused.borrow().first() {
        Some((reference, reason)) => Err(ImportError::Reference {
            file: name.to_string(),
            reference: reference.clone(),
            reason: reason.clone(),
        }),
        None => Ok(()),
    };
    // A layer refused for its depth or as a package reads as a failed
    // open to `openusd`: that refusal is the reason to report.
    let stage = stage.map_err(|e| {
        budget
            .tripped()
            .or_else(|| bad_layer.borrow_mut().take())
            .or_else(|| check_refused().err())
            .unwrap_or_else(|| malformed(name, format!("{e:#}")))
    })?;
    check_refused()?;
    // A referenced layer refused as malformed may not fail the open.
    if let Some(e) = bad_layer.borrow_mut().take() {
        return Err(e);
    }

    let meta = |field: &str| {
        stage
            .stage_metadata(field)
            .map_err(|e| malformed(name, format!("stage metadata `{field}`: {e}")))
    };
    let up_axis = meta("upAxis")?
        .as_ref()
        .and_then(token_of)
        .unwrap_or("Y")
        .to_string();
    let meters_per_unit = match meta("metersPerUnit")? {
        Some(v) => f64_of(&v)
            .filter(|m| m.is_finite() && *m > 0.0)
            .ok_or_else(|| {
                malformed(
                    name,
                    format!("metersPerUnit {v:?} must be a positive number"),
                )
            })?,
        None => 0.01, // USD's fallback: centimetres
    };
    let up = match up_axis.as_str() {
        "Y" => DMat4::IDENTITY,
        // Z-up → Y-up: (x, y, z) ↦ (x, z, −y). glam's `from_rotation_x`,
        // with libm's sine and cosine (as everywhere in the core).
        "Z" => {
            let (sin, cos) = libm::sincos(-std::f64::consts::FRAC_PI_2);
            DMat4::from_cols(
                glam::DVec4::X,
                glam::DVec4::new(0.0, cos, sin, 0.0),
                glam::DVec4::new(0.0, -sin, cos, 0.0),
                glam::DVec4::W,
            )
        }
        other => return Err(malformed(name, format!("upAxis `{other}` must be Y or Z"))),
    };
    let root = DMat4::from_scale(DVec3::splat(meters_per_unit)) * up;

    let mut reader = Reader {
        file: name,
        stage: &stage,
        files,
        budget,
        time: TimeCode::new(stage.start_time_code()),
        materials: BTreeMap::new(),
        textures: BTreeMap::new(),
        bound: BTreeMap::new(),
        shapes: Vec::new(),
        lights: Vec::new(),
        camera: None,
        min: Vec3::splat(f32::INFINITY),
        max: Vec3::splat(f32::NEG_INFINITY),
    };
    let roots = stage
        .root_prims()
        .map_err(|e| malformed(name, format!("{e:#}")))?;
    for r in roots {
        let path = sdf::Path::new(&format!("/{}", r.as_str()))
            .map_err(|e| malformed(name, format!("root prim `{}`: {e}", r.as_str())))?;
        let prim = stage.prim(path);
        reader.walk(&prim, root, root, None, 0)?;
    }
    check_refused()?;
    if let Some(e) = stage.composition_errors().first() {
        return Err(malformed(name, format!("composition: {e}")));
    }
    let Reader {
        camera,
        min,
        max,
        materials,
        shapes,
        lights,
        textures,
        ..
    } = reader;
    let lights = merge_domes(name, lights)?;
    finish(
        name,
        camera,
        (min, max),
        materials,
        shapes,
        lights,
        textures,
    )
}
