//! The JSON scene format (`docs/scene-format.md`), version [`FORMAT`].
//!
//! These types are what a person writes by hand and what importers produce;
//! [`crate::scene::Scene::build`] compiles them into the renderer's form.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::SceneError;

/// The scene format version this build reads and writes.
pub const FORMAT: u32 = 1;

pub type Vec3Desc = [f32; 3];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneDesc {
    /// Format version; must be [`FORMAT`].
    pub format: u32,
    pub camera: CameraDesc,
    /// Materials by name; shapes refer to them by name.
    pub materials: BTreeMap<String, MaterialDesc>,
    #[serde(default)]
    pub shapes: Vec<ShapeDesc>,
    /// Lights without geometry (area lights are shapes with `emission`).
    #[serde(default)]
    pub lights: Vec<LightDesc>,
    /// Images by name; `diffuse-texture` materials refer to them by name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub textures: BTreeMap<String, TextureDesc>,
}

/// An RGB image a material looks up by texture coordinates: (0, 0) is the
/// image's bottom-left corner, (1, 1) its top-right (USD's and OBJ's
/// convention; the glTF importer flips v), repeating outside [0, 1].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "kebab-case", deny_unknown_fields)]
pub enum TextureDesc {
    /// A PNG or JPEG file next to the scene (in its bundle or directory),
    /// sRGB-encoded. The loader ([`crate::import::load`]) decodes it into
    /// [`TextureDesc::Rgb8`]; a scene compiled with a file left unresolved
    /// is refused.
    File { path: String },
    /// Decoded texels: `width`×`height` RGB triples, 8-bit sRGB-encoded,
    /// rows from the top of the image; base64 in JSON.
    Rgb8 {
        width: u32,
        height: u32,
        #[serde(with = "base64_bytes")]
        data: Vec<u8>,
    },
    /// Decoded linear texels (high-dynamic-range images: EXR, Radiance
    /// HDR): RGB triples of little-endian f32, rows from the top; base64.
    RgbF32 {
        width: u32,
        height: u32,
        #[serde(with = "base64_f32")]
        data: Vec<f32>,
    },
}

/// f32s as one base64 string of their little-endian bytes in JSON.
mod base64_f32 {
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(values: &[f32], s: S) -> Result<S::Ok, S::Error> {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        super::base64_bytes::serialize(&bytes, s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        let bytes = super::base64_bytes::deserialize(d)?;
        if bytes.len() % 4 != 0 {
            return Err(serde::de::Error::custom(format!(
                "{} bytes is not a whole number of f32s",
                bytes.len()
            )));
        }
        Ok(bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    }
}

/// Bytes as one base64 string (RFC 4648, with padding) in JSON.
mod base64_bytes {
    use base64::Engine;
    use base64::engine::general_purpose::STANDARD;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(bytes: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&STANDARD.encode(bytes))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        let text = String::deserialize(d)?;
        STANDARD
            .decode(text.as_bytes())
            .map_err(|e| serde::de::Error::custom(format!("not base64: {e}")))
    }
}

/// Pinhole or thin-lens camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraDesc {
    pub position: Vec3Desc,
    pub look_at: Vec3Desc,
    #[serde(default = "up_y")]
    pub up: Vec3Desc,
    /// Full vertical field of view in degrees (perspective cameras; unused
    /// by an orthographic one, so it may be left out there).
    #[serde(default)]
    pub fov_y_degrees: f32,
    /// Full height of the view in scene units. Set, it makes the camera
    /// orthographic: parallel rays along the viewing axis from a
    /// `orthographic_height × orthographic_height·W/H` window centred on
    /// `position` (architectural elevations, technical views).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub orthographic_height: Option<f32>,
    /// Lens radius; 0 is a pinhole.
    #[serde(default)]
    pub aperture_radius: f32,
    /// Distance of the plane in focus; defaults to |look_at − position|.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub focus_distance: Option<f32>,
    /// `[near, far]` clipping planes, as distances along the viewing axis:
    /// camera rays see no surface nearer than `near` or farther than `far`
    /// (beyond `far` they see the environment). None: no clipping.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip: Option<[f32; 2]>,
}

