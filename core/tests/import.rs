//! The same geometry written as JSON, OBJ, glTF and USD renders to the same bits:
//! importers map onto the one scene model, nothing renders differently
//! because of the format it came from.

use base64::Engine;
use farm_core::import::{ImportLimits, gltf, load, obj};
use farm_core::scene::{LightDesc, MaterialDesc, ShapeDesc};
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

fn as_usda() -> String {
    let list = |items: Vec<String>| items.join(", ");
    let points = list(
        POSITIONS
            .iter()
            .map(|p| format!("({}, {}, {})", p[0], p[1], p[2]))
            .collect(),
    );
    let indices = list(TRIANGLES.iter().flatten().map(|i| i.to_string()).collect());
    let counts = list(TRIANGLES.iter().map(|_| "3".to_string()).collect());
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
    rel material:binding = </m>
}}
def Material "m"
{{
    token outputs:surface.connect = </m/s.outputs:surface>
    def Shader "s"
    {{
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor = (0.7, 0.6, 0.3)
        token outputs:surface
    }}
}}
def DomeLight "sky" {{ float inputs:intensity = 1 }}
"#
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
        as_usda().as_bytes(),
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
