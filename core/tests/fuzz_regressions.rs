//! What the coverage-guided fuzzer (`fuzz/`, docs/fuzzing.md) found, and
//! the attacks of issue 31 at the library's level: each file in
//! `fuzz/regressions/` is an upload that once crashed, hung or exhausted
//! memory in `import::load` or `Scene::build`. Loaded under the
//! coordinator's default limits, on a thread with the stack the coordinator
//! and the worker import on, each must come back as a scene
//! that builds or as an error, within a time bound, without panicking
//! anywhere (not even a panic that `load`'s safety net would catch: that
//! is a bug the net hides, and the user gets a vague error).
//! Findings not fixed yet are `#[ignore]`d with what they are.

use std::cell::Cell;
use std::path::PathBuf;
use std::sync::{Once, mpsc};
use std::time::{Duration, Instant};

use farm_core::Scene;
use farm_core::import::{ImportLimits, load};

/// The stack of the coordinator's and the worker's import threads.
const IMPORT_STACK_BYTES: usize = farm_core::import::IMPORT_STACK_BYTES;

/// Far above what a valid upload of this size needs, far below a hang.
const TIME_BOUND: Duration = Duration::from_secs(10);

thread_local! {
    /// Whether a panic started on this thread (set by the hook, even when
    /// the panic is caught later).
    static PANICKED: Cell<bool> = const { Cell::new(false) };
}

/// Chains a hook that notes every panic on the thread where it starts.
fn note_panics() {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            PANICKED.with(|p| p.set(true));
            previous(info);
        }));
    });
}

fn regression(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz/regressions")
        .join(name)
}

/// How loading (and, when it loads, building) `fuzz/regressions/NAME`
/// ended: `Ok(true)` built, `Ok(false)` an error; `Err` says what went wrong.
fn load_regression(name: &str) -> Result<bool, String> {
    note_panics();
    let bytes = std::fs::read(regression(name)).map_err(|e| format!("{name}: {e}"))?;
    let (send, receive) = mpsc::channel();
    let start = Instant::now();
    let file = name.to_string();
    std::thread::Builder::new()
        .name(format!("import {name}"))
        .stack_size(IMPORT_STACK_BYTES)
        .spawn(move || {
            let outcome = std::panic::catch_unwind(|| {
                match load(Some(&file), &bytes, &ImportLimits::default()) {
                    Ok(desc) => Scene::build(&desc)
                        .map(|_| true)
                        .map_err(|e| format!("loaded, but does not build: {e}")),
                    Err(_) => Ok(false),
                }
            });
            let outcome = match outcome {
                Err(_) => Err("panicked".to_string()),
                Ok(_) if PANICKED.with(Cell::get) => {
                    Err("panicked (caught by load's safety net)".to_string())
                }
                Ok(outcome) => outcome,
            };
            let _ = send.send(outcome);
        })
        .map_err(|e| e.to_string())?;
    let outcome = receive
        .recv_timeout(TIME_BOUND)
        .map_err(|_| format!("{name}: no answer within {TIME_BOUND:?}"))?;
    outcome.map_err(|e| format!("{name}: {e} after {:?}", start.elapsed()))
}

