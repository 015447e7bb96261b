//! Statistical and exact properties of whole renders, through the public API:
//! white furnaces, analytic direct lighting, agreement between integrators,
//! watertightness, and the determinism contract (bit-identical splits).

// Tests may take the platform's maths library (clippy.toml).
#![allow(clippy::disallowed_methods)]

use farm_core::scene::{CameraDesc, LightDesc, MaterialDesc, RotateDesc, ShapeDesc, TransformDesc};
use farm_core::{
    ImageJob, IntegratorKind, PixelSums, RectLightSampling, RenderSettings, SampleRange, Scene,
    SceneDesc, TileGrid, TileRect, TileSums, render_image, render_tile,
};

fn render(desc: &SceneDesc, settings: &RenderSettings, spp: u32) -> TileSums {
    let scene = Scene::build(desc).unwrap();
    let rect = TileRect::full(settings.width, settings.height).unwrap();
    render_tile(&scene, settings, rect, SampleRange::new(0, spp).unwrap())
}

fn settings(width: u32, height: u32, integrator: IntegratorKind, max_depth: u32) -> RenderSettings {
    RenderSettings {
        integrator,
        max_depth,
        ..RenderSettings::new(width, height)
    }
}

/// Mean over pixels of one channel, and the standard error of that mean
/// (from each pixel's sample variance; conservative for stratified samples).
fn mean_and_error(pixels: &[&PixelSums], channel: usize) -> (f64, f64) {
    let n = pixels.len() as f64;
    let mean = pixels.iter().map(|p| p.mean()[channel] as f64).sum::<f64>() / n;
    let var: f64 = pixels
        .iter()
        .map(|p| p.standard_error().powi(2))
        .sum::<f64>()
        / (n * n);
    (mean, var.sqrt())
}

/// Every pair of (integrator, mean, standard error) agrees within 3σ.
fn agree_within_three_standard_errors(results: &[(IntegratorKind, f64, f64)]) {
    for a in results {
        for b in results {
            let tol = 3.0 * (a.2 * a.2 + b.2 * b.2).sqrt();
            assert!(
                (a.1 - b.1).abs() <= tol,
                "{} mean {} vs {} mean {} (3σ = {tol})",
                a.0,
                a.1,
                b.0,
                b.1
            );
        }
    }
}

fn furnace(albedo: f32) -> SceneDesc {
    let mut desc = SceneDesc::builtin("furnace").unwrap();
    desc.materials.insert(
        "white".into(),
        MaterialDesc::Diffuse {
            albedo: [albedo; 3],
        },
    );
    desc
}

#[test]
fn white_furnace_sphere_is_invisible_for_every_integrator() {
    for integrator in IntegratorKind::ALL {
        let sums = render(&furnace(1.0), &settings(32, 32, integrator, 8), 1024);
        let all: Vec<&PixelSums> = sums.pixels().iter().collect();
        for c in 0..3 {
            let (mean, _) = mean_and_error(&all, c);
            assert!(
                (mean - 1.0).abs() < 0.005,
                "{integrator}: furnace mean {mean}, expected 1 ± 0.5 %"
            );
        }
    }
}

#[test]
fn half_albedo_furnace_sphere_reflects_half_the_environment() {
    for integrator in IntegratorKind::ALL {
        let sums = render(&furnace(0.5), &settings(32, 32, integrator, 8), 512);
        // The sphere covers the central 16×16 pixels completely.
        let centre: Vec<&PixelSums> = (8..24)
            .flat_map(|y| (8..24).map(move |x| (x, y)))
            .map(|(x, y)| sums.pixel(x, y).unwrap())
            .collect();
        let (mean, _) = mean_and_error(&centre, 1);
        assert!(
            (mean - 0.5).abs() < 0.005,
            "{integrator}: sphere radiance {mean}, expected 0.5 ± 1 %"
        );
    }
}

/// A diffuse plane y = 0 (normal +y) seen obliquely (clear of the lights
/// above) by a 1-pixel camera with a 0.5° field of view aimed at the origin.
fn plane_scene(albedo: f32) -> SceneDesc {
    let mut desc = SceneDesc::builtin("furnace").unwrap();
    desc.camera = CameraDesc::pinhole([1.5, 0.3, 0.2], [0.0, 0.0, 0.0], 0.5);
    desc.materials.insert(
        "white".into(),
        MaterialDesc::Diffuse {
            albedo: [albedo; 3],
        },
    );
    desc.lights.clear();
    desc.shapes = vec![ShapeDesc::Quad {
        corners: [
            [-10.0, 0.0, 10.0],
            [10.0, 0.0, 10.0],
            [10.0, 0.0, -10.0],
            [-10.0, 0.0, -10.0],
        ],
        material: "white".into(),
        emission: None,
    }];
    desc
}

#[test]
fn point_light_over_a_diffuse_plane_matches_inverse_square_law() {
    let mut desc = plane_scene(0.5);
    let (pos, intensity) = ([0.3f32, 1.0, 0.0], 2.0f32);
    desc.lights.push(LightDesc::Point {
        position: pos,
        intensity: [intensity; 3],
    });
    // E = I·cosθ / r², Lo = albedo/π · E.
    let r2 = pos[0] * pos[0] + pos[1] * pos[1];
    let expected = 0.5 / std::f32::consts::PI * intensity * (pos[1] / r2.sqrt()) / r2;
    for integrator in IntegratorKind::ALL {
        let sums = render(&desc, &settings(1, 1, integrator, 2), 64);
        let got = sums.pixels()[0].mean()[0];
        assert!(
            (got - expected).abs() < 0.01 * expected,
            "{integrator}: {got} vs {expected}"
        );
    }
}

