//! Scenes from real tools uploaded to a real coordinator over HTTP and
//! rendered by a real worker over gRPC: USD, OBJ + MTL in a zip bundle and
//! glTF (and a textured, smooth-shaded OBJ) render on the farm to the same bits as the core renders them
//! locally, and every malformed or oversized upload gets its own 4xx with
//! a message naming the file, the element or the limit, while the
//! coordinator keeps serving.

use std::io::{Cursor, Write};

use anyhow::{Result, bail};
use farm_core::import::{ImportLimits, load};
use farm_core::output::exr::{self, ExrMetadata};
use farm_core::render::{ImageJob, render_image};
use farm_core::scene::{Scene, content_hash};
use farm_tests::{Api, InProcessCoordinator, Render, assert_same_image};
use serde_json::Value;

const CORNELL_USDA: &[u8] = include_bytes!("../../../core/tests/fixtures/usd/cornell-box.usda");

const CUBE_OBJ: &str = "mtllib materials/box.mtl
v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1
usemtl red
f 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nf 4 8 7 3\nf 1 5 8 4
usemtl lamp
f 2 3 7 6
";
const CUBE_MTL: &str = "newmtl red\nKd 0.8 0.1 0.1\nnewmtl lamp\nKd 0.5 0.5 0.5\nKe 4 4 4\n";

/// A floor with texture coordinates and smooth normals, textured by `map_Kd`.
const TEXTURED_OBJ: &str = "mtllib m.mtl\nusemtl checker
v -1 0 1\nv 1 0 1\nv 1 0 -1\nv -1 0 -1
vt 0 0\nvt 2 0\nvt 2 2\nvt 0 2
vn 0.2 1 0\nvn -0.2 1 0\nvn 0 1 0.3\nvn 0 1 -0.3
f 1/1/1 2/2/2 3/3/3 4/4/4
";

