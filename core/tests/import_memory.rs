//! Memory that a refused import allocated, measured by a counting global
//! allocator: a scene refused by a limit is refused before it spends what
//! the limit guards. Its own test binary with one test, so that nothing
//! else allocates while the peak is measured.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::{Cursor, Write};
use std::sync::atomic::{AtomicUsize, Ordering};

use base64::Engine;
use farm_core::import::{ImportError, ImportLimits, Limit, load};

/// The system allocator, keeping the bytes live now and their peak.
struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded unchanged to the system allocator.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(live, Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The most bytes live at once while `f` runs, beyond those live before.
fn peak_during<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let before = LIVE.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let out = f();
    (out, PEAK.load(Ordering::Relaxed) - before)
}

fn limit_of(r: Result<farm_core::scene::SceneDesc, ImportError>) -> Limit {
    match r {
        Err(ImportError::Limit { limit, .. }) => limit,
        other => panic!("{other:?}"),
    }
}

/// A chain of `depth` nodes each listing the next twice, the last holding
/// a mesh of `triangles` unindexed triangles (about 48 bytes of base64 each).
fn dag_gltf(depth: usize, triangles: usize) -> Vec<u8> {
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
    let data = base64::engine::general_purpose::STANDARD.encode(&buffer);
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0]}}],"nodes":[{}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}}}}]}}],
        "buffers":[{{"uri":"data:application/octet-stream;base64,{data}","byteLength":{len}}}],
        "bufferViews":[{{"buffer":0,"byteLength":{len}}}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":{count},"type":"VEC3","min":[0,0,0],"max":[{triangles},1,0]}}]}}"#,
        nodes.join(","),
        len = buffer.len(),
        count = 3 * triangles,
    )
    .into_bytes()
}

#[test]
fn refused_scenes_allocate_little_of_what_they_ask_for() {
    const BOUND: usize = 16 << 20;

    // A 50 KB glTF: 1024 triangles under a depth-15 DAG, 33.5 M triangles
    // instanced (about 1.6 GB of scene description if it were built).
    let gltf = dag_gltf(15, 1024);
    assert!(gltf.len() < 64 << 10, "{} bytes", gltf.len());
    let (limit, peak) =
        peak_during(|| limit_of(load(Some("dag.gltf"), &gltf, &ImportLimits::default())));
    assert_eq!(limit, Limit::Triangles);
    assert!(peak < BOUND, "the refused glTF allocated {peak} bytes");

    // A zip whose one entry inflates to 64 MiB while declaring 1000 bytes.
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    w.start_file(
        "scene.obj",
        zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated),
    )
    .unwrap();
    w.write_all(&vec![b' '; 64 << 20]).unwrap();
    let mut zip = w.finish().unwrap().into_inner();
    let find = |zip: &[u8], magic: &[u8]| zip.windows(4).position(|w| w == magic).unwrap();
    let local = find(&zip, b"PK\x03\x04");
    zip[local + 22..local + 26].copy_from_slice(&1000u32.to_le_bytes());
    let central = find(&zip, b"PK\x01\x02");
    zip[central + 24..central + 28].copy_from_slice(&1000u32.to_le_bytes());
    let (limit, peak) =
        peak_during(|| limit_of(load(Some("lie.zip"), &zip, &ImportLimits::default())));
    assert_eq!(limit, Limit::UncompressedBytes);
    assert!(peak < BOUND, "the lying zip allocated {peak} bytes");
}
