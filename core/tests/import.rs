//! The same geometry written as JSON, OBJ, glTF and USD renders to the same bits:
//! importers map onto the one scene model, nothing renders differently
//! because of the format it came from.

mod common;

use base64::Engine;
use common::bundle;
use farm_core::import::{ImportLimits, gltf, load, obj};
use farm_core::scene::{LightDesc, MaterialDesc, ShapeDesc, TextureDesc};
use farm_core::{RenderSettings, SampleRange, Scene, SceneDesc, TileRect, TileSums, render_tile};

/// A tetrahedron-ish spike over a floor quad, counter-clockwise outward.
const POSITIONS: [[f32; 3]; 8] = [
    [-1.0, 0.0, -1.0],
    [1.0, 0.0, -1.0],
    [1.0, 0.0, 1.0],
    [-1.0, 0.0, 1.0],
    [0.0, 1.2, 0.0],
    [-0.4, 0.0, 0.4],
    [0.4, 0.0, 0.4],
    [0.0, 0.0, -0.4],
];
const TRIANGLES: [[u32; 3]; 5] = [[0, 2, 1], [0, 3, 2], [5, 6, 4], [6, 7, 4], [7, 5, 4]];

fn reference() -> SceneDesc {
    let mut desc = SceneDesc::builtin("furnace").unwrap();
    desc.camera.position = [0.5, 1.5, 3.0];
    desc.materials.clear();
    desc.materials.insert(
        "m".into(),
        MaterialDesc::Diffuse {
            albedo: [0.7, 0.6, 0.3],
        },
    );
    desc.shapes = vec![ShapeDesc::Mesh {
        normals: None,
        uvs: None,
        positions: POSITIONS.to_vec(),
        triangles: TRIANGLES.to_vec(),
        material: "m".into(),
        emission: None,
        transform: None,
    }];
    desc.lights = vec![LightDesc::Environment { radiance: [1.0; 3] }];
    desc
}

fn render(desc: &SceneDesc) -> TileSums {
    let scene = Scene::build(desc).unwrap();
    let s = RenderSettings {
        seed: 5,
        ..RenderSettings::new(40, 30)
    };
    render_tile(
        &scene,
        &s,
        TileRect::full(40, 30).unwrap(),
        SampleRange::new(0, 16).unwrap(),
    )
}

fn as_obj() -> String {
    let mut s = String::from("mtllib m.mtl\nusemtl m\n");
    for p in POSITIONS {
        s += &format!("v {} {} {}\n", p[0], p[1], p[2]);
    }
    for t in TRIANGLES {
        s += &format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    s
}

fn as_gltf() -> String {
    let mut buffer = Vec::new();
    for p in POSITIONS {
        for c in p {
            buffer.extend_from_slice(&c.to_le_bytes());
        }
    }
    for t in TRIANGLES {
        for i in t {
            buffer.extend_from_slice(&i.to_le_bytes());
        }
    }
    let data = base64::engine::general_purpose::STANDARD.encode(&buffer);
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0]}}],"nodes":[{{"mesh":0}}],
        "materials":[{{"name":"m","pbrMetallicRoughness":{{"baseColorFactor":[0.7,0.6,0.3,1],"metallicFactor":0}}}}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"indices":1,"material":0}}]}}],
        "buffers":[{{"uri":"data:application/octet-stream;base64,{data}","byteLength":{len}}}],
        "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":96}},{{"buffer":0,"byteOffset":96,"byteLength":60}}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":8,"type":"VEC3","min":[-1,0,-1],"max":[1,1.2,1]}},
                     {{"bufferView":1,"componentType":5125,"count":15,"type":"SCALAR"}}]}}"#,
        len = buffer.len()
    )
}

#[test]
fn the_same_mesh_as_json_obj_gltf_and_usd_renders_the_same_bits() {
    let want = render(&reference());
    let mut from_obj = obj::import("s.obj", as_obj().as_bytes(), &|name| {
        (name == "m.mtl").then(|| b"newmtl m\nKd 0.7 0.6 0.3\n".to_vec())
    })
    .unwrap();
    let mut from_gltf = gltf::import("s.gltf", as_gltf().as_bytes(), &|_| None).unwrap();
    let mut from_usd = load(
        Some("s.usda"),
        spike_usda(false).as_bytes(),
        &ImportLimits::default(),
    )
    .unwrap();
    // None of the files carried a camera: use the reference's.
    from_obj.camera = reference().camera;
    from_gltf.camera = reference().camera;
    from_usd.camera = reference().camera;
    assert_eq!(render(&from_obj), want, "OBJ");
    assert_eq!(render(&from_gltf), want, "glTF");
    assert_eq!(render(&from_usd), want, "USD");
}

