//! USD stages import onto the core's scene model: the CC0 Cornell box from
//! the course framework renders as a Cornell box, and the same box built by
//! hand in our JSON format renders to the same image within noise.

// Tests may take the platform's maths library (clippy.toml).
#![allow(clippy::disallowed_methods)]

mod common;

use common::bundle;
use farm_core::import::{ImportError, ImportLimits, load};
use farm_core::scene::{CameraDesc, LightDesc, MaterialDesc, ShapeDesc};
use farm_core::{RenderSettings, SampleRange, Scene, SceneDesc, TileRect, TileSums, render_tile};

const CORNELL: &[u8] = include_bytes!("fixtures/usd/cornell-box.usda");

const SIZE: u32 = 48;

fn cornell() -> SceneDesc {
    load(Some("cornell-box.usda"), CORNELL, &ImportLimits::default()).unwrap()
}

fn render(desc: &SceneDesc, spp: u32) -> TileSums {
    let scene = Scene::build(desc).unwrap();
    let s = RenderSettings {
        seed: 3,
        ..RenderSettings::new(SIZE, SIZE)
    };
    render_tile(
        &scene,
        &s,
        TileRect::full(SIZE, SIZE).unwrap(),
        SampleRange::new(0, spp).unwrap(),
    )
}

/// Mean RGB over the pixel columns `[x0, x1)` and rows `[y0, y1)`.
fn region(img: &TileSums, x0: u32, x1: u32, y0: u32, y1: u32) -> [f64; 3] {
    let mut sum = [0f64; 3];
    for y in y0..y1 {
        for x in x0..x1 {
            let p = img.pixel(x, y).unwrap().mean();
            for c in 0..3 {
                sum[c] += p[c] as f64;
            }
        }
    }
    sum.map(|s| s / ((x1 - x0) * (y1 - y0)) as f64)
}

#[test]
fn the_usd_cornell_box_imports_its_walls_materials_light_and_camera() {
    let desc = cornell();
    assert_eq!(desc.shapes.len(), 16, "16 quad meshes");
    let scene = Scene::build(&desc).unwrap();
    assert_eq!(scene.triangle_count(), 32, "each quad fan-triangulated");
    assert_eq!(
        desc.shapes
            .iter()
            .filter(|s| s.emission().is_some())
            .count(),
        1,
        "the emissive quad is the only light"
    );
    assert!(
        desc.shapes
            .iter()
            .any(|s| s.emission() == Some([17.0, 12.0, 4.0]))
    );
    assert!(
        desc.lights.is_empty(),
        "no environment added: the box has a light"
    );
    let albedo = |name: &str| match &desc.materials[&format!("usd:/cornell_box/materials/{name}")] {
        MaterialDesc::Diffuse { albedo } => *albedo,
        other => panic!("{name}: {other:?}"),
    };
    assert_eq!(albedo("red"), [0.63, 0.065, 0.05]);
    assert_eq!(albedo("green"), [0.14, 0.45, 0.091]);
    // focalLength 35, verticalAperture 25: fov = 2·atan(12.5 / 35).
    let want_fov = (2.0 * (12.5f32 / 35.0).atan()).to_degrees();
    assert!((desc.camera.fov_y_degrees - want_fov).abs() < 1e-4);
    // Z-up stage with a root transform back to Y-up: the camera ends up upright.
    assert!(
        (desc.camera.up[1] - 1.0).abs() < 1e-6,
        "{:?}",
        desc.camera.up
    );
    // The authored clippingRange (0.1, 100), in metres at metersPerUnit 1.
    let [near, far] = desc.camera.clip.expect("clippingRange is authored");
    assert!(
        (near - 0.1).abs() < 1e-6 && (far - 100.0).abs() < 1e-4,
        "{near} {far}"
    );
}

