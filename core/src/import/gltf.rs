//! glTF 2.0 (`.gltf` with its buffers, `.glb`) through the `gltf` crate.
//!
//! The default scene's node hierarchy is flattened (world transforms applied
//! to the positions). Materials: `KHR_materials_transmission` ≥ 0.5 →
//! dielectric with `KHR_materials_ior` (default 1.5); metallic ≥ 0.5 →
//! conductor reproducing the base colour at normal incidence (Gulbrandsen
//! 2014); otherwise diffuse base colour. Roughness is glTF's perceptual
//! roughness, as in our format. `emissiveFactor × emissive_strength` makes an
//! emitter. `KHR_lights_punctual`: point → point light, directional →
//! distant light, spot → spot light (glTF's cone falloff). The
//! first camera in the scene is used (perspective or orthographic, whose
//! `ymag` is half the view's height), its znear/zfar as clipping planes;
//! otherwise one frames the geometry.
//! A base-colour texture (PNG or JPEG, embedded, in a buffer view or a file
//! next to the scene) multiplies a diffuse base colour factor per texel,
//! looked up with the texture's `TEXCOORD_n` (v flipped: glTF's v points
//! down the image); a metal takes its mean linear colour. `NORMAL`s become
//! shading normals.
//!
//! Nodes form a DAG, not a tree, as far as the reader is concerned: a node
//! may be listed as a child of several nodes (or twice by one), and each
//! listing is an instance, flattened anew. Before anything is built, the
//! instances, their triangles and the depth are counted over the DAG in
//! one pass (each node once), so a hierarchy with 2^60 paths is refused
//! in microseconds instead of walked.

use glam::{Mat4, Vec3, Vec4};

use super::{
    ImportBudget, ImportError, ImportLimits, check_relative_reference, conductor_with_reflectance,
    finish,
};
use crate::scene::{CameraDesc, LightDesc, MaterialDesc, SceneDesc, ShapeDesc, TextureDesc};

fn malformed(file: &str, message: impl Into<String>) -> ImportError {
    ImportError::Malformed {
        file: file.to_string(),
        message: message.into(),
    }
}

fn decode_data_uri(file: &str, uri: &str) -> Result<Vec<u8>, ImportError> {
    use base64::Engine;
    let (header, data) = uri
        .split_once(',')
        .ok_or_else(|| malformed(file, "data URI without a comma"))?;
    if !header.ends_with(";base64") {
        return Err(malformed(file, "only base64 data URIs are supported"));
    }
    base64::engine::general_purpose::STANDARD
        .decode(data)
        .map_err(|e| malformed(file, format!("data URI: {e}")))
}

/// `texture` is the base-colour texture's name and decoded texels, if any.
fn material_of(
    m: &gltf::Material,
    texture: Option<(String, &TextureDesc)>,
) -> (MaterialDesc, Option<[f32; 3]>) {
    let pbr = m.pbr_metallic_roughness();
    let base = pbr.base_color_factor();
    let factor = [base[0], base[1], base[2]];
    let mean = texture
        .as_ref()
        .map_or([1.0; 3], |(_, t)| super::texture::mean_linear_rgb(t));
    let rgb = [0, 1, 2].map(|c| {
        let v = base[c] * mean[c];
        if v.is_finite() {
            v.clamp(0.0, 1.0)
        } else {
            0.8
        }
    });
    let roughness = pbr.roughness_factor();
    let roughness = if roughness.is_finite() {
        roughness.clamp(0.0, 1.0)
    } else {
        1.0
    };
    let metallic = pbr.metallic_factor();
    let transmission = m.transmission().map_or(0.0, |t| t.transmission_factor());
    let desc = if transmission >= 0.5 {
        let ior = m
            .ior()
            .filter(|n| n.is_finite() && *n >= 1.0 / 8.0 && *n <= 8.0)
            .unwrap_or(1.5);
        MaterialDesc::Dielectric { ior, roughness }
    } else if metallic >= 0.5 {
        conductor_with_reflectance(rgb, roughness)
    } else {
        super::diffuse(factor, texture.map(|(name, _)| name))
    };
    let strength = m.emissive_strength().unwrap_or(1.0);
    let emission = m.emissive_factor().map(|c| c * strength);
    let emission = (emission.iter().all(|c| c.is_finite() && *c >= 0.0)
        && emission.iter().any(|&c| c > 0.0))
    .then_some(emission);
    (desc, emission)
}

