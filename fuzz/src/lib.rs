//! Fuzz targets over the scene importers. Every target turns the fuzzer's
//! bytes into what `farm_core::import::load` receives from an upload (one
//! scene file, or a zip bundle of several), loads it under the
//! coordinator's default [`ImportLimits`] and, when that succeeds, builds
//! the scene as a worker does. A target only decides which inputs it
//! spends time on: `load` detects the format from content, so a direct
//! target is `load` restricted to inputs of its format (or packing its
//! input into a bundle), which keeps every finding reproducible by `load`
//! alone (`reproduce --materialise` writes those bytes).

use std::io::Write;

use farm_core::Scene;
use farm_core::import::{ImportLimits, SceneFormat, load};

/// The coordinator and the worker import on tokio's blocking threads,
/// whose stacks are 2 MiB: a recursion that overflows there must overflow
/// here too, not hide in the main thread's 8 MiB.
pub const IMPORT_STACK_BYTES: usize = 2 << 20;

/// Longest entry name kept from a multi-file input (longer names are cut):
/// names are labels and lookup keys, not what the fuzzer should grow.
const MAX_NAME_BYTES: usize = 100;

/// One fuzz target: an importer entry point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    /// `import::load` on raw bytes: format detection and every importer.
    Load,
    /// Our JSON scene format.
    Json,
    /// glTF JSON.
    Gltf,
    /// Binary glTF.
    Glb,
    /// OBJ, with the MTL libraries and textures of a multi-file input.
    Obj,
    /// USD text layers.
    Usda,
    /// USD binary crate layers.
    Usdc,
    /// A usdz package: a multi-file input whose first file is a USD layer.
    Usdz,
    /// Raw zip archives (bundle reading: entries, sizes, bombs).
    Zip,
    /// Any multi-file input packed as a bundle: cross-file references.
    Bundle,
}

impl Target {
    pub const ALL: [Target; 10] = [
        Target::Load,
        Target::Json,
        Target::Gltf,
        Target::Glb,
        Target::Obj,
        Target::Usda,
        Target::Usdc,
        Target::Usdz,
        Target::Zip,
        Target::Bundle,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Target::Load => "load",
            Target::Json => "json",
            Target::Gltf => "gltf",
            Target::Glb => "glb",
            Target::Obj => "obj",
            Target::Usda => "usda",
            Target::Usdc => "usdc",
            Target::Usdz => "usdz",
            Target::Zip => "zip",
            Target::Bundle => "bundle",
        }
    }

    pub fn from_name(name: &str) -> Option<Target> {
        Target::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Whether inputs of this target are multi-file (see [`split_files`]).
    pub fn is_multi_file(self) -> bool {
        matches!(self, Target::Obj | Target::Usdz | Target::Bundle)
    }

    /// The name of a multi-file input's first file when it has no `@@ ` header.
    fn default_root(self) -> &'static str {
        match self {
            Target::Obj => "scene.obj",
            Target::Usdz => "scene.usda",
            _ => "scene",
        }
    }

    /// Whether a single scene file of `format` is this target's business.
    fn accepts(self, format: Option<SceneFormat>) -> bool {
        match self {
            Target::Load | Target::Bundle => true,
            Target::Json => format == Some(SceneFormat::Json),
            Target::Gltf => format == Some(SceneFormat::Gltf),
            Target::Glb => format == Some(SceneFormat::Glb),
            Target::Obj => format == Some(SceneFormat::Obj),
            Target::Usda => format == Some(SceneFormat::Usda),
            Target::Usdc => format == Some(SceneFormat::Usdc),
            Target::Usdz => matches!(format, Some(SceneFormat::Usda | SceneFormat::Usdc)),
            Target::Zip => format == Some(SceneFormat::Zip),
        }
    }
}

/// Splits a multi-file input into `(name, bytes)` files. Each file starts
/// with a line `@@ NAME`; bytes before the first such line form a file
/// named `root` (so a plain scene file is a one-file input). Text the
/// fuzzer can edit in place, unlike a zip's compressed and checksummed
/// entries.
pub fn split_files<'a>(data: &'a [u8], root: &str) -> Vec<(String, &'a [u8])> {
    const MARK: &[u8] = b"@@ ";
    let mut files = Vec::new();
    let mut rest = data;
    let mut name = root.to_string();
    if rest.starts_with(MARK) {
        let (n, after) = header(rest);
        name = n;
        rest = after;
    }
    loop {
        match find(rest, b"\n@@ ") {
            Some(at) => {
                files.push((name, &rest[..at]));
                let (n, after) = header(&rest[at + 1..]);
                name = n;
                rest = after;
            }
            None => {
                files.push((name, rest));
                return files;
            }
        }
    }
}