#[test]
fn an_orthographic_usd_camera_views_a_window_of_its_vertical_aperture() {
    let text = std::str::from_utf8(CORNELL).unwrap().replace(
        r#"token projection = "perspective""#,
        r#"token projection = "orthographic""#,
    );
    assert!(text.contains("orthographic"));
    let desc = load(
        Some("cornell-box.usda"),
        text.as_bytes(),
        &ImportLimits::default(),
    )
    .unwrap();
    // verticalAperture 25 tenths of a unit: a window 2.5 units tall.
    let height = desc
        .camera
        .orthographic_height
        .expect("an orthographic camera");
    assert!((height - 2.5).abs() < 1e-5, "{height}");
    assert_eq!(desc.camera.clip, cornell().camera.clip, "clipping kept");
    assert_eq!(desc.camera.position, cornell().camera.position);
    desc.camera.validate().unwrap();
    // It renders, and sees the box: the window is inside the back wall.
    let img = render(&desc, 4);
    let middle = region(&img, SIZE / 4, 3 * SIZE / 4, SIZE / 4, 3 * SIZE / 4);
    assert!(middle.iter().all(|&c| c > 0.0), "{middle:?}");
}

#[test]
fn the_usd_cornell_box_renders_as_a_cornell_box() {
    let img = render(&cornell(), 32);
    assert!(
        img.mean_rgb().iter().all(|v| v.is_finite()),
        "no NaN or infinity"
    );
    let third = SIZE / 3;
    let left = region(&img, 2, 6, third, 2 * third);
    let right = region(&img, SIZE - 6, SIZE - 2, third, 2 * third);
    assert!(left[0] > 2.0 * left[1], "left wall red-dominant: {left:?}");
    assert!(
        right[1] > 1.5 * right[0],
        "right wall green-dominant: {right:?}"
    );
    let brightest = img
        .pixels()
        .iter()
        .map(|p| p.mean()[0])
        .fold(0f32, f32::max);
    assert!(
        brightest > 10.0,
        "the light (radiance 17 in red) is visible: {brightest}"
    );
}

/// The file's points under its transforms, written out by hand: the root
/// turns Y-up into Z-up, the stage's Z-up is turned back, together
/// (x, y, z) ↦ (−x, y, −z); each quad keeps its face-vertex order.
#[allow(clippy::approx_constant)] // 3.14 is a coordinate from the file, not π
fn hand_built() -> SceneDesc {
    let t = |p: [f32; 3]| [-p[0], p[1], -p[2]];
    let q = |p: [[f32; 3]; 4], order: [usize; 4], material: &str, emission: Option<[f32; 3]>| {
        ShapeDesc::Quad {
            corners: order.map(|i| t(p[i])),
            material: format!("usd:/cornell_box/materials/{material}"),
            emission,
        }
    };
    let a = [0, 2, 3, 1];
    let b = [0, 1, 3, 2];
    let shapes = vec![
        q(
            [
                [2.65, 0., 2.96],
                [4.23, 0., 2.47],
                [2.65, 3.3, 2.96],
                [4.23, 3.3, 2.47],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [3.14, 0., 4.56],
                [2.65, 0., 2.96],
                [3.14, 3.3, 4.56],
                [2.65, 3.3, 2.96],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [4.72, 0., 4.06],
                [3.14, 0., 4.56],
                [4.72, 3.3, 4.06],
                [3.14, 3.3, 4.56],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [4.23, 0., 2.47],
                [4.72, 0., 4.06],
                [4.23, 3.3, 2.47],
                [4.72, 3.3, 4.06],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [4.23, 3.3, 2.47],
                [4.72, 3.3, 4.06],
                [2.65, 3.3, 2.96],
                [3.14, 3.3, 4.56],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [2.4, 0., 2.72],
                [0.82, 0., 2.25],
                [2.4, 1.65, 2.72],
                [0.82, 1.65, 2.25],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [0.82, 0., 2.25],
                [1.3, 0., 0.65],
                [0.82, 1.65, 2.25],
                [1.3, 1.65, 0.65],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [1.3, 0., 0.65],
                [2.9, 0., 1.14],
                [1.3, 1.65, 0.65],
                [2.9, 1.65, 1.14],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [2.9, 0., 1.14],
                [2.4, 0., 2.72],
                [2.9, 1.65, 1.14],
                [2.4, 1.65, 2.72],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [1.3, 1.65, 0.65],
                [2.9, 1.65, 1.14],
                [0.82, 1.65, 2.25],
                [2.4, 1.65, 2.72],
            ],
            a,
            "white",
            None,
        ),
        q(
            [
                [5.528, 0., 0.],
                [5.56, 5.488, 0.],
                [5.496, 0., 5.592],
                [5.56, 5.488, 5.592],
            ],
            a,
            "red",
            None,
        ),
        q(
            [
                [0., 0., 5.592],
                [0., 5.488, 5.592],
                [0., 0., 0.],
                [0., 5.488, 0.],
            ],
            a,
            "green",
            None,
        ),
        q(
            [
                [0., 0., 5.592],
                [0., 5.488, 5.592],
                [5.496, 0., 5.592],
                [5.56, 5.488, 5.592],
            ],
            b,
            "white",
            None,
        ),
        q(
            [
                [3.43, 5.487, 3.32],
                [2.13, 5.487, 3.32],
                [3.43, 5.487, 2.27],
                [2.13, 5.487, 2.27],
            ],
            b,
            "light",
            Some([17.0, 12.0, 4.0]),
        ),
        q(
            [
                [5.56, 5.488, 5.592],
                [0., 5.488, 5.592],
                [5.56, 5.488, 0.],
                [0., 5.488, 0.],
            ],
            b,
            "white",
            None,
        ),
        q(
            [
                [5.528, 0., 0.],
                [0., 0., 0.],
                [5.496, 0., 5.592],
                [0., 0., 5.592],
            ],
            b,
            "white",
            None,
        ),
    ];
    let mut desc = cornell();
    desc.shapes = shapes;
    desc.camera = CameraDesc::pinhole(
        [-2.78, 2.73, 8.0],
        [-2.78, 2.73, 7.0],
        desc.camera.fov_y_degrees,
    );
    desc
}