/// Imports glTF JSON or GLB bytes; `resolve` returns the bytes of a
/// referenced buffer or image file (a plain relative path, already checked).
pub fn import(
    file_name: &str,
    bytes: &[u8],
    resolve: &dyn Fn(&str) -> Option<Vec<u8>>,
) -> Result<SceneDesc, ImportError> {
    import_with_budget(
        file_name,
        bytes,
        resolve,
        &ImportBudget::new(&ImportLimits::default()),
    )
}

/// The bytes a URI names: a base64 data URI, or a file next to the scene.
fn uri_bytes(
    file_name: &str,
    uri: &str,
    resolve: &dyn Fn(&str) -> Option<Vec<u8>>,
) -> Result<Vec<u8>, ImportError> {
    if uri.starts_with("data:") {
        return decode_data_uri(file_name, uri);
    }
    let reference = urlencoding_decode(uri);
    check_relative_reference(&reference).map_err(|reason| ImportError::Reference {
        file: file_name.to_string(),
        reference: reference.clone(),
        reason,
    })?;
    resolve(&reference).ok_or_else(|| ImportError::Reference {
        file: file_name.to_string(),
        reference: reference.clone(),
        reason: super::NOT_FOUND.into(),
    })
}

/// A material's base-colour texture: its name (`image N`), decoded
/// texels and the texture-coordinate set it is looked up with.
fn base_color_texture(
    file_name: &str,
    m: &gltf::Material,
    buffers: &[Vec<u8>],
    resolve: &dyn Fn(&str) -> Option<Vec<u8>>,
    budget: &ImportBudget,
) -> Result<Option<(String, TextureDesc, u32)>, ImportError> {
    let Some(info) = m.pbr_metallic_roughness().base_color_texture() else {
        return Ok(None);
    };
    let image = info.texture().source();
    let name = format!("image {}", image.index());
    let label = format!("{file_name} {name}");
    let bytes = match image.source() {
        gltf::image::Source::View { view, .. } => {
            let buffer = buffers.get(view.buffer().index()).ok_or_else(|| {
                malformed(
                    file_name,
                    format!("image {} names a missing buffer", image.index()),
                )
            })?;
            buffer
                .get(view.offset()..view.offset().saturating_add(view.length()))
                .ok_or_else(|| {
                    malformed(
                        file_name,
                        format!(
                            "image {}: buffer view {} is out of range",
                            image.index(),
                            view.index()
                        ),
                    )
                })?
                .to_vec()
        }
        gltf::image::Source::Uri { uri, .. } => uri_bytes(file_name, uri, resolve)?,
    };
    let texture = super::texture::decode(&label, &bytes, budget)?;
    Ok(Some((name, texture, info.tex_coord())))
}

/// Triangles one instance of `mesh` adds, from its accessors' declared
/// counts (what the reader will read), before any is read.
fn mesh_triangles(mesh: &gltf::Mesh) -> u64 {
    mesh.primitives()
        .filter(|p| p.mode() == gltf::mesh::Mode::Triangles)
        .map(|p| {
            let corners = match p.indices() {
                Some(indices) => indices.count(),
                None => p.get(&gltf::Semantic::Positions).map_or(0, |a| a.count()),
            };
            (corners / 3) as u64
        })
        .sum()
}

/// What flattening one instance of a node's subtree costs.
#[derive(Clone, Copy, Default)]
struct Subtree {
    /// Node instances, the node's own included (saturating).
    visits: u64,
    /// Triangles of those instances' meshes (saturating).
    triangles: u64,
    /// Levels below and including the node.
    depth: usize,
}

