//! The one way every part of the farm turns scene bytes into a
//! [`SceneDesc`]: `render` for local files, the coordinator when validating
//! an upload, a worker when loading a stored blob. The bytes are
//! self-describing: the format is detected from their content (a name only
//! labels errors), and a bundle names its own root, so a worker needs
//! nothing but the blob whose hash it was given.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use super::budget::ImportBudget;
use super::bundle::{Bundle, ZIP_MAGIC, join, normalise, parent};
use super::limits::{ImportLimits, Limit};
use super::{ImportError, gltf, obj, usd};
use crate::scene::{SceneDesc, ShapeDesc, TextureDesc};

/// What a scene file is, told from its bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SceneFormat {
    /// Our JSON format (`docs/scene-format.md`).
    Json,
    /// glTF 2.0 JSON (a top-level `asset` object).
    Gltf,
    /// Binary glTF.
    Glb,
    /// Wavefront OBJ: text that is none of the others.
    Obj,
    Usda,
    Usdc,
    /// A zip archive (a bundle or a usdz package).
    Zip,
}

impl SceneFormat {
    /// Detects the format from content alone; `None` for binary data that
    /// is no scene format.
    pub fn detect(bytes: &[u8]) -> Option<SceneFormat> {
        if bytes.starts_with(ZIP_MAGIC) {
            return Some(SceneFormat::Zip);
        }
        if bytes.starts_with(b"glTF") {
            return Some(SceneFormat::Glb);
        }
        if bytes.starts_with(b"PXR-USDC") {
            return Some(SceneFormat::Usdc);
        }
        let text = std::str::from_utf8(bytes).ok()?;
        let text = text.trim_start_matches('\u{feff}').trim_start();
        if text.starts_with("#usda") {
            return Some(SceneFormat::Usda);
        }
        if text.starts_with('{') {
            // glTF is JSON with an `asset` object; ours never has one. Every
            // other value is skipped, not built: scenes can be large.
            #[derive(serde::Deserialize)]
            struct Probe {
                asset: Option<serde::de::IgnoredAny>,
            }
            let is_gltf = match serde_json::from_str::<Probe>(text) {
                Ok(p) => p.asset.is_some(),
                // Broken JSON: let the glTF reader explain what is wrong if it looks like glTF.
                Err(_) => text.contains("\"asset\""),
            };
            return Some(if is_gltf {
                SceneFormat::Gltf
            } else {
                SceneFormat::Json
            });
        }
        Some(SceneFormat::Obj)
    }

    /// Whether a bundle entry with this name is a scene (not a texture,
    /// buffer or material library).
    fn is_scene_name(name: &str) -> bool {
        let ext = name.rsplit_once('.').map(|(_, e)| e.to_ascii_lowercase());
        matches!(
            ext.as_deref(),
            Some("json" | "gltf" | "glb" | "obj" | "usda" | "usdc" | "usd")
        )
    }
}

/// Files besides the root scene file, by `/`-separated path relative to
/// the upload's root. Implementations own their data so a USD stage can
/// hold one.
pub(crate) trait SceneFiles {
    fn read(&self, path: &str) -> Option<Vec<u8>>;

    /// The size of the file at `path`, without copying it.
    fn len(&self, path: &str) -> Option<u64> {
        self.read(path).map(|b| b.len() as u64)
    }
}

/// The files of an upload, each read charged to the import's budget
/// before it is copied: a scene naming one large file many times
/// (4096 glTF buffers on one `.bin`) is refused, not copied 4096 times.
struct Metered {
    /// The files themselves.
    inner: Rc<dyn SceneFiles>,
    /// What the reads are charged to.
    budget: Rc<ImportBudget>,
    /// The root scene, named in the error.
    root: String,
}