/// A 4 × 4 floor at y = 0 facing up, lit by a glTF spot 2 above it pointing
/// down (intensity 4, cone 10°–20°), seen from 3 above.
fn spot_over_floor() -> String {
    let mut buffer = Vec::new();
    for p in [[-2f32, 0., 2.], [2., 0., 2.], [2., 0., -2.], [-2., 0., -2.]] {
        for c in p {
            buffer.extend_from_slice(&c.to_le_bytes());
        }
    }
    for i in [0u16, 1, 2, 0, 2, 3] {
        buffer.extend_from_slice(&i.to_le_bytes());
    }
    let data = base64::engine::general_purpose::STANDARD.encode(&buffer);
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0,1]}}],
        "nodes":[{{"mesh":0}},
                 {{"translation":[0,2,0],"rotation":[-0.70710678,0,0,0.70710678],"extensions":{{"KHR_lights_punctual":{{"light":0}}}}}}],
        "extensionsUsed":["KHR_lights_punctual"],
        "extensions":{{"KHR_lights_punctual":{{"lights":[{{"type":"spot","intensity":4,"spot":{{"innerConeAngle":0.17453293,"outerConeAngle":0.34906585}}}}]}}}},
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"indices":1}}]}}],
        "buffers":[{{"uri":"data:application/octet-stream;base64,{data}","byteLength":60}}],
        "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":48}},{{"buffer":0,"byteOffset":48,"byteLength":12}}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3","min":[-2,0,-2],"max":[2,0,2]}},
                     {{"bufferView":1,"componentType":5123,"count":6,"type":"SCALAR"}}]}}"#
    )
}

#[test]
fn a_gltf_spot_light_lights_its_cone_and_nothing_outside() {
    let mut desc = gltf::import("spot.gltf", spot_over_floor().as_bytes(), &|_| None).unwrap();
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
    assert!((glam::Vec3::from(*position) - glam::Vec3::new(0.0, 2.0, 0.0)).length() < 1e-6);
    assert!((glam::Vec3::from(*direction) - glam::Vec3::NEG_Y).length() < 1e-6);
    assert_eq!(*intensity, [4.0; 3]);
    assert!((inner_angle_degrees - 10.0).abs() < 1e-4 && (outer_angle_degrees - 20.0).abs() < 1e-4);

    desc.camera = farm_core::scene::CameraDesc {
        up: [0.0, 0.0, -1.0],
        ..farm_core::scene::CameraDesc::pinhole([0.0, 3.0, 0.0], [0.0, 0.0, 0.0], 60.0)
    };
    let scene = Scene::build(&desc).unwrap();
    let s = RenderSettings {
        integrator: farm_core::IntegratorKind::Direct,
        ..RenderSettings::new(33, 33)
    };
    let img = render_tile(
        &scene,
        &s,
        TileRect::full(33, 33).unwrap(),
        SampleRange::new(0, 4).unwrap(),
    );
    // Under the axis: albedo/π · I/d² = 0.8/π · 4/4.
    let center = img.pixel(16, 16).unwrap().mean();
    let want = 0.8 / std::f32::consts::PI;
    assert!(
        (center[0] - want).abs() < 0.01 * want,
        "{center:?} vs {want}"
    );
    // The floor 1.7 from the axis is 40° off it: outside the 20° cone, black.
    assert_eq!(img.pixel(0, 16).unwrap().mean(), [0.0; 3]);
}

/// Shading normals per position of the spike scene (each on the geometric
/// side of its triangles; axis-aligned, so every format stores them exactly).
const NORMALS: [[f32; 3]; 8] = [
    [0.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 0.0, 1.0],
    [1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, -1.0],
];
/// Texture coordinates per position; dyadic, so glTF's flipped v is exact.
const UVS: [[f32; 2]; 8] = [
    [0.0, 0.0],
    [1.0, 0.0],
    [1.0, 1.0],
    [0.0, 1.0],
    [0.5, 0.5],
    [0.25, 0.75],
    [0.75, 0.75],
    [0.5, 0.25],
];
/// 2 × 2 sRGB texels, top row first.
const TEXELS: [u8; 12] = [200, 30, 30, 30, 200, 30, 30, 30, 200, 230, 230, 230];