/// glTF's default outer cone angle, π/4.
fn default_outer_angle() -> f32 {
    45.0
}

fn unit_scale() -> Vec3Desc {
    [1.0; 3]
}

fn up_y() -> Vec3Desc {
    [0.0, 1.0, 0.0]
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "kebab-case", deny_unknown_fields)]
pub enum MaterialDesc {
    /// Lambertian, `albedo / π`, one-sided.
    Diffuse { albedo: Vec3Desc },
    /// Lambertian whose albedo is `scale ×` the texture `texture` at the
    /// hit's texture coordinates (surfaces without any get (0, 0)).
    DiffuseTexture {
        texture: String,
        #[serde(default = "unit_scale")]
        scale: Vec3Desc,
    },
    /// GGX microfacet metal with complex index of refraction `eta + i·k`, one-sided.
    /// `roughness` 0 is a perfect mirror; GGX α = roughness².
    Conductor {
        eta: Vec3Desc,
        k: Vec3Desc,
        #[serde(default)]
        roughness: f32,
    },
    /// Glass-like interface with index `ior` inside (1 outside); `roughness` 0 is smooth.
    Dielectric {
        ior: f32,
        #[serde(default)]
        roughness: f32,
    },
}

/// An affine transform: either `matrix` (row-major 4×4, last row 0 0 0 1)
/// or `translate · rotate · scale` (each optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct TransformDesc {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub matrix: Option<[[f32; 4]; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub translate: Option<Vec3Desc>,
    /// Rotation about `axis` by `degrees`, right-handed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotate: Option<RotateDesc>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<Vec3Desc>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RotateDesc {
    pub axis: Vec3Desc,
    pub degrees: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "kebab-case", deny_unknown_fields)]
pub enum ShapeDesc {
    /// A planar quad; corners counter-clockwise about its normal. Emissive
    /// rectangles become rectangle lights (solid-angle sampled).
    Quad {
        corners: [Vec3Desc; 4],
        material: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        emission: Option<Vec3Desc>,
    },
    /// Analytic sphere, normals outward. Emissive spheres are sphere lights.
    Sphere {
        center: Vec3Desc,
        radius: f32,
        material: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        emission: Option<Vec3Desc>,
    },
    /// Triangle mesh; each triangle counter-clockwise about its normal.
    Mesh {
        positions: Vec<Vec3Desc>,
        triangles: Vec<[u32; 3]>,
        /// Per-position shading normals, interpolated across each triangle
        /// (smooth shading); the geometric normal still decides which side
        /// is the front and where light may go. A triangle with a zero
        /// normal at a corner shades flat.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        normals: Option<Vec<Vec3Desc>>,
        /// Per-position texture coordinates, for textured materials.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        uvs: Option<Vec<[f32; 2]>>,
        material: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        emission: Option<Vec3Desc>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        transform: Option<TransformDesc>,
    },
    /// The cube [−1, 1]³ (12 triangles, outward normals) under `transform`.
    Cube {
        material: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        emission: Option<Vec3Desc>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        transform: Option<TransformDesc>,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "kebab-case", deny_unknown_fields)]
pub enum LightDesc {
    /// Isotropic point light of radiant intensity `intensity` (E = I·cosθ/r²).
    Point {
        position: Vec3Desc,
        intensity: Vec3Desc,
    },
    /// A point light shining along `direction`: radiant intensity
    /// `intensity` within `inner_angle_degrees` of the axis, falling to 0 at
    /// `outer_angle_degrees` (glTF's falloff).
    Spot {
        position: Vec3Desc,
        direction: Vec3Desc,
        intensity: Vec3Desc,
        #[serde(default)]
        inner_angle_degrees: f32,
        #[serde(default = "default_outer_angle")]
        outer_angle_degrees: f32,
    },
    /// Light from infinitely far away travelling along `direction`, irradiance `irradiance`.
    Distant {
        direction: Vec3Desc,
        irradiance: Vec3Desc,
    },
    /// Uniform radiance from every direction (a constant dome).
    Environment { radiance: Vec3Desc },
    /// Radiance from every direction given by a latitude–longitude image,
    /// times `scale`, turned by the rotation `transform`. The OpenEXR
    /// convention USD's DomeLight uses: the top row looks along +y, the
    /// bottom row along −y, the centre column along +z, a quarter in from
    /// the left along +x, the left and right edges along −z.
    /// Importance-sampled by the image's luminance.
    EnvironmentMap {
        texture: String,
        #[serde(default = "unit_scale")]
        scale: Vec3Desc,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        transform: Option<TransformDesc>,
    },
}