#[test]
fn small_rect_light_over_a_plane_matches_the_form_factor() {
    let mut desc = plane_scene(0.5);
    let (a, h, radiance) = (0.1f32, 1.0f32, 10.0f32);
    desc.materials
        .insert("black".into(), MaterialDesc::Diffuse { albedo: [0.0; 3] });
    desc.shapes.push(ShapeDesc::Quad {
        corners: [[-a, h, -a], [a, h, -a], [a, h, a], [-a, h, a]], // facing down
        material: "black".into(),
        emission: Some([radiance; 3]),
    });
    // Differential area to a parallel rectangle centred above it: four
    // corner form factors, F = 1/(2π)·[X/√(1+X²)·atan(Y/√(1+X²)) + (X↔Y)].
    let (x, y) = ((a / h) as f64, (a / h) as f64);
    let corner = (x / (1.0 + x * x).sqrt() * (y / (1.0 + x * x).sqrt()).atan()
        + y / (1.0 + y * y).sqrt() * (x / (1.0 + y * y).sqrt()).atan())
        / (2.0 * std::f64::consts::PI);
    // Lo = albedo/π · E, E = π·L·F.
    let expected = (0.5 * radiance as f64 * 4.0 * corner) as f32;
    for mode in [RectLightSampling::SolidAngle, RectLightSampling::Area] {
        for integrator in IntegratorKind::ALL {
            let s = RenderSettings {
                rect_light_sampling: mode,
                ..settings(1, 1, integrator, 2)
            };
            // BSDF sampling alone rarely hits a small light: give it more samples.
            let spp = if integrator == IntegratorKind::PathBsdf {
                1 << 18
            } else {
                1 << 14
            };
            let sums = render(&desc, &s, spp);
            let got = sums.pixels()[0].mean()[0];
            assert!(
                (got - expected).abs() < 0.01 * expected,
                "{integrator} {mode:?}: {got} vs {expected}"
            );
        }
    }
}

/// The three estimators of the same path-traced image, which must agree.
const PATH_INTEGRATORS: [IntegratorKind; 3] = [
    IntegratorKind::PathBsdf,
    IntegratorKind::PathNee,
    IntegratorKind::Path,
];

#[test]
fn path_integrators_agree_on_the_cornell_box_within_three_standard_errors() {
    let desc = SceneDesc::builtin("cornell-box").unwrap();
    let results: Vec<(IntegratorKind, f64, f64)> = PATH_INTEGRATORS
        .into_iter()
        .map(|k| {
            let sums = render(&desc, &settings(48, 48, k, 8), 192);
            let all: Vec<&PixelSums> = sums.pixels().iter().collect();
            let (m, e) = mean_and_error(&all, 0);
            (k, m, e)
        })
        .collect();
    agree_within_three_standard_errors(&results);
}

#[test]
fn direct_equals_path_with_max_depth_2_bit_for_bit_on_diffuse_scenes() {
    for name in ["cornell-box", "cornell-seed"] {
        let desc = SceneDesc::builtin(name).unwrap();
        let direct = render(&desc, &settings(24, 24, IntegratorKind::Direct, 8), 16);
        let path = render(&desc, &settings(24, 24, IntegratorKind::Path, 2), 16);
        assert_eq!(direct, path, "{name}");
    }
}

/// A rotated, non-uniformly scaled, off-centre cube transform.
fn skewed_box() -> TransformDesc {
    TransformDesc {
        matrix: None,
        translate: Some([0.01, -0.02, 0.03]),
        rotate: Some(RotateDesc {
            axis: [1.0, 2.0, 3.0],
            degrees: 37.0,
        }),
        scale: Some([1.0, 0.7, 1.3]),
    }
}

#[test]
fn no_camera_ray_escapes_a_closed_rotated_cube() {
    let mut desc = SceneDesc::builtin("furnace").unwrap();
    desc.materials
        .insert("white".into(), MaterialDesc::Diffuse { albedo: [0.0; 3] });
    desc.shapes = vec![ShapeDesc::Cube {
        material: "white".into(),
        emission: None,
        transform: Some(skewed_box()),
    }];
    // Look from inside towards corners and edges with a wide lens.
    let targets = [
        [1.0, 1.0, 1.0],
        [-1.0, 0.3, 0.9],
        [0.2, -1.0, 0.0],
        [0.7, -0.7, -0.7],
    ];
    for (i, target) in targets.into_iter().enumerate() {
        desc.camera = CameraDesc {
            position: [0.0, 0.0, 0.0],
            look_at: target,
            up: [0.3, 1.0, 0.1],
            fov_y_degrees: 150.0,
            orthographic_height: None,
            aperture_radius: 0.0,
            focus_distance: None,
            clip: None,
        };
        let sums = render(&desc, &settings(160, 160, IntegratorKind::Path, 1), 4);
        let leaked = sums.pixels().iter().filter(|p| p.mean()[0] > 0.0).count();
        assert_eq!(
            leaked, 0,
            "view {i}: {leaked} pixels saw the environment through a seam"
        );
    }
}