/// A 2 × 2 checker PNG.
fn checker_png() -> Vec<u8> {
    let img = image::RgbImage::from_fn(2, 2, |x, y| {
        image::Rgb(if (x + y) % 2 == 0 {
            [230, 40, 40]
        } else {
            [40, 40, 230]
        })
    });
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn zip_of(entries: &[(&str, &[u8])], method: zip::CompressionMethod) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    for (name, data) in entries {
        w.start_file(
            *name,
            zip::write::SimpleFileOptions::default().compression_method(method),
        )
        .unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// `POST /api/v1/scenes?name=…`: the status and the JSON body.
async fn upload(api: &Api, name: &str, bytes: Vec<u8>) -> Result<(u16, Value)> {
    let r = api
        .client()
        .post(api.url(&format!("/api/v1/scenes?name={name}")))
        .body(bytes)
        .send()
        .await?;
    let status = r.status().as_u16();
    Ok((status, r.json().await?))
}

/// Uploads, expecting 201; returns the hash.
async fn upload_ok(api: &Api, name: &str, bytes: Vec<u8>) -> Result<String> {
    let (status, v) = upload(api, name, bytes).await?;
    if status != 201 {
        bail!("{name}: upload returned {status}: {v}");
    }
    Ok(v["hash"].as_str().unwrap_or_default().to_string())
}

/// The EXR the core alone renders from the same uploaded bytes.
async fn local_exr(bytes: Vec<u8>, render: Render) -> Result<Vec<u8>> {
    tokio::task::spawn_blocking(move || {
        let desc = load(None, &bytes, &ImportLimits::default())?;
        let scene = Scene::build(&desc)?;
        let settings = render.settings();
        let job = ImageJob {
            spp: render.spp,
            pass_spp: render.pass_spp,
            tile_size: render.tile_size,
        };
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
        let (sums, _) = pool.install(|| render_image(&scene, &settings, &job, &|_, _| {}));
        let meta = ExrMetadata {
            spp: render.spp,
            seed: render.seed,
            integrator: settings.integrator.name().to_string(),
            max_depth: render.max_depth,
            scene_hash: content_hash(&bytes),
            renderers: vec![farm_core::RENDERER.to_string()],
        };
        Ok(exr::encode(&sums, &meta)?)
    })
    .await?
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scenes_in_every_format_render_on_the_farm_to_the_local_bits() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| {
        c.local_workers = 1;
        c.local_worker_threads = 1;
    })
    .await?;
    let api = farm.api();
    let render = Render {
        width: 24,
        height: 24,
        spp: 8,
        pass_spp: 4,
        tile_size: 12,
        ..Render::small()
    };
    let gltf = r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":0}],
        "meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}],
        "buffers":[{"uri":"tri.bin","byteLength":36}],
        "bufferViews":[{"buffer":0,"byteLength":36}],
        "accessors":[{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}]}"#;
    let tri: Vec<u8> = [0f32, 0., 0., 1., 0., 0., 0., 1., 0.]
        .iter()
        .flat_map(|f| f.to_le_bytes())
        .collect();
    let uploads = [
        ("cornell-box.usda", CORNELL_USDA.to_vec()),
        (
            // A usdz is a zip whose first entry is the root layer.
            "cornell-box.usdz",
            zip_of(
                &[("cornell-box.usda", CORNELL_USDA)],
                zip::CompressionMethod::Stored,
            ),
        ),
        (
            "cube.zip",
            zip_of(
                &[
                    ("cube.obj", CUBE_OBJ.as_bytes()),
                    ("materials/box.mtl", CUBE_MTL.as_bytes()),
                ],
                zip::CompressionMethod::Deflated,
            ),
        ),
        (
            "tri.zip",
            zip_of(
                &[("tri.bin", &tri), ("tri.gltf", gltf.as_bytes())],
                zip::CompressionMethod::Stored,
            ),
        ),
        (
            "textured.zip",
            zip_of(
                &[
                    ("floor.obj", TEXTURED_OBJ.as_bytes()),
                    (
                        "m.mtl",
                        b"newmtl checker\nKd 1 1 1\nmap_Kd tex/checker.png\n",
                    ),
                    ("tex/checker.png", &checker_png()),
                ],
                zip::CompressionMethod::Deflated,
            ),
        ),
    ];
    for (name, bytes) in uploads {
        let hash = upload_ok(&api, name, bytes.clone()).await?;
        assert_eq!(
            hash,
            content_hash(&bytes),
            "{name}: the hash covers every uploaded byte"
        );
        let mut body = render.job_body();
        body["scene"] = hash.into();
        let job = api.submit(&body).await?;
        let id = job["id"].as_str().unwrap_or_default().to_string();
        api.wait_done(&id).await?;
        let farm_exr = api.exr(&id).await?;
        assert_same_image(&farm_exr, &local_exr(bytes, render.clone()).await?)
            .map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
    }
    farm.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_and_oversized_uploads_get_a_specific_4xx_and_the_farm_keeps_serving()
-> Result<()> {
    let farm = InProcessCoordinator::start(|c| {
        c.max_scene_bytes = 8 << 20;
        c.scene_limits.max_uncompressed_bytes = 1 << 20;
        c.scene_limits.max_triangles = 1000;
        c.scene_limits.max_entries = 16;
        c.scene_limits.max_texture_dimension = 64;
    })
    .await?;
    let api = farm.api();
    let textured = |png: &[u8]| {
        zip_of(
            &[
                ("floor.obj", TEXTURED_OBJ.as_bytes()),
                ("m.mtl", b"newmtl checker\nmap_Kd tex/checker.png\n"),
                ("tex/checker.png", png),
            ],
            zip::CompressionMethod::Stored,
        )
    };
    let truncated_png = {
        let png = checker_png();
        png[..png.len() / 2].to_vec()
    };
    let wide_png = {
        let mut out = Cursor::new(Vec::new());
        image::RgbImage::new(65, 1)
            .write_to(&mut out, image::ImageFormat::Png)
            .unwrap();
        out.into_inner()
    };
    let usd_mesh = |counts: &str, indices: &str| {
        format!(
            "#usda 1.0\ndef Mesh \"wall\" {{\n int[] faceVertexCounts = [{counts}]\n int[] faceVertexIndices = [{indices}]\n point3f[] points = [(0,0,0), (1,0,0), (0,1,0)]\n}}\n"
        )
        .into_bytes()
    };
    let many_triangles = {
        let mut s = String::from("v 0 0 0\nv 1 0 0\nv 0 1 0\n");
        for _ in 0..1001 {
            s += "f 1 2 3\n";
        }
        s.into_bytes()
    };
    let glb = {
        let mut b = b"glTF\x02\x00\x00\x00".to_vec();
        b.extend_from_slice(&1000u32.to_le_bytes());
        b
    };
    let names: Vec<String> = (0..17).map(|i| format!("f{i}.bin")).collect();
    let many_entries: Vec<(&str, &[u8])> = names.iter().map(|n| (n.as_str(), &b""[..])).collect();
    // (file name, bytes, status, what the message must name)
    let cases: Vec<(&str, Vec<u8>, u16, &str)> = vec![
        ("truncated.glb", glb, 422, "truncated.glb"),
        ("half.usda", CORNELL_USDA[..CORNELL_USDA.len() / 2].to_vec(), 422, "half.usda"),
        ("wall.usda", usd_mesh("3", "0, 1, 9"), 422, "faceVertexIndices[2] = 9"),
        ("huge.usda", usd_mesh("2000000000", "0, 1, 2"), 422, "sum to 2000000000"),
        (
            "nan.usda",
            b"#usda 1.0\ndef Xform \"x\" {\n double3 xformOp:translate = (nan, 0, 0)\n uniform token[] xformOpOrder = [\"xformOp:translate\"]\n}\n".to_vec(),
            422,
            "/x",
        ),
        ("bad.obj", b"v 0 0 0\nv 1 0 0\nf 1 2 9\n".to_vec(), 422, "bad.obj"),
        ("dense.obj", many_triangles, 422, "max_triangles"),
        (
            "lonely.obj",
            b"mtllib box.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".to_vec(),
            422,
            "box.mtl",
        ),
        (
            "escape.zip",
            zip_of(
                &[("scene.obj", b"mtllib ../box.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")],
                zip::CompressionMethod::Stored,
            ),
            422,
            "../box.mtl",
        ),
        (
            "traversal.zip",
            zip_of(&[("../../etc/cron.d/x", b"boom")], zip::CompressionMethod::Stored),
            422,
            "../../etc/cron.d/x",
        ),
        (
            "bomb.zip",
            zip_of(&[("zeros.obj", &vec![b' '; 4 << 20])], zip::CompressionMethod::Deflated),
            422,
            "max_compression_ratio",
        ),
        (
            "big.zip",
            zip_of(&[("big.bin", &vec![7u8; 2 << 20])], zip::CompressionMethod::Stored),
            413,
            "max_uncompressed_bytes",
        ),
        (
            "crowd.zip",
            zip_of(&many_entries, zip::CompressionMethod::Stored),
            422,
            "max_entries",
        ),
        ("noise.bin", vec![0xff, 0xfe, 0x00, 0x80], 422, "not a scene"),
        ("badtex.zip", textured(&truncated_png), 422, "tex/checker.png"),
        ("widetex.zip", textured(&wide_png), 422, "max_texture_dimension"),
        (
            "texels.json",
            br#"{"format":1,"camera":{"position":[0,0,3],"look_at":[0,0,0],"fov_y_degrees":40},
                "materials":{"m":{"type":"diffuse-texture","texture":"t"}},
                "textures":{"t":{"type":"rgb8","width":2,"height":2,"data":"AAAA"}},
                "shapes":[{"type":"sphere","center":[0,0,0],"radius":1,"material":"m"}]}"#
                .to_vec(),
            422,
            "textures.t.data`: holds 3 values",
        ),
    ];
    for (name, bytes, status, names_it) in cases {
        let (got, body) = upload(&api, name, bytes).await?;
        let message = body["error"].as_str().unwrap_or_default();
        assert_eq!(got, status, "{name}: {message}");
        assert!(
            message.contains(names_it),
            "{name}: `{message}` should name `{names_it}`"
        );
    }
    // Still serving, and still storing good scenes.
    let health = api.client().get(api.url("/healthz")).send().await?;
    assert!(health.status().is_success());
    upload_ok(&api, "cornell-box.usda", CORNELL_USDA.to_vec()).await?;
    farm.stop().await?;

    // Over the upload size itself: refused before it is read. (Small, so
    // the whole body fits in the socket buffers before the 413 comes back.)
    let small = InProcessCoordinator::start(|c| c.max_scene_bytes = 16 << 10).await?;
    let (got, body) = upload(&small.api(), "huge.obj", vec![b'#'; 20 << 10]).await?;
    assert_eq!(got, 413, "{body}");
    small.stop().await
}