impl SceneFiles for Metered {
    fn read(&self, path: &str) -> Option<Vec<u8>> {
        let n = self.inner.len(path)?;
        // Refused reads look like missing files to the readers; the
        // budget keeps the reason, which `import_root` reports instead.
        self.budget.referenced(&self.root, n).ok()?;
        self.inner.read(path)
    }

    fn len(&self, path: &str) -> Option<u64> {
        self.inner.len(path)
    }
}

/// A single-file upload references nothing.
struct NoFiles;

impl SceneFiles for NoFiles {
    fn read(&self, _path: &str) -> Option<Vec<u8>> {
        None
    }
}

impl SceneFiles for Bundle {
    fn read(&self, path: &str) -> Option<Vec<u8>> {
        self.get(path).map(<[u8]>::to_vec)
    }

    fn len(&self, path: &str) -> Option<u64> {
        self.get(path).map(|b| b.len() as u64)
    }
}

/// Files next to a scene on disk: regular files below `root` only (no
/// symlinks out, no `..`), each remembered so that an upload can bundle them.
struct Directory {
    root: PathBuf,
    read: RefCell<BTreeMap<String, Vec<u8>>>,
}

impl SceneFiles for Directory {
    fn read(&self, path: &str) -> Option<Vec<u8>> {
        if super::check_relative_reference(path).is_err() {
            return None;
        }
        let path = normalise(path);
        if let Some(b) = self.read.borrow().get(&path) {
            return Some(b.clone());
        }
        let full = self.root.join(&path);
        let meta = std::fs::symlink_metadata(&full).ok()?;
        let canonical = full.canonicalize().ok()?;
        let root = self.root.canonicalize().ok()?;
        if !meta.is_file() || !canonical.starts_with(&root) {
            return None;
        }
        let bytes = std::fs::read(&canonical).ok()?;
        self.read.borrow_mut().insert(path, bytes.clone());
        Some(bytes)
    }
}

/// Loads an upload or stored blob: one scene file, or a zip/usdz bundle
/// holding the scene and the files it references. `name` (a file name)
/// only labels errors.
pub fn load(
    name: Option<&str>,
    bytes: &[u8],
    limits: &ImportLimits,
) -> Result<SceneDesc, ImportError> {
    load_with(name, bytes, ImportBudget::new(limits))
}

/// [`load`] charging `budget` (whose limits apply), so a caller can cancel
/// it through [`ImportBudget::cancelled_by`]. Run it on an
/// [`import_thread`](super::import_thread): the readers recurse as deep as
/// the depth limit lets a file nest.
pub fn load_with(
    name: Option<&str>,
    bytes: &[u8],
    budget: ImportBudget,
) -> Result<SceneDesc, ImportError> {
    let budget = Rc::new(budget);
    let name = name
        .and_then(|n| n.rsplit(['/', '\\']).next())
        .filter(|n| !n.is_empty())
        .unwrap_or("scene");
    // The readers we build on are not all panic-free on hostile input (the
    // gltf crate's validation indexes accessors unchecked; proptest found
    // it): a panic must become this upload's error, not take down the
    // coordinator or a worker.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        load_guarded(name, bytes, &budget)
    }))
    .unwrap_or_else(|_| {
        Err(ImportError::Malformed {
            file: name.to_string(),
            message: "the scene reader failed on this file (it is malformed, or uses a \
                      feature the reader does not support)"
                .into(),
        })
    })
}

fn load_guarded(
    name: &str,
    bytes: &[u8],
    budget: &Rc<ImportBudget>,
) -> Result<SceneDesc, ImportError> {
    let limits = budget.limits();
    if bytes.len() as u64 > limits.max_upload_bytes {
        return Err(ImportError::Limit {
            file: name.to_string(),
            limit: Limit::UploadBytes,
            message: format!(
                "{} bytes, at most {} allowed",
                bytes.len(),
                limits.max_upload_bytes
            ),
        });
    }
    if SceneFormat::detect(bytes) == Some(SceneFormat::Zip) {
        let bundle = Bundle::read(name, bytes, budget)?;
        let root = bundle_root(name, &bundle)?;
        let root_bytes = bundle.get(&root).unwrap_or_default().to_vec();
        return import_root(&root, &root_bytes, Rc::new(bundle), budget);
    }
    import_root(name, bytes, Rc::new(NoFiles), budget)
}