#[test]
fn rays_aimed_at_a_boxs_edges_and_corners_from_outside_never_slip_inside() {
    // Cube faces are parallelograms, whose plane test is not exact along
    // shared edges the way the watertight triangle test is: this is the
    // guard that their edge slack closes every crack.
    let transform = skewed_box();
    let mut desc = SceneDesc::builtin("furnace").unwrap();
    desc.shapes = vec![ShapeDesc::Cube {
        material: "white".into(),
        emission: None,
        transform: Some(transform.clone()),
    }];
    let scene = Scene::build(&desc).unwrap();
    let m = transform.to_mat4();
    let normal_matrix = glam::Mat3::from_mat4(m).inverse().transpose();
    let mut query = scene.ray_query();
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut uniform = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 40) as f32 / (1u64 << 24) as f32
    };
    let (mut rays, mut slipped) = (0, Vec::new());
    // An edge runs along local axis `along` at the signs (sa, sb) of the
    // other two; a corner is an edge point at s = ±1.
    for along in 0..3 {
        let (a, b) = ((along + 1) % 3, (along + 2) % 3);
        for (sa, sb) in [(-1.0f32, -1.0f32), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
            for k in 0..400 {
                let mut local = glam::Vec3::ZERO;
                local[along] = if k < 8 {
                    [-1.0, 1.0][k % 2]
                } else {
                    2.0 * uniform() - 1.0
                };
                local[a] = sa;
                local[b] = sb;
                let target = m.transform_point3(local);
                // Come from outside, inside the cone of the two faces'
                // normals, so the ray enters the box right at the edge.
                let (mut na, mut nb) = (glam::Vec3::ZERO, glam::Vec3::ZERO);
                na[a] = sa;
                nb[b] = sb;
                let (na, nb) = (
                    (normal_matrix * na).normalize(),
                    (normal_matrix * nb).normalize(),
                );
                let w = 0.05 + 0.9 * uniform();
                let out = (w * na + (1.0 - w) * nb).normalize();
                let org = target + 3.0 * out;
                let dir = target - org;
                let dist = dir.length();
                rays += 1;
                match query.intersect(org.into(), (dir / dist).into()) {
                    Some(t) if t <= dist * (1.0 + 1e-4) => {}
                    other => slipped.push((target, out, other)),
                }
            }
        }
    }
    assert!(
        slipped.is_empty(),
        "{} of {rays} rays slipped through an edge, e.g. {:?}",
        slipped.len(),
        &slipped[..slipped.len().min(3)]
    );
}

#[test]
fn a_textured_quad_spans_its_texture_from_corner_0_parallelogram_or_not() {
    // Left texel red, right texel blue; the quad is seen from above under
    // the furnace's white sky, u (corner 0 → 1) running to the image's right.
    let mut desc = furnace(0.8);
    desc.textures.insert(
        "halves".into(),
        farm_core::scene::TextureDesc::Rgb8 {
            width: 2,
            height: 1,
            data: vec![255, 0, 0, 0, 0, 255],
        },
    );
    desc.materials.insert(
        "board".into(),
        MaterialDesc::DiffuseTexture {
            texture: "halves".into(),
            scale: [1.0; 3],
        },
    );
    desc.camera = CameraDesc {
        position: [0.0, 3.0, 0.0],
        look_at: [0.0, 0.0, 0.0],
        up: [0.0, 0.0, -1.0],
        fov_y_degrees: 30.0,
        orthographic_height: None,
        aperture_radius: 0.0,
        focus_distance: None,
        clip: None,
    };
    let parallelogram = [
        [-1.0, 0.0, 1.0],
        [1.0, 0.0, 1.0],
        [1.0, 0.0, -1.0],
        [-1.0, 0.0, -1.0],
    ];
    let mut trapezoid = parallelogram;
    trapezoid[3] = [-1.3, 0.0, -1.0];
    for (name, corners) in [("parallelogram", parallelogram), ("trapezoid", trapezoid)] {
        desc.shapes = vec![ShapeDesc::Quad {
            corners,
            material: "board".into(),
            emission: None,
        }];
        let sums = render(&desc, &settings(40, 40, IntegratorKind::Path, 2), 16);
        let colour = |x: u32| sums.pixel(x, 20).unwrap().mean();
        let (left, right) = (colour(8), colour(31));
        assert!(
            left[0] > 4.0 * left[2] && right[2] > 4.0 * right[0],
            "{name}: left {left:?}, right {right:?}"
        );
    }
}

fn cornell() -> (Scene, RenderSettings) {
    (
        Scene::build(&SceneDesc::builtin("cornell-seed").unwrap()).unwrap(),
        RenderSettings {
            seed: 7,
            ..RenderSettings::new(64, 48)
        },
    )
}

#[test]
fn tile_size_does_not_change_a_single_bit() {
    let (scene, s) = cornell();
    let image = |tile_size| {
        render_image(
            &scene,
            &s,
            &ImageJob {
                spp: 16,
                pass_spp: 16,
                tile_size,
            },
            &|_, _| {},
        )
        .0
    };
    let whole = image(64);
    assert_eq!(image(8), whole);
    assert_eq!(image(13), whole);
}

