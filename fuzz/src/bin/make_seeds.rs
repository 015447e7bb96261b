//! Writes the seed corpora, `make_seeds REPO OUT`: `OUT/TARGET/` for every
//! target, from the repository's own scenes (the USD conformance scene, the
//! built-in scenes, the scene-format example) and the scene files its
//! tests write (raw string literals in `core/tests/*.rs`), plus a textured
//! mesh in every format and each as a bundle with its references. A seed
//! that is not an input of a target is left out of that target's corpus.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use base64::Engine;
use farm_core::import::SceneFormat;
use farm_fuzz::{Target, materialise, zip_files};

/// The textured test mesh of `core/tests/import.rs`: a spike over a floor.
const POSITIONS: [[f32; 3]; 8] = [
    [-1.0, 0.0, -1.0],
    [1.0, 0.0, -1.0],
    [1.0, 0.0, 1.0],
    [-1.0, 0.0, 1.0],
    [0.0, 1.2, 0.0],
    [-0.5, 0.0, -0.5],
    [0.5, 0.0, -0.5],
    [0.0, 0.0, 0.5],
];
const NORMALS: [[f32; 3]; 8] = [[0.0, 1.0, 0.0]; 8];
const UVS: [[f32; 2]; 8] = [
    [0.0, 0.0],
    [1.0, 0.0],
    [1.0, 1.0],
    [0.0, 1.0],
    [0.5, 0.5],
    [0.25, 0.25],
    [0.75, 0.25],
    [0.5, 0.75],
];
const TRIANGLES: [[u32; 3]; 5] = [[0, 2, 1], [0, 3, 2], [5, 7, 4], [7, 6, 4], [6, 5, 4]];

/// Seeds by name; a multi-file seed is written in `split_files`' format.
type Seeds = BTreeMap<String, Vec<u8>>;

fn main() {
    let args: Vec<PathBuf> = std::env::args().skip(1).map(PathBuf::from).collect();
    let [repo, out] = args.as_slice() else {
        eprintln!("usage: make_seeds REPO OUT");
        std::process::exit(2);
    };
    let mut seeds = Seeds::new();
    repository_scenes(repo, &mut seeds);
    test_literals(repo, &mut seeds);
    textured_mesh(&mut seeds);
    usd_binaries(&mut seeds);
    for target in Target::ALL {
        let dir = out.join(target.name());
        std::fs::create_dir_all(&dir).expect("create the corpus directory");
        let mut kept = 0;
        for (name, data) in &seeds {
            // A multi-file seed is, for a target of single files, the
            // bundle it packs into (a zip: only `load` and `zip` take it).
            let seed = if name.ends_with(".files") && !target.is_multi_file() {
                materialise(Target::Bundle, data)
            } else {
                Some(data.clone())
            };
            if let Some(seed) = seed
                && materialise(target, &seed).is_some()
            {
                std::fs::write(dir.join(name), seed).expect("write a seed");
                kept += 1;
            }
        }
        println!("{}: {kept} seeds", target.name());
    }
}

fn multi_file(files: &[(&str, &[u8])]) -> Vec<u8> {
    let mut out = Vec::new();
    for (i, (name, data)) in files.iter().enumerate() {
        if i > 0 {
            out.push(b'\n');
        }
        out.extend_from_slice(format!("@@ {name}\n").as_bytes());
        out.extend_from_slice(data);
    }
    out
}

fn as_zip(files: &[(&str, &[u8])]) -> Vec<u8> {
    let files: Vec<(String, &[u8])> = files.iter().map(|(n, d)| (n.to_string(), *d)).collect();
    zip_files(&files).expect("zip the seed")
}

/// The USD conformance scene, the built-in scenes and the format's example.
fn repository_scenes(repo: &Path, seeds: &mut Seeds) {
    let cornell = std::fs::read(repo.join("core/tests/fixtures/usd/cornell-box.usda"))
        .expect("the Cornell box USD fixture");
    seeds.insert("cornell-box.usda".into(), cornell.clone());
    let shared = repo.join("../shared/scenes/usd/cornell-box.usda");
    if let Ok(shared) = std::fs::read(shared)
        && shared != cornell
    {
        seeds.insert("shared-cornell-box.usda".into(), shared);
    }
    for name in farm_core::scene::BUILTIN_NAMES {
        let json = farm_core::SceneDesc::builtin(name).unwrap().to_json();
        seeds.insert(format!("builtin-{name}.json"), json);
    }
    let doc = std::fs::read_to_string(repo.join("docs/scene-format.md")).unwrap_or_default();
    for (i, block) in doc.split("```json\n").skip(1).enumerate() {
        let json = block.split("```").next().unwrap_or_default();
        seeds.insert(format!("scene-format-{i}.json"), json.as_bytes().to_vec());
    }
}