impl SceneDesc {
    /// Parses and validates a scene file. Errors name the offending field.
    pub fn from_json(bytes: &[u8]) -> Result<SceneDesc, SceneError> {
        let de = &mut serde_json::Deserializer::from_slice(bytes);
        let desc: SceneDesc = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            SceneError::Parse {
                path: if path == "." { "(root)".into() } else { path },
                message: e.into_inner().to_string(),
            }
        })?;
        desc.validate()?;
        Ok(desc)
    }

    /// Pretty JSON in the documented format.
    pub fn to_json(&self) -> Vec<u8> {
        let mut out = serde_json::to_vec_pretty(self).expect("scene serialises");
        out.push(b'\n');
        out
    }

    /// Checks every value a parser cannot: finiteness, ranges, references.
    pub fn validate(&self) -> Result<(), SceneError> {
        if self.format != FORMAT {
            return Err(SceneError::Format(self.format));
        }
        self.camera
            .validate()
            .map_err(|m| SceneError::invalid("camera", m))?;
        for (name, t) in &self.textures {
            t.validate().map_err(|(field, msg)| {
                SceneError::invalid(format!("textures.{name}{field}"), msg)
            })?;
        }
        for (name, m) in &self.materials {
            m.validate(&self.textures)
                .map_err(|msg| SceneError::invalid(format!("materials.{name}"), msg))?;
        }
        for (i, s) in self.shapes.iter().enumerate() {
            s.validate(&self.materials)
                .map_err(|(field, msg)| SceneError::invalid(format!("shapes[{i}]{field}"), msg))?;
            let extent = s.world_extent();
            if extent.is_nan() || extent > super::MAX_COORDINATE {
                return Err(SceneError::invalid(
                    format!("shapes[{i}]"),
                    format!(
                        "reaches {extent:e} scene units from the origin, beyond ±{:e}, \
                         where single-precision arithmetic overflows: scale the scene \
                         down or remove the stray vertex",
                        super::MAX_COORDINATE
                    ),
                ));
            }
        }
        let environments = self
            .lights
            .iter()
            .filter(|l| {
                matches!(
                    l,
                    LightDesc::Environment { .. } | LightDesc::EnvironmentMap { .. }
                )
            })
            .count();
        if environments > 1 {
            return Err(SceneError::invalid(
                "lights",
                format!("{environments} environment lights; a scene has at most one"),
            ));
        }
        for (i, l) in self.lights.iter().enumerate() {
            l.validate(&self.textures)
                .map_err(|(field, msg)| SceneError::invalid(format!("lights[{i}]{field}"), msg))?;
        }
        Ok(())
    }
}

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn check_vec(field: &str, v: &Vec3Desc) -> Result<(), (String, String)> {
    if finite(v) {
        Ok(())
    } else {
        Err((format!(".{field}"), format!("{v:?} is not finite")))
    }
}

fn check_color(field: &str, v: &Vec3Desc, max: Option<f32>) -> Result<(), (String, String)> {
    check_vec(field, v)?;
    if v.iter().any(|&c| c < 0.0) {
        return Err((
            format!(".{field}"),
            format!("{v:?} has a negative component"),
        ));
    }
    if let Some(max) = max
        && v.iter().any(|&c| c > max)
    {
        return Err((
            format!(".{field}"),
            format!("{v:?} exceeds {max} (energy would not be conserved)"),
        ));
    }
    Ok(())
}