#[test]
fn thread_count_does_not_change_a_single_bit() {
    let (scene, s) = cornell();
    let job = ImageJob {
        spp: 16,
        pass_spp: 8,
        tile_size: 16,
    };
    let on = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| render_image(&scene, &s, &job, &|_, _| {}).0)
    };
    assert_eq!(on(1), on(2));
}

#[test]
fn samples_0_to_64_equal_16_plus_16_plus_32_merged_in_order() {
    let (scene, s) = cornell();
    let rect = TileRect::new(16, 8, 24, 20).unwrap();
    let whole = render_tile(&scene, &s, rect, SampleRange::new(0, 64).unwrap());
    let mut parts = render_tile(&scene, &s, rect, SampleRange::new(0, 16).unwrap());
    parts
        .add(&render_tile(
            &scene,
            &s,
            rect,
            SampleRange::new(16, 16).unwrap(),
        ))
        .unwrap();
    parts
        .add(&render_tile(
            &scene,
            &s,
            rect,
            SampleRange::new(32, 32).unwrap(),
        ))
        .unwrap();
    assert_eq!(whole, parts);
    assert_eq!(whole.encode(), parts.encode());
}

#[test]
fn pass_size_and_extension_do_not_change_a_single_bit() {
    let (scene, s) = cornell();
    let image = |spp, pass_spp| {
        render_image(
            &scene,
            &s,
            &ImageJob {
                spp,
                pass_spp,
                tile_size: 32,
            },
            &|_, _| {},
        )
        .0
    };
    let at_once = image(24, 24);
    assert_eq!(image(24, 8), at_once);
    // A job of 16 extended by 8 more is the 24-sample job.
    let mut extended = image(16, 8);
    for tile in TileGrid::new(64, 48, 32).unwrap().tiles() {
        extended
            .add(&render_tile(
                &scene,
                &s,
                tile,
                SampleRange::new(16, 8).unwrap(),
            ))
            .unwrap();
    }
    assert_eq!(extended, at_once);
}

#[test]
fn cornell_box_looks_like_the_cornell_box() {
    let sums = render(
        &SceneDesc::builtin("cornell-box").unwrap(),
        &settings(64, 64, IntegratorKind::Path, 8),
        16,
    );
    let px = |x, y| sums.pixel(x, y).unwrap().mean();
    let left = px(1, 32);
    let right = px(62, 32);
    assert!(left[0] > 3.0 * left[1], "left wall is red: {left:?}");
    // The light is warm (red-heavy), so green dominates the green wall by less.
    assert!(right[1] > 1.5 * right[0], "right wall is green: {right:?}");
    // The light spans rows 8.0–9.3 of 64 at the centre column.
    assert!(
        px(32, 8)[0] > 5.0,
        "the light is visible at the top centre: {:?}",
        px(32, 8)
    );
}

/// Irradiance at `p` (normal +x) from the cornell-box light, by a 600×600
/// midpoint rule over the light's area: E = ∫ L cosθ cosθ' / r² dA.
fn cornell_light_irradiance_on_left_wall(y: f64) -> f64 {
    let n = 600;
    let (w, d) = (0.46 / n as f64, 0.38 / n as f64);
    let mut e = 0.0;
    for i in 0..n {
        for j in 0..n {
            let (lx, lz) = (-0.23 + (i as f64 + 0.5) * w, -0.18 + (j as f64 + 0.5) * d);
            let (dx, dy, dz) = (lx + 1.0, 0.99 - y, lz);
            let r2 = dx * dx + dy * dy + dz * dz;
            e += (dx / r2.sqrt()) * (dy / r2.sqrt()) / r2 * w * d;
        }
    }
    e
}

#[test]
fn light_sampling_is_exact_at_grazing_angles_below_the_light() {
    // A wall point 3 mm below the light's plane sees it almost edge-on:
    // where f32 spherical-rectangle sampling and self-occluding shadow rays
    // once lost light (found against Mitsuba 3).
    let y = 0.987f32;
    let mut desc = SceneDesc::builtin("cornell-box").unwrap();
    desc.camera = CameraDesc::pinhole([0.0, y, 0.5], [-1.0, y, 0.0], 0.2);
    let red = 0.570068 / std::f64::consts::PI;
    let expected = red * 18.387 * cornell_light_irradiance_on_left_wall(y as f64);
    for mode in [RectLightSampling::SolidAngle, RectLightSampling::Area] {
        let s = RenderSettings {
            rect_light_sampling: mode,
            ..settings(1, 1, IntegratorKind::PathNee, 2)
        };
        let got = render(&desc, &s, 1 << 16).pixels()[0].mean()[0] as f64;
        assert!(
            (got - expected).abs() < 2e-3 * expected,
            "{mode:?}: {got} vs analytic {expected}"
        );
    }
}