/// The root scene of a bundle: the first entry when it is a scene (the usdz
/// rule, and how `render` writes bundles), else the one scene file nearest
/// the top.
fn bundle_root(archive: &str, bundle: &Bundle) -> Result<String, ImportError> {
    let malformed = |message: String| ImportError::Malformed {
        file: archive.to_string(),
        message,
    };
    if let Some(first) = bundle.paths().next()
        && SceneFormat::is_scene_name(first)
    {
        return Ok(first.to_string());
    }
    let scenes: Vec<&str> = bundle
        .paths()
        .filter(|p| SceneFormat::is_scene_name(p))
        .collect();
    let depth = |p: &str| p.matches('/').count();
    let Some(top) = scenes.iter().map(|p| depth(p)).min() else {
        return Err(malformed(format!(
            "the bundle holds no scene file (.json, .gltf, .glb, .obj, .usda, .usdc, .usd) among its {} files",
            bundle.file_count()
        )));
    };
    let candidates: Vec<&str> = scenes.into_iter().filter(|p| depth(p) == top).collect();
    match candidates.as_slice() {
        [one] => Ok(one.to_string()),
        many => Err(malformed(format!(
            "the bundle holds several scene files at its top level ({}); put the root scene first in the archive or keep one",
            many.join(", ")
        ))),
    }
}

/// Imports the root scene `name` (a path inside the upload) with the other
/// files of the upload in `files`.
fn import_root(
    name: &str,
    bytes: &[u8],
    files: Rc<dyn SceneFiles>,
    budget: &Rc<ImportBudget>,
) -> Result<SceneDesc, ImportError> {
    let files: Rc<dyn SceneFiles> = Rc::new(Metered {
        inner: files,
        budget: budget.clone(),
        root: name.to_string(),
    });
    // A bound crossed where a reader could only say "missing" or "failed"
    // is the real reason, whatever the reader made of it.
    import_format(name, bytes, files, budget).map_err(|e| budget.tripped().unwrap_or(e))
}

fn import_format(
    name: &str,
    bytes: &[u8],
    files: Rc<dyn SceneFiles>,
    budget: &Rc<ImportBudget>,
) -> Result<SceneDesc, ImportError> {
    let limits = budget.limits();
    let dir = parent(name).to_string();
    let resolve = |reference: &str| join(&dir, reference).and_then(|p| files.read(&p));
    let format = SceneFormat::detect(bytes).ok_or_else(|| ImportError::Malformed {
        file: name.to_string(),
        message: "not a scene: expected our JSON, glTF (.gltf/.glb), OBJ, USD (.usda/.usdc/.usdz) or a zip bundle".into(),
    })?;
    let desc = match format {
        SceneFormat::Json => {
            let mut desc =
                SceneDesc::from_json(bytes).map_err(|e| ImportError::Scene(e, name.to_string()))?;
            // Texture files resolve next to the scene, like every other format's.
            for texture in desc.textures.values_mut() {
                if let TextureDesc::File { path } = texture {
                    let bytes = resolve(path).ok_or_else(|| ImportError::Reference {
                        file: name.to_string(),
                        reference: path.clone(),
                        reason: super::NOT_FOUND.into(),
                    })?;
                    *texture = super::texture::decode(path, &bytes, budget)?;
                }
            }
            desc
        }
        SceneFormat::Gltf | SceneFormat::Glb => {
            gltf::import_with_budget(name, bytes, &resolve, budget)?
        }
        SceneFormat::Obj => obj::import_with_budget(name, bytes, &resolve, budget)?,
        SceneFormat::Usda | SceneFormat::Usdc => {
            // The USD reader picks its parser by extension.
            let ext = if format == SceneFormat::Usda {
                "usda"
            } else {
                "usdc"
            };
            let id = if name.ends_with(&format!(".{ext}")) || name.ends_with(".usd") {
                name.to_string()
            } else {
                format!("{name}.{ext}")
            };
            usd::import(&id, bytes, files.clone(), budget.clone())?
        }
        SceneFormat::Zip => {
            return Err(ImportError::Malformed {
                file: name.to_string(),
                message: "a zip inside a bundle is not supported; unpack it into the bundle".into(),
            });
        }
    };
    let triangles = triangle_count(&desc);
    if triangles > limits.max_triangles {
        return Err(ImportError::Limit {
            file: name.to_string(),
            limit: Limit::Triangles,
            message: format!(
                "{triangles} triangles, at most {} allowed",
                limits.max_triangles
            ),
        });
    }
    Ok(desc)
}

