//! Wavefront OBJ + MTL through `tobj`. Materials map as follows:
//! - `d` < 1 or `illum` 4/6/7/9 → dielectric with `ior = Ni` (default 1.5);
//! - `illum` 3, or `Ks` brighter than `Kd` → conductor whose complex index
//!   reproduces reflectance `Ks` at normal incidence (Gulbrandsen 2014,
//!   "Artist Friendly Metallic Fresnel", with edge tint = `Ks`);
//! - otherwise diffuse `Kd`.
//!
//! Glossiness: Blinn–Phong `Ns` → GGX α = √(2/(Ns+2)), roughness = √α.
//! `Ke` makes a material emissive. `map_Kd` (resolved next to the OBJ)
//! multiplies a diffuse `Kd` per texel through the `vt` coordinates (a
//! metal takes its mean linear colour); `vn` normals become shading
//! normals. OBJ has no cameras or lights: the camera
//! frames the geometry from +z, and a scene without emitters gets a white
//! environment of radiance 1 so it is not black.

use std::collections::BTreeMap;
use std::io::{BufReader, Cursor};
use std::path::Path;

use glam::Vec3;

use super::{
    ImportBudget, ImportError, ImportLimits, check_relative_reference, conductor_with_reflectance,
    finish, roughness_from_shininess,
};
use crate::scene::{MaterialDesc, SceneDesc, ShapeDesc, TextureDesc};

fn finite3(v: Option<[f32; 3]>) -> Option<[f32; 3]> {
    v.filter(|c| c.iter().all(|x| x.is_finite()))
}

/// `texture` is `map_Kd`'s name and decoded texels, if any.
fn material_of(
    m: &tobj::Material,
    texture: Option<(String, &TextureDesc)>,
) -> (MaterialDesc, Option<[f32; 3]>) {
    let mean = texture
        .as_ref()
        .map_or([1.0; 3], |(_, t)| super::texture::mean_linear_rgb(t));
    let kd_factor = finite3(m.diffuse).unwrap_or([0.8; 3]);
    let kd = [0, 1, 2].map(|c| (kd_factor[c] * mean[c]).clamp(0.0, 1.0));
    let ks = finite3(m.specular)
        .unwrap_or([0.0; 3])
        .map(|c| c.clamp(0.0, 1.0));
    let illum = m.illumination_model.unwrap_or(2);
    let dissolve = m.dissolve.filter(|d| d.is_finite()).unwrap_or(1.0);
    let roughness = roughness_from_shininess(m.shininess);
    let emission = finite3(m.emissive)
        .or_else(|| {
            m.unknown_param.get("Ke").and_then(|s| {
                let v: Vec<f32> = s
                    .split_whitespace()
                    .filter_map(|x| x.parse().ok())
                    .collect();
                (v.len() == 3).then(|| [v[0], v[1], v[2]])
            })
        })
        .map(|e| e.map(|c| c.max(0.0)))
        .filter(|e| e.iter().any(|&c| c > 0.0));
    let max = |c: [f32; 3]| c[0].max(c[1]).max(c[2]);
    let desc = if dissolve < 1.0 || matches!(illum, 4 | 6 | 7 | 9) {
        let ior = m
            .optical_density
            .filter(|n| n.is_finite() && *n >= 1.0 / 8.0 && *n <= 8.0)
            .unwrap_or(1.5);
        MaterialDesc::Dielectric {
            ior,
            roughness: if illum == 7 || roughness < 0.05 {
                0.0
            } else {
                roughness
            },
        }
    } else if illum == 3 || max(ks) > max(kd) {
        conductor_with_reflectance(ks, roughness)
    } else {
        super::diffuse(kd_factor, texture.map(|(name, _)| name))
    };
    (desc, emission)
}

/// Imports `obj` (the bytes of `file_name`); `resolve` returns the bytes of
/// a file it references (MTL libraries), already checked to be a plain
/// relative path.
pub fn import(
    file_name: &str,
    obj: &[u8],
    resolve: &dyn Fn(&str) -> Option<Vec<u8>>,
) -> Result<SceneDesc, ImportError> {
    import_with_budget(
        file_name,
        obj,
        resolve,
        &ImportBudget::new(&ImportLimits::default()),
    )
}

