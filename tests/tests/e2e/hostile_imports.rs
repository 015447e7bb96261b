//! Hostile scene uploads against a real coordinator process: files small
//! enough to upload in a blink that ask the importer for unbounded stack,
//! time or memory. Each is refused with its limit named, quickly, without
//! the memory it asks for, and the coordinator goes on serving (the next
//! upload gets its import slot). The coordinator runs as a child process,
//! so that a stack overflow, which aborts a process, or its peak memory
//! (`VmHWM`) are its own and not this test binary's.

use std::io::{Cursor, Write};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use farm_tests::{Api, ChildProcess};
use serde_json::Value;

/// The coordinator binary: this build's, or the one named by
/// `HOSTILE_IMPORTS_COORDINATOR` (how these attacks are replayed against
/// another build, such as one without the fixes).
fn coordinator_bin() -> String {
    std::env::var("HOSTILE_IMPORTS_COORDINATOR")
        .unwrap_or_else(|_| env!("CARGO_BIN_EXE_farm-test-coordinator").to_string())
}

/// A triangle: the valid upload that must succeed after a hostile one.
const TRIANGLE_OBJ: &[u8] = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";

/// Longest a refusal may take on a loaded two-core machine; the attacks
/// ran for minutes, or forever, before.
const QUICKLY: Duration = Duration::from_secs(30);

/// A coordinator process with `args` beyond its addresses and data directory.
async fn coordinator(args: &[&str]) -> Result<(ChildProcess, tempfile::TempDir)> {
    let dir = tempfile::tempdir()?;
    let data = dir.path().to_str().context("utf-8 path")?.to_string();
    let mut all = vec![
        "--http",
        "127.0.0.1:0",
        "--grpc",
        "127.0.0.1:0",
        "--data-dir",
        &data,
    ];
    all.extend_from_slice(args);
    let child = ChildProcess::coordinator(&coordinator_bin(), &all).await?;
    Ok((child, dir))
}

/// `POST /api/v1/scenes?name=…`: the status and the JSON body.
async fn upload(api: &Api, name: &str, bytes: Vec<u8>) -> Result<(u16, Value)> {
    let r = api
        .client()
        .post(api.url(&format!("/api/v1/scenes?name={name}")))
        .body(bytes)
        .send()
        .await
        .with_context(|| format!("uploading {name} (did the coordinator die?)"))?;
    let status = r.status().as_u16();
    Ok((status, r.json().await?))
}

/// Uploads `bytes`, expecting `status` with an error naming `names`.
async fn refused(api: &Api, name: &str, bytes: Vec<u8>, status: u16, names: &str) -> Result<()> {
    let (got, body) = upload(api, name, bytes).await?;
    let error = body["error"].as_str().unwrap_or_default();
    if got != status || !error.contains(names) {
        bail!("{name}: expected {status} naming `{names}`, got {got}: {body}");
    }
    Ok(())
}

/// The coordinator is alive and serving: `/healthz` answers and a valid
/// upload gets an import slot and is stored.
async fn still_serving(farm: &mut ChildProcess) -> Result<()> {
    if let Some(status) = farm.child.try_wait()? {
        bail!("the coordinator exited: {status}");
    }
    let api = Api::new(&farm.http);
    let health = api.client().get(api.url("/healthz")).send().await?;
    anyhow::ensure!(
        health.status().is_success(),
        "/healthz: {}",
        health.status()
    );
    let (status, body) = upload(&api, "triangle.obj", TRIANGLE_OBJ.to_vec()).await?;
    anyhow::ensure!(status == 201, "the next upload got {status}: {body}");
    Ok(())
}

/// The peak resident memory of process `pid` (`VmHWM`), in bytes.
fn peak_rss(pid: u32) -> Result<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .context("no VmHWM")?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()?;
    Ok(kb << 10)
}

