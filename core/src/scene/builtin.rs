//! Built-in scenes, exactly as `shared/scenes/cornell-box.md` defines them.

use std::collections::BTreeMap;

use super::desc::*;

/// Names accepted by [`SceneDesc::builtin`].
pub const BUILTIN_NAMES: [&str; 3] = ["cornell-box", "cornell-seed", "furnace"];

const WHITE: Vec3Desc = [0.885809, 0.698859, 0.666422];
const GREEN: Vec3Desc = [0.105421, 0.37798, 0.076425];
const RED: Vec3Desc = [0.570068, 0.0430135, 0.0443706];
const LIGHT_RADIANCE: Vec3Desc = [18.387, 13.9873, 6.75357];

fn diffuse(albedo: Vec3Desc) -> MaterialDesc {
    MaterialDesc::Diffuse { albedo }
}

fn quad(corners: [Vec3Desc; 4], material: &str) -> ShapeDesc {
    ShapeDesc::Quad {
        corners,
        material: material.into(),
        emission: None,
    }
}

fn cube(translate: Vec3Desc, rotate_y: f32, scale: Vec3Desc) -> ShapeDesc {
    ShapeDesc::Cube {
        material: "white".into(),
        emission: None,
        transform: Some(TransformDesc {
            matrix: None,
            translate: Some(translate),
            rotate: Some(RotateDesc {
                axis: [0.0, 1.0, 0.0],
                degrees: rotate_y,
            }),
            scale: Some(scale),
        }),
    }
}

/// Mitsuba 3's `cornell_box()`, number for number.
fn cornell_box() -> SceneDesc {
    let materials = BTreeMap::from([
        ("white".to_string(), diffuse(WHITE)),
        ("green".to_string(), diffuse(GREEN)),
        ("red".to_string(), diffuse(RED)),
    ]);
    let shapes = vec![
        quad(
            [
                [-1., -1., 1.],
                [1., -1., 1.],
                [1., -1., -1.],
                [-1., -1., -1.],
            ],
            "white",
        ),
        quad(
            [[-1., 1., -1.], [1., 1., -1.], [1., 1., 1.], [-1., 1., 1.]],
            "white",
        ),
        quad(
            [
                [-1., -1., -1.],
                [1., -1., -1.],
                [1., 1., -1.],
                [-1., 1., -1.],
            ],
            "white",
        ),
        quad(
            [[1., -1., -1.], [1., -1., 1.], [1., 1., 1.], [1., 1., -1.]],
            "green",
        ),
        quad(
            [
                [-1., -1., 1.],
                [-1., -1., -1.],
                [-1., 1., -1.],
                [-1., 1., 1.],
            ],
            "red",
        ),
        ShapeDesc::Quad {
            corners: [
                [-0.23, 0.99, -0.18],
                [0.23, 0.99, -0.18],
                [0.23, 0.99, 0.20],
                [-0.23, 0.99, 0.20],
            ],
            material: "white".into(),
            emission: Some(LIGHT_RADIANCE),
        },
        cube([0.335, -0.7, 0.38], -17.0, [0.3, 0.3, 0.3]),
        cube([-0.33, -0.4, -0.28], 18.25, [0.3, 0.61, 0.3]),
    ];
    SceneDesc {
        format: FORMAT,
        camera: CameraDesc::pinhole([0.0, 0.0, 3.9], [0.0, 0.0, 0.0], 39.3077),
        materials,
        shapes,
        lights: vec![],
        textures: BTreeMap::new(),
    }
}

/// The seed assignment's variant: a sphere for the small box, plus a point light.
fn cornell_seed() -> SceneDesc {
    let mut scene = cornell_box();
    scene.shapes[6] = ShapeDesc::Sphere {
        center: [0.335, -0.7, 0.38],
        radius: 0.3,
        material: "white".into(),
        emission: None,
    };
    scene.lights.push(LightDesc::Point {
        position: [0.0, 0.5, 0.4],
        intensity: [0.8, 0.8, 0.8],
    });
    scene
}

/// White furnace: an albedo-1 diffuse sphere inside a uniform environment of
/// radiance 1. A correct estimator makes the sphere vanish.
fn furnace() -> SceneDesc {
    SceneDesc {
        format: FORMAT,
        camera: CameraDesc::pinhole([0.0, 0.0, 4.0], [0.0, 0.0, 0.0], 30.0),
        materials: BTreeMap::from([("white".to_string(), diffuse([1.0, 1.0, 1.0]))]),
        shapes: vec![ShapeDesc::Sphere {
            center: [0.0, 0.0, 0.0],
            radius: 1.0,
            material: "white".into(),
            emission: None,
        }],
        lights: vec![LightDesc::Environment {
            radiance: [1.0, 1.0, 1.0],
        }],
        textures: BTreeMap::new(),
    }
}

impl SceneDesc {
    /// A built-in scene by name (see [`BUILTIN_NAMES`]).
    pub fn builtin(name: &str) -> Option<SceneDesc> {
        match name {
            "cornell-box" => Some(cornell_box()),
            "cornell-seed" => Some(cornell_seed()),
            "furnace" => Some(furnace()),
            _ => None,
        }
    }
}
