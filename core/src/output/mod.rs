//! Image files: OpenEXR with the beauty and noise layers, PNG previews.

pub mod exr;
pub mod png;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum OutputError {
    #[error("EXR: {0}")]
    Exr(String),
    #[error("PNG: {0}")]
    Png(String),
    #[error("I/O on {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}