fn texture_png() -> Vec<u8> {
    let img = image::RgbImage::from_raw(2, 2, TEXELS.to_vec()).unwrap();
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn textured_reference() -> SceneDesc {
    let mut desc = reference();
    desc.materials.insert(
        "m".into(),
        MaterialDesc::DiffuseTexture {
            texture: "t".into(),
            scale: [1.0; 3],
        },
    );
    desc.textures.insert(
        "t".into(),
        TextureDesc::Rgb8 {
            width: 2,
            height: 2,
            data: TEXELS.to_vec(),
        },
    );
    let ShapeDesc::Mesh { normals, uvs, .. } = &mut desc.shapes[0] else {
        unreachable!()
    };
    *normals = Some(NORMALS.to_vec());
    *uvs = Some(UVS.to_vec());
    desc
}

fn textured_obj() -> String {
    let mut s = String::from("mtllib m.mtl\nusemtl m\n");
    for p in POSITIONS {
        s += &format!("v {} {} {}\n", p[0], p[1], p[2]);
    }
    for t in UVS {
        s += &format!("vt {} {}\n", t[0], t[1]);
    }
    for n in NORMALS {
        s += &format!("vn {} {} {}\n", n[0], n[1], n[2]);
    }
    for t in TRIANGLES {
        let v = t.map(|i| i + 1);
        s += &format!("f {0}/{0}/{0} {1}/{1}/{1} {2}/{2}/{2}\n", v[0], v[1], v[2]);
    }
    s
}

fn textured_gltf() -> String {
    let mut buffer = Vec::new();
    for c in POSITIONS.iter().chain(&NORMALS).flatten() {
        buffer.extend_from_slice(&c.to_le_bytes());
    }
    for [u, v] in UVS {
        // glTF's v points down the image.
        buffer.extend_from_slice(&u.to_le_bytes());
        buffer.extend_from_slice(&(1.0 - v).to_le_bytes());
    }
    for i in TRIANGLES.iter().flatten() {
        buffer.extend_from_slice(&i.to_le_bytes());
    }
    let b64 = |b: &[u8]| base64::engine::general_purpose::STANDARD.encode(b);
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0]}}],"nodes":[{{"mesh":0}}],
        "materials":[{{"name":"m","pbrMetallicRoughness":{{"baseColorFactor":[1,1,1,1],"metallicFactor":0,"baseColorTexture":{{"index":0}}}}}}],
        "textures":[{{"source":0}}],"images":[{{"uri":"data:image/png;base64,{png}"}}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"NORMAL":1,"TEXCOORD_0":2}},"indices":3,"material":0}}]}}],
        "buffers":[{{"uri":"data:application/octet-stream;base64,{data}","byteLength":{len}}}],
        "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":96}},{{"buffer":0,"byteOffset":96,"byteLength":96}},
                       {{"buffer":0,"byteOffset":192,"byteLength":64}},{{"buffer":0,"byteOffset":256,"byteLength":60}}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":8,"type":"VEC3","min":[-1,0,-1],"max":[1,1.2,1]}},
                     {{"bufferView":1,"componentType":5126,"count":8,"type":"VEC3"}},
                     {{"bufferView":2,"componentType":5126,"count":8,"type":"VEC2"}},
                     {{"bufferView":3,"componentType":5125,"count":15,"type":"SCALAR"}}]}}"#,
        png = b64(&texture_png()),
        data = b64(&buffer),
        len = buffer.len()
    )
}

