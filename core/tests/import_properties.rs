//! Property tests over the loader's one entry point: whatever bytes arrive
//! (random, or a valid scene of each format truncated or with bytes
//! overwritten), `import::load` returns a scene or an error, never panics,
//! and a scene it returns is one the renderer builds.

use std::io::Write;

use farm_core::Scene;
use farm_core::import::{ImportLimits, load};
use proptest::prelude::*;

const CORNELL_USDA: &[u8] = include_bytes!("fixtures/usd/cornell-box.usda");

const OBJ: &str =
    "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nusemtl m\nf 1//1 2//1 3//1 4//1\n";
const MTL: &str = "newmtl m\nKd 0.5 0.5 0.5\nKs 0.9 0.9 0.9\nNs 50\nKe 1 1 1\n";
const GLTF: &str = r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":0,"translation":[0,1,0]}],
"meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}],
"buffers":[{"uri":"data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAA","byteLength":36}],
"bufferViews":[{"buffer":0,"byteLength":36}],
"accessors":[{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}]}"#;

fn bundle() -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (name, data) in [("s.obj", OBJ), ("m.mtl", MTL)] {
        w.start_file(name, options).unwrap();
        w.write_all(data.as_bytes()).unwrap();
    }
    w.finish().unwrap().into_inner()
}

fn seeds() -> Vec<Vec<u8>> {
    vec![
        CORNELL_USDA.to_vec(),
        // A single OBJ references nothing; the bundle below carries its MTL.
        OBJ.trim_start_matches("mtllib m.mtl\n").as_bytes().to_vec(),
        GLTF.as_bytes().to_vec(),
        bundle(),
        farm_core::SceneDesc::builtin("cornell-seed")
            .unwrap()
            .to_json(),
    ]
}

/// Loads and, when that succeeds, builds: neither may panic.
fn load_and_build(bytes: &[u8]) {
    if let Ok(desc) = load(Some("fuzzed"), bytes, &ImportLimits::default()) {
        Scene::build(&desc).expect("a loaded scene is a valid scene");
    }
}

#[test]
fn every_seed_loads_before_it_is_mutated() {
    for (i, seed) in seeds().iter().enumerate() {
        load(None, seed, &ImportLimits::default()).unwrap_or_else(|e| panic!("seed {i}: {e}"));
    }
}

/// The gltf crate's validation indexes `accessors` with an unchecked
/// POSITION index and panics; found by `scenes_with_overwritten_bytes_never_panic`.
#[test]
fn gltf_with_an_out_of_range_position_accessor_is_an_error_not_a_panic() {
    let gltf = r#"{"asset":{"version":"2.0"},"scene":0,"scenes":[{"nodes":[0]}],
        "nodes":[{"mesh":0}],"meshes":[{"primitives":[{"attributes":{"POSITION":7}}]}]}"#;
    let err = load(
        Some("broken.gltf"),
        gltf.as_bytes(),
        &ImportLimits::default(),
    )
    .expect_err("an accessor index out of range must not load");
    assert!(err.to_string().contains("broken.gltf"), "{err}");
}

proptest! {
    // A fixed seed keeps CI reproducible (a random one found the glTF panic
    // below once; search wider with PROPTEST_CASES and another seed here).
    #![proptest_config(ProptestConfig {
        cases: 96,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5eed_f00d),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        load_and_build(&bytes);
    }

    #[test]
    fn truncated_scenes_never_panic(seed in 0usize..5, cut in 0.0f64..1.0) {
        let bytes = &seeds()[seed];
        load_and_build(&bytes[..(bytes.len() as f64 * cut) as usize]);
    }

    #[test]
    fn scenes_with_overwritten_bytes_never_panic(
        seed in 0usize..5,
        edits in proptest::collection::vec((0.0f64..1.0, any::<u8>()), 1..8),
    ) {
        let mut bytes = seeds()[seed].clone();
        for (at, value) in edits {
            let i = ((bytes.len() as f64 * at) as usize).min(bytes.len() - 1);
            bytes[i] = value;
        }
        load_and_build(&bytes);
    }
}