impl CameraDesc {
    /// A pinhole at `position` looking at `look_at`, +y up.
    pub fn pinhole(position: Vec3Desc, look_at: Vec3Desc, fov_y_degrees: f32) -> CameraDesc {
        CameraDesc {
            position,
            look_at,
            up: up_y(),
            fov_y_degrees,
            orthographic_height: None,
            aperture_radius: 0.0,
            focus_distance: None,
            clip: None,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("position", &self.position),
            ("look_at", &self.look_at),
            ("up", &self.up),
        ] {
            if !finite(v) {
                return Err(format!("{name} {v:?} is not finite"));
            }
        }
        let pos = glam::Vec3::from(self.position);
        let forward = glam::Vec3::from(self.look_at) - pos;
        if forward.length_squared() <= 1e-12 {
            return Err("look_at must differ from position".into());
        }
        let up = glam::Vec3::from(self.up);
        if forward.normalize().cross(up).length_squared() <= 1e-12 {
            return Err("up must not be parallel to the viewing direction".into());
        }
        match self.orthographic_height {
            Some(h) => {
                if !(h > 0.0 && h.is_finite()) {
                    return Err(format!(
                        "orthographic_height must be > 0 and finite, got {h}"
                    ));
                }
                if self.aperture_radius != 0.0 {
                    return Err(format!(
                        "aperture_radius {} needs a perspective camera: an orthographic \
                         one (orthographic_height set) has no lens; set it to 0",
                        self.aperture_radius
                    ));
                }
            }
            None if self.fov_y_degrees == 0.0 => {
                return Err("fov_y_degrees is missing: a perspective camera needs its \
                            vertical field of view in (0, 180), or set orthographic_height \
                            for an orthographic one"
                    .into());
            }
            None if !(self.fov_y_degrees > 0.0 && self.fov_y_degrees < 180.0) => {
                return Err(format!(
                    "fov_y_degrees must be in (0, 180), got {}",
                    self.fov_y_degrees
                ));
            }
            None => {}
        }
        if !(self.aperture_radius >= 0.0 && self.aperture_radius.is_finite()) {
            return Err(format!(
                "aperture_radius must be ≥ 0 and finite, got {}",
                self.aperture_radius
            ));
        }
        if let Some(d) = self.focus_distance
            && !(d > 0.0 && d.is_finite())
        {
            return Err(format!("focus_distance must be > 0 and finite, got {d}"));
        }
        if let Some([near, far]) = self.clip
            && !(near >= 0.0 && near < far && far.is_finite())
        {
            return Err(format!(
                "clip must be [near, far] with 0 ≤ near < far, both finite, got [{near}, {far}]"
            ));
        }
        Ok(())
    }
}

impl TextureDesc {
    /// Largest width or height accepted, whatever a loader's limits say:
    /// texel offsets must fit comfortably in 32-bit arithmetic.
    pub const MAX_DIMENSION: u32 = 1 << 15;

    fn validate(&self) -> Result<(), (String, String)> {
        match self {
            TextureDesc::File { path } => crate::import::check_relative_reference(path)
                .map_err(|reason| (".path".into(), format!("`{path}` {reason}"))),
            TextureDesc::RgbF32 {
                width,
                height,
                data,
            } => {
                Self::check_size(*width, *height, data.len())?;
                if let Some(i) = data.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
                    return Err((
                        ".data".into(),
                        format!("value {i} is {}; texels must be finite and ≥ 0", data[i]),
                    ));
                }
                Ok(())
            }
            TextureDesc::Rgb8 {
                width,
                height,
                data,
            } => Self::check_size(*width, *height, data.len()),
        }
    }

    /// The dimensions are in range and `len` values fill them with RGB triples.
    fn check_size(width: u32, height: u32, len: usize) -> Result<(), (String, String)> {
        let max = Self::MAX_DIMENSION;
        if width == 0 || height == 0 || width > max || height > max {
            return Err((
                String::new(),
                format!("is {width}×{height} texels; each side must be in 1..={max}"),
            ));
        }
        let expected = width as u64 * height as u64 * 3;
        if len as u64 != expected {
            return Err((
                ".data".into(),
                format!("holds {len} values; {width}×{height} RGB texels need {expected}"),
            ));
        }
        Ok(())
    }
}