/// The scene files the core's tests write: raw string literals that are
/// a scene of some format (with `format!`'s braces unescaped and its
/// placeholders made numbers, which may leave a scene invalid: still a seed).
fn test_literals(repo: &Path, seeds: &mut Seeds) {
    let mut tests: Vec<PathBuf> = std::fs::read_dir(repo.join("core/tests"))
        .expect("core/tests")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "rs"))
        .collect();
    tests.sort();
    for path in tests {
        let source = std::fs::read_to_string(&path).unwrap();
        let stem = path.file_stem().unwrap().to_string_lossy().to_string();
        let mut rest = source.as_str();
        let mut i = 0;
        while let Some(start) = rest.find("r#\"") {
            let before = rest[..start].trim_end();
            let body_start = start + 3;
            let Some(len) = rest[body_start..].find("\"#") else {
                break;
            };
            let mut text = rest[body_start..body_start + len].to_string();
            rest = &rest[body_start + len + 2..];
            if before.ends_with("format!(") {
                text = unformat(&text);
            }
            let format = SceneFormat::detect(text.as_bytes());
            let ext = match format {
                Some(SceneFormat::Usda) => "usda",
                Some(SceneFormat::Gltf) => "gltf",
                Some(SceneFormat::Json) => "json",
                // OBJ is "any other text": keep only what has OBJ statements.
                Some(SceneFormat::Obj) if text.contains("\nf ") || text.starts_with("v ") => {
                    "obj"
                }
                _ => continue,
            };
            seeds.insert(format!("test-{stem}-{i}.{ext}"), text.into_bytes());
            i += 1;
        }
    }
}

/// `format!` text as it would print: `{{`/`}}` unescaped, `{…}` made `1`.
fn unformat(text: &str) -> String {
    let mut out = String::new();
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '{' if chars.peek() == Some(&'{') => {
                chars.next();
                out.push('{');
            }
            '}' if chars.peek() == Some(&'}') => {
                chars.next();
                out.push('}');
            }
            '{' => {
                for c in chars.by_ref() {
                    if c == '}' {
                        break;
                    }
                }
                out.push('1');
            }
            c => out.push(c),
        }
    }
    out
}