/// Triangles the scene flattens to (what BVH memory and build time scale with).
pub fn triangle_count(desc: &SceneDesc) -> u64 {
    desc.shapes
        .iter()
        .map(|s| match s {
            ShapeDesc::Quad { .. } => 2,
            ShapeDesc::Cube { .. } => 12,
            ShapeDesc::Mesh { triangles, .. } => triangles.len() as u64,
            ShapeDesc::Sphere { .. } => 0,
        })
        .sum()
}

/// A scene file on disk, loaded, and what to upload for it.
#[derive(Debug)]
pub struct LoadedFile {
    pub desc: SceneDesc,
    /// The file itself, or — when it references other files — a zip
    /// bundle of it (first) and them, which [`load`] reads back identically.
    pub upload: Vec<u8>,
}

/// Loads `path`, resolving references next to it on disk (regular files
/// below its directory only).
pub fn load_file(path: &Path, limits: &ImportLimits) -> Result<LoadedFile, ImportError> {
    let label = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| ImportError::Malformed {
        file: label.clone(),
        message: format!("cannot read: {e}"),
    })?;
    if SceneFormat::detect(&bytes) == Some(SceneFormat::Zip) {
        let name = path.file_name().map(|n| n.to_string_lossy().to_string());
        let desc = load(name.as_deref(), &bytes, limits)?;
        return Ok(LoadedFile {
            desc,
            upload: bytes,
        });
    }
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "scene".into());
    let dir = Rc::new(Directory {
        root: path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf(),
        read: RefCell::new(BTreeMap::new()),
    });
    let desc = import_root(
        &file_name,
        &bytes,
        dir.clone(),
        &Rc::new(ImportBudget::new(limits)),
    )?;
    let referenced = dir.read.take();
    if referenced.is_empty() {
        return Ok(LoadedFile {
            desc,
            upload: bytes,
        });
    }
    let upload =
        write_bundle(&file_name, &bytes, &referenced).map_err(|e| ImportError::Malformed {
            file: label,
            message: format!("cannot bundle it with its references: {e}"),
        })?;
    Ok(LoadedFile { desc, upload })
}