impl MaterialDesc {
    fn validate(&self, textures: &BTreeMap<String, TextureDesc>) -> Result<(), String> {
        let rough = |r: f32| {
            if (0.0..=1.0).contains(&r) {
                Ok(())
            } else {
                Err(format!("roughness must be in [0, 1], got {r}"))
            }
        };
        match self {
            MaterialDesc::Diffuse { albedo } => {
                check_color("albedo", albedo, Some(1.0)).map_err(|(f, m)| format!("{f}: {m}"))
            }
            MaterialDesc::DiffuseTexture { texture, scale } => {
                if !textures.contains_key(texture) {
                    return Err(format!(
                        ".texture: unknown texture `{texture}` (defined: {})",
                        textures.keys().cloned().collect::<Vec<_>>().join(", ")
                    ));
                }
                check_color("scale", scale, Some(1.0)).map_err(|(f, m)| format!("{f}: {m}"))
            }
            MaterialDesc::Conductor { eta, k, roughness } => {
                check_color("eta", eta, None).map_err(|(f, m)| format!("{f}: {m}"))?;
                check_color("k", k, None).map_err(|(f, m)| format!("{f}: {m}"))?;
                rough(*roughness)
            }
            MaterialDesc::Dielectric { ior, roughness } => {
                if !(ior.is_finite() && *ior >= 1.0 / 8.0 && *ior <= 8.0) {
                    return Err(format!(".ior must be in [0.125, 8], got {ior}"));
                }
                rough(*roughness)
            }
        }
    }
}

impl ShapeDesc {
    pub fn material(&self) -> &str {
        match self {
            ShapeDesc::Quad { material, .. }
            | ShapeDesc::Sphere { material, .. }
            | ShapeDesc::Mesh { material, .. }
            | ShapeDesc::Cube { material, .. } => material,
        }
    }

    pub fn emission(&self) -> Option<Vec3Desc> {
        match self {
            ShapeDesc::Quad { emission, .. }
            | ShapeDesc::Sphere { emission, .. }
            | ShapeDesc::Mesh { emission, .. }
            | ShapeDesc::Cube { emission, .. } => *emission,
        }
    }

