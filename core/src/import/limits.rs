//! How much a scene may ask of whoever loads it. Uploads come from users;
//! every bound here is checked before the work or memory it guards is spent
//! (declared sizes first, then actual bytes while decompressing, since a
//! zip bomb's declared sizes lie).

use std::fmt;
use std::time::Duration;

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
    /// Nesting depth: glTF nodes, USD prims, and brackets in a USDA layer.
    /// Bounds every recursive reader (ours and the USD parser's) so that a
    /// deep file is refused before it can overflow a thread's stack.
    pub max_depth: usize,
    /// Node (glTF) or prim (USD) visits while flattening the hierarchy. A
    /// node listed as a child twice is visited twice, so this bounds the
    /// work of a hierarchy that is a DAG with exponentially many paths.
    pub max_nodes: u64,
    /// Decoded texels summed over every texture: bounds texture memory
    /// however many textures a scene holds.
    pub max_texels: u64,
    /// Bytes of referenced files (buffers, layers, images) read by the
    /// importers, each read counted: bounds copies of a file named many times.
    pub max_referenced_bytes: u64,
    /// Wall-clock time of one import: an importer checks it inside its
    /// loops and stops with an error, so a thread never outlives its request.
    pub max_import_time: Duration,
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
            max_depth: 256,
            max_nodes: 1_000_000,
            max_texels: 1 << 28,
            max_referenced_bytes: 2 << 30,
            max_import_time: Duration::from_secs(60),
        }
    }
}

impl ImportLimits {
    /// No bounds beyond memory: for a scene already checked against a
    /// coordinator's limits (a worker loading a stored blob), so that a
    /// coordinator configured above the defaults is not second-guessed.
    /// The depth stays bounded (at the largest a coordinator may set): the
    /// readers' recursion must fit the import thread's stack whatever
    /// the blob, and a stored scene passed this check on upload.
    pub fn already_checked() -> Self {
        ImportLimits {
            max_upload_bytes: u64::MAX,
            max_uncompressed_bytes: u64::MAX,
            max_entries: usize::MAX,
            max_compression_ratio: u64::MAX,
            max_triangles: u64::MAX,
            max_texture_dimension: u32::MAX,
            max_depth: MAX_DEPTH,
            max_nodes: u64::MAX,
            max_texels: u64::MAX,
            max_referenced_bytes: u64::MAX,
            max_import_time: Duration::MAX,
        }
    }
}

/// The deepest nesting any configuration may allow: what the import
/// thread's stack ([`super::IMPORT_STACK_BYTES`]) is sized for, with room
/// to spare. A USD prim level costs 2–4 KiB of stack in parsing,
/// composition and our walk (128 nested prims overflow 256 KiB and fit in
/// 512 KiB), so 1024 levels need about 4 MiB. Deeper USD is impractical
/// anyway: composing n nested prims takes time growing as about n³.
pub const MAX_DEPTH: usize = 1024;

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
    Depth,
    Nodes,
    Texels,
    ReferencedBytes,
    ImportTime,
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
            Limit::Depth => "max_depth",
            Limit::Nodes => "max_nodes",
            Limit::Texels => "max_texels",
            Limit::ReferencedBytes => "max_referenced_bytes",
            Limit::ImportTime => "max_import_time",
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