#[test]
fn the_usd_cornell_box_matches_the_same_box_built_by_hand_within_noise() {
    let from_usd = render(&cornell(), 64);
    let by_hand = render(&hand_built(), 64);
    let mean = |img: &TileSums| region(img, 0, SIZE, 0, SIZE);
    let (a, b) = (mean(&from_usd), mean(&by_hand));
    // 2304 pixels × 64 spp; the light is sampled as two triangles from USD
    // and as one rectangle by hand, so only the noise differs: 3 % allows it.
    for c in 0..3 {
        assert!(
            (a[c] - b[c]).abs() <= 0.03 * b[c],
            "channel {c}: USD {} vs by hand {}",
            a[c],
            b[c]
        );
    }
}

#[test]
fn usd_lights_map_onto_the_cores_lights_with_usd_units() {
    let usda = r#"#usda 1.0
(
    upAxis = "Y"
    metersPerUnit = 1
)
def Sphere "ball" { double radius = 2 }
def DistantLight "sun" (
) {
    float inputs:intensity = 3
    float inputs:exposure = 1
    color3f inputs:color = (1, 0.5, 0.25)
    bool inputs:normalize = 1
    float3 xformOp:rotateXYZ = (-90, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}
def SphereLight "bulb" {
    float inputs:intensity = 8
    float inputs:radius = 0
    double3 xformOp:translate = (0, 5, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def DomeLight "sky" { float inputs:intensity = 0.5 }
def RectLight "panel" {
    float inputs:intensity = 2
    float inputs:width = 2
    float inputs:height = 0.5
    bool inputs:normalize = 1
    double3 xformOp:translate = (0, 4, 0)
    float xformOp:rotateX = -90
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateX"]
}
"#;
    let desc = load(
        Some("lights.usda"),
        usda.as_bytes(),
        &ImportLimits::default(),
    )
    .unwrap();
    let close = |a: [f32; 3], b: [f32; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    let LightDesc::Distant {
        direction,
        irradiance,
    } = &desc.lights[0]
    else {
        panic!("{:?}", desc.lights)
    };
    // intensity × color × 2^exposure; the light shines down its −Z, turned to −Y.
    assert!(close(*irradiance, [6.0, 3.0, 1.5]), "{irradiance:?}");
    assert!(close(*direction, [0.0, -1.0, 0.0]), "{direction:?}");
    assert_eq!(
        desc.lights[1],
        LightDesc::Point {
            position: [0.0, 5.0, 0.0],
            intensity: [2.0; 3]
        },
        "radius 0: a point light, intensity L/4"
    );
    assert_eq!(
        desc.lights[2],
        LightDesc::Environment { radiance: [0.5; 3] }
    );
    let ShapeDesc::Sphere { radius, .. } = desc.shapes[0] else {
        panic!("{:?}", desc.shapes[0])
    };
    assert_eq!(radius, 2.0);
    let ShapeDesc::Quad {
        corners, emission, ..
    } = &desc.shapes[1]
    else {
        panic!("{:?}", desc.shapes[1])
    };
    // normalize: radiance ÷ area (2 × 0.5).
    assert_eq!(*emission, Some([2.0; 3]));
    // Rotated −90° about X, the panel's −Z faces −Y: it lights the ball below.
    let c = corners.map(glam::Vec3::from);
    let n = (c[1] - c[0]).cross(c[3] - c[0]).normalize();
    assert!((n - glam::Vec3::NEG_Y).length() < 1e-5, "{n}");
    let img = render(&desc, 4);
    assert!(img.mean_rgb().iter().all(|v| v.is_finite()));
}

#[test]
fn malformed_usd_gives_an_error_naming_the_prim_not_a_panic() {
    let mesh = |counts: &str, indices: &str, points: &str| {
        format!(
            "#usda 1.0\ndef Mesh \"m\" {{\n int[] faceVertexCounts = [{counts}]\n int[] faceVertexIndices = [{indices}]\n point3f[] points = [{points}]\n}}\n"
        )
    };
    let tri = "(0,0,0), (1,0,0), (0,1,0)";
    let cases = [
        (mesh("3", "0, 1, 7", tri), "out of range"),
        (mesh("4", "0, 1, 2", tri), "sum to 4"),
        (mesh("2", "0, 1", tri), "at least 3"),
        (
            "#usda 1.0\ndef Xform \"x\" {\n double3 xformOp:translate = (nan, 0, 0)\n uniform token[] xformOpOrder = [\"xformOp:translate\"]\n}\n".to_string(),
            "not finite",
        ),
    ];
    for (usda, want) in cases {
        let err = load(Some("bad.usda"), usda.as_bytes(), &ImportLimits::default()).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("bad.usda") && msg.contains(want),
            "{want}: {msg}"
        );
        assert!(
            msg.contains("/m") || msg.contains("/x"),
            "names the prim: {msg}"
        );
    }
    let truncated = &CORNELL[..CORNELL.len() / 2];
    let err = load(
        Some("cornell-box.usda"),
        truncated,
        &ImportLimits::default(),
    )
    .unwrap_err();
    assert!(matches!(err, ImportError::Malformed { .. }), "{err}");
}

#[test]
fn usd_references_outside_the_upload_are_refused() {
    for target in [
        "/etc/passwd.usda",
        "../up.usda",
        "http://example.invalid/a.usda",
    ] {
        let usda = format!("#usda 1.0\ndef \"a\" (references = @{target}@) {{}}\n");
        let err = load(Some("r.usda"), usda.as_bytes(), &ImportLimits::default()).unwrap_err();
        assert!(
            matches!(&err, ImportError::Reference { reference, .. } if reference.contains(target.trim_start_matches("../"))),
            "{target}: {err}"
        );
    }
}

/// The Cornell box's text layer rewritten as a binary crate layer (by
/// `openusd`'s own writer), and that packed as a usdz.
fn cornell_usdc_and_usdz() -> (Vec<u8>, Vec<u8>) {
    let data = openusd::usda::parse(std::str::from_utf8(CORNELL).unwrap()).unwrap();
    let mut usdc = std::io::Cursor::new(Vec::new());
    openusd::usdc::CrateWriter::write(&data, &mut usdc).unwrap();
    let usdc = usdc.into_inner();
    let mut usdz = openusd::usdz::ArchiveWriter::new(std::io::Cursor::new(Vec::new()));
    usdz.add_layer("cornell-box.usdc", &usdc).unwrap();
    (usdc, usdz.finish().unwrap().into_inner())
}

#[test]
fn binary_and_packaged_usd_import_to_the_same_scene_as_text() {
    let want = cornell();
    let (usdc, usdz) = cornell_usdc_and_usdz();
    assert!(usdc.starts_with(b"PXR-USDC"));
    for (name, bytes) in [("cornell-box.usdc", usdc), ("cornell-box.usdz", usdz)] {
        // No name at all: a worker loads a stored blob from its bytes alone.
        let got = load(None, &bytes, &ImportLimits::default()).unwrap();
        assert_eq!(got.shapes, want.shapes, "{name}");
        assert_eq!(got.materials, want.materials, "{name}");
        assert_eq!(got.camera, want.camera, "{name}");
    }
}

#[test]
fn references_and_instances_compose_and_classes_are_not_geometry() {
    let usda = r#"#usda 1.0
(
    upAxis = "Y"
    metersPerUnit = 1
)
class Xform "proto"
{
    def Mesh "tri" {
        int[] faceVertexCounts = [3]
        int[] faceVertexIndices = [0, 1, 2]
        point3f[] points = [(0,0,0), (1,0,0), (0,1,0)]
        color3f[] primvars:displayColor = [(1, 0, 0)]
    }
}
def Xform "a" (instanceable = true references = </proto>) {}
def Xform "b" (instanceable = true references = </proto>) {
    double3 xformOp:translate = (2, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def Xform "c" (references = </proto>) {
    double3 xformOp:translate = (4, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def Xform "hidden" (references = </proto>) { token visibility = "invisible" }
"#;
    let desc = load(Some("inst.usda"), usda.as_bytes(), &ImportLimits::default()).unwrap();
    let xs: Vec<f32> = desc
        .shapes
        .iter()
        .map(|s| match s {
            ShapeDesc::Mesh { positions, .. } => positions[0][0],
            other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(
        xs,
        [0.0, 2.0, 4.0],
        "two instances and a reference; no class, nothing hidden"
    );
    let ShapeDesc::Mesh { material, .. } = &desc.shapes[0] else {
        unreachable!()
    };
    assert_eq!(
        desc.materials[material],
        MaterialDesc::Diffuse {
            albedo: [1.0, 0.0, 0.0]
        },
        "an unbound mesh shows its displayColor"
    );
}

#[test]
fn geom_subsets_bind_their_own_materials_to_their_faces() {
    let usda = r#"#usda 1.0
(
    upAxis = "Y"
    metersPerUnit = 1
)
def Material "red" {
    token outputs:surface.connect = </red/s.outputs:surface>
    def Shader "s" {
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor = (0.8, 0, 0)
        token outputs:surface
    }
}
def Mesh "two" {
    int[] faceVertexCounts = [3, 3]
    int[] faceVertexIndices = [0, 1, 2, 0, 2, 3]
    point3f[] points = [(0,0,0), (1,0,0), (1,1,0), (0,1,0)]
    def GeomSubset "second" (prepend apiSchemas = ["MaterialBindingAPI"]) {
        uniform token elementType = "face"
        uniform token familyName = "materialBind"
        int[] indices = [1]
        rel material:binding = </red>
    }
}
"#;
    let desc = load(
        Some("subsets.usda"),
        usda.as_bytes(),
        &ImportLimits::default(),
    )
    .unwrap();
    let meshes: Vec<(&str, usize)> = desc
        .shapes
        .iter()
        .map(|s| match s {
            ShapeDesc::Mesh {
                material,
                triangles,
                ..
            } => (material.as_str(), triangles.len()),
            other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(meshes, [("usd:default", 1), ("usd:/red", 1)]);
    let bad = usda.replace("int[] indices = [1]", "int[] indices = [5]");
    let err = load(
        Some("subsets.usda"),
        bad.as_bytes(),
        &ImportLimits::default(),
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("/two/second") && err.to_string().contains("indices[0] = 5"),
        "{err}"
    );
}

#[test]
fn a_usd_diffuse_texture_in_the_bundle_is_looked_up_through_st() {
    let usda = r#"#usda 1.0
(
    upAxis = "Y"
    metersPerUnit = 1
)
def Material "wood" {
    token outputs:surface.connect = </wood/s.outputs:surface>
    def Shader "s" {
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor.connect = </wood/tex.outputs:rgb>
        token outputs:surface
    }
    def Shader "tex" {
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @textures/wood.png@
        float3 outputs:rgb
    }
}
def Mesh "board" (prepend apiSchemas = ["MaterialBindingAPI"]) {
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(0,0,0), (1,0,0), (1,1,0), (0,1,0)]
    texCoord2f[] primvars:st = [(0,0), (1,0), (1,1), (0,1)] (interpolation = "vertex")
    rel material:binding = </wood>
}
"#;
    let mut png = std::io::Cursor::new(Vec::new());
    image::RgbImage::from_fn(2, 1, |x, _| {
        image::Rgb(if x == 0 { [255, 0, 0] } else { [0, 0, 255] })
    })
    .write_to(&mut png, image::ImageFormat::Png)
    .unwrap();
    let bundle = bundle(&[
        ("board.usda", usda.as_bytes()),
        ("textures/wood.png", png.get_ref()),
    ]);
    let desc = load(None, &bundle, &ImportLimits::default()).unwrap();
    assert_eq!(
        desc.materials["usd:/wood"],
        MaterialDesc::DiffuseTexture {
            texture: "textures/wood.png".into(),
            scale: [1.0; 3]
        },
    );
    assert_eq!(
        desc.textures["textures/wood.png"],
        farm_core::scene::TextureDesc::Rgb8 {
            width: 2,
            height: 1,
            data: vec![255, 0, 0, 0, 0, 255]
        }
    );
    // Rendered under the white sky the importer adds, the board's left
    // part (u ≈ 0.35) shows the red texel, its right part (u ≈ 0.65) the blue.
    let scene = Scene::build(&desc).unwrap();
    let img = render_tile(
        &scene,
        &RenderSettings::new(32, 32),
        TileRect::full(32, 32).unwrap(),
        SampleRange::new(0, 16).unwrap(),
    );
    let left = img.pixel(13, 16).unwrap().mean();
    let right = img.pixel(19, 16).unwrap().mean();
    assert!(left[0] > 2.0 * left[2] && left[1] < 0.05, "left {left:?}");
    assert!(
        right[2] > 2.0 * right[0] && right[1] < 0.05,
        "right {right:?}"
    );
    // The same stage uploaded alone cannot resolve its texture, and says so.
    let err = load(
        Some("board.usda"),
        usda.as_bytes(),
        &ImportLimits::default(),
    )
    .unwrap_err();
    assert!(
        matches!(&err, ImportError::Reference { reference, .. } if reference == "textures/wood.png"),
        "{err}"
    );
}

#[test]
fn a_shaped_point_sphere_light_is_a_spot_along_its_minus_z() {
    let usda = r#"#usda 1.0
(
    upAxis = "Y"
    metersPerUnit = 1
)
def Cube "floor" { double size = 1 }
def SphereLight "lamp" (prepend apiSchemas = ["ShapingAPI"]) {
    float inputs:intensity = 8
    float inputs:radius = 0
    float inputs:shaping:cone:angle = 30
    float inputs:shaping:cone:softness = 0.5
    double3 xformOp:translate = (0, 3, 0)
    float xformOp:rotateX = -90
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateX"]
}
"#;
    let desc = load(Some("spot.usda"), usda.as_bytes(), &ImportLimits::default()).unwrap();
    let [
        LightDesc::Spot {
            position,
            direction,
            intensity,
            inner_angle_degrees,
            outer_angle_degrees,
        },
    ] = desc.lights.as_slice()
    else {
        panic!("{:?}", desc.lights)
    };
    assert_eq!(*position, [0.0, 3.0, 0.0]);
    assert!((glam::Vec3::from(*direction) - glam::Vec3::NEG_Y).length() < 1e-6);
    assert_eq!(*intensity, [2.0; 3], "L/4, as for a point");
    assert_eq!((*inner_angle_degrees, *outer_angle_degrees), (15.0, 30.0));
    let img = render(&desc, 2);
    assert!(img.mean_rgb().iter().all(|v| v.is_finite()));
}

#[test]
fn a_usd_dome_light_with_a_latlong_exr_lights_from_its_image() {
    let usda = r#"#usda 1.0
(
    upAxis = "Y"
    metersPerUnit = 1
)
def Sphere "ball" { double radius = 1 }
def DomeLight "sky" {
    float inputs:intensity = 2
    asset inputs:texture:file = @maps/sky.exr@
    token inputs:texture:format = "latlong"
}
"#;
    // Bright upper half, black lower half.
    let sky = image::Rgb32FImage::from_fn(16, 8, |_, y| {
        image::Rgb(if y < 4 { [1.0, 0.9, 0.8] } else { [0.0; 3] })
    });
    let mut exr = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb32F(sky)
        .write_to(&mut exr, image::ImageFormat::OpenExr)
        .unwrap();
    let bundle = bundle(&[
        ("dome.usda", usda.as_bytes()),
        ("maps/sky.exr", exr.get_ref()),
    ]);
    let desc = load(None, &bundle, &ImportLimits::default()).unwrap();
    assert_eq!(
        desc.lights,
        [LightDesc::EnvironmentMap {
            texture: "maps/sky.exr".into(),
            scale: [2.0; 3],
            transform: None
        }]
    );
    let farm_core::scene::TextureDesc::RgbF32 { width, height, .. } = desc.textures["maps/sky.exr"]
    else {
        panic!("an EXR decodes to linear floats")
    };
    assert_eq!((width, height), (16, 8));
    let scene = Scene::build(&desc).unwrap();
    let img = render_tile(
        &scene,
        &RenderSettings::new(32, 32),
        TileRect::full(32, 32).unwrap(),
        SampleRange::new(0, 16).unwrap(),
    );
    assert!(
        img.pixels()
            .iter()
            .all(|p| p.mean().iter().all(|v| v.is_finite()))
    );
    // Lit from above: the ball's top is bright, its bottom dark.
    let (top, bottom) = (
        img.pixel(16, 9).unwrap().mean(),
        img.pixel(16, 23).unwrap().mean(),
    );
    assert!(
        top[0] > 0.1 && top[0] > 5.0 * bottom[0],
        "top {top:?}, bottom {bottom:?}"
    );

    let cube_map = usda.replace("\"latlong\"", "\"cubeMapVerticalCross\"");
    let err = load(
        Some("dome.usda"),
        cube_map.as_bytes(),
        &ImportLimits::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("cubeMapVerticalCross"), "{err}");
}

#[test]
fn several_constant_domes_add_up_and_a_textured_one_must_be_alone() {
    let stage = |second: &str| {
        format!(
            "#usda 1.0\n(\n    upAxis = \"Y\"\n    metersPerUnit = 1\n)\ndef Sphere \"ball\" {{ double radius = 1 }}\ndef DomeLight \"a\" {{ float inputs:intensity = 0.5 }}\n{second}\n"
        )
    };
    let desc = load(
        Some("two.usda"),
        stage("def DomeLight \"b\" { float inputs:intensity = 0.25 }").as_bytes(),
        &ImportLimits::default(),
    )
    .unwrap();
    assert_eq!(
        desc.lights,
        [LightDesc::Environment {
            radiance: [0.75; 3]
        }]
    );
    let mixed = stage("def DomeLight \"b\" { asset inputs:texture:file = @sky.exr@ }");
    let mut exr = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb32F(image::Rgb32FImage::new(4, 2))
        .write_to(&mut exr, image::ImageFormat::OpenExr)
        .unwrap();
    let bundle = bundle(&[("mixed.usda", mixed.as_bytes()), ("sky.exr", exr.get_ref())]);
    let err = load(None, &bundle, &ImportLimits::default()).unwrap_err();
    assert!(
        err.to_string()
            .contains("2 DomeLights, one of them textured"),
        "{err}"
    );
}