    fn validate(&self, materials: &BTreeMap<String, MaterialDesc>) -> Result<(), (String, String)> {
        if !materials.contains_key(self.material()) {
            return Err((
                ".material".into(),
                format!(
                    "unknown material `{}` (defined: {})",
                    self.material(),
                    materials.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            ));
        }
        if let Some(e) = self.emission() {
            check_color("emission", &e, None)?;
        }
        match self {
            ShapeDesc::Quad { corners, .. } => {
                for (i, c) in corners.iter().enumerate() {
                    check_vec(&format!("corners[{i}]"), c)?;
                }
            }
            ShapeDesc::Sphere { center, radius, .. } => {
                check_vec("center", center)?;
                if !(radius.is_finite() && *radius > 0.0) {
                    return Err((
                        ".radius".into(),
                        format!("must be > 0 and finite, got {radius}"),
                    ));
                }
            }
            ShapeDesc::Mesh {
                positions,
                triangles,
                normals,
                uvs,
                transform,
                ..
            } => {
                for (i, p) in positions.iter().enumerate() {
                    check_vec(&format!("positions[{i}]"), p)?;
                }
                let per_position = |field: &str, len: usize| {
                    if len == positions.len() {
                        Ok(())
                    } else {
                        Err((
                            format!(".{field}"),
                            format!(
                                "has {len} entries; it needs one per position ({})",
                                positions.len()
                            ),
                        ))
                    }
                };
                if let Some(normals) = normals {
                    per_position("normals", normals.len())?;
                    for (i, n) in normals.iter().enumerate() {
                        check_vec(&format!("normals[{i}]"), n)?;
                    }
                }
                if let Some(uvs) = uvs {
                    per_position("uvs", uvs.len())?;
                    if let Some(i) = uvs.iter().position(|uv| !finite(uv)) {
                        return Err((format!(".uvs[{i}]"), format!("{:?} is not finite", uvs[i])));
                    }
                }
                for (i, t) in triangles.iter().enumerate() {
                    if let Some(&bad) = t.iter().find(|&&v| v as usize >= positions.len()) {
                        return Err((
                            format!(".triangles[{i}]"),
                            format!(
                                "index {bad} is out of range: the mesh has {} positions",
                                positions.len()
                            ),
                        ));
                    }
                }
                if let Some(t) = transform {
                    t.validate().map_err(|m| (".transform".to_string(), m))?;
                }
            }
            ShapeDesc::Cube { transform, .. } => {
                if let Some(t) = transform {
                    t.validate().map_err(|m| (".transform".to_string(), m))?;
                }
            }
        }
        Ok(())
    }
}

impl ShapeDesc {
    /// The largest coordinate magnitude the shape reaches in world space
    /// (a bound for spheres; infinite when any is not finite).
    fn world_extent(&self) -> f32 {
        let transformed = |transform: &Option<TransformDesc>,
                           points: &mut dyn Iterator<Item = glam::Vec3>| {
            let m = transform
                .as_ref()
                .map_or(glam::Mat4::IDENTITY, TransformDesc::to_mat4);
            points.fold(0.0f32, |e, p| {
                let w = m.transform_point3(p);
                if w.is_finite() {
                    e.max(w.abs().max_element())
                } else {
                    f32::INFINITY
                }
            })
        };
        match self {
            ShapeDesc::Quad { corners, .. } => {
                transformed(&None, &mut corners.iter().map(|c| glam::Vec3::from(*c)))
            }
            ShapeDesc::Sphere { center, radius, .. } => {
                let c = glam::Vec3::from(*center);
                let e = c.abs().max_element() + radius;
                if e.is_finite() { e } else { f32::INFINITY }
            }
            ShapeDesc::Mesh {
                positions,
                transform,
                ..
            } => transformed(
                transform,
                &mut positions.iter().map(|p| glam::Vec3::from(*p)),
            ),
            ShapeDesc::Cube { transform, .. } => transformed(
                transform,
                &mut (0..8).map(|i| {
                    glam::Vec3::new(
                        if i & 1 == 0 { -1.0 } else { 1.0 },
                        if i & 2 == 0 { -1.0 } else { 1.0 },
                        if i & 4 == 0 { -1.0 } else { 1.0 },
                    )
                }),
            ),
        }
    }
}

impl TransformDesc {
    pub fn validate(&self) -> Result<(), String> {
        if self.matrix.is_some()
            && (self.translate.is_some() || self.rotate.is_some() || self.scale.is_some())
        {
            return Err("give either `matrix` or translate/rotate/scale, not both".into());
        }
        let m = self.to_mat4();
        if !m.is_finite() {
            return Err("transform is not finite".into());
        }
        if m.row(3) != glam::Vec4::new(0.0, 0.0, 0.0, 1.0) {
            return Err("matrix must be affine (last row 0 0 0 1)".into());
        }
        if m.determinant().abs() <= 1e-12 {
            return Err("transform is singular (determinant 0)".into());
        }
        if let Some(r) = &self.rotate
            && glam::Vec3::from(r.axis).length_squared() <= 1e-12
        {
            return Err("rotate.axis must be non-zero".into());
        }
        Ok(())
    }