/// Counts what flattening `roots` would cost, each node's subtree once
/// (memoised: a DAG of n nodes costs O(n + edges), whatever its number of
/// paths), and charges it to `budget` before anything is built. A cycle is
/// malformed (glTF forbids them); the count is iterative, so a deep
/// hierarchy cannot overflow the stack.
fn charge_hierarchy(
    file_name: &str,
    document: &gltf::Document,
    roots: &[gltf::Node],
    budget: &ImportBudget,
) -> Result<(), ImportError> {
    #[derive(Clone, Copy)]
    enum State {
        New,
        Open,
        Done(Subtree),
    }
    let mut state = vec![State::New; document.nodes().len()];
    let nodes: Vec<gltf::Node> = document.nodes().collect();
    let mut total = Subtree::default();
    for root in roots {
        // (node, whether its children have been pushed)
        let mut stack = vec![(root.index(), false)];
        while let Some((i, expanded)) = stack.pop() {
            if !expanded {
                match state[i] {
                    State::Done(_) => continue,
                    State::Open => {
                        return Err(malformed(
                            file_name,
                            format!(
                                "node {i} is its own descendant (a cycle in the node hierarchy)"
                            ),
                        ));
                    }
                    State::New => {}
                }
                budget.check_time(file_name)?;
                state[i] = State::Open;
                stack.push((i, true));
                for child in nodes[i].children() {
                    match state[child.index()] {
                        State::Done(_) => {}
                        State::Open => {
                            return Err(malformed(
                                file_name,
                                format!(
                                    "node {} is its own descendant (a cycle in the node hierarchy)",
                                    child.index()
                                ),
                            ));
                        }
                        State::New => stack.push((child.index(), false)),
                    }
                }
                continue;
            }
            let mut sub = Subtree {
                visits: 1,
                triangles: nodes[i].mesh().map_or(0, |m| mesh_triangles(&m)),
                depth: 1,
            };
            for child in nodes[i].children() {
                let State::Done(c) = state[child.index()] else {
                    unreachable!("children are done before their parent")
                };
                sub.visits = sub.visits.saturating_add(c.visits);
                sub.triangles = sub.triangles.saturating_add(c.triangles);
                sub.depth = sub.depth.max(c.depth + 1);
            }
            state[i] = State::Done(sub);
        }
        let State::Done(r) = state[root.index()] else {
            unreachable!("the root is done")
        };
        total.visits = total.visits.saturating_add(r.visits);
        total.triangles = total.triangles.saturating_add(r.triangles);
        total.depth = total.depth.max(r.depth);
    }
    // Depth counts the roots as level 0, like the walk.
    budget.depth(
        file_name,
        total.depth.saturating_sub(1),
        "the node hierarchy is",
    )?;
    budget.visit(file_name, total.visits)?;
    budget.triangles(file_name, total.triangles)
}