/// 2 × 2 sRGB texels as a PNG.
fn texture_png() -> Vec<u8> {
    let texels = vec![200, 30, 30, 30, 200, 30, 30, 30, 200, 230, 230, 230];
    let img = image::RgbImage::from_raw(2, 2, texels).unwrap();
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn mesh_buffer() -> Vec<u8> {
    let mut buffer = Vec::new();
    for c in POSITIONS.iter().chain(&NORMALS).flatten() {
        buffer.extend_from_slice(&c.to_le_bytes());
    }
    for [u, v] in UVS {
        buffer.extend_from_slice(&u.to_le_bytes());
        buffer.extend_from_slice(&(1.0 - v).to_le_bytes());
    }
    for i in TRIANGLES.iter().flatten() {
        buffer.extend_from_slice(&i.to_le_bytes());
    }
    buffer
}

/// A textured glTF document whose buffer is `buffer_uri` (`None`: the GLB
/// chunk) and image `image_uri` (`None`: a buffer view after the mesh).
fn gltf_json(buffer_uri: Option<&str>, image: Result<&str, usize>, len: usize) -> String {
    let buffer = match buffer_uri {
        Some(uri) => format!(r#"{{"uri":"{uri}","byteLength":{len}}}"#),
        None => format!(r#"{{"byteLength":{len}}}"#),
    };
    let (image, image_view) = match image {
        Ok(uri) => (format!(r#"{{"uri":"{uri}"}}"#), String::new()),
        Err(png_len) => (
            r#"{"bufferView":4,"mimeType":"image/png"}"#.to_string(),
            format!(r#",{{"buffer":0,"byteOffset":316,"byteLength":{png_len}}}"#),
        ),
    };
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0,1]}}],
"nodes":[{{"mesh":0,"children":[2],"rotation":[0,0,0,1]}},{{"extensions":{{"KHR_lights_punctual":{{"light":0}}}},"translation":[0,2,0]}},{{"camera":0,"translation":[0,1,4]}}],
"cameras":[{{"type":"perspective","perspective":{{"yfov":0.7,"znear":0.01,"aspectRatio":1.5}}}}],
"extensionsUsed":["KHR_lights_punctual","KHR_materials_emissive_strength"],
"extensions":{{"KHR_lights_punctual":{{"lights":[{{"type":"spot","intensity":4,"color":[1,1,1],"spot":{{"innerConeAngle":0.17,"outerConeAngle":0.35}}}}]}}}},
"materials":[{{"name":"m","pbrMetallicRoughness":{{"baseColorFactor":[1,1,1,1],"metallicFactor":0,"baseColorTexture":{{"index":0}}}},"emissiveFactor":[0,0,0],"extensions":{{"KHR_materials_emissive_strength":{{"emissiveStrength":1}}}}}}],
"textures":[{{"source":0}}],"images":[{image}],
"meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"NORMAL":1,"TEXCOORD_0":2}},"indices":3,"material":0}}]}}],
"buffers":[{buffer}],
"bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":96}},{{"buffer":0,"byteOffset":96,"byteLength":96}},
{{"buffer":0,"byteOffset":192,"byteLength":64}},{{"buffer":0,"byteOffset":256,"byteLength":60}}{image_view}],
"accessors":[{{"bufferView":0,"componentType":5126,"count":8,"type":"VEC3","min":[-1,0,-1],"max":[1,1.2,1]}},
{{"bufferView":1,"componentType":5126,"count":8,"type":"VEC3"}},
{{"bufferView":2,"componentType":5126,"count":8,"type":"VEC2"}},
{{"bufferView":3,"componentType":5125,"count":15,"type":"SCALAR"}}]}}"#
    )
}

/// A GLB container of `json` and the binary chunk `bin`.
fn glb(json: &str, bin: &[u8]) -> Vec<u8> {
    let mut json = json.as_bytes().to_vec();
    while json.len() % 4 != 0 {
        json.push(b' ');
    }
    let mut bin = bin.to_vec();
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::new();
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin);
    out
}