/// The error `load` gives for `fuzz/regressions/NAME` (panics if it loads).
fn load_error(name: &str) -> String {
    let bytes = std::fs::read(regression(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    match load(Some(name), &bytes, &ImportLimits::default()) {
        Ok(_) => panic!("{name} loaded; an error was expected"),
        Err(e) => e.to_string(),
    }
}

/// Asserts that `name` loads cleanly: a scene that builds, or an error.
fn assert_clean(name: &str) {
    if let Err(e) = load_regression(name) {
        panic!("{e}");
    }
}

/// Every regression file has a test below (a file nobody loads guards nothing).
#[test]
fn every_regression_file_is_tested() {
    let source = include_str!("fuzz_regressions.rs");
    let dir = regression("");
    let mut untested = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let name = entry.unwrap().file_name().to_string_lossy().to_string();
        if name != "README.md" && !source.contains(&format!("assert_clean(\"{name}\")")) {
            untested.push(name);
        }
    }
    assert!(
        untested.is_empty(),
        "untested regression files: {untested:?}"
    );
}

/// Issue 31, item 1: 20,000 nested `def Xform` blocks overflowed the
/// import thread's stack and aborted the coordinator.
#[test]
fn deeply_nested_usda_prims_are_an_error_not_a_stack_overflow() {
    assert_eq!(load_regression("usda-nested-xform-20000"), Ok(false));
    assert_clean("usda-nested-xform-20000");
}

/// Issue 31, item 1, inside a zip bundle (as a .usdz would carry it).
#[test]
fn deeply_nested_usda_inside_a_bundle_is_an_error_not_a_stack_overflow() {
    assert_eq!(load_regression("usdz-nested-xform-20000"), Ok(false));
    assert_clean("usdz-nested-xform-20000");
}

/// Issue 31, item 3: a glTF whose nodes each list their child twice has
/// 2^63 paths; the walk is charged per path and stops at the node budget.
#[test]
fn a_gltf_dag_of_doubled_children_is_an_error_within_the_time_bound() {
    assert_eq!(load_regression("gltf-doubled-children-63"), Ok(false));
    assert_clean("gltf-doubled-children-63");
}

/// AFL++ (usda, 2026-12-22): one byte of the Cornell box's USDA turned into
/// `}` overflowed the import thread's stack.
#[test]
fn a_stray_closing_brace_in_usda_is_an_error_not_a_stack_overflow() {
    assert_clean("usda-stray-brace-overflow");
}

/// AFL++ (usdc, 2026-12-22): arrays whose counts claim 33 GB to 158 TB in
/// a 2 KB crate file; openusd allocated the claim up front and the failed
/// allocation aborted the process (third_party/openusd/PATCHED.md).
#[test]
fn usdc_arrays_whose_counts_lie_are_errors_not_aborts() {
    for name in [
        "usdc-lying-count-1",
        "usdc-lying-count-2",
        "usdc-lying-count-3",
    ] {
        assert_eq!(load_regression(name), Ok(false), "{name}");
    }
    assert_clean("usdc-lying-count-1");
    assert_clean("usdc-lying-count-2");
    assert_clean("usdc-lying-count-3");
}

/// AFL++ (usda, 2026-12-22): a path literal whose `>` became `<`, and a
/// `}` inside an `xformOpOrder` token, made openusd's `Path::parent` return
/// the path itself and composition walk up its ancestors forever (hangs).
#[test]
fn usda_paths_that_are_their_own_parent_are_errors_not_hangs() {
    assert_eq!(load_regression("usda-unclosed-path-hang"), Ok(false));
    assert_clean("usda-unclosed-path-hang");
    assert_clean("usda-brace-in-token-hang");
}

/// AFL++ (gltf, glb, 2026-12-22) and the glTF 2.0 specification's rules
/// the `gltf` crate's reader assumes without checking
/// (core/src/import/gltf_spec.rs): each made it panic, or with debug
/// assertions off read the wrong bytes. Each is now an error that says
/// which rule the file breaks, where.
#[test]
fn gltf_files_breaking_the_rules_the_reader_assumes_are_errors_that_name_the_rule() {
    let cases = [
        (
            "gltf-float-indices",
            "indices (accessor 1) is Scalar of F32",
        ),
        (
            "gltf-position-accessor-out-of-range",
            "attribute POSITION refers to accessor 7, but the file has 1",
        ),
        (
            "gltf-image-without-source",
            "image 0 has neither `uri` nor `bufferView`",
        ),
        (
            "gltf-texcoord-signed-bytes",
            "attribute TEXCOORD_0 (accessor 1) is Vec2 of I8",
        ),
        (
            "gltf-position-vec2",
            "attribute POSITION (accessor 0) is Vec2",
        ),
        (
            "gltf-sparse-count-overflow",
            "has 4611686018427387904 elements",
        ),
        ("gltf-count-zero", "has count 0"),
    ];
    for (name, expected) in cases {
        let message = load_error(name);
        assert!(message.contains(expected), "{name}: {message}");
    }
    assert_clean("gltf-float-indices");
    assert_clean("gltf-position-accessor-out-of-range");
    assert_clean("gltf-image-without-source");
    assert_clean("gltf-texcoord-signed-bytes");
    assert_clean("gltf-position-vec2");
    assert_clean("gltf-sparse-count-overflow");
    assert_clean("gltf-count-zero");
}

/// AFL++ (obj, 2026-12-22): tobj's relative-index arithmetic overflowed on
/// an index of -2^63 (core/src/import/obj_scan.rs).
#[test]
fn obj_indices_that_name_no_element_are_errors_with_their_line() {
    let message = load_error("obj-index-isize-min");
    assert!(
        message.contains("line 5: texture coordinate index -9223372036854775808"),
        "{message}"
    );
    assert_clean("obj-index-isize-min");
}

/// AFL++ (obj, 2026-12-22): tobj unwrapped a three-number colour from
/// `Kd 0.5`, which the MTL specification defines as grey; it now loads.
#[test]
fn a_one_number_mtl_colour_loads_as_grey() {
    assert_eq!(load_regression("obj-mtl-one-number-colour"), Ok(true));
    assert_clean("obj-mtl-one-number-colour");
}

/// AFL++ (glb, 2026-12-25): a GLB header whose length is under its own 12
/// bytes made the gltf crate's length arithmetic underflow.
#[test]
fn a_glb_header_shorter_than_itself_is_an_error() {
    let message = load_error("glb-header-length-under-12");
    assert!(
        message.contains("less than the header's own 12 bytes"),
        "{message}"
    );
    assert_clean("glb-header-length-under-12");
}

/// AFL++ (obj, 2026-12-25): `Kd 1 0` in an MTL whose later lines are not
/// text; tobj acts on the lines before the first non-UTF-8 one, so those
/// are checked too.
#[test]
fn an_mtl_colour_of_two_numbers_before_binary_bytes_is_an_error() {
    let message = load_error("obj-two-number-colour-before-binary");
    assert!(
        message.contains("needs one number (grey) or three"),
        "{message}"
    );
    assert_clean("obj-two-number-colour-before-binary");
}

/// AFL++ (json, 2026-12-25): a quad corner at -1e38 gave bounds that
/// overflow to infinity and NaN, which reached the BVH builder (its NaN
/// assertion). Such geometry is refused with the bound it passes.
#[test]
fn geometry_beyond_single_precision_range_is_an_error() {
    let message = load_error("json-quad-corner-1e38");
    assert!(
        message.contains("`shapes[5]`: reaches 1e38 scene units"),
        "{message}"
    );
    assert_clean("json-quad-corner-1e38");
}

/// AFL++ (gltf, usdc, 2026-12-25): one vertex of a small scene moved
/// 5·10¹¹ to 10³⁸ away failed obvhs' debug-build BVH validation. Past
/// ±1e12 (all but `bvh-usdc-spike-3`) the scene is now refused: there
/// obvhs' surface-area costs overflowed, a collapse decision stayed unmade
/// and the build indexed out of bounds in release builds too
/// (`bvh-gltf-cost-overflow-*`). Within it (`bvh-usdc-spike-3` reaches
/// z = −2³⁹; `bvh-gltf-spike-in-range` is `bvh-gltf-spike` with its vertex
/// at y = −(2³⁹ + 2³³)) obvhs' f32 quantisation flattened the root's box
/// of the rest of the scene onto one of its faces, and rays missed it; the
/// BVH is now quantised again with margins (core/src/bvh.rs, `requantise`;
/// its tests trace these scenes against brute force).
#[test]
fn far_reaching_geometry_is_refused_or_builds_a_bvh_that_holds_it() {
    for name in ["bvh-usdc-spike-3", "bvh-gltf-spike-in-range"] {
        assert_eq!(load_regression(name), Ok(true), "{name}");
    }
    let refused = (1..=11)
        .map(|i| format!("bvh-gltf-cost-overflow-{i}"))
        .chain([1, 2, 4, 5, 6].map(|i| format!("bvh-usdc-spike-{i}")))
        .chain(["bvh-gltf-spike".to_string()]);
    for name in refused {
        assert_eq!(load_regression(&name), Ok(false), "{name}");
    }
    assert_clean("bvh-gltf-spike");
    assert_clean("bvh-gltf-spike-in-range");
    assert_clean("bvh-gltf-cost-overflow-1");
    assert_clean("bvh-gltf-cost-overflow-2");
    assert_clean("bvh-gltf-cost-overflow-3");
    assert_clean("bvh-gltf-cost-overflow-4");
    assert_clean("bvh-gltf-cost-overflow-5");
    assert_clean("bvh-gltf-cost-overflow-6");
    assert_clean("bvh-gltf-cost-overflow-7");
    assert_clean("bvh-gltf-cost-overflow-8");
    assert_clean("bvh-gltf-cost-overflow-9");
    assert_clean("bvh-gltf-cost-overflow-10");
    assert_clean("bvh-gltf-cost-overflow-11");
    assert_clean("bvh-usdc-spike-1");
    assert_clean("bvh-usdc-spike-2");
    assert_clean("bvh-usdc-spike-3");
    assert_clean("bvh-usdc-spike-4");
    assert_clean("bvh-usdc-spike-5");
    assert_clean("bvh-usdc-spike-6");
}

/// AFL++ (usdc, 2026-12-25, found in two campaigns): one bit flipped at
/// byte 10,396 of the Cornell box's USDC claimed 33,554,635 paths for 203
/// encoded ones; each open of the layer built and dropped an 800 MB path
/// table (2.4 s, 790 MB in a release build). The table is bounded by the
/// entries that fill it (openusd farm patch), so the layer is refused at
/// once, naming the section.
#[test]
fn a_usdc_bit_flip_that_claims_millions_of_paths_is_refused_at_once() {
    let started = Instant::now();
    assert_clean("usdc-slow-bit-flip-10396");
    let error = load_error("usdc-slow-bit-flip-10396");
    assert!(
        error.contains("PATHS section: 33554635 paths claimed, but 203 are encoded"),
        "{error}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "{:?}",
        started.elapsed()
    );
}