    /// The matrix, `translate · rotate · scale` when composed.
    pub fn to_mat4(&self) -> glam::Mat4 {
        if let Some(m) = self.matrix {
            return glam::Mat4::from_cols_array_2d(&m).transpose();
        }
        let t = glam::Mat4::from_translation(self.translate.unwrap_or([0.0; 3]).into());
        let r = match &self.rotate {
            Some(r) if glam::Vec3::from(r.axis).length_squared() > 1e-12 => {
                axis_angle(glam::Vec3::from(r.axis).normalize(), r.degrees.to_radians())
            }
            _ => glam::Mat4::IDENTITY,
        };
        let s = glam::Mat4::from_scale(self.scale.unwrap_or([1.0; 3]).into());
        t * r * s
    }
}

impl LightDesc {
    fn validate(&self, textures: &BTreeMap<String, TextureDesc>) -> Result<(), (String, String)> {
        match self {
            LightDesc::Point {
                position,
                intensity,
            } => {
                check_vec("position", position)?;
                check_color("intensity", intensity, None)
            }
            LightDesc::Distant {
                direction,
                irradiance,
            } => {
                check_vec("direction", direction)?;
                if glam::Vec3::from(*direction).length_squared() <= 1e-12 {
                    return Err((".direction".into(), "must be non-zero".into()));
                }
                check_color("irradiance", irradiance, None)
            }
            LightDesc::Spot {
                position,
                direction,
                intensity,
                inner_angle_degrees: inner,
                outer_angle_degrees: outer,
            } => {
                check_vec("position", position)?;
                check_vec("direction", direction)?;
                if glam::Vec3::from(*direction).length_squared() <= 1e-12 {
                    return Err((".direction".into(), "must be non-zero".into()));
                }
                if !(*outer > 0.0 && *outer <= 90.0) {
                    return Err((
                        ".outer_angle_degrees".into(),
                        format!("must be in (0, 90], got {outer}"),
                    ));
                }
                if !(*inner >= 0.0 && *inner <= *outer) {
                    return Err((
                        ".inner_angle_degrees".into(),
                        format!("must be in [0, outer_angle_degrees = {outer}], got {inner}"),
                    ));
                }
                check_color("intensity", intensity, None)
            }
            LightDesc::Environment { radiance } => check_color("radiance", radiance, None),
            LightDesc::EnvironmentMap {
                texture,
                scale,
                transform,
            } => {
                if !textures.contains_key(texture) {
                    return Err((
                        ".texture".into(),
                        format!(
                            "unknown texture `{texture}` (defined: {})",
                            textures.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
                if let Some(t) = transform {
                    t.validate().map_err(|m| (".transform".to_string(), m))?;
                    let m = glam::Mat3::from_mat4(t.to_mat4());
                    let off = (m.transpose() * m - glam::Mat3::IDENTITY)
                        .to_cols_array()
                        .iter()
                        .fold(0.0f32, |a, x| a.max(x.abs()));
                    if off > 1e-4 || m.determinant() <= 0.0 {
                        return Err((
                            ".transform".into(),
                            "must be a rotation (an environment cannot be scaled, sheared or mirrored)"
                                .into(),
                        ));
                    }
                }
                check_color("scale", scale, None)
            }
        }
    }
}

/// glam's `Mat4::from_axis_angle` (`axis` unit length), term for term, with
/// libm's sine and cosine: the platform's would make a scene's bits depend
/// on the machine that builds it.
fn axis_angle(axis: glam::Vec3, angle: f32) -> glam::Mat4 {
    use glam::Vec4;
    let (sin, cos) = libm::sincosf(angle);
    let axis_sin = axis * sin;
    let axis_sq = axis * axis;
    let omc = 1.0 - cos;
    let xyomc = axis.x * axis.y * omc;
    let xzomc = axis.x * axis.z * omc;
    let yzomc = axis.y * axis.z * omc;
    glam::Mat4::from_cols(
        Vec4::new(
            axis_sq.x * omc + cos,
            xyomc + axis_sin.z,
            xzomc - axis_sin.y,
            0.0,
        ),
        Vec4::new(
            xyomc - axis_sin.z,
            axis_sq.y * omc + cos,
            yzomc + axis_sin.x,
            0.0,
        ),
        Vec4::new(
            xzomc + axis_sin.y,
            yzomc - axis_sin.x,
            axis_sq.z * omc + cos,
            0.0,
        ),
        Vec4::W,
    )
}