/// Every material and light type in one scene, with thin lens.
fn kitchen_sink() -> SceneDesc {
    let mut desc = SceneDesc::builtin("cornell-seed").unwrap();
    desc.camera.aperture_radius = 0.05;
    desc.camera.focus_distance = Some(3.5);
    let m = &mut desc.materials;
    m.insert(
        "mirror".into(),
        MaterialDesc::Conductor {
            eta: [0.2, 0.9, 1.1],
            k: [3.9, 2.4, 2.2],
            roughness: 0.0,
        },
    );
    m.insert(
        "gold".into(),
        MaterialDesc::Conductor {
            eta: [0.143, 0.374, 1.442],
            k: [3.983, 2.385, 1.603],
            roughness: 0.3,
        },
    );
    m.insert(
        "glass".into(),
        MaterialDesc::Dielectric {
            ior: 1.5,
            roughness: 0.0,
        },
    );
    m.insert(
        "frosted".into(),
        MaterialDesc::Dielectric {
            ior: 1.33,
            roughness: 0.4,
        },
    );
    desc.shapes[6] = ShapeDesc::Sphere {
        center: [0.335, -0.7, 0.38],
        radius: 0.3,
        material: "glass".into(),
        emission: None,
    };
    desc.shapes.push(ShapeDesc::Sphere {
        center: [-0.5, 0.5, 0.3],
        radius: 0.15,
        material: "frosted".into(),
        emission: None,
    });
    desc.shapes.push(ShapeDesc::Sphere {
        center: [0.5, 0.4, -0.5],
        radius: 0.2,
        material: "gold".into(),
        emission: None,
    });
    desc.shapes.push(ShapeDesc::Sphere {
        center: [0.0, 0.6, -0.6],
        radius: 0.05,
        material: "white".into(),
        emission: Some([20.0, 20.0, 20.0]),
    });
    // A textured sphere, and smooth-shaded triangles of a metal and a glass.
    m.insert(
        "checker".into(),
        MaterialDesc::DiffuseTexture {
            texture: "checker".into(),
            scale: [0.9, 0.8, 0.7],
        },
    );
    desc.textures.insert(
        "checker".into(),
        farm_core::scene::TextureDesc::Rgb8 {
            width: 2,
            height: 2,
            data: vec![255, 255, 255, 20, 20, 20, 20, 20, 20, 255, 255, 255],
        },
    );
    desc.shapes.push(ShapeDesc::Sphere {
        center: [-0.4, -0.75, 0.5],
        radius: 0.25,
        material: "checker".into(),
        emission: None,
    });
    desc.shapes.push(ShapeDesc::Mesh {
        normals: Some(vec![[0.3, 0.2, 1.0], [-0.4, 0.1, 1.0], [0.0, -0.5, 1.0]]),
        uvs: Some(vec![[0.0, 0.0], [1.0, 0.0], [0.5, 1.0]]),
        positions: vec![[0.2, 0.1, -0.9], [0.6, 0.1, -0.9], [0.4, 0.5, -0.9]],
        triangles: vec![[0, 1, 2]],
        material: "gold".into(),
        emission: None,
        transform: None,
    });
    desc.shapes.push(ShapeDesc::Mesh {
        normals: Some(vec![
            [0.0, -1.0, 0.3],
            [1.0, 0.2, 0.3],
            [-1.0, 0.2, 0.3],
            [0.0, 0.0, 1.0],
        ]),
        uvs: None,
        positions: vec![
            [0.0, -0.2, 0.2],
            [0.25, 0.1, 0.2],
            [-0.25, 0.1, 0.2],
            [0.0, 0.0, 0.45],
        ],
        triangles: vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]],
        material: "frosted".into(),
        emission: None,
        transform: None,
    });
    desc.shapes.push(ShapeDesc::Mesh {
        normals: None,
        uvs: None,
        positions: vec![[-0.9, -0.9, -0.9], [-0.5, -0.9, -0.9], [-0.7, -0.3, -0.9]],
        triangles: vec![[0, 1, 2]],
        material: "mirror".into(),
        emission: Some([2.0, 1.0, 0.5]),
        transform: None,
    });
    desc.lights.push(LightDesc::Distant {
        direction: [0.3, -1.0, -0.2],
        irradiance: [0.5, 0.5, 0.5],
    });
    desc.lights.push(LightDesc::Environment {
        radiance: [0.05, 0.05, 0.08],
    });
    desc
}

#[test]
fn every_material_and_light_gives_finite_non_negative_radiance() {
    let desc = kitchen_sink();
    let scene = Scene::build(&desc).unwrap();
    for integrator in IntegratorKind::ALL {
        let s = settings(32, 32, integrator, 12);
        let sums = render_tile(
            &scene,
            &s,
            TileRect::full(32, 32).unwrap(),
            SampleRange::new(0, 16).unwrap(),
        );
        for p in sums.pixels() {
            let m = p.mean();
            assert!(
                m.iter().all(|v| v.is_finite() && *v >= 0.0),
                "{integrator}: {m:?}"
            );
        }
        let all: Vec<&PixelSums> = sums.pixels().iter().collect();
        assert!(
            mean_and_error(&all, 1).0 > 0.01,
            "{integrator}: the scene is lit"
        );
    }
}