/// [`import`] charging `budget` (node instances, triangles, textures, time).
pub(crate) fn import_with_budget(
    file_name: &str,
    bytes: &[u8],
    resolve: &dyn Fn(&str) -> Option<Vec<u8>>,
    budget: &ImportBudget,
) -> Result<SceneDesc, ImportError> {
    let document = super::gltf_spec::parse(file_name, bytes, budget.limits())?;
    let scene = document
        .default_scene()
        .or_else(|| document.scenes().next())
        .ok_or_else(|| malformed(file_name, "no scene"))?;
    // Before buffers, textures or meshes are read: the hierarchy's cost.
    charge_hierarchy(
        file_name,
        &document,
        &scene.nodes().collect::<Vec<_>>(),
        budget,
    )?;
    let mut buffers = Vec::new();
    for buffer in document.buffers() {
        let data = match buffer.source() {
            gltf::buffer::Source::Bin => document.blob.clone().ok_or_else(|| {
                malformed(
                    file_name,
                    "buffer refers to a GLB binary chunk that is missing",
                )
            })?,
            gltf::buffer::Source::Uri(uri) => uri_bytes(file_name, uri, resolve)?,
        };
        if data.len() < buffer.length() {
            return Err(malformed(
                file_name,
                format!(
                    "buffer {} has {} bytes, the file declares {}",
                    buffer.index(),
                    data.len(),
                    buffer.length()
                ),
            ));
        }
        buffers.push(data);
    }

    let mut materials = std::collections::BTreeMap::from([(
        "default".to_string(),
        MaterialDesc::Diffuse { albedo: [0.8; 3] },
    )]);
    // Per material: its name, emission, and the texture-coordinate set
    // its texture reads (None without a per-texel texture).
    let mut emission_of = std::collections::HashMap::new();
    let mut textures = std::collections::BTreeMap::new();
    for m in document.materials() {
        let texture = base_color_texture(file_name, &m, &buffers, resolve, budget)?;
        let (desc, emission) =
            material_of(&m, texture.as_ref().map(|(name, t, _)| (name.clone(), t)));
        let tex_coord = match (&desc, texture) {
            (MaterialDesc::DiffuseTexture { .. }, Some((name, t, set))) => {
                textures.insert(name, t);
                Some(set)
            }
            _ => None,
        };
        let name = format!(
            "{}:{}",
            m.index().unwrap_or(0),
            m.name().unwrap_or("material")
        );
        materials.insert(name.clone(), desc);
        emission_of.insert(m.index(), (name, emission, tex_coord));
    }

    let mut shapes = Vec::new();
    let mut lights = Vec::new();
    let mut camera: Option<CameraDesc> = None;
    let (mut min, mut max) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    let mut stack: Vec<(gltf::Node, Mat4, usize)> =
        scene.nodes().map(|n| (n, Mat4::IDENTITY, 0)).collect();
    while let Some((node, parent, depth)) = stack.pop() {
        // Instances, triangles and depth were charged up front; the clock
        // still runs while they are built.
        budget.check_time(file_name)?;
        budget.depth(file_name, depth, "the node hierarchy is")?;
        let world = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
        if !world.is_finite() {
            return Err(malformed(
                file_name,
                format!("node {} has a non-finite transform", node.index()),
            ));
        }
        for child in node.children() {
            stack.push((child, world, depth + 1));
        }
        if let Some(mesh) = node.mesh() {
            for primitive in mesh.primitives() {
                if primitive.mode() != gltf::mesh::Mode::Triangles {
                    continue; // points and lines have no area
                }
                let reader = primitive.reader(|b| buffers.get(b.index()).map(Vec::as_slice));
                let positions: Vec<[f32; 3]> = reader
                    .read_positions()
                    .ok_or_else(|| {
                        malformed(
                            file_name,
                            format!("mesh {} has a primitive without positions", mesh.index()),
                        )
                    })?
                    .map(|p| world.transform_point3(Vec3::from(p)).to_array())
                    .collect();
                let indices: Vec<u32> = match reader.read_indices() {
                    Some(i) => i.into_u32().collect(),
                    None => (0..positions.len() as u32).collect(),
                };
                let triangles: Vec<[u32; 3]> = indices
                    .chunks_exact(3)
                    .map(|t| [t[0], t[1], t[2]])
                    .collect();
                for p in &positions {
                    min = min.min(Vec3::from(*p));
                    max = max.max(Vec3::from(*p));
                }
                let (material, emission, tex_coord) = emission_of
                    .get(&primitive.material().index())
                    .cloned()
                    .unwrap_or(("default".to_string(), None, None));
                let normals = reader
                    .read_normals()
                    .map(|n| super::transform_normals(world, &n.collect::<Vec<_>>()));
                let uvs = tex_coord
                    .and_then(|set| reader.read_tex_coords(set))
                    .map(|uv| uv.into_f32().map(|[u, v]| [u, 1.0 - v]).collect::<Vec<_>>());
                shapes.push(ShapeDesc::Mesh {
                    positions,
                    triangles,
                    normals,
                    uvs,
                    material,
                    emission,
                    transform: None,
                });
            }
        }
        if camera.is_none()
            && let Some(cam) = node.camera()
        {
            let eye = world.transform_point3(Vec3::ZERO);
            let axis = world.transform_vector3(Vec3::NEG_Z);
            let forward = axis.normalize_or_zero();
            let up_axis = world.transform_vector3(Vec3::Y);
            let up = up_axis.normalize_or_zero();
            // ymag is half the view's height, in the camera node's units.
            let (fov_y_degrees, orthographic_height, znear, zfar) = match cam.projection() {
                gltf::camera::Projection::Perspective(p) => {
                    (p.yfov().to_degrees(), None, p.znear(), p.zfar())
                }
                gltf::camera::Projection::Orthographic(o) => (
                    0.0,
                    Some(2.0 * o.ymag().abs() * up_axis.length()),
                    o.znear(),
                    Some(o.zfar()),
                ),
            };
            // znear and zfar are in the camera node's units; no zfar is infinite.
            let scale = axis.length();
            let near = znear * scale;
            let far = zfar.map_or(f32::MAX, |f| f * scale);
            let clip = (near >= 0.0 && near < far && far.is_finite()).then_some([near, far]);
            camera = Some(CameraDesc {
                position: eye.to_array(),
                look_at: (eye + forward).to_array(),
                up: up.to_array(),
                fov_y_degrees,
                orthographic_height,
                aperture_radius: 0.0,
                focus_distance: None,
                clip,
            });
        }
        if let Some(light) = node.light() {
            let color = Vec3::from(light.color()) * light.intensity();
            let position = world.transform_point3(Vec3::ZERO);
            lights.push(match light.kind() {
                gltf::khr_lights_punctual::Kind::Directional => LightDesc::Distant {
                    direction: (world * Vec4::new(0.0, 0.0, -1.0, 0.0))
                        .truncate()
                        .normalize_or_zero()
                        .to_array(),
                    irradiance: color.to_array(),
                },
                gltf::khr_lights_punctual::Kind::Spot {
                    inner_cone_angle,
                    outer_cone_angle,
                } => LightDesc::Spot {
                    position: position.to_array(),
                    direction: (world * Vec4::new(0.0, 0.0, -1.0, 0.0))
                        .truncate()
                        .normalize_or_zero()
                        .to_array(),
                    intensity: color.to_array(),
                    inner_angle_degrees: inner_cone_angle.to_degrees().clamp(0.0, 90.0),
                    outer_angle_degrees: outer_cone_angle.to_degrees().clamp(1e-3, 90.0),
                },
                gltf::khr_lights_punctual::Kind::Point => LightDesc::Point {
                    position: position.to_array(),
                    intensity: color.to_array(),
                },
            });
        }
    }
    finish(
        file_name,
        camera,
        (min, max),
        materials,
        shapes,
        lights,
        textures,
    )
}

