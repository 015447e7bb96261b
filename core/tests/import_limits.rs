//! Hostile scenes against the import limits: each is refused by the limit
//! that names it, while it is read and before the work or memory it asks
//! for is spent, and on a thread whose stack could not hold the recursion
//! a deep file would otherwise cause.

use std::io::{Cursor, Write};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use base64::Engine;
use farm_core::import::{
    IMPORT_STACK_BYTES, ImportBudget, ImportError, ImportLimits, Limit, MAX_DEPTH, load, load_with,
};

/// The limit an import was refused by (panics on success or another error).
fn refused_by(result: Result<farm_core::scene::SceneDesc, ImportError>) -> (Limit, String) {
    match result {
        Err(ImportError::Limit { limit, message, .. }) => (limit, message),
        Err(e) => panic!("refused, but not by a limit: {e}"),
        Ok(_) => panic!("imported"),
    }
}

/// USDA with `n` nested Xforms, a triangle in the innermost.
fn nested_usda(n: usize) -> String {
    let mut s = String::from("#usda 1.0\n");
    for i in 0..n {
        s += &format!("def Xform \"x{i}\" {{\n");
    }
    s += "def Mesh \"m\" {\n point3f[] points = [(0,0,0),(1,0,0),(0,1,0)]\n int[] faceVertexCounts = [3]\n int[] faceVertexIndices = [0,1,2]\n}\n";
    s += &"}\n".repeat(n);
    s
}

fn zip_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    for (name, data) in entries {
        w.start_file(*name, zip::write::SimpleFileOptions::default())
            .unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// A glTF whose nodes form a chain `depth` long in which every node lists
/// the next as a child twice: 2^depth paths to the last node, which holds
/// a `triangles`-triangle mesh when `triangles` > 0.
fn doubled_children_gltf(depth: usize, triangles: usize) -> Vec<u8> {
    let mut nodes: Vec<String> = (0..depth)
        .map(|i| format!(r#"{{"children":[{0},{0}]}}"#, i + 1))
        .collect();
    let mut rest = String::new();
    if triangles > 0 {
        nodes.push(r#"{"mesh":0}"#.into());
        let mut buffer = Vec::new();
        for t in 0..triangles {
            let x = t as f32;
            for p in [[x, 0.0, 0.0], [x + 1.0, 0.0, 0.0], [x, 1.0, 0.0]] {
                for c in p {
                    buffer.extend_from_slice(&f32::to_le_bytes(c));
                }
            }
        }
        let data = base64::engine::general_purpose::STANDARD.encode(&buffer);
        rest = format!(
            r#","meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}}}}]}}],
            "buffers":[{{"uri":"data:application/octet-stream;base64,{data}","byteLength":{len}}}],
            "bufferViews":[{{"buffer":0,"byteLength":{len}}}],
            "accessors":[{{"bufferView":0,"componentType":5126,"count":{count},"type":"VEC3","min":[0,0,0],"max":[{triangles},1,0]}}]"#,
            len = buffer.len(),
            count = 3 * triangles,
        );
    } else {
        nodes.push("{}".into());
    }
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0]}}],"nodes":[{}]{rest}}}"#,
        nodes.join(",")
    )
    .into_bytes()
}

/// Runs `f` on a thread with only `stack` bytes of stack.
fn on_small_stack<T: Send + 'static>(stack: usize, f: impl FnOnce() -> T + Send + 'static) -> T {
    std::thread::Builder::new()
        .stack_size(stack)
        .spawn(f)
        .unwrap()
        .join()
        .unwrap()
}

#[test]
fn a_usda_nested_deeper_than_the_limit_is_refused_before_the_recursive_parser_runs() {
    // 100 000 levels would overflow any stack in the USD parser; the
    // refusal happens in a loop, so 512 KiB of stack is plenty.
    let deep = nested_usda(100_000);
    let (limit, message) = on_small_stack(512 << 10, move || {
        refused_by(load(
            Some("deep.usda"),
            deep.as_bytes(),
            &ImportLimits::default(),
        ))
    });
    assert_eq!(limit, Limit::Depth);
    assert!(message.contains("line 258"), "{message}");

    // The same layer inside a usdz package.
    let usdz = zip_of(&[("deep.usda", nested_usda(2_000).as_bytes())]);
    let (limit, _) = on_small_stack(512 << 10, move || {
        refused_by(load(Some("deep.usdz"), &usdz, &ImportLimits::default()))
    });
    assert_eq!(limit, Limit::Depth);

    // And as a layer another one references.
    let root = "#usda 1.0\ndef Xform \"a\" (references = @deep.usda@) {}\n";
    let bundle = zip_of(&[
        ("root.usda", root.as_bytes()),
        ("deep.usda", nested_usda(2_000).as_bytes()),
    ]);
    let (limit, _) = on_small_stack(512 << 10, move || {
        refused_by(load(Some("b.zip"), &bundle, &ImportLimits::default()))
    });
    assert_eq!(limit, Limit::Depth);
}