/// A UV sphere of radius 1 at the origin as a triangle mesh, `stacks` ×
/// `slices` facets, with the true normals at its vertices when `smooth`.
fn faceted_sphere(stacks: u32, slices: u32, smooth: bool) -> ShapeDesc {
    let mut positions = Vec::new();
    for i in 0..=stacks {
        let theta = std::f32::consts::PI * i as f32 / stacks as f32;
        for j in 0..=slices {
            let phi = std::f32::consts::TAU * j as f32 / slices as f32;
            positions.push([
                theta.sin() * phi.cos(),
                theta.cos(),
                -theta.sin() * phi.sin(),
            ]);
        }
    }
    let at = |i: u32, j: u32| i * (slices + 1) + j;
    let mut triangles = Vec::new();
    for i in 0..stacks {
        for j in 0..slices {
            // Counter-clockwise seen from outside.
            triangles.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
            triangles.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
        }
    }
    ShapeDesc::Mesh {
        normals: smooth.then(|| positions.clone()),
        uvs: None,
        positions,
        triangles,
        material: "white".into(),
        emission: None,
        transform: None,
    }
}

#[test]
fn shading_normals_make_a_faceted_sphere_shade_like_the_round_one() {
    let mut round = SceneDesc::builtin("furnace").unwrap();
    round.lights = vec![LightDesc::Distant {
        direction: [-0.5, -0.6, -1.0],
        irradiance: [2.0; 3],
    }];
    round
        .materials
        .insert("white".into(), MaterialDesc::Diffuse { albedo: [0.8; 3] });
    let s = settings(48, 48, IntegratorKind::Direct, 2);
    let rmse = |shape: ShapeDesc| {
        let want = render(&round, &s, 16);
        let mut desc = round.clone();
        desc.shapes = vec![shape];
        let got = render(&desc, &s, 16);
        // Inside the silhouette (which spans ≈ 23 pixels from the centre),
        // away from where the polygon and the circle differ.
        let mut sq = Vec::new();
        for y in 0..48u32 {
            for x in 0..48u32 {
                let (dx, dy) = (x as f64 - 23.5, y as f64 - 23.5);
                if dx.hypot(dy) < 17.0 {
                    let (a, b) = (got.pixel(x, y).unwrap(), want.pixel(x, y).unwrap());
                    sq.push((a.mean()[1] as f64 - b.mean()[1] as f64).powi(2));
                }
            }
        }
        (sq.iter().sum::<f64>() / sq.len() as f64).sqrt()
    };
    let flat = rmse(faceted_sphere(8, 16, false));
    let smooth = rmse(faceted_sphere(8, 16, true));
    assert!(
        smooth < 0.3 * flat,
        "RMSE against the analytic sphere: smooth {smooth:.4}, flat {flat:.4}"
    );
}

#[test]
fn clipping_planes_hide_exactly_what_lies_outside_them() {
    // The box spans depths 2.9 (its open front) to 4.9 (the back wall) from the camera.
    let mut desc = SceneDesc::builtin("cornell-box").unwrap();
    let s = settings(24, 24, IntegratorKind::Path, 8);
    let unclipped = render(&desc, &s, 4);
    desc.camera.clip = Some([0.0, 100.0]);
    assert_eq!(
        render(&desc, &s, 4),
        unclipped,
        "planes around the scene change nothing"
    );
    for clip in [[0.0, 2.8], [4.95, 10.0]] {
        desc.camera.clip = Some(clip);
        let img = render(&desc, &s, 4);
        assert!(
            img.pixels().iter().all(|p| p.mean() == [0.0; 3]),
            "{clip:?}: all of the box is clipped away"
        );
    }
    // Clipping the front half away shows the back wall through the boxes' cut.
    desc.camera.clip = Some([4.0, 10.0]);
    let img = render(&desc, &s, 4);
    let lit = img.pixels().iter().filter(|p| p.mean()[0] > 0.0).count();
    assert!(
        lit > 24 * 24 / 4,
        "the back of the box is still seen ({lit} pixels)"
    );
    desc.camera.clip = Some([3.0, 2.0]);
    assert!(Scene::build(&desc).is_err(), "near must be below far");
}

/// A 32 × 16 sky: a gradient from a dim ground to a blue zenith, and a small
/// sun of radiance 200 (a few texels) high in the +x, +z quadrant.
fn sky() -> farm_core::scene::TextureDesc {
    let (w, h) = (32u32, 16u32);
    let mut data = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let up = 1.0 - (y as f32 + 0.5) / h as f32;
            let sun = (x == 11 || x == 12) && y == 4;
            data.extend(if sun {
                [200.0, 190.0, 170.0]
            } else {
                [0.1 + 0.3 * up, 0.1 + 0.4 * up, 0.1 + 0.8 * up]
            });
        }
    }
    farm_core::scene::TextureDesc::RgbF32 {
        width: w,
        height: h,
        data,
    }
}