/// A zip of the root scene (first, so it is the bundle's root) and the files it references.
fn write_bundle(
    root: &str,
    bytes: &[u8],
    files: &BTreeMap<String, Vec<u8>>,
) -> zip::result::ZipResult<Vec<u8>> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        // Fixed timestamps: the same files give the same bundle, hence the same hash.
        .last_modified_time(zip::DateTime::default());
    w.start_file(root, options)?;
    w.write_all(bytes)?;
    for (path, data) in files {
        w.start_file(path.as_str(), options)?;
        w.write_all(data)?;
    }
    Ok(w.finish()?.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_are_told_from_content_alone() {
        let cases: [(&[u8], SceneFormat); 8] = [
            (b"PK\x03\x04rest", SceneFormat::Zip),
            (b"glTF\x02\x00\x00\x00", SceneFormat::Glb),
            (b"PXR-USDC", SceneFormat::Usdc),
            (b"#usda 1.0\n", SceneFormat::Usda),
            (br#"{"asset":{"version":"2.0"}}"#, SceneFormat::Gltf),
            (
                br#"{"asset":{"version":"2.0"},"nodes":[{"#,
                SceneFormat::Gltf,
            ),
            (br#" {"format":1}"#, SceneFormat::Json),
            (b"v 0 0 0\n", SceneFormat::Obj),
        ];
        for (bytes, want) in cases {
            assert_eq!(SceneFormat::detect(bytes), Some(want), "{bytes:?}");
        }
        assert_eq!(SceneFormat::detect(&[0xff, 0xfe, 0x00, 0x80]), None);
    }

    #[test]
    fn an_upload_over_the_size_limit_is_refused_naming_the_limit() {
        let limits = ImportLimits {
            max_upload_bytes: 4,
            ..ImportLimits::default()
        };
        let err = load(Some("a.obj"), b"v 0 0 0\n", &limits).unwrap_err();
        assert!(
            matches!(
                err,
                ImportError::Limit {
                    limit: Limit::UploadBytes,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("max_upload_bytes"), "{err}");
    }

    fn png(rgb: [u8; 3]) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        image::RgbImage::from_pixel(2, 2, image::Rgb(rgb))
            .write_to(&mut out, image::ImageFormat::Png)
            .unwrap();
        out.into_inner()
    }

    fn zip_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
        let files: BTreeMap<String, Vec<u8>> = entries[1..]
            .iter()
            .map(|(n, b)| (n.to_string(), b.to_vec()))
            .collect();
        write_bundle(entries[0].0, entries[0].1, &files).unwrap()
    }

    fn albedo(desc: &SceneDesc) -> [f32; 3] {
        let ShapeDesc::Mesh { material, .. } = &desc.shapes[0] else {
            panic!("{:?}", desc.shapes[0])
        };
        match desc.materials[material] {
            crate::scene::MaterialDesc::Diffuse { albedo } => albedo,
            ref m => panic!("{m:?}"),
        }
    }

    /// The texture and scale of the first shape's textured diffuse material.
    fn textured(desc: &SceneDesc) -> (&crate::scene::TextureDesc, [f32; 3]) {
        let ShapeDesc::Mesh { material, .. } = &desc.shapes[0] else {
            panic!("{:?}", desc.shapes[0])
        };
        match &desc.materials[material] {
            crate::scene::MaterialDesc::DiffuseTexture { texture, scale } => {
                (&desc.textures[texture], *scale)
            }
            m => panic!("{m:?}"),
        }
    }

    #[test]
    fn base_colour_textures_become_textured_diffuse_materials_scaled_by_the_colour() {
        let tex = png([255, 188, 255]);
        let texels = crate::scene::TextureDesc::Rgb8 {
            width: 2,
            height: 2,
            data: [255u8, 188, 255].repeat(4),
        };
        let obj = "mtllib m.mtl\nusemtl m\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
        let mtl = "newmtl m\nKd 0.5 0.8 1\nmap_Kd tex/a.png\n";
        let bundle = zip_of(&[
            ("s.obj", obj.as_bytes()),
            ("m.mtl", mtl.as_bytes()),
            ("tex/a.png", &tex),
        ]);
        let desc = load(None, &bundle, &ImportLimits::default()).unwrap();
        assert_eq!(textured(&desc), (&texels, [0.5, 0.8, 1.0]), "OBJ map_Kd");

        let gltf = r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":0}],
            "meshes":[{"primitives":[{"attributes":{"POSITION":0},"material":0}]}],
            "materials":[{"pbrMetallicRoughness":{"baseColorFactor":[0.5,0.8,1,1],"metallicFactor":0,"baseColorTexture":{"index":0}}}],
            "textures":[{"source":0}],"images":[{"uri":"tex/a.png"}],
            "buffers":[{"uri":"tri.bin","byteLength":36}],"bufferViews":[{"buffer":0,"byteLength":36}],
            "accessors":[{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}]}"#;
        let tri: Vec<u8> = [0f32, 0., 0., 1., 0., 0., 0., 1., 0.]
            .iter()
            .flat_map(|f| f.to_le_bytes())
            .collect();
        let bundle = zip_of(&[
            ("s.gltf", gltf.as_bytes()),
            ("tri.bin", &tri),
            ("tex/a.png", &tex),
        ]);
        let desc = load(None, &bundle, &ImportLimits::default()).unwrap();
        assert_eq!(textured(&desc), (&texels, [0.5, 0.8, 1.0]), "glTF");

        let small = ImportLimits {
            max_texture_dimension: 1,
            ..ImportLimits::default()
        };
        let err = load(None, &bundle, &small).unwrap_err();
        assert!(
            matches!(
                err,
                ImportError::Limit {
                    limit: Limit::TextureDimension,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn a_file_on_disk_uploads_as_a_bundle_of_it_and_its_references_that_loads_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let obj = "mtllib sub/m.mtl\nusemtl red\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        std::fs::write(dir.path().join("q.obj"), obj).unwrap();
        std::fs::write(dir.path().join("sub/m.mtl"), "newmtl red\nKd 0.8 0.1 0.1\n").unwrap();
        let loaded = load_file(&dir.path().join("q.obj"), &ImportLimits::default()).unwrap();
        assert!(
            loaded.upload.starts_with(ZIP_MAGIC),
            "references make it a bundle"
        );
        let again = load(None, &loaded.upload, &ImportLimits::default()).unwrap();
        assert_eq!(again, loaded.desc);
        assert_eq!(albedo(&again), [0.8, 0.1, 0.1]);
        // The same files give the same bundle, hence the same scene hash.
        let twice = load_file(&dir.path().join("q.obj"), &ImportLimits::default()).unwrap();
        assert_eq!(twice.upload, loaded.upload);

        let plain = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
        std::fs::write(dir.path().join("plain.obj"), plain).unwrap();
        let loaded = load_file(&dir.path().join("plain.obj"), &ImportLimits::default()).unwrap();
        assert_eq!(
            loaded.upload,
            plain.as_bytes(),
            "no references: the file itself"
        );
    }

    #[cfg(unix)]
    #[test]
    fn symlinks_out_of_the_scene_directory_are_not_followed() {
        let outside = tempfile::tempdir().unwrap();
        std::fs::write(outside.path().join("m.mtl"), "newmtl red\nKd 1 0 0\n").unwrap();
        let dir = tempfile::tempdir().unwrap();
        std::os::unix::fs::symlink(outside.path().join("m.mtl"), dir.path().join("m.mtl")).unwrap();
        std::fs::write(
            dir.path().join("s.obj"),
            "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        )
        .unwrap();
        let err = load_file(&dir.path().join("s.obj"), &ImportLimits::default()).unwrap_err();
        assert!(
            matches!(&err, ImportError::Reference { reference, .. } if reference == "m.mtl"),
            "{err}"
        );
        assert!(
            err.to_string().contains("symlinks are not followed"),
            "{err}"
        );
    }

    #[test]
    fn a_triangle_limit_counts_flattened_triangles() {
        let obj = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n";
        let limits = ImportLimits {
            max_triangles: 1,
            ..ImportLimits::default()
        };
        let err = load(Some("q.obj"), obj.as_bytes(), &limits).unwrap_err();
        assert!(
            matches!(
                err,
                ImportError::Limit {
                    limit: Limit::Triangles,
                    ..
                }
            ),
            "{err}"
        );
        assert!(load(Some("q.obj"), obj.as_bytes(), &ImportLimits::default()).is_ok());
    }
}