#[test]
fn the_import_thread_stack_holds_the_deepest_nesting_any_configuration_allows() {
    // Recursion is linear in depth, so an eighth of the levels must fit in
    // an eighth of the stack (the full depth takes minutes to compose).
    let levels = MAX_DEPTH / 8;
    let stack = IMPORT_STACK_BYTES / 8;
    let limits = ImportLimits {
        max_depth: MAX_DEPTH,
        ..ImportLimits::default()
    };
    // Brackets nest three deeper than the Xforms (the mesh, its arrays, tuples).
    let usda = nested_usda(levels - 3);
    let desc = on_small_stack(stack, move || {
        load(Some("deep.usda"), usda.as_bytes(), &limits)
    })
    .unwrap();
    assert_eq!(desc.shapes.len(), 1);
}

#[test]
fn a_usdz_referenced_from_a_layer_is_refused_rather_than_unpacked_unchecked() {
    let inner = zip_of(&[("deep.usda", nested_usda(2_000).as_bytes())]);
    let root = "#usda 1.0\ndef Xform \"a\" (references = @inner.usdz@) {}\n";
    let bundle = zip_of(&[("root.usda", root.as_bytes()), ("inner.usdz", &inner)]);
    match load(Some("b.zip"), &bundle, &ImportLimits::default()) {
        Err(ImportError::Reference {
            reference, reason, ..
        }) => {
            assert_eq!(reference, "inner.usdz");
            assert!(reason.contains("unpack it"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_gltf_listing_children_twice_is_refused_by_node_visits_without_walking_its_paths() {
    let t = Instant::now();
    let gltf = doubled_children_gltf(63, 0);
    let (limit, message) = refused_by(load(Some("dag.gltf"), &gltf, &ImportLimits::default()));
    assert_eq!(limit, Limit::Nodes);
    assert!(message.contains("1000000"), "{message}");
    // 2^63 paths; counted over 64 nodes. Generous for a loaded machine.
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
}

#[test]
fn a_gltf_dag_is_refused_by_its_instanced_triangles_before_any_is_built() {
    // 1024 triangles under 2^15 paths: 33 554 432 triangles, counted in
    // full up front (a running count would stop just past the limit).
    let gltf = doubled_children_gltf(15, 1024);
    let (limit, message) = refused_by(load(Some("dag.gltf"), &gltf, &ImportLimits::default()));
    assert_eq!(limit, Limit::Triangles);
    assert!(message.contains("33554432"), "{message}");

    // Instances count: 2^3 of them fit under 8 × 1024.
    let small = doubled_children_gltf(3, 1024);
    let fits = ImportLimits {
        max_triangles: 8 * 1024,
        ..ImportLimits::default()
    };
    let desc = load(Some("dag.gltf"), &small, &fits).unwrap();
    assert_eq!(desc.shapes.len(), 8);
    let one_short = ImportLimits {
        max_triangles: 8 * 1024 - 1,
        ..ImportLimits::default()
    };
    assert_eq!(
        refused_by(load(Some("dag.gltf"), &small, &one_short)).0,
        Limit::Triangles
    );
}

#[test]
fn a_gltf_hierarchy_deeper_than_the_limit_or_with_a_cycle_is_refused() {
    let chain = |n: usize| {
        let nodes: Vec<String> = (0..n)
            .map(|i| format!(r#"{{"children":[{}]}}"#, i + 1))
            .chain(std::iter::once("{}".to_string()))
            .collect();
        format!(
            r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0]}}],"nodes":[{}]}}"#,
            nodes.join(",")
        )
    };
    let limits = ImportLimits {
        max_depth: 10,
        ..ImportLimits::default()
    };
    let (limit, _) = refused_by(load(Some("c.gltf"), chain(11).as_bytes(), &limits));
    assert_eq!(limit, Limit::Depth);

    let cycle = r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"children":[1]},{"children":[0]}]}"#;
    match load(Some("c.gltf"), cycle.as_bytes(), &ImportLimits::default()) {
        Err(ImportError::Malformed { message, .. }) => {
            assert!(message.contains("cycle"), "{message}")
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn an_import_past_its_deadline_stops_inside_its_loop() {
    // Nothing else bounds this one: 2^40 paths, every other limit lifted.
    let gltf = doubled_children_gltf(40, 0);
    let limits = ImportLimits {
        max_import_time: Duration::from_millis(200),
        ..ImportLimits::already_checked()
    };
    let t = Instant::now();
    let (limit, message) = refused_by(load(Some("slow.gltf"), &gltf, &limits));
    assert_eq!(limit, Limit::ImportTime);
    assert!(message.contains("0.2 s"), "{message}");
    assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());
}

#[test]
fn a_raised_cancel_flag_stops_an_import() {
    let gltf = doubled_children_gltf(40, 0);
    let flag = Arc::new(AtomicBool::new(true));
    let budget = ImportBudget::new(&ImportLimits::already_checked()).cancelled_by(flag);
    let (limit, message) = refused_by(load_with(Some("slow.gltf"), &gltf, budget));
    assert_eq!(limit, Limit::ImportTime);
    assert!(message.contains("cancelled"), "{message}");
}

#[test]
fn usd_prims_are_counted_as_they_are_visited() {
    let usda = nested_usda(5); // five Xforms and a mesh
    let limits = ImportLimits {
        max_nodes: 5,
        ..ImportLimits::default()
    };
    assert_eq!(
        refused_by(load(Some("n.usda"), usda.as_bytes(), &limits)).0,
        Limit::Nodes
    );
    let six = ImportLimits {
        max_nodes: 6,
        ..ImportLimits::default()
    };
    load(Some("n.usda"), usda.as_bytes(), &six).unwrap();
}

#[test]
fn usd_instances_are_charged_their_triangles_each() {
    // One single-triangle mesh, referenced by four prims.
    let usda = "#usda 1.0\n\
        def Xform \"proto\" { def Mesh \"m\" {\n point3f[] points = [(0,0,0),(1,0,0),(0,1,0)]\n int[] faceVertexCounts = [3]\n int[] faceVertexIndices = [0,1,2]\n} }\n\
        def Xform \"a\" (references = </proto>) {}\n\
        def Xform \"b\" (references = </proto>) {}\n\
        def Xform \"c\" (references = </proto>) {}\n";
    let limits = ImportLimits {
        max_triangles: 3,
        ..ImportLimits::default()
    };
    let (limit, message) = refused_by(load(Some("i.usda"), usda.as_bytes(), &limits));
    assert_eq!(limit, Limit::Triangles);
    assert!(message.contains("at least 4"), "{message}");
}

#[test]
fn a_file_read_many_times_is_charged_each_read() {
    // 64 buffers, all the same 36-byte file.
    let buffers: Vec<String> = (0..64)
        .map(|_| r#"{"uri":"tri.bin","byteLength":36}"#.to_string())
        .collect();
    let gltf = format!(
        r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0]}}],"nodes":[{{"mesh":0}}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}}}}]}}],
        "buffers":[{}],"bufferViews":[{{"buffer":0,"byteLength":36}}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}}]}}"#,
        buffers.join(",")
    );
    let tri: Vec<u8> = [0f32, 0., 0., 1., 0., 0., 0., 1., 0.]
        .iter()
        .flat_map(|f| f.to_le_bytes())
        .collect();
    let bundle = zip_of(&[("s.gltf", gltf.as_bytes()), ("tri.bin", &tri)]);
    load(Some("b.zip"), &bundle, &ImportLimits::default()).unwrap();
    let limits = ImportLimits {
        max_referenced_bytes: 63 * 36,
        ..ImportLimits::default()
    };
    assert_eq!(
        refused_by(load(Some("b.zip"), &bundle, &limits)).0,
        Limit::ReferencedBytes
    );
}

/// `zip` with the uncompressed size of its one entry rewritten to
/// `declared`, in the local header and the central directory.
fn lying_about_size(mut zip: Vec<u8>, declared: u32) -> Vec<u8> {
    let find = |zip: &[u8], magic: &[u8]| zip.windows(4).position(|w| w == magic).unwrap();
    let local = find(&zip, b"PK\x03\x04");
    zip[local + 22..local + 26].copy_from_slice(&declared.to_le_bytes());
    let central = find(&zip, b"PK\x01\x02");
    zip[central + 24..central + 28].copy_from_slice(&declared.to_le_bytes());
    zip
}

#[test]
fn a_zip_entry_inflating_past_its_declared_size_is_refused_after_one_byte_too_many() {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    w.start_file(
        "scene.obj",
        zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated),
    )
    .unwrap();
    w.write_all(&vec![b' '; 4 << 20]).unwrap();
    let zip = lying_about_size(w.finish().unwrap().into_inner(), 1000);
    let (limit, message) = refused_by(load(Some("lie.zip"), &zip, &ImportLimits::default()));
    assert_eq!(limit, Limit::UncompressedBytes, "a size limit: HTTP 413");
    assert!(message.contains("1000 bytes it declares"), "{message}");
}
