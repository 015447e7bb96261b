//! Scenes: the JSON description ([`SceneDesc`]), the built-in scenes, and
//! the compiled [`Scene`] the renderer traverses (BVH, materials, lights).

mod builtin;
mod desc;

use glam::{Mat4, Vec3};
use sha2::{Digest, Sha256};
use thiserror::Error;

pub use builtin::BUILTIN_NAMES;
pub use desc::*;

use crate::bsdf::{Conductor, Dielectric, Diffuse, Material, microfacet::Ggx};
#[cfg(target_arch = "x86_64")]
use crate::bvh::Avx2Nodes;
use crate::bvh::{Geometry, NodeTest, SseNodes};
use crate::envmap::EnvMap;
use crate::light::{Light, LightDistribution};
use crate::shape::{
    NO_ATTRIBUTES, NO_LIGHT, Parallelogram, Primitive, Shape, Sphere, Triangle, TriangleAttributes,
};
use crate::texture::Texture;

#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum SceneError {
    #[error("scene is not valid JSON for format {FORMAT} at `{path}`: {message}")]
    Parse { path: String, message: String },
    #[error("`{path}`: {message}")]
    Invalid { path: String, message: String },
    #[error("unsupported scene format {0}: this build reads format {FORMAT}")]
    Format(u32),
}

