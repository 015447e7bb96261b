//! How much a scene may ask of whoever loads it. Uploads come from users;
//! every bound here is checked before the work or memory it guards is spent
//! (declared sizes first, then actual bytes while decompressing, since a
//! zip bomb's declared sizes lie).

use std::fmt;

/// Upper bounds on one scene import. The defaults fit a farm on ordinary
/// machines; a coordinator exposes each as a flag.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImportLimits {
    /// Bytes of the uploaded file or bundle: bounds what is held before parsing.
    pub max_upload_bytes: u64,
    /// Bytes of a bundle after decompression, summed over its entries:
    /// bounds memory whatever the archive claims.
    pub max_uncompressed_bytes: u64,
    /// Entries in a bundle: bounds per-entry bookkeeping (a million empty files).
    pub max_entries: usize,
    /// Uncompressed ÷ compressed size of any bundle entry: a ratio no real
    /// scene reaches is a zip bomb, refused before it is inflated.
    pub max_compression_ratio: u64,
    /// Triangles after triangulation: bounds BVH build time and memory on every worker.
    pub max_triangles: u64,
    /// Width or height of a texture in pixels: bounds decoded image memory.
    pub max_texture_dimension: u32,
}

impl Default for ImportLimits {
    fn default() -> Self {
        ImportLimits {
            max_upload_bytes: 256 << 20,
            max_uncompressed_bytes: 1 << 30,
            max_entries: 4096,
            max_compression_ratio: 200,
            max_triangles: 20_000_000,
            max_texture_dimension: 16384,
        }
    }
}

impl ImportLimits {
    /// No bounds beyond memory: for a scene already checked against a
    /// coordinator's limits (a worker loading a stored blob), so that a
    /// coordinator configured above the defaults is not second-guessed.
    pub fn already_checked() -> Self {
        ImportLimits {
            max_upload_bytes: u64::MAX,
            max_uncompressed_bytes: u64::MAX,
            max_entries: usize::MAX,
            max_compression_ratio: u64::MAX,
            max_triangles: u64::MAX,
            max_texture_dimension: u32::MAX,
        }
    }
}

/// Which bound a scene exceeded: named in errors so a user knows what to
/// shrink (or which coordinator setting to raise).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Limit {
    UploadBytes,
    UncompressedBytes,
    Entries,
    CompressionRatio,
    Triangles,
    TextureDimension,
}

impl Limit {
    /// The [`ImportLimits`] field (and, dashed, the coordinator flag) it is.
    pub fn field(self) -> &'static str {
        match self {
            Limit::UploadBytes => "max_upload_bytes",
            Limit::UncompressedBytes => "max_uncompressed_bytes",
            Limit::Entries => "max_entries",
            Limit::CompressionRatio => "max_compression_ratio",
            Limit::Triangles => "max_triangles",
            Limit::TextureDimension => "max_texture_dimension",
        }
    }

    /// Whether exceeding it means "too many bytes" (HTTP 413) rather than
    /// "content the farm will not take" (HTTP 422).
    pub fn is_size(self) -> bool {
        matches!(self, Limit::UploadBytes | Limit::UncompressedBytes)
    }
}

impl fmt::Display for Limit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.field())
    }
}