/// The textured spike in every format, alone and with its references.
fn textured_mesh(seeds: &mut Seeds) {
    let png = texture_png();
    let b64 = |b: &[u8]| base64::engine::general_purpose::STANDARD.encode(b);
    let buffer = mesh_buffer();

    // glTF: data URIs, external files, and GLB with the image in the chunk.
    let data_uri = format!("data:application/octet-stream;base64,{}", b64(&buffer));
    let png_uri = format!("data:image/png;base64,{}", b64(&png));
    let inline = gltf_json(Some(&data_uri), Ok(&png_uri), buffer.len());
    seeds.insert("spike.gltf".into(), inline.clone().into_bytes());
    let external = gltf_json(Some("spike.bin"), Ok("t%20x.png"), buffer.len());
    seeds.insert(
        "spike-external-gltf.files".into(),
        multi_file(&[
            ("spike.gltf", external.as_bytes()),
            ("spike.bin", &buffer),
            ("t x.png", &png),
        ]),
    );
    let mut bin = buffer.clone();
    bin.extend_from_slice(&png);
    let chunked = gltf_json(None, Err(png.len()), bin.len());
    seeds.insert("spike.glb".into(), glb(&chunked, &bin));
    seeds.insert(
        "spike-external-glb.files".into(),
        multi_file(&[
            ("spike.glb", &glb(&external, &[])),
            ("spike.bin", &buffer),
            ("t x.png", &png),
        ]),
    );

    // OBJ with its MTL and texture.
    let mut obj = String::from("# spike\nmtllib m.mtl\no spike\ng floor\ns 1\nusemtl m\n");
    for p in POSITIONS {
        obj += &format!("v {} {} {}\n", p[0], p[1], p[2]);
    }
    for t in UVS {
        obj += &format!("vt {} {}\n", t[0], t[1]);
    }
    for n in NORMALS {
        obj += &format!("vn {} {} {}\n", n[0], n[1], n[2]);
    }
    for t in TRIANGLES {
        let v = t.map(|i| i + 1);
        obj += &format!("f {0}/{0}/{0} {1}/{1}/{1} {2}/{2}/{2}\n", v[0], v[1], v[2]);
    }
    obj += "usemtl lamp\nf -1 -2 -3 -4\n";
    let mtl = "newmtl m\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\nNs 10\nd 1\nillum 2\nmap_Kd t.png\n\
               newmtl lamp\nKd 0.1 0.1 0.1\nKe 4 4 4\nNi 1.5\nTf 1 1 1\n";
    seeds.insert("spike.obj".into(), obj.clone().into_bytes());
    seeds.insert(
        "spike-obj.files".into(),
        multi_file(&[("s.obj", obj.as_bytes()), ("m.mtl", mtl.as_bytes()), ("t.png", &png)]),
    );

    // Our JSON with a texture file next to it.
    let json = format!(
        r#"{{"format":1,"camera":{{"position":[0,1,4],"look_at":[0,0.5,0],"up":[0,1,0],"fov_y_degrees":40}},
"materials":{{"m":{{"type":"diffuse-texture","texture":"t","scale":[1,1,1]}}}},
"textures":{{"t":{{"type":"file","path":"tex/t.png"}},"env":{{"type":"rgb8","width":1,"height":1,"data":"{env}"}}}},
"shapes":[{{"type":"mesh","positions":{positions:?},"triangles":{triangles:?},"normals":{normals:?},"uvs":{uvs:?},"material":"m"}}],
"lights":[{{"type":"environment-map","texture":"env","scale":1}},{{"type":"spot","position":[0,2,0],"direction":[0,-1,0],"intensity":[4,4,4],"inner_angle_degrees":10,"outer_angle_degrees":20}}]}}"#,
        env = b64(&[255, 255, 255]),
        positions = POSITIONS,
        triangles = TRIANGLES,
        normals = NORMALS,
        uvs = UVS,
    );
    seeds.insert(
        "spike-json.files".into(),
        multi_file(&[("scene.json", json.as_bytes()), ("tex/t.png", &png)]),
    );

    // USD: the spike textured, and a stage that composes layers.
    let list = |items: Vec<String>| items.join(", ");
    let triple = |v: &[f32; 3]| format!("({}, {}, {})", v[0], v[1], v[2]);
    let usda = format!(
        r#"#usda 1.0
(
    defaultPrim = "spike"
    upAxis = "Y"
    metersPerUnit = 1
)
def Xform "spike" (kind = "component")
{{
    double3 xformOp:translate = (0, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
    def Mesh "mesh" (prepend apiSchemas = ["MaterialBindingAPI"])
    {{
        int[] faceVertexCounts = [{counts}]
        int[] faceVertexIndices = [{indices}]
        point3f[] points = [{points}]
        normal3f[] normals = [{normals}] (interpolation = "vertex")
        texCoord2f[] primvars:st = [{st}] (interpolation = "vertex")
        uniform token subdivisionScheme = "none"
        rel material:binding = </spike/m>
    }}
    def Material "m"
    {{
        token outputs:surface.connect = </spike/m/surface.outputs:surface>
        def Shader "surface"
        {{
            uniform token info:id = "UsdPreviewSurface"
            color3f inputs:diffuseColor.connect = </spike/m/tex.outputs:rgb>
            float inputs:roughness = 0.5
            float inputs:metallic = 0
            token outputs:surface
        }}
        def Shader "tex"
        {{
            uniform token info:id = "UsdUVTexture"
            asset inputs:file = @t.png@
            float3 outputs:rgb
        }}
    }}
}}
def SphereLight "lamp" {{ float inputs:intensity = 10 float inputs:radius = 0.1 }}
def Camera "camera" {{ double3 xformOp:translate = (0, 1, 4) uniform token[] xformOpOrder = ["xformOp:translate"] }}
"#,
        counts = list(TRIANGLES.iter().map(|_| "3".to_string()).collect()),
        indices = list(TRIANGLES.iter().flatten().map(|i| i.to_string()).collect()),
        points = list(POSITIONS.iter().map(triple).collect()),
        normals = list(NORMALS.iter().map(triple).collect()),
        st = list(UVS.iter().map(|t| format!("({}, {})", t[0], t[1])).collect()),
    );
    seeds.insert("spike.usda".into(), usda.clone().into_bytes());
    seeds.insert(
        "spike-usd.files".into(),
        multi_file(&[("spike.usda", usda.as_bytes()), ("t.png", &png)]),
    );
    let composed = r#"#usda 1.0
(
    subLayers = [@lights.usda@]
)
def Xform "a" (references = @spike.usda@) { double3 xformOp:translate = (2, 0, 0) uniform token[] xformOpOrder = ["xformOp:translate"] }
def Xform "b" (payload = @spike.usda@</spike>) {}
def Xform "c" (instanceable = true references = </a>) {}
over "a" { token visibility = "inherited" }
"#;
    let lights = "#usda 1.0\ndef DomeLight \"dome\" { float inputs:intensity = 0.5 }\n\
                  def DistantLight \"sun\" { float inputs:intensity = 2 float inputs:angle = 1 }\n\
                  def RectLight \"rect\" { float inputs:width = 1 float inputs:height = 1 }\n\
                  def DiskLight \"disk\" { float inputs:radius = 0.5 }\n";
    seeds.insert(
        "composed-usd.files".into(),
        multi_file(&[
            ("stage.usda", composed.as_bytes()),
            ("lights.usda", lights.as_bytes()),
            ("spike.usda", usda.as_bytes()),
            ("t.png", &png),
        ]),
    );

    // Raw zips, deflated as `render` writes bundles.
    let deflated = |files: &[(&str, &[u8])]| {
        let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated);
        for (name, data) in files {
            w.start_file(*name, options).unwrap();
            std::io::Write::write_all(&mut w, data).unwrap();
        }
        w.finish().unwrap().into_inner()
    };
    seeds.insert(
        "spike-obj.zip".into(),
        deflated(&[("s.obj", obj.as_bytes()), ("m.mtl", mtl.as_bytes()), ("t.png", &png)]),
    );
    seeds.insert(
        "spike-gltf.zip".into(),
        as_zip(&[
            ("spike.gltf", external.as_bytes()),
            ("spike.bin", &buffer),
            ("t x.png", &png),
        ]),
    );
    seeds.insert(
        "spike-json.zip".into(),
        deflated(&[("scene.json", json.as_bytes()), ("tex/t.png", &png)]),
    );
    seeds.insert(
        "composed-usd.zip".into(),
        as_zip(&[
            ("stage.usda", composed.as_bytes()),
            ("lights.usda", lights.as_bytes()),
            ("spike.usda", usda.as_bytes()),
            ("t.png", &png),
        ]),
    );
}