impl SceneError {
    pub(crate) fn invalid(path: impl Into<String>, message: impl Into<String>) -> Self {
        SceneError::Invalid {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// Lowercase hex SHA-256 of a scene's bytes: its content address.
pub fn content_hash(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Largest coordinate magnitude a primitive's bounds may reach, in scene
/// units. Products of two coordinates (edge cross products, squared
/// distances) stay finite in f32 up to about 1.8e19; this leaves room.
pub const MAX_COORDINATE: f32 = 1e12;

/// A scene compiled for rendering. Immutable and `Send + Sync`: build once,
/// share (e.g. in an `Arc`) across threads and tasks.
pub struct Scene {
    pub(crate) camera: CameraDesc,
    pub(crate) geometry: Geometry,
    pub(crate) materials: Vec<Material>,
    /// Per material: the texture its diffuse albedo is multiplied by
    /// (the material's albedo then holds the scale).
    pub(crate) albedo_textures: Vec<Option<u32>>,
    pub(crate) textures: Vec<Texture>,
    /// Shading normals and texture coordinates of the triangles that have them.
    pub(crate) attributes: Vec<TriangleAttributes>,
    pub(crate) lights: Vec<Light>,
    /// Light selection ∝ power over all lights (NEE).
    pub(crate) light_choice: LightDistribution,
    /// The same over delta lights only: what `path-bsdf` must still sample explicitly.
    pub(crate) delta_light_choice: LightDistribution,
    /// The environment light, seen by rays that leave the scene.
    pub(crate) environment: Option<u32>,
    triangle_count: usize,
}

/// A quad whose edges from corner 0 are orthogonal and whose corner 2
/// closes the parallelogram: sampled as a rectangle light.
fn as_rectangle(c: &[Vec3; 4]) -> Option<(Vec3, Vec3, Vec3)> {
    let ex = c[1] - c[0];
    let ey = c[3] - c[0];
    let scale = ex.length().max(ey.length());
    let closes = (c[0] + ex + ey - c[2]).length() <= 1e-5 * scale;
    let orthogonal = ex.dot(ey).abs() <= 1e-5 * ex.length() * ey.length();
    (closes && orthogonal && scale > 0.0).then_some((c[0], ex, ey))
}

/// Texture coordinates of a quad's corners.
const QUAD_UVS: [[f32; 2]; 4] = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];

/// A quad whose corner 2 closes the parallelogram from corner 0 (to
/// rounding): one primitive instead of two triangles.
fn as_parallelogram(c: &[Vec3; 4]) -> Option<Parallelogram> {
    let (e1, e2) = (c[1] - c[0], c[3] - c[0]);
    let scale = e1.length().max(e2.length());
    let closes = (c[0] + e1 + e2 - c[2]).length() <= 1e-6 * scale;
    if closes {
        Parallelogram::new(c[0], e1, e2)
    } else {
        None
    }
}

fn triangle(p0: Vec3, p1: Vec3, p2: Vec3) -> Option<Triangle> {
    let n = (p1 - p0).cross(p2 - p0);
    let len = n.length();
    // Degenerate triangles can never be hit by the watertight test; drop them.
    (len > 0.0 && len.is_finite()).then(|| Triangle {
        p: [p0, p1, p2],
        n: n / len,
    })
}

/// The unit cube's 12 triangles, as quads of corner indices
/// `4·(x>0) + 2·(y>0) + (z>0)` in cyclic order.
const CUBE_FACES: [[usize; 4]; 6] = [
    [0, 1, 3, 2],
    [4, 6, 7, 5],
    [0, 4, 5, 1],
    [2, 3, 7, 6],
    [0, 2, 6, 4],
    [1, 5, 7, 3],
];

/// The cube's corners under `m`, and its centre.
fn cube_corners(m: &Mat4) -> ([Vec3; 8], Vec3) {
    let corner = |i: usize| {
        let s = |bit: usize| if i & bit != 0 { 1.0 } else { -1.0 };
        m.transform_point3(Vec3::new(s(4), s(2), s(1)))
    };
    (std::array::from_fn(corner), m.transform_point3(Vec3::ZERO))
}

/// The cube's six faces as parallelograms (an affine image of a square is
/// one), normals pointing away from the centre whatever the transform's
/// determinant; degenerate faces are dropped.
fn cube_parallelograms(m: &Mat4) -> Vec<Parallelogram> {
    let (corners, center) = cube_corners(m);
    CUBE_FACES
        .iter()
        .filter_map(|f| {
            let q = f.map(|i| corners[i]);
            let (mut e1, mut e2) = (q[1] - q[0], q[3] - q[0]);
            if e1.cross(e2).dot(0.5 * (q[0] + q[2]) - center) < 0.0 {
                std::mem::swap(&mut e1, &mut e2);
            }
            Parallelogram::new(q[0], e1, e2)
        })
        .collect()
}

fn cube_triangles(m: &Mat4) -> Vec<Triangle> {
    let (corners, center) = cube_corners(m);
    let corner = |i: usize| corners[i];
    let mut out = Vec::new();
    for f in CUBE_FACES {
        let q = f.map(corner);
        for (a, b, c) in [(q[0], q[1], q[2]), (q[0], q[2], q[3])] {
            // Wind each triangle so its normal points away from the centre
            // (robust to transforms with a negative determinant).
            let mut t = (a, b, c);
            if (b - a).cross(c - a).dot((a + b + c) / 3.0 - center) < 0.0 {
                t = (a, c, b);
            }
            out.extend(triangle(t.0, t.1, t.2));
        }
    }
    out
}

/// How the triangles of one shape emit.
enum Emitter {
    None,
    /// Each triangle is its own triangle light of this radiance.
    PerTriangle(Vec3),
    /// All triangles belong to this (already created) light.
    Shared(u32),
}

impl From<Option<Vec3>> for Emitter {
    fn from(e: Option<Vec3>) -> Self {
        e.map_or(Emitter::None, Emitter::PerTriangle)
    }
}

/// Non-emissive parallelograms (emissive quads and cubes stay triangles or
/// rectangle lights, which the light sampling knows).
fn push_parallelograms(
    prims: &mut Vec<Primitive>,
    faces: impl IntoIterator<Item = Parallelogram>,
    material: u32,
    light: u32,
) {
    prims.extend(faces.into_iter().map(|q| Primitive {
        shape: Shape::Parallelogram(q),
        material,
        light,
        attributes: NO_ATTRIBUTES,
    }));
}

fn push_triangles(
    prims: &mut Vec<Primitive>,
    lights: &mut Vec<Light>,
    tris: impl IntoIterator<Item = (Triangle, u32)>,
    material: u32,
    emitter: Emitter,
) {
    for (t, attributes) in tris {
        let light = match emitter {
            Emitter::None => NO_LIGHT,
            Emitter::Shared(light) => light,
            Emitter::PerTriangle(radiance) => {
                lights.push(Light::Triangle {
                    p: t.p,
                    normal: t.n,
                    radiance,
                });
                lights.len() as u32 - 1
            }
        };
        prims.push(Primitive {
            shape: Shape::Triangle(t),
            material,
            light,
            attributes,
        });
    }
}

fn emission_of(e: Option<Vec3Desc>) -> Option<Vec3> {
    e.map(Vec3::from).filter(|e| e.max_element() > 0.0)
}

impl Scene {
    /// Compiles a validated description: flattens shapes to primitives,
    /// builds the BVH, creates lights for emissive shapes.
    pub fn build(desc: &SceneDesc) -> Result<Scene, SceneError> {
        desc.validate()?;
        let names: Vec<&String> = desc.materials.keys().collect();
        let texture_names: Vec<&String> = desc.textures.keys().collect();
        let textures = desc
            .textures
            .iter()
            .map(|(name, t)| texture_of(name, t))
            .collect::<Result<Vec<_>, _>>()?;
        let albedo_textures: Vec<Option<u32>> = desc
            .materials
            .values()
            .map(|m| match m {
                MaterialDesc::DiffuseTexture { texture, .. } => texture_names
                    .iter()
                    .position(|n| *n == texture)
                    .map(|i| i as u32),
                _ => None,
            })
            .collect();
        let materials = desc
            .materials
            .values()
            .map(|m| match *m {
                MaterialDesc::Diffuse { albedo } => Material::Diffuse(Diffuse {
                    albedo: albedo.into(),
                }),
                MaterialDesc::DiffuseTexture { scale, .. } => Material::Diffuse(Diffuse {
                    albedo: scale.into(),
                }),
                MaterialDesc::Conductor { eta, k, roughness } => Material::Conductor(Conductor {
                    eta: eta.into(),
                    k: k.into(),
                    ggx: Ggx::from_roughness(roughness),
                }),
                MaterialDesc::Dielectric { ior, roughness } => Material::Dielectric(Dielectric {
                    eta: ior,
                    ggx: Ggx::from_roughness(roughness),
                }),
            })
            .collect();
        let material_index =
            |name: &str| names.iter().position(|n| n.as_str() == name).unwrap() as u32;

        let mut prims = Vec::new();
        let mut lights = Vec::new();
        let mut spheres = Vec::new();
        let mut attributes = Vec::new();
        let plain = |t: Triangle| (t, NO_ATTRIBUTES);
        for shape in &desc.shapes {
            let material = material_index(shape.material());
            let emission = emission_of(shape.emission());
            match shape {
                ShapeDesc::Quad { corners, .. } => {
                    let c = corners.map(Vec3::from);
                    if let Some(q) = as_parallelogram(&c) {
                        match (emission, as_rectangle(&c)) {
                            (None, _) => {
                                push_parallelograms(&mut prims, [q], material, NO_LIGHT);
                                continue;
                            }
                            // An emitting rectangle: one primitive, which is
                            // the rectangle light a ray reaches. Its two
                            // triangles cost the Cornell box's packet tests a
                            // third of their time (a triangle test and the
                            // rays' shear set-up, for the light alone).
                            (Some(radiance), Some((corner, ex, ey))) => {
                                lights.push(Light::rect(corner, ex, ey, radiance));
                                let light = lights.len() as u32 - 1;
                                push_parallelograms(&mut prims, [q], material, light);
                                continue;
                            }
                            // Other emitting parallelograms are two triangle
                            // lights, below.
                            (Some(_), None) => {}
                        }
                    }
                    // Texture coordinates as a parallelogram would have them
                    // (corner 0 → 1 is u, 0 → 3 is v), for textured materials.
                    let textured = albedo_textures[material as usize].is_some();
                    let uv = |i: usize| glam::Vec2::from(QUAD_UVS[i]);
                    let tris: Vec<(Triangle, u32)> = [[0, 1, 2], [0, 2, 3]]
                        .into_iter()
                        .filter_map(|[a, b, d]| {
                            let t = triangle(c[a], c[b], c[d])?;
                            if !textured {
                                return Some(plain(t));
                            }
                            attributes.push(TriangleAttributes {
                                normals: None,
                                uvs: Some([uv(a), uv(b), uv(d)]),
                            });
                            Some((t, attributes.len() as u32 - 1))
                        })
                        .collect();
                    match (emission, as_rectangle(&c)) {
                        (Some(radiance), Some((corner, ex, ey))) => {
                            lights.push(Light::rect(corner, ex, ey, radiance));
                            // Both halves of the rectangle are the one rectangle light.
                            let light = Emitter::Shared(lights.len() as u32 - 1);
                            push_triangles(&mut prims, &mut lights, tris, material, light);
                        }
                        _ => push_triangles(
                            &mut prims,
                            &mut lights,
                            tris,
                            material,
                            Emitter::from(emission),
                        ),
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
                    let m = transform
                        .as_ref()
                        .map_or(Mat4::IDENTITY, TransformDesc::to_mat4);
                    let pos: Vec<Vec3> = positions
                        .iter()
                        .map(|&p| m.transform_point3(p.into()))
                        .collect();
                    // Normals transform by the inverse transpose (pbrt-v4 §3.10.3).
                    let normal_matrix = glam::Mat3::from_mat4(m).inverse().transpose();
                    let normals: Option<Vec<Vec3>> = normals.as_ref().map(|ns| {
                        ns.iter()
                            .map(|&n| (normal_matrix * Vec3::from(n)).normalize_or_zero())
                            .collect()
                    });
                    let mut tris = Vec::with_capacity(triangles.len());
                    for t in triangles {
                        let [a, b, c] = t.map(|i| i as usize);
                        let Some(tri) = triangle(pos[a], pos[b], pos[c]) else {
                            continue;
                        };
                        let shading_normals = normals.as_ref().and_then(|ns| {
                            // Flipped onto the geometric side: importers'
                            // normals may disagree with the winding.
                            let n = [ns[a], ns[b], ns[c]]
                                .map(|n| if n.dot(tri.n) < 0.0 { -n } else { n });
                            // Zero (degenerate transform) or all equal to the
                            // face normal: nothing to interpolate.
                            let useful =
                                n.iter().all(|n| *n != Vec3::ZERO) && n.iter().any(|n| *n != tri.n);
                            useful.then_some(n)
                        });
                        let tex = uvs
                            .as_ref()
                            .map(|uv| [uv[a], uv[b], uv[c]].map(glam::Vec2::from));
                        let index = if shading_normals.is_some() || tex.is_some() {
                            attributes.push(TriangleAttributes {
                                normals: shading_normals,
                                uvs: tex,
                            });
                            attributes.len() as u32 - 1
                        } else {
                            NO_ATTRIBUTES
                        };
                        tris.push((tri, index));
                    }
                    push_triangles(
                        &mut prims,
                        &mut lights,
                        tris,
                        material,
                        Emitter::from(emission),
                    );
                }
                ShapeDesc::Cube { transform, .. } => {
                    let m = transform
                        .as_ref()
                        .map_or(Mat4::IDENTITY, TransformDesc::to_mat4);
                    if emission.is_none() {
                        push_parallelograms(
                            &mut prims,
                            cube_parallelograms(&m),
                            material,
                            NO_LIGHT,
                        );
                        continue;
                    }
                    // Emissive cubes stay triangles: each is a triangle light.
                    push_triangles(
                        &mut prims,
                        &mut lights,
                        cube_triangles(&m).into_iter().map(plain),
                        material,
                        Emitter::from(emission),
                    );
                }
                ShapeDesc::Sphere { center, radius, .. } => spheres.push((
                    Sphere {
                        center: (*center).into(),
                        radius: *radius,
                    },
                    material,
                    emission,
                )),
            }
        }
        for (s, material, emission) in spheres {
            let light = match emission {
                Some(radiance) => {
                    lights.push(Light::Sphere {
                        center: s.center,
                        radius: s.radius,
                        radiance,
                    });
                    lights.len() as u32 - 1
                }
                None => NO_LIGHT,
            };
            prims.push(Primitive {
                shape: Shape::Sphere(s),
                material,
                light,
                attributes: NO_ATTRIBUTES,
            });
        }
        let mut environment = None;
        for l in &desc.lights {
            lights.push(match *l {
                LightDesc::Point {
                    position,
                    intensity,
                } => Light::Point {
                    position: position.into(),
                    intensity: intensity.into(),
                },
                LightDesc::Spot {
                    position,
                    direction,
                    intensity,
                    inner_angle_degrees,
                    outer_angle_degrees,
                } => Light::Spot {
                    position: position.into(),
                    direction: Vec3::from(direction).normalize(),
                    intensity: intensity.into(),
                    // In f64, rounded once.
                    cos_inner: libm::cos((inner_angle_degrees as f64).to_radians()) as f32,
                    cos_outer: libm::cos((outer_angle_degrees as f64).to_radians()) as f32,
                },
                LightDesc::Distant {
                    direction,
                    irradiance,
                } => Light::Distant {
                    direction: Vec3::from(direction).normalize(),
                    irradiance: irradiance.into(),
                },
                LightDesc::Environment { radiance } => {
                    environment = Some(lights.len() as u32);
                    Light::Environment {
                        radiance: radiance.into(),
                    }
                }
                LightDesc::EnvironmentMap {
                    ref texture,
                    scale,
                    ref transform,
                } => {
                    environment = Some(lights.len() as u32);
                    let rotation = transform
                        .as_ref()
                        .map_or(glam::Mat3::IDENTITY, |t| glam::Mat3::from_mat4(t.to_mat4()));
                    Light::EnvironmentMap {
                        scale: scale.into(),
                        map: std::sync::Arc::new(EnvMap::new(
                            texture_of(texture, &desc.textures[texture])?,
                            rotation,
                        )),
                    }
                }
            });
        }
        // A textured material needs shading work on every primitive it
        // covers, which the integrator keys on the primitive's attributes.
        for p in prims.iter_mut() {
            let textured = albedo_textures[p.material as usize].is_some();
            if textured && p.attributes == NO_ATTRIBUTES {
                attributes.push(TriangleAttributes {
                    normals: None,
                    uvs: None,
                });
                p.attributes = attributes.len() as u32 - 1;
            }
        }
        let triangle_count = prims
            .iter()
            .map(|p| match p.shape {
                Shape::Triangle(_) => 1,
                Shape::Parallelogram(_) => 2,
                Shape::Sphere(_) => 0,
            })
            .sum();
        // Bounds past what f32 arithmetic carries (an overflow to ±inf,
        // then inf − inf = NaN) would reach the BVH builder as NaN boxes.
        let within = |b: obvhs::aabb::Aabb| {
            // `max_element` skips NaN; `is_finite` does not.
            b.min.is_finite()
                && b.max.is_finite()
                && b.min.abs().max_element() <= MAX_COORDINATE
                && b.max.abs().max_element() <= MAX_COORDINATE
        };
        if let Some(i) = prims.iter().position(|p| !within(p.aabb())) {
            let b = prims[i].aabb();
            return Err(SceneError::invalid(
                "shapes",
                format!(
                    "a primitive spans {:?} to {:?}, beyond ±{MAX_COORDINATE:e} scene units, \
                     where single-precision arithmetic overflows: scale the scene down \
                     or remove the stray vertex",
                    b.min.to_array(),
                    b.max.to_array()
                ),
            ));
        }
        let radius = scene_radius(&prims);
        let primitive_count = prims.len();
        let geometry = Geometry::build(prims);
        let depth = geometry.depth();
        if depth > Geometry::MAX_DEPTH {
            return Err(SceneError::invalid(
                "shapes",
                format!(
                    "the {primitive_count} primitives make a BVH {depth} levels deep (at most {} \
                     can be traversed): the geometry is degenerate (thousands of \
                     coincident copies of a surface?); remove the duplicates",
                    Geometry::MAX_DEPTH
                ),
            ));
        }
        let light_choice = LightDistribution::new(&lights, radius, |_| true);
        let delta_light_choice = LightDistribution::new(&lights, radius, Light::is_delta);
        Ok(Scene {
            camera: desc.camera.clone(),
            geometry,
            materials,
            albedo_textures,
            textures,
            attributes,
            lights,
            light_choice,
            delta_light_choice,
            environment,
            triangle_count,
        })
    }

    /// Triangles after flattening meshes, quads and cubes.
    pub fn triangle_count(&self) -> usize {
        self.triangle_count
    }

    pub fn light_count(&self) -> usize {
        self.lights.len()
    }

    pub fn camera(&self) -> &CameraDesc {
        &self.camera
    }

    /// Distance to the closest surface along a ray (`dir` need not be unit
    /// length), `None` if it escapes. One-off queries; use
    /// [`ray_query`](Self::ray_query) for many.
    pub fn intersect(&self, org: [f32; 3], dir: [f32; 3]) -> Option<f32> {
        self.ray_query().intersect(org, dir)
    }

    /// Whether anything lies along `org + t·dir` for t in (0, tmax): the
    /// shadow-ray query. One-off queries; use [`ray_query`](Self::ray_query) for many.
    pub fn occluded(&self, org: [f32; 3], dir: [f32; 3], tmax: f32) -> bool {
        self.ray_query().occluded(org, dir, tmax)
    }

    /// A ray caster for many queries from one thread (tools, benchmarks):
    /// it keeps the traversal's stack between rays, as the renderer does.
    pub fn ray_query(&self) -> RayQuery<'_> {
        RayQuery {
            scene: self,
            scratch: self.geometry.scratch(),
        }
    }
}

/// Closest-hit and shadow queries against one scene, reusing their
/// traversal state (see [`Scene::ray_query`]).
pub struct RayQuery<'s> {
    scene: &'s Scene,
    scratch: crate::bvh::Scratch,
}

impl RayQuery<'_> {
    /// As [`Scene::intersect`]. Like the render loop, it runs a copy
    /// compiled for x86-64-v2 where the CPU has it (`render::Row::render`),
    /// so benchmarks time what renders run.
    pub fn intersect(&mut self, org: [f32; 3], dir: [f32; 3]) -> Option<f32> {
        #[cfg(target_arch = "x86_64")]
        if crate::render::cpu_is_x86_64_v2() {
            if let Some(test) = Avx2Nodes::detect() {
                // SAFETY: the CPU has the features the copy is compiled for.
                return unsafe { self.intersect_avx2(test, org, dir) };
            }
            // SAFETY: the CPU has the features the copy is compiled for.
            return unsafe { self.intersect_x86_64_v2(org, dir) };
        }
        self.intersect_with(SseNodes, org, dir)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt")]
    fn intersect_x86_64_v2(&mut self, org: [f32; 3], dir: [f32; 3]) -> Option<f32> {
        self.intersect_with(SseNodes, org, dir)
    }

    /// x86-64-v2 plus AVX and AVX2 (no FMA), for the eight-wide node test
    /// (`render::Row::render` has the same copy).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2")]
    fn intersect_avx2(&mut self, test: Avx2Nodes, org: [f32; 3], dir: [f32; 3]) -> Option<f32> {
        self.intersect_with(test, org, dir)
    }

    #[inline(always)]
    fn intersect_with(&mut self, test: impl NodeTest, org: [f32; 3], dir: [f32; 3]) -> Option<f32> {
        let d = unit(dir)?;
        self.scene
            .geometry
            .intersect_with(test, org.into(), d, f32::INFINITY, &mut self.scratch)
            .map(|h| h.t)
    }

    /// As [`Scene::occluded`], with the same dispatch as [`intersect`](Self::intersect).
    pub fn occluded(&mut self, org: [f32; 3], dir: [f32; 3], tmax: f32) -> bool {
        #[cfg(target_arch = "x86_64")]
        if crate::render::cpu_is_x86_64_v2() {
            if let Some(test) = Avx2Nodes::detect() {
                // SAFETY: the CPU has the features the copy is compiled for.
                return unsafe { self.occluded_avx2(test, org, dir, tmax) };
            }
            // SAFETY: the CPU has the features the copy is compiled for.
            return unsafe { self.occluded_x86_64_v2(org, dir, tmax) };
        }
        self.occluded_with(SseNodes, org, dir, tmax)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt")]
    fn occluded_x86_64_v2(&mut self, org: [f32; 3], dir: [f32; 3], tmax: f32) -> bool {
        self.occluded_with(SseNodes, org, dir, tmax)
    }

    /// As [`intersect_avx2`](Self::intersect_avx2).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2")]
    fn occluded_avx2(&mut self, test: Avx2Nodes, org: [f32; 3], dir: [f32; 3], tmax: f32) -> bool {
        self.occluded_with(test, org, dir, tmax)
    }

    /// [`intersect`](Self::intersect) for each of `rays` (origin,
    /// direction), into `hits` (as many), the same answers. On large meshes
    /// it interleaves the rays' traversals, so that one ray's memory
    /// latency overlaps the others' work: the faster way to cast many.
    pub fn intersect_many(&mut self, rays: &[([f32; 3], [f32; 3])], hits: &mut [Option<f32>]) {
        assert_eq!(rays.len(), hits.len(), "one hit per ray");
        #[cfg(target_arch = "x86_64")]
        if crate::render::cpu_is_x86_64_v2() {
            if let Some(avx2) = Avx2Nodes::detect() {
                // SAFETY: the CPU has the features the copy is compiled for.
                return unsafe { self.intersect_many_avx2(avx2, rays, hits) };
            }
            // SAFETY: the CPU has the features the copy is compiled for.
            return unsafe { self.intersect_many_x86_64_v2(rays, hits) };
        }
        self.intersect_many_with(SseNodes, rays, hits)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt")]
    fn intersect_many_x86_64_v2(
        &mut self,
        rays: &[([f32; 3], [f32; 3])],
        hits: &mut [Option<f32>],
    ) {
        self.intersect_many_with(SseNodes, rays, hits)
    }

    /// x86-64-v2 plus AVX and AVX2 (no FMA), for the eight-wide node test.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2")]
    fn intersect_many_avx2(
        &mut self,
        test: Avx2Nodes,
        rays: &[([f32; 3], [f32; 3])],
        hits: &mut [Option<f32>],
    ) {
        self.intersect_many_with(test, rays, hits)
    }

    #[inline(always)]
    fn intersect_many_with(
        &mut self,
        test: impl NodeTest,
        rays: &[([f32; 3], [f32; 3])],
        hits: &mut [Option<f32>],
    ) {
        // Rays without a direction are never walked, and hit nothing.
        hits.fill(None);
        let mut todo = rays.iter().enumerate();
        self.scene.geometry.walk_all::<false, _>(
            test,
            &mut self.scratch,
            || {
                todo.by_ref().find_map(|(i, &(org, dir))| {
                    unit(dir).map(|d| (i as u32, org.into(), d, f32::INFINITY))
                })
            },
            |i, hit| hits[i as usize] = hit.map(|h| h.t),
        );
    }

    /// [`occluded`](Self::occluded) for each of `rays` (origin, direction,
    /// extent), into `blocked` (as many), the same answers, interleaved as
    /// [`intersect_many`](Self::intersect_many).
    pub fn occluded_many(&mut self, rays: &[([f32; 3], [f32; 3], f32)], blocked: &mut [bool]) {
        assert_eq!(rays.len(), blocked.len(), "one answer per ray");
        #[cfg(target_arch = "x86_64")]
        if crate::render::cpu_is_x86_64_v2() {
            if let Some(avx2) = Avx2Nodes::detect() {
                // SAFETY: the CPU has the features the copy is compiled for.
                return unsafe { self.occluded_many_avx2(avx2, rays, blocked) };
            }
            // SAFETY: the CPU has the features the copy is compiled for.
            return unsafe { self.occluded_many_x86_64_v2(rays, blocked) };
        }
        self.occluded_many_with(SseNodes, rays, blocked)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt")]
    fn occluded_many_x86_64_v2(
        &mut self,
        rays: &[([f32; 3], [f32; 3], f32)],
        blocked: &mut [bool],
    ) {
        self.occluded_many_with(SseNodes, rays, blocked)
    }

    /// x86-64-v2 plus AVX and AVX2 (no FMA), for the eight-wide node test.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2")]
    fn occluded_many_avx2(
        &mut self,
        test: Avx2Nodes,
        rays: &[([f32; 3], [f32; 3], f32)],
        blocked: &mut [bool],
    ) {
        self.occluded_many_with(test, rays, blocked)
    }

    #[inline(always)]
    fn occluded_many_with(
        &mut self,
        test: impl NodeTest,
        rays: &[([f32; 3], [f32; 3], f32)],
        blocked: &mut [bool],
    ) {
        // As in `intersect_many_with`.
        blocked.fill(false);
        let mut todo = rays.iter().enumerate();
        self.scene.geometry.walk_all::<true, _>(
            test,
            &mut self.scratch,
            || {
                todo.by_ref().find_map(|(i, &(org, dir, tmax))| {
                    unit(dir).map(|d| (i as u32, org.into(), d, tmax))
                })
            },
            |i, hit| blocked[i as usize] = hit.is_some(),
        );
    }

    #[inline(always)]
    fn occluded_with(
        &mut self,
        test: impl NodeTest,
        org: [f32; 3],
        dir: [f32; 3],
        tmax: f32,
    ) -> bool {
        let Some(d) = unit(dir) else { return false };
        self.scene
            .geometry
            .occluded_with(test, org.into(), d, tmax, &mut self.scratch)
    }
}

/// A query's direction made unit length; `None` if it has none (zero,
/// infinite or NaN), and such a ray hits nothing.
#[inline(always)]
fn unit(dir: [f32; 3]) -> Option<Vec3> {
    let d = Vec3::from(dir);
    let len = d.length();
    (len > 0.0 && len.is_finite()).then(|| d / len)
}

/// The renderer's form of a texture description.
fn texture_of(name: &str, t: &TextureDesc) -> Result<Texture, SceneError> {
    match t {
        TextureDesc::Rgb8 {
            width,
            height,
            data,
        } => Ok(Texture::srgb8(*width, *height, data.clone())),
        TextureDesc::RgbF32 {
            width,
            height,
            data,
        } => Ok(Texture::linear(*width, *height, data.clone())),
        TextureDesc::File { path } => Err(SceneError::invalid(
            format!("textures.{name}"),
            format!(
                "refers to the file `{path}`, which was not loaded: load scenes that \
                 reference files with `farm_core::import::load` (as `render --scene` and \
                 the farm do), which decodes it"
            ),
        )),
    }
}

/// Radius of a sphere around the origin-centred bounds of the primitives.
fn scene_radius(prims: &[Primitive]) -> f32 {
    let mut min = Vec3::splat(f32::INFINITY);
    let mut max = Vec3::splat(f32::NEG_INFINITY);
    for p in prims {
        let b = p.aabb();
        min = min.min(Vec3::from(b.min));
        max = max.max(Vec3::from(b.max));
    }
    if prims.is_empty() {
        return 1.0;
    }
    ((max - min).length() * 0.5).max(1e-3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_scenes_round_trip_through_json() {
        for name in BUILTIN_NAMES {
            let desc = SceneDesc::builtin(name).unwrap();
            let back = SceneDesc::from_json(&desc.to_json()).unwrap();
            assert_eq!(desc, back, "{name}");
            Scene::build(&back).unwrap();
        }
    }

    #[test]
    fn cornell_boxes_match_the_published_world_corners() {
        let desc = SceneDesc::builtin("cornell-box").unwrap();
        let small = [
            [0.13582, -1.0, 0.005397],
            [-0.039603, -1.0, 0.57918],
            [0.709603, -0.4, 0.18082],
            [0.53418, -0.4, 0.754603],
        ];
        let large = [[-0.708859, -1.01, -0.470961], [0.048859, 0.21, -0.089039]];
        let corners = |shape: &ShapeDesc| {
            let ShapeDesc::Cube { transform, .. } = shape else {
                panic!("not a cube")
            };
            let m = transform.as_ref().unwrap().to_mat4();
            (0..8)
                .map(|i| {
                    let s = |bit: usize| if i & bit != 0 { 1.0 } else { -1.0 };
                    m.transform_point3(Vec3::new(s(4), s(2), s(1)))
                })
                .collect::<Vec<_>>()
        };
        let got_small = corners(&desc.shapes[6]);
        for (i, want) in [(0, small[0]), (1, small[1]), (6, small[2]), (7, small[3])] {
            assert!(
                (got_small[i] - Vec3::from(want)).length() < 1e-5,
                "small {i}: {}",
                got_small[i]
            );
        }
        let got_large = corners(&desc.shapes[7]);
        for (i, want) in [(0, large[0]), (7, large[1])] {
            assert!(
                (got_large[i] - Vec3::from(want)).length() < 1e-5,
                "large {i}: {}",
                got_large[i]
            );
        }
    }

    #[test]
    fn cornell_light_is_one_downward_rectangle() {
        let scene = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();
        assert_eq!(scene.lights.len(), 1);
        let Light::Rect { normal, ex, ey, .. } = scene.lights[0] else {
            panic!("expected a rectangle light")
        };
        assert!((normal - Vec3::NEG_Y).length() < 1e-6);
        assert!((ex.cross(ey).length() - 0.1748).abs() < 1e-5);
        assert_eq!(scene.triangle_count(), 12 + 24);
        // The light is one primitive, a parallelogram a ray reaching it
        // finds as the rectangle light (no triangle in the whole box).
        let prims = scene.geometry.primitives();
        assert_eq!(prims.len(), 18);
        assert!(
            prims
                .iter()
                .all(|p| matches!(p.shape, Shape::Parallelogram(_)))
        );
        let emitting: Vec<&Primitive> = prims.iter().filter(|p| p.light != NO_LIGHT).collect();
        assert_eq!(emitting.len(), 1);
        assert_eq!(emitting[0].light, 0);
        let Shape::Parallelogram(q) = emitting[0].shape else {
            unreachable!()
        };
        assert!((q.n - normal).length() < 1e-6, "it emits downwards");
    }

    #[test]
    fn invalid_scenes_name_the_offending_field() {
        let mut desc = SceneDesc::builtin("cornell-seed").unwrap();
        if let ShapeDesc::Sphere { radius, .. } = &mut desc.shapes[6] {
            *radius = -1.0;
        }
        let err = Scene::build(&desc).err().unwrap().to_string();
        assert!(err.contains("shapes[6].radius"), "{err}");

        let json = br#"{"format":1,"camera":{"position":[0,0,1],"look_at":[0,0,0],"fov_y_degrees":40},
            "materials":{"m":{"type":"diffuse","albedo":[0.5,0.5,0.5]}},
            "shapes":[{"type":"mesh","positions":[[0,0,0],[1,0,0]],"triangles":[[0,1,2]],"material":"m"}]}"#;
        let err = SceneDesc::from_json(json).err().unwrap().to_string();
        assert!(
            err.contains("shapes[0].triangles[0]") && err.contains("out of range"),
            "{err}"
        );

        let json = br#"{"format":1,"camera":{"position":[0,0,1],"look_at":[0,0,0],"fov_y_degrees":"wide"},"materials":{}}"#;
        let err = SceneDesc::from_json(json).err().unwrap().to_string();
        assert!(err.contains("camera.fov_y_degrees"), "{err}");

        let json =
            br#"{"format":1,"camera":{"position":[0,0,1],"look_at":[0,0,0],"fov_y_degrees":40},
            "materials":{"m":{"type":"diffuse","albedo":[0.5,0.5,0.5]}},
            "shapes":[{"type":"sphere","center":[0,0,0],"radius":1,"material":"nope"}]}"#;
        let err = SceneDesc::from_json(json).err().unwrap().to_string();
        assert!(
            err.contains("shapes[0].material") && err.contains("nope"),
            "{err}"
        );

        let json = br#"{"format":1,"camera":{"position":[0,0,1],"look_at":[0,0,0],"fov_y_degrees":40},"materials":{},"shapes":[{"type":"sphere","center":[0,0,1e999],"radius":1,"material":"m"}]}"#;
        assert!(SceneDesc::from_json(json).is_err());
    }

    #[test]
    fn a_camera_is_perspective_with_a_field_of_view_or_orthographic_with_a_height() {
        let scene = |camera: &str| {
            format!(
                r#"{{"format":1,"camera":{{"position":[0,0,1],"look_at":[0,0,0]{camera}}},"materials":{{}}}}"#
            )
        };
        let ortho = SceneDesc::from_json(scene(r#","orthographic_height":2"#).as_bytes()).unwrap();
        assert_eq!(ortho.camera.orthographic_height, Some(2.0));
        for (camera, says) in [
            ("", "fov_y_degrees is missing"),
            (
                r#","fov_y_degrees":200"#,
                "fov_y_degrees must be in (0, 180)",
            ),
            (
                r#","orthographic_height":-1"#,
                "orthographic_height must be > 0",
            ),
            (
                r#","orthographic_height":2,"aperture_radius":0.1"#,
                "needs a perspective camera",
            ),
        ] {
            let err = SceneDesc::from_json(scene(camera).as_bytes())
                .err()
                .unwrap()
                .to_string();
            assert!(
                err.contains(says) && err.contains("camera"),
                "{camera}: {err}"
            );
        }
    }
}