/// A material's `map_Kd`, resolved next to the OBJ: its name (the
/// reference) and decoded texels.
fn diffuse_texture(
    file_name: &str,
    m: &tobj::Material,
    resolve: &dyn Fn(&str) -> Option<Vec<u8>>,
    budget: &ImportBudget,
) -> Result<Option<(String, TextureDesc)>, ImportError> {
    let Some(reference) = m.diffuse_texture.as_deref() else {
        return Ok(None);
    };
    let reference_error = |reason: String| ImportError::Reference {
        file: file_name.to_string(),
        reference: reference.to_string(),
        reason,
    };
    check_relative_reference(reference).map_err(reference_error)?;
    let bytes = resolve(reference).ok_or_else(|| reference_error(super::NOT_FOUND.into()))?;
    let texture = super::texture::decode(reference, &bytes, budget)?;
    Ok(Some((reference.to_string(), texture)))
}

/// [`import`] charging `budget` (triangles, textures, time).
pub(crate) fn import_with_budget(
    file_name: &str,
    obj: &[u8],
    resolve: &dyn Fn(&str) -> Option<Vec<u8>>,
    budget: &ImportBudget,
) -> Result<SceneDesc, ImportError> {
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ..Default::default()
    };
    super::obj_scan::obj(file_name, obj)?;
    let reference_error = std::cell::RefCell::new(None);
    let (models, materials) = tobj::load_obj_buf(
        &mut BufReader::new(Cursor::new(obj)),
        &options,
        |path: &Path| {
            let reference = path.to_string_lossy().to_string();
            if let Err(reason) = check_relative_reference(&reference) {
                *reference_error.borrow_mut() = Some(ImportError::Reference {
                    file: file_name.to_string(),
                    reference,
                    reason,
                });
                return Err(tobj::LoadError::OpenFileFailed);
            }
            match resolve(&reference) {
                Some(bytes) => match super::obj_scan::mtl(&reference, &bytes) {
                    Ok(bytes) => tobj::load_mtl_buf(&mut BufReader::new(Cursor::new(bytes))),
                    Err(e) => {
                        *reference_error.borrow_mut() = Some(e);
                        Err(tobj::LoadError::MaterialParseError)
                    }
                },
                None => {
                    *reference_error.borrow_mut() = Some(ImportError::Reference {
                        file: file_name.to_string(),
                        reference,
                        reason: super::NOT_FOUND.into(),
                    });
                    Err(tobj::LoadError::OpenFileFailed)
                }
            }
        },
    )
    .map_err(|e| ImportError::Malformed {
        file: file_name.to_string(),
        message: e.to_string(),
    })?;
    if let Some(e) = reference_error.into_inner() {
        return Err(e);
    }
    let materials = materials.map_err(|e| ImportError::Malformed {
        file: file_name.to_string(),
        message: format!("material library: {e}"),
    })?;

    let mut descs = BTreeMap::from([(
        "default".to_string(),
        MaterialDesc::Diffuse { albedo: [0.8; 3] },
    )]);
    let mut emissions = BTreeMap::new();
    let mut textures = BTreeMap::new();
    for (i, m) in materials.iter().enumerate() {
        let texture = diffuse_texture(file_name, m, resolve, budget)?;
        let (desc, emission) = material_of(m, texture.as_ref().map(|(n, t)| (n.clone(), t)));
        if let (MaterialDesc::DiffuseTexture { .. }, Some((name, t))) = (&desc, texture) {
            textures.insert(name, t);
        }
        let name = format!("{i}:{}", m.name);
        descs.insert(name.clone(), desc);
        emissions.insert(i, (name, emission));
    }
    let (mut min, mut max) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    let mut shapes = Vec::new();
    for model in &models {
        let mesh = &model.mesh;
        budget.check_time(file_name)?;
        budget.triangles(file_name, (mesh.indices.len() / 3) as u64)?;
        if mesh.positions.len() % 3 != 0 || mesh.indices.len() % 3 != 0 {
            return Err(ImportError::Malformed {
                file: file_name.to_string(),
                message: format!(
                    "object `{}` has a ragged position or index list",
                    model.name
                ),
            });
        }
        let positions: Vec<[f32; 3]> = mesh
            .positions
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect();
        for p in &positions {
            min = min.min(Vec3::from(*p));
            max = max.max(Vec3::from(*p));
        }
        let triangles: Vec<[u32; 3]> = mesh
            .indices
            .chunks_exact(3)
            .map(|t| [t[0], t[1], t[2]])
            .collect();
        if triangles.is_empty() {
            continue;
        }
        let (material, emission) = match mesh.material_id.and_then(|i| emissions.get(&i)) {
            Some((name, emission)) => (name.clone(), *emission),
            None => ("default".to_string(), None),
        };
        // With `single_index`, tobj gives normals and coordinates per
        // position, or none at all.
        let normals = (!mesh.normals.is_empty()).then(|| {
            mesh.normals
                .chunks_exact(3)
                .map(|n| [n[0], n[1], n[2]])
                .collect::<Vec<_>>()
        });
        let uvs = (!mesh.texcoords.is_empty()).then(|| {
            mesh.texcoords
                .chunks_exact(2)
                .map(|t| [t[0], t[1]])
                .collect::<Vec<_>>()
        });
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
    finish(
        file_name,
        None,
        (min, max),
        descs,
        shapes,
        Vec::new(),
        textures,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Scene;

    const CUBE_OBJ: &str = "mtllib box.mtl
v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1
usemtl red
f 1 4 3 2
f 5 6 7 8
f 1 2 6 5
usemtl gold
f 4 8 7 3
usemtl glass
f 1 5 8 4
usemtl lamp
f 2 3 7 6
";
    const CUBE_MTL: &str = "newmtl red\nKd 0.8 0.1 0.1\nNs 10\n
newmtl gold\nKd 0.1 0.1 0.1\nKs 1.0 0.78 0.34\nNs 200\nillum 3\n
newmtl glass\nKd 0 0 0\nNi 1.5\nd 0.1\nillum 4\n
newmtl lamp\nKd 0.5 0.5 0.5\nKe 4 4 4\n";

    fn resolve(name: &str) -> Option<Vec<u8>> {
        (name == "box.mtl").then(|| CUBE_MTL.as_bytes().to_vec())
    }

    #[test]
    fn obj_cube_imports_with_its_materials_and_renders() {
        let desc = import("box.obj", CUBE_OBJ.as_bytes(), &resolve).unwrap();
        assert_eq!(desc.shapes.len(), 4, "one mesh per material group");
        let triangles: usize = desc
            .shapes
            .iter()
            .map(|s| match s {
                ShapeDesc::Mesh { triangles, .. } => triangles.len(),
                _ => 0,
            })
            .sum();
        assert_eq!(triangles, 12, "six quads, fan-triangulated");
        let kinds: Vec<&str> = desc
            .materials
            .values()
            .map(|m| match m {
                MaterialDesc::Diffuse { .. } | MaterialDesc::DiffuseTexture { .. } => "diffuse",
                MaterialDesc::Conductor { .. } => "conductor",
                MaterialDesc::Dielectric { .. } => "dielectric",
            })
            .collect();
        // Sorted by name: 0:red, 1:gold, 2:glass, 3:lamp, default.
        assert_eq!(
            kinds,
            ["diffuse", "conductor", "dielectric", "diffuse", "diffuse"]
        );
        assert!(desc.shapes.iter().any(|s| s.emission() == Some([4.0; 3])));
        assert!(desc.lights.is_empty(), "an emissive material is the light");
        let scene = Scene::build(&desc).unwrap();
        assert_eq!(scene.triangle_count(), 12);
        assert_eq!(scene.light_count(), 2, "the lamp face's two triangles");
        let s = crate::RenderSettings::new(8, 8);
        let sums = crate::render_tile(
            &scene,
            &s,
            crate::TileRect::full(8, 8).unwrap(),
            crate::SampleRange::new(0, 4).unwrap(),
        );
        assert!(sums.mean_rgb().iter().all(|v| v.is_finite()));
    }

    #[test]
    fn metal_fit_reproduces_its_reflectance_at_normal_incidence() {
        use crate::import::artist_friendly_conductor;
        for r in [0.04f32, 0.5, 0.95] {
            let (n, k) = artist_friendly_conductor(r, r);
            let f = ((n - 1.0).powi(2) + k * k) / ((n + 1.0).powi(2) + k * k);
            assert!((f - r).abs() < 1e-4, "r = {r}: F(0) = {f}");
        }
    }

    #[test]
    fn references_outside_the_scene_are_refused() {
        for lib in ["/etc/passwd", "../x.mtl", "http://example.invalid/x.mtl"] {
            let obj = format!("mtllib {lib}\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
            let err = import("a.obj", obj.as_bytes(), &|_| Some(Vec::new())).unwrap_err();
            assert!(matches!(err, ImportError::Reference { .. }), "{lib}: {err}");
        }
        let err = import(
            "a.obj",
            b"mtllib missing.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
            &|_| None,
        )
        .unwrap_err();
        assert!(
            err.to_string().contains("missing.mtl") && err.to_string().contains("not found"),
            "{err}"
        );
    }

    #[test]
    fn malformed_obj_gives_an_error_not_a_panic() {
        for bad in [
            "v 0 0\nf 1 2 3\n",
            "v 0 0 0\nf 1 2 9\n",
            "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
            "",
            "f 1 2 3\n",
        ] {
            assert!(
                import("bad.obj", bad.as_bytes(), &|_| None).is_err(),
                "{bad:?} was accepted"
            );
        }
    }
}