/// USDA with `n` nested `def Xform` blocks (43 KB at 2 000).
fn nested_usda(n: usize) -> Vec<u8> {
    let mut s = String::from("#usda 1.0\n");
    for i in 0..n {
        s += &format!("def Xform \"x{i}\" {{\n");
    }
    s += &"}\n".repeat(n);
    s.into_bytes()
}

/// A glTF whose `depth` chained nodes each list the next as a child twice
/// (2^depth paths to the last node).
fn doubled_children_gltf(depth: usize) -> Vec<u8> {
    let nodes: Vec<String> = (0..depth)
        .map(|i| format!(r#"{{"children":[{0},{0}]}}"#, i + 1))
        .chain(std::iter::once("{}".to_string()))
        .collect();
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0]}}],"nodes":[{}]}}"#,
        nodes.join(",")
    )
    .into_bytes()
}

/// A bundle of a glTF like [`doubled_children_gltf`] whose last node holds
/// a mesh of `triangles` unindexed triangles, and the mesh's buffer.
fn doubled_children_mesh_bundle(depth: usize, triangles: usize) -> Result<Vec<u8>> {
    let mut nodes: Vec<String> = (0..depth)
        .map(|i| format!(r#"{{"children":[{0},{0}]}}"#, i + 1))
        .collect();
    nodes.push(r#"{"mesh":0}"#.into());
    let buffer: Vec<u8> = (0..triangles)
        .flat_map(|t| {
            let x = t as f32;
            [x, 0.0, 0.0, x + 1.0, 0.0, 0.0, x, 1.0, 0.0]
        })
        .flat_map(f32::to_le_bytes)
        .collect();
    let gltf = format!(
        r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0]}}],"nodes":[{}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}}}}]}}],
        "buffers":[{{"uri":"mesh.bin","byteLength":{len}}}],
        "bufferViews":[{{"buffer":0,"byteLength":{len}}}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":{count},"type":"VEC3","min":[0,0,0],"max":[{triangles},1,0]}}]}}"#,
        nodes.join(","),
        len = buffer.len(),
        count = 3 * triangles,
    );
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    for (name, data) in [("dag.gltf", gltf.as_bytes()), ("mesh.bin", &buffer)] {
        w.start_file(name, zip::write::SimpleFileOptions::default())?;
        w.write_all(data)?;
    }
    Ok(w.finish()?.into_inner())
}

fn zip_of(name: &str, data: &[u8], method: zip::CompressionMethod) -> Result<Vec<u8>> {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    w.start_file(
        name,
        zip::write::SimpleFileOptions::default()
            .compression_method(method)
            // The fastest deflate: the lying entry is 80 MiB to compress.
            .compression_level((method == zip::CompressionMethod::Deflated).then_some(1)),
    )?;
    w.write_all(data)?;
    Ok(w.finish()?.into_inner())
}

#[tokio::test]
async fn a_deeply_nested_usda_gets_422_and_the_coordinator_survives_it() -> Result<()> {
    // 2 000 levels overflowed the import thread's stack and aborted the
    // coordinator; 20 000 did as well, as did the same layer in a usdz.
    let (mut farm, _dir) = coordinator(&[]).await?;
    let api = Api::new(&farm.http);
    for n in [2_000, 20_000] {
        refused(&api, "deep.usda", nested_usda(n), 422, "max_depth").await?;
        still_serving(&mut farm).await?;
    }
    let usdz = zip_of(
        "deep.usda",
        &nested_usda(2_000),
        zip::CompressionMethod::Stored,
    )?;
    refused(&api, "deep.usdz", usdz, 422, "max_depth").await?;
    still_serving(&mut farm).await?;
    farm.kill().await
}