/// The spike scene as a USD stage: flat with the constant diffuse colour,
/// or with `NORMALS`, `UVS` and the `t.png` texture when `textured`.
fn spike_usda(textured: bool) -> String {
    let list = |items: Vec<String>| items.join(", ");
    let triple = |v: &[f32; 3]| format!("({}, {}, {})", v[0], v[1], v[2]);
    let points = list(POSITIONS.iter().map(triple).collect());
    let indices = list(TRIANGLES.iter().flatten().map(|i| i.to_string()).collect());
    let counts = list(TRIANGLES.iter().map(|_| "3".to_string()).collect());
    let (attributes, diffuse) = if textured {
        let normals = list(NORMALS.iter().map(triple).collect());
        let st = list(
            UVS.iter()
                .map(|t| format!("({}, {})", t[0], t[1]))
                .collect(),
        );
        (
            format!(
                "normal3f[] normals = [{normals}] (interpolation = \"vertex\")\n    texCoord2f[] primvars:st = [{st}] (interpolation = \"vertex\")"
            ),
            r#"color3f inputs:diffuseColor.connect = </m/tex.outputs:rgb>
        token outputs:surface
    }
    def Shader "tex"
    {
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @t.png@
        float3 outputs:rgb
    }"#,
        )
    } else {
        (
            String::new(),
            r#"color3f inputs:diffuseColor = (0.7, 0.6, 0.3)
        token outputs:surface
    }"#,
        )
    };
    format!(
        r#"#usda 1.0
(
    upAxis = "Y"
    metersPerUnit = 1
)
def Mesh "spike" (prepend apiSchemas = ["MaterialBindingAPI"])
{{
    int[] faceVertexCounts = [{counts}]
    int[] faceVertexIndices = [{indices}]
    point3f[] points = [{points}]
    {attributes}
    rel material:binding = </m>
}}
def Material "m"
{{
    token outputs:surface.connect = </m/s.outputs:surface>
    def Shader "s"
    {{
        uniform token info:id = "UsdPreviewSurface"
        {diffuse}
}}
def DomeLight "sky" {{ float inputs:intensity = 1 }}
"#
    )
}

#[test]
fn a_textured_smooth_mesh_as_json_obj_gltf_and_usd_renders_the_same_bits() {
    let reference = textured_reference();
    let want = render(&reference);
    let flat = render(&self::reference());
    assert_ne!(want, flat, "the texture and normals change the image");
    let png = texture_png();
    let limits = ImportLimits::default();

    let json = load(Some("s.json"), &reference.to_json(), &limits).unwrap();
    // JSON may also name the image file instead of embedding its texels.
    let mut by_file = reference.clone();
    by_file.textures.insert(
        "t".into(),
        TextureDesc::File {
            path: "tex/t.png".into(),
        },
    );
    let json_file = load(
        None,
        &bundle(&[("s.json", &by_file.to_json()), ("tex/t.png", &png)]),
        &limits,
    )
    .unwrap();
    assert_eq!(json_file, reference, "the file decodes to the same texels");
    let obj = load(
        None,
        &bundle(&[
            ("s.obj", textured_obj().as_bytes()),
            ("m.mtl", b"newmtl m\nKd 1 1 1\nmap_Kd t.png\n"),
            ("t.png", &png),
        ]),
        &limits,
    )
    .unwrap();
    let gltf = load(Some("s.gltf"), textured_gltf().as_bytes(), &limits).unwrap();
    let usd = load(
        None,
        &bundle(&[("s.usda", spike_usda(true).as_bytes()), ("t.png", &png)]),
        &limits,
    )
    .unwrap();
    for (format, mut desc) in [("JSON", json), ("OBJ", obj), ("glTF", gltf), ("USD", usd)] {
        desc.camera = reference.camera.clone();
        assert!(
            desc.shapes.iter().all(|s| matches!(
                s,
                ShapeDesc::Mesh {
                    normals: Some(_),
                    uvs: Some(_),
                    ..
                }
            )),
            "{format}: {:?}",
            desc.shapes
        );
        assert_eq!(render(&desc), want, "{format}");
    }
}

#[test]
fn an_unresolved_texture_file_is_refused_naming_it() {
    let mut desc = textured_reference();
    desc.textures.insert(
        "t".into(),
        TextureDesc::File {
            path: "missing.png".into(),
        },
    );
    let err = load(Some("s.json"), &desc.to_json(), &ImportLimits::default()).unwrap_err();
    assert!(err.to_string().contains("missing.png"), "{err}");
    // Compiling it without the loader says what to do instead of rendering it untextured.
    let err = Scene::build(&desc).err().unwrap().to_string();
    assert!(
        err.contains("textures.t") && err.contains("import::load"),
        "{err}"
    );
    desc.textures.insert(
        "t".into(),
        TextureDesc::File {
            path: "../outside.png".into(),
        },
    );
    let err = load(Some("s.json"), &desc.to_json(), &ImportLimits::default()).unwrap_err();
    assert!(err.to_string().contains(".."), "{err}");
}