#[test]
fn estimators_agree_under_an_environment_map_and_a_constant_map_is_the_constant_environment() {
    let mut desc = furnace(0.6);
    desc.textures.insert("sky".into(), sky());
    desc.lights = vec![LightDesc::EnvironmentMap {
        texture: "sky".into(),
        scale: [1.0; 3],
        transform: Some(TransformDesc {
            rotate: Some(RotateDesc {
                axis: [0.0, 1.0, 0.0],
                degrees: 30.0,
            }),
            ..TransformDesc::default()
        }),
    }];
    assert_eq!(
        SceneDesc::from_json(&desc.to_json()).unwrap(),
        desc,
        "float texels survive JSON"
    );
    // The sphere's pixels only: the sky behind it is seen directly by all.
    let sphere = |sums: &TileSums| -> Vec<PixelSums> {
        let mut out = Vec::new();
        for y in 0..32u32 {
            for x in 0..32u32 {
                if (x as f32 - 15.5).hypot(y as f32 - 15.5) < 11.0 {
                    out.push(*sums.pixel(x, y).unwrap());
                }
            }
        }
        out
    };
    let results: Vec<(IntegratorKind, f64, f64)> = PATH_INTEGRATORS
        .into_iter()
        .map(|k| {
            let px = sphere(&render(&desc, &settings(32, 32, k, 6), 256));
            let refs: Vec<&PixelSums> = px.iter().collect();
            let (m, e) = mean_and_error(&refs, 0);
            (k, m, e)
        })
        .collect();
    agree_within_three_standard_errors(&results);
    // Light sampling pays: next-event estimation ∝ the sky's luminance has
    // a far smaller error than hoping BSDF samples find the sun.
    assert!(results[1].2 < 0.5 * results[0].2, "{results:?}");

    // A map of constant radiance 0.7 lights like the constant environment.
    desc.textures.insert(
        "sky".into(),
        farm_core::scene::TextureDesc::RgbF32 {
            width: 4,
            height: 2,
            data: vec![0.7; 24],
        },
    );
    let map = render(&desc, &settings(32, 32, IntegratorKind::Path, 6), 64);
    desc.lights = vec![LightDesc::Environment { radiance: [0.7; 3] }];
    let constant = render(&desc, &settings(32, 32, IntegratorKind::Path, 6), 64);
    let (a, b) = (sphere(&map), sphere(&constant));
    let (ra, rb): (Vec<&PixelSums>, Vec<&PixelSums>) = (a.iter().collect(), b.iter().collect());
    let ((ma, ea), (mb, eb)) = (mean_and_error(&ra, 1), mean_and_error(&rb, 1));
    assert!(
        (ma - mb).abs() <= 3.0 * (ea * ea + eb * eb).sqrt() + 1e-4,
        "map {ma} ± {ea} vs constant {mb} ± {eb}"
    );
}

/// Coincident copies of a surface tie every merge cost in obvhs' PLOC
/// build, which then merged one pair per pass into a chain-shaped tree
/// (quadratic to build, deeper than the traversal stack, whose overflow
/// silently drops subtrees). Now a few thousand copies build a tree the
/// traversal serves, and far more are refused with the reason.
#[test]
fn coincident_copies_of_a_triangle_are_traversed_or_refused_never_dropped() {
    let copies = |n: usize| {
        let mut desc = furnace(0.5);
        desc.shapes.clear();
        desc.shapes.push(ShapeDesc::Mesh {
            normals: None,
            uvs: None,
            positions: vec![[-0.2, -0.2, 0.0], [0.2, -0.2, 0.0], [0.0, 0.2, 0.0]],
            triangles: vec![[0, 1, 2]; n],
            material: "white".into(),
            emission: None,
            transform: None,
        });
        desc
    };
    let scene = Scene::build(&copies(2_000)).unwrap();
    // Straight at the copies from in front of them.
    let t = scene.intersect([0.0, 0.0, 2.0], [0.0, 0.0, -1.0]);
    assert_eq!(t, Some(2.0));
    let error = Scene::build(&copies(20_000)).err().unwrap().to_string();
    assert!(error.contains("degenerate"), "{error}");
}

/// The square [−½, ½]² at z = 0, facing +z, of the furnace's white material.
fn unit_square_facing_z(emission: Option<[f32; 3]>) -> ShapeDesc {
    ShapeDesc::Quad {
        corners: [
            [-0.5, -0.5, 0.0],
            [0.5, -0.5, 0.0],
            [0.5, 0.5, 0.0],
            [-0.5, 0.5, 0.0],
        ],
        material: "white".into(),
        emission,
    }
}

#[test]
fn an_orthographic_view_of_an_emitter_is_the_same_image_from_any_distance() {
    // A unit emitting square facing +z, seen by an orthographic camera two
    // units tall on a 16² image: its edges fall on pixel boundaries 4 and
    // 12, so the exact image is 1 on the middle 8 × 8 pixels and 0 around,
    // at every distance (a perspective camera's square would shrink).
    let mut desc = SceneDesc::builtin("furnace").unwrap();
    desc.lights.clear();
    desc.shapes = vec![unit_square_facing_z(Some([1.0; 3]))];
    for distance in [0.5, 3.0, 40.0] {
        desc.camera = CameraDesc {
            orthographic_height: Some(2.0),
            fov_y_degrees: 0.0,
            ..CameraDesc::pinhole([0.0, 0.0, distance], [0.0, 0.0, 0.0], 40.0)
        };
        let sums = render(&desc, &settings(16, 16, IntegratorKind::Path, 1), 4);
        for (i, p) in sums.pixels().iter().enumerate() {
            let (x, y) = (i % 16, i / 16);
            let inside = (4..12).contains(&x) && (4..12).contains(&y);
            let want = if inside { 1.0 } else { 0.0 };
            assert_eq!(p.mean()[0], want, "distance {distance}, pixel ({x}, {y})");
        }
    }
}

