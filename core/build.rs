//! Names this build of the renderer: `farm_core::RENDERER`, a digest of
//! the core's sources and the workspace's locked dependency versions.
//!
//! The farm's images are bit-identical only among workers that run the
//! same renderer (`design.md`, determinism): a changed estimator, sampler
//! or BVH, or another version of a dependency that rounds differently,
//! moves bits. The coordinator compares each worker's `RENDERER` with its
//! own and refuses the ones that differ, so a fleet of mixed releases
//! cannot merge two renderers' samples into one image. Conservative by
//! design: any change to the sources — a comment too — names a new build.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

fn main() {
    let manifest = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("set by cargo"));
    let mut files = Vec::new();
    collect(&manifest.join("src"), &mut files);
    files.sort();
    files.push(manifest.join("Cargo.toml"));
    // The workspace's lock file: the versions of glam, obvhs, libm… this
    // build links. Absent when the crate is built outside the workspace.
    let lock = manifest.join("../Cargo.lock");
    if lock.exists() {
        files.push(lock.clone());
        println!("cargo:rerun-if-changed={}", lock.display());
    }
    let mut digest = Sha256::new();
    for file in &files {
        let name = file.strip_prefix(&manifest).unwrap_or(file);
        digest.update(name.to_string_lossy().as_bytes());
        digest.update([0]);
        let bytes = std::fs::read(file).expect("a source file of the core");
        digest.update((bytes.len() as u64).to_le_bytes());
        digest.update(&bytes);
    }
    let hex: String = digest.finalize()[..8]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let version = std::env::var("CARGO_PKG_VERSION").expect("set by cargo");
    // Bits are compared on one architecture only: no test shows that an
    // x86-64 and an AArch64 build round alike.
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").expect("set by cargo");
    println!("cargo:rustc-env=FARM_CORE_RENDERER=farm-core {version}+{hex} {arch}");
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=Cargo.toml");
}

/// Every file under `dir`, recursively.
fn collect(dir: &Path, files: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("the core's source directory") {
        let path = entry.expect("a directory entry").path();
        if path.is_dir() {
            collect(&path, files);
        } else {
            files.push(path);
        }
    }
}