#[tokio::test]
async fn a_gltf_listing_each_child_twice_is_refused_quickly_and_frees_its_slot() -> Result<()> {
    // One import slot: a thread that kept it would make the next upload 503.
    let (mut farm, _dir) = coordinator(&["--max-concurrent-imports", "1"]).await?;
    let api = Api::new(&farm.http);
    let t = Instant::now();
    refused(
        &api,
        "dag.gltf",
        doubled_children_gltf(63),
        422,
        "max_nodes",
    )
    .await?;
    assert!(t.elapsed() < QUICKLY, "refused after {:?}", t.elapsed());
    still_serving(&mut farm).await?;
    farm.kill().await
}

#[tokio::test]
async fn an_import_past_its_deadline_is_stopped_and_the_next_upload_is_served() -> Result<()> {
    // Every count lifted, so only the clock can stop the 2^63-path walk.
    let (mut farm, _dir) = coordinator(&[
        "--max-concurrent-imports",
        "1",
        "--max-scene-nodes",
        &u64::MAX.to_string(),
        "--max-scene-import-seconds",
        "2",
    ])
    .await?;
    let api = Api::new(&farm.http);
    let t = Instant::now();
    refused(
        &api,
        "dag.gltf",
        doubled_children_gltf(63),
        422,
        "max_import_time",
    )
    .await?;
    assert!(t.elapsed() < QUICKLY, "refused after {:?}", t.elapsed());
    let t = Instant::now();
    still_serving(&mut farm).await?;
    assert!(
        t.elapsed() < QUICKLY,
        "the next upload waited {:?} for a slot",
        t.elapsed()
    );
    farm.kill().await
}

#[tokio::test]
async fn a_dag_gltf_is_refused_by_its_instanced_triangles_before_it_spends_memory() -> Result<()> {
    let (mut farm, _dir) = coordinator(&[]).await?;
    let api = Api::new(&farm.http);
    // 50 KB: 1 024 triangles under 2^15 paths, 33.5 M triangles
    // instanced; it reached 1.6 GB of resident memory before its 422.
    let gltf = doubled_children_mesh_bundle(15, 1024)?;
    assert!(gltf.len() < 64 << 10, "{} bytes", gltf.len());
    let pid = farm.child.id().context("no pid")?;
    let before = peak_rss(pid)?;
    refused(&api, "dag.zip", gltf, 422, "max_triangles").await?;
    let grown = peak_rss(pid)?.saturating_sub(before);
    assert!(grown < 64 << 20, "peak RSS grew by {} MiB", grown >> 20);
    still_serving(&mut farm).await?;
    farm.kill().await
}

#[tokio::test]
async fn a_zip_whose_entry_lies_about_its_size_gets_413_without_being_inflated() -> Result<()> {
    // 80 MiB that declares 1 000 bytes, against a 64 MiB bound: it used to
    // be inflated up to the bound before the 413.
    let (mut farm, _dir) = coordinator(&["--max-scene-uncompressed-bytes", "67108864"]).await?;
    let api = Api::new(&farm.http);
    let mut zip = zip_of(
        "scene.obj",
        &vec![b' '; 80 << 20],
        zip::CompressionMethod::Deflated,
    )?;
    let find = |zip: &[u8], magic: &[u8]| zip.windows(4).position(|w| w == magic);
    let local = find(&zip, b"PK\x03\x04").context("local header")?;
    zip[local + 22..local + 26].copy_from_slice(&1000u32.to_le_bytes());
    let central = find(&zip, b"PK\x01\x02").context("central directory")?;
    zip[central + 24..central + 28].copy_from_slice(&1000u32.to_le_bytes());
    assert!(zip.len() < 1 << 20, "{} bytes", zip.len());

    let pid = farm.child.id().context("no pid")?;
    let before = peak_rss(pid)?;
    refused(&api, "lie.zip", zip, 413, "declares").await?;
    let grown = peak_rss(pid)?.saturating_sub(before);
    assert!(grown < 32 << 20, "peak RSS grew by {} MiB", grown >> 20);
    still_serving(&mut farm).await?;
    farm.kill().await
}