#[test]
fn rays_with_negative_zero_components_hit_what_they_point_at() {
    // obvhs' node test chose a slab's near plane by `d < 0` but inverted −0
    // to −1/ε, so along such an axis the slab came out empty: an
    // orthographic camera saw nothing, and shadow rays between axis-aligned
    // points passed through occluders.
    let mut desc = SceneDesc::builtin("furnace").unwrap();
    desc.shapes = vec![
        unit_square_facing_z(None),
        ShapeDesc::Sphere {
            center: [0.0, 0.0, -3.0],
            radius: 0.5,
            material: "white".into(),
            emission: None,
        },
    ];
    let scene = Scene::build(&desc).unwrap();
    let mut query = scene.ray_query();
    for dir in [
        [-0.0, -0.0, -1.0],
        [0.0, -0.0, -1.0],
        [-0.0, 0.0, -1.0],
        [0.0, 0.0, -1.0],
    ] {
        let t = query.intersect([0.1, 0.2, 1.0], dir);
        assert_eq!(t, Some(1.0), "direction {dir:?}");
        assert!(
            query.occluded([0.1, 0.2, 1.0], dir, 2.0),
            "direction {dir:?}"
        );
        // And along x and y, towards the sphere's side.
        let sideways = [dir[2], dir[0], dir[1]];
        let t = query.intersect([2.0, 0.0, -3.0], sideways);
        assert!(
            t.is_some_and(|t| (t - 1.5).abs() < 1e-5),
            "{sideways:?}: {t:?}"
        );
    }
}

/// A wavy height field of `2·n²` triangles over [−1, 1]² (the throughput
/// bench's).
fn height_field(n: usize) -> SceneDesc {
    let mut positions = Vec::with_capacity((n + 1) * (n + 1));
    for j in 0..=n {
        for i in 0..=n {
            let (x, z) = (
                i as f32 / n as f32 * 2.0 - 1.0,
                j as f32 / n as f32 * 2.0 - 1.0,
            );
            positions.push([x, 0.1 * (7.0 * x).sin() * (5.0 * z).cos(), z]);
        }
    }
    let mut triangles = Vec::with_capacity(2 * n * n);
    for j in 0..n {
        for i in 0..n {
            let a = (j * (n + 1) + i) as u32;
            let (b, c, d) = (a + 1, a + (n + 1) as u32, a + (n + 2) as u32);
            triangles.extend([[a, c, b], [b, c, d]]);
        }
    }
    let mut desc = furnace(0.5);
    desc.shapes = vec![ShapeDesc::Mesh {
        normals: None,
        uvs: None,
        positions,
        triangles,
        material: "white".into(),
        emission: None,
        transform: None,
    }];
    desc
}

#[test]
fn casting_many_rays_answers_as_casting_them_one_by_one() {
    // 97k triangles: beyond the size (4 MiB of tree and primitives) from
    // which the rays' walks are interleaved; and the Cornell box, traced
    // one ray at a time either way.
    let large = Scene::build(&height_field(220)).unwrap();
    let small = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();
    let mut state = 0x2545_f491u32;
    let mut uniform = move || {
        state = state.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
        (state >> 8) as f32 / (1u32 << 24) as f32
    };
    // Origins just above the field, or inside the box ([−1, 1]³), from
    // (u, v) in [0, 1)²; shadow rays' reach.
    type Origin = fn(f32, f32) -> [f32; 3];
    let over_the_field: Origin = |u, v| [2.0 * u - 1.0, 0.15, 2.0 * v - 1.0];
    let in_the_box: Origin = |u, v| [1.9 * u - 0.95, 0.0, 1.9 * v - 0.95];
    for (scene, origin, reach) in [(&large, over_the_field, 0.5), (&small, in_the_box, 1.0)] {
        let mut rays: Vec<([f32; 3], [f32; 3])> = (0..20_000)
            .map(|_| {
                let o = origin(uniform(), uniform());
                (o, [uniform() - 0.5, uniform() - 0.5, uniform() - 0.5])
            })
            .collect();
        // Rays without a direction hit nothing, alone or in a batch.
        rays[7].1 = [0.0; 3];
        rays[12_345].1 = [f32::NAN, 0.0, 1.0];
        let mut query = scene.ray_query();
        let alone: Vec<Option<u32>> = rays
            .iter()
            .map(|&(o, d)| query.intersect(o, d).map(f32::to_bits))
            .collect();
        let mut many = vec![Some(-1.0); rays.len()];
        query.intersect_many(&rays, &mut many);
        let many: Vec<Option<u32>> = many.into_iter().map(|h| h.map(f32::to_bits)).collect();
        assert_eq!(many, alone);
        let hits = alone.iter().filter(|h| h.is_some()).count();
        assert!(hits > 2_000, "{hits} hits: the rays test too little");
        let shadow: Vec<_> = rays.iter().map(|&(o, d)| (o, d, reach)).collect();
        let blocked_alone: Vec<bool> = shadow
            .iter()
            .map(|&(o, d, t)| query.occluded(o, d, t))
            .collect();
        let mut blocked = vec![true; rays.len()];
        query.occluded_many(&shadow, &mut blocked);
        assert_eq!(blocked, blocked_alone);
        assert!(blocked.contains(&true) && blocked.contains(&false));
    }
}