/// Binary crate layers and usdz packages written by `openusd` itself from
/// every text layer that it parses.
fn usd_binaries(seeds: &mut Seeds) {
    let text: Vec<(String, Vec<u8>)> = seeds
        .iter()
        .filter(|(name, _)| name.ends_with(".usda"))
        .map(|(n, d)| (n.clone(), d.clone()))
        .collect();
    for (name, data) in text {
        let Ok(text) = std::str::from_utf8(&data) else {
            continue;
        };
        let Ok(layer) = openusd::usda::parse(text) else {
            continue;
        };
        let mut usdc = std::io::Cursor::new(Vec::new());
        if openusd::usdc::CrateWriter::write(&layer, &mut usdc).is_err() {
            continue;
        }
        let usdc = usdc.into_inner();
        let stem = name.trim_end_matches(".usda");
        let mut usdz = openusd::usdz::ArchiveWriter::new(std::io::Cursor::new(Vec::new()));
        if usdz.add_layer(&format!("{stem}.usdc"), &usdc).is_ok()
            && let Ok(usdz) = usdz.finish()
        {
            seeds.insert(format!("{stem}.usdz"), usdz.into_inner());
        }
        seeds.insert(
            format!("{stem}-usdc.files"),
            multi_file(&[(&format!("{stem}.usdc"), &usdc)]),
        );
        seeds.insert(format!("{stem}.usdc"), usdc);
    }
}