/// Percent-decoding of a URI path (glTF URIs are RFC 3986 references).
fn urlencoding_decode(uri: &str) -> String {
    let bytes = uri.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%'
            && i + 2 < bytes.len()
            && let Some(hex) = uri.get(i + 1..i + 3)
            && let Ok(v) = u8::from_str_radix(hex, 16)
        {
            out.push(v);
            i += 3;
            continue;
        }
        out.push(bytes[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

#[cfg(test)]
mod tests {
    use base64::Engine;

    use super::*;
    use crate::scene::Scene;

    /// A unit quad (two triangles) at z = 0 facing +z, under a node that
    /// moves it by +1 in x, a camera node, a point light, and `buffer_uri`.
    fn quad_gltf(buffer_uri: &str, byte_length: usize) -> String {
        format!(
            r#"{{"asset":{{"version":"2.0"}},"scene":0,
            "scenes":[{{"nodes":[0,1,2]}}],
            "nodes":[{{"mesh":0,"translation":[1,0,0]}},
                     {{"camera":0,"translation":[1,0,3]}},
                     {{"extensions":{{"KHR_lights_punctual":{{"light":0}}}},"translation":[1,0,1]}}],
            "extensionsUsed":["KHR_lights_punctual"],
            "extensions":{{"KHR_lights_punctual":{{"lights":[{{"type":"point","intensity":2.0,"color":[1,0.5,0.25]}}]}}}},
            "cameras":[{{"type":"perspective","perspective":{{"yfov":0.8,"znear":0.01}}}}],
            "materials":[{{"name":"gold","pbrMetallicRoughness":{{"baseColorFactor":[1,0.78,0.34,1],"metallicFactor":1,"roughnessFactor":0.3}}}}],
            "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"indices":1,"material":0}}]}}],
            "buffers":[{{"uri":"{buffer_uri}","byteLength":{byte_length}}}],
            "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":48}},{{"buffer":0,"byteOffset":48,"byteLength":12}}],
            "accessors":[{{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3","min":[-0.5,-0.5,0],"max":[0.5,0.5,0]}},
                         {{"bufferView":1,"componentType":5123,"count":6,"type":"SCALAR"}}]}}"#
        )
    }

    fn quad_buffer() -> Vec<u8> {
        let mut b = Vec::new();
        for p in [
            [-0.5f32, -0.5, 0.0],
            [0.5, -0.5, 0.0],
            [0.5, 0.5, 0.0],
            [-0.5, 0.5, 0.0],
        ] {
            for c in p {
                b.extend_from_slice(&c.to_le_bytes());
            }
        }
        for i in [0u16, 1, 2, 0, 2, 3] {
            b.extend_from_slice(&i.to_le_bytes());
        }
        b
    }

    #[test]
    fn an_orthographic_gltf_camera_keeps_its_view_height_and_clipping() {
        let data = base64::engine::general_purpose::STANDARD.encode(quad_buffer());
        let json = quad_gltf(&format!("data:application/octet-stream;base64,{data}"), 60)
            .replace(
                r#"{"type":"perspective","perspective":{"yfov":0.8,"znear":0.01}}"#,
                r#"{"type":"orthographic","orthographic":{"xmag":1.5,"ymag":0.75,"znear":0.5,"zfar":10}}"#,
            );
        assert!(json.contains("orthographic"));
        let desc = import("quad.gltf", json.as_bytes(), &|_| None).unwrap();
        assert_eq!(desc.camera.orthographic_height, Some(1.5));
        assert_eq!(desc.camera.clip, Some([0.5, 10.0]));
        assert_eq!(desc.camera.position, [1.0, 0.0, 3.0]);
        desc.camera.validate().unwrap();
        Scene::build(&desc).unwrap();
    }

    #[test]
    fn gltf_with_embedded_buffer_imports_mesh_camera_light_and_material() {
        let data = base64::engine::general_purpose::STANDARD.encode(quad_buffer());
        let json = quad_gltf(&format!("data:application/octet-stream;base64,{data}"), 60);
        let desc = import("quad.gltf", json.as_bytes(), &|_| None).unwrap();
        let ShapeDesc::Mesh {
            positions,
            triangles,
            material,
            ..
        } = &desc.shapes[0]
        else {
            panic!("a mesh")
        };
        assert_eq!(triangles.len(), 2);
        assert_eq!(positions[0], [0.5, -0.5, 0.0], "node translation applied");
        assert!(
            matches!(desc.materials[material], MaterialDesc::Conductor { roughness, .. } if (roughness - 0.3).abs() < 1e-6)
        );
        assert_eq!(desc.camera.position, [1.0, 0.0, 3.0]);
        assert!((desc.camera.fov_y_degrees - 0.8f32.to_degrees()).abs() < 1e-4);
        assert_eq!(
            desc.lights,
            vec![LightDesc::Point {
                position: [1.0, 0.0, 1.0],
                intensity: [2.0, 1.0, 0.5]
            }]
        );
        let scene = Scene::build(&desc).unwrap();
        let s = crate::RenderSettings::new(8, 8);
        let sums = crate::render_tile(
            &scene,
            &s,
            crate::TileRect::full(8, 8).unwrap(),
            crate::SampleRange::new(0, 4).unwrap(),
        );
        assert!(sums.mean_rgb().iter().all(|v| v.is_finite()));
        assert!(
            sums.mean_rgb().iter().any(|&v| v > 0.0),
            "the lit quad is visible"
        );
    }

    #[test]
    fn external_buffers_resolve_next_to_the_file_only() {
        let json = quad_gltf("quad%20data.bin", 60);
        let desc = import("quad.gltf", json.as_bytes(), &|name| {
            (name == "quad data.bin").then(quad_buffer)
        })
        .unwrap();
        assert_eq!(desc.shapes.len(), 1);
        for bad in [
            "../quad.bin",
            "/tmp/quad.bin",
            "https://example.invalid/quad.bin",
        ] {
            let err = import("quad.gltf", quad_gltf(bad, 60).as_bytes(), &|_| {
                Some(quad_buffer())
            })
            .unwrap_err();
            assert!(matches!(err, ImportError::Reference { .. }), "{bad}: {err}");
        }
    }

    #[test]
    fn malformed_gltf_gives_an_error_not_a_panic() {
        let data = base64::engine::general_purpose::STANDARD.encode(&quad_buffer()[..30]);
        let truncated = quad_gltf(&format!("data:application/octet-stream;base64,{data}"), 60);
        assert!(
            import("t.gltf", truncated.as_bytes(), &|_| None).is_err(),
            "truncated buffer"
        );
        assert!(
            import("t.gltf", b"{\"asset\":", &|_| None).is_err(),
            "truncated JSON"
        );
        assert!(
            import("t.glb", b"glTF\x02\x00\x00\x00\xff\xff\xff\xff", &|_| None).is_err(),
            "bad GLB header"
        );
        let full = base64::engine::general_purpose::STANDARD.encode(quad_buffer());
        let bad_index = quad_gltf(&format!("data:application/octet-stream;base64,{full}"), 60)
            .replace("\"indices\":1", "\"indices\":7");
        assert!(
            import("t.gltf", bad_index.as_bytes(), &|_| None).is_err(),
            "accessor index out of range"
        );
    }
}