/// The name on a `@@ NAME` line starting `line`, and what follows the line.
fn header(line: &[u8]) -> (String, &[u8]) {
    let line = &line[3..];
    let end = line.iter().position(|&b| b == b'\n').unwrap_or(line.len());
    let name = String::from_utf8_lossy(&line[..end.min(MAX_NAME_BYTES)]).into_owned();
    (name, line.get(end + 1..).unwrap_or_default())
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// A zip bundle of `files` in order, stored uncompressed (as usdz
/// requires); `None` when the zip writer refuses them (duplicate names).
pub fn zip_files(files: &[(String, &[u8])]) -> Option<Vec<u8>> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .last_modified_time(zip::DateTime::default());
    for (name, data) in files {
        w.start_file(name.as_str(), options).ok()?;
        w.write_all(data).ok()?;
    }
    Some(w.finish().ok()?.into_inner())
}

/// What `load` receives for the fuzz input `data` of `target`: the bytes
/// of one upload, or `None` when the input is not this target's business.
pub fn materialise(target: Target, data: &[u8]) -> Option<Vec<u8>> {
    if !target.is_multi_file() {
        return target
            .accepts(SceneFormat::detect(data))
            .then(|| data.to_vec());
    }
    let mut files = split_files(data, target.default_root());
    let (root_name, root) = files.first_mut()?;
    let format = SceneFormat::detect(root);
    if !target.accepts(format) {
        return None;
    }
    if target == Target::Usdz {
        // usdz names its root layer by extension; keep the name's stem.
        let ext = if format == Some(SceneFormat::Usdc) { "usdc" } else { "usda" };
        let stem = root_name.rsplit_once('.').map_or(root_name.as_str(), |(s, _)| s);
        *root_name = format!("{stem}.{ext}");
    }
    if files.len() == 1 && target != Target::Usdz {
        return Some(files[0].1.to_vec());
    }
    zip_files(&files)
}

/// Loads `upload` as the coordinator does and builds it as a worker does;
/// what happened, for `reproduce` to print. Panics propagate.
pub fn load_and_build(upload: &[u8]) -> Result<String, String> {
    let desc = load(None, upload, &ImportLimits::default()).map_err(|e| e.to_string())?;
    let scene = Scene::build(&desc).map_err(|e| format!("loaded, but does not build: {e}"))?;
    drop(scene);
    Ok(format!(
        "loaded and built: {} shapes, {} materials, {} lights, {} textures",
        desc.shapes.len(),
        desc.materials.len(),
        desc.lights.len(),
        desc.textures.len()
    ))
}

/// One fuzz iteration: materialise, then load and build on a thread with
/// the importers' production stack size. A panic anywhere (even one that
/// `load`'s own `catch_unwind` would turn into an error) reaches AFL's
/// panic hook, which aborts: that is a finding. A scene that loads but
/// does not build is one too, since `load` promises a valid scene.
pub fn run(target: Target, data: &[u8]) {
    let Some(upload) = materialise(target, data) else {
        return;
    };
    let outcome = std::thread::Builder::new()
        .name("import".into())
        .stack_size(IMPORT_STACK_BYTES)
        .spawn(move || load_and_build(&upload))
        .expect("spawn the import thread")
        .join();
    match outcome {
        Ok(Ok(_)) => {}
        Ok(Err(e)) if e.starts_with("loaded, but does not build") => {
            panic!("{e}")
        }
        Ok(Err(_)) => {}
        Err(panic) => std::panic::resume_unwind(panic),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_multi_file_input_splits_at_its_headers() {
        let files = split_files(b"v 0 0 0\n@@ m.mtl\nnewmtl m\n@@ t.png\n\x89PNG", "s.obj");
        let names: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["s.obj", "m.mtl", "t.png"]);
        assert_eq!(files[0].1, b"v 0 0 0");
        assert_eq!(files[1].1, b"newmtl m");
        assert_eq!(files[2].1, b"\x89PNG");
        let files = split_files(b"@@ a.usda\n#usda 1.0\n", "x");
        assert_eq!(files, [("a.usda".to_string(), &b"#usda 1.0\n"[..])]);
    }
}
