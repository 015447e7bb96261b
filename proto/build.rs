//! Generates the tonic/prost code for `proto/farm/v1/farm.proto`.
//!
//! Uses `$PROTOC` when set, else the protoc shipped inside
//! `protoc-bin-vendored`, so a fresh machine needs nothing installed by hand.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = match std::env::var_os("PROTOC") {
        Some(path) => PathBuf::from(path),
        None => protoc_bin_vendored::protoc_bin_path()?,
    };
    println!("cargo:rerun-if-env-changed=PROTOC");
    println!("cargo:rerun-if-changed=proto/farm/v1/farm.proto");
    let mut config = prost_build::Config::new();
    config.protoc_executable(protoc);
    tonic_prost_build::configure().compile_with_config(
        config,
        &["proto/farm/v1/farm.proto"],
        &["proto"],
    )?;
    Ok(())
}
