//! Scene bundles: a zip (or usdz, which is a zip) holding a scene and the
//! files it references. Entries are read into memory under
//! [`ImportLimits`]: declared sizes are checked before inflating, and each
//! entry is inflated through a bound of its declared size plus one byte,
//! since a zip bomb's headers lie: an entry that inflates past what it
//! declares is refused after one byte too many, never read to the end. Entry
//! names must be plain relative paths; symlinks, absolute paths and `..` are
//! refused rather than skipped, so a user learns why a file is "missing".

use std::collections::BTreeMap;
use std::io::{Cursor, Read};

use super::limits::{ImportLimits, Limit};
use super::{ImportBudget, ImportError, check_relative_reference};

/// The first bytes of every zip archive (a local file header).
pub(crate) const ZIP_MAGIC: &[u8] = b"PK\x03\x04";

/// Files of a bundle by normalised relative path (`/`-separated), plus the
/// order they appear in the archive (usdz: the first is the root layer).
#[derive(Debug, Default)]
pub struct Bundle {
    files: BTreeMap<String, Vec<u8>>,
    order: Vec<String>,
}

impl Bundle {
    /// Unpacks `bytes` (named `archive` in errors) under `budget`'s limits.
    pub fn read(archive: &str, bytes: &[u8], budget: &ImportBudget) -> Result<Bundle, ImportError> {
        let limits = budget.limits();
        let malformed = |message: String| ImportError::Malformed {
            file: archive.to_string(),
            message,
        };
        let mut zip = zip::ZipArchive::new(Cursor::new(bytes))
            .map_err(|e| malformed(format!("not a readable zip archive: {e}")))?;
        if zip.len() > limits.max_entries {
            return Err(ImportError::Limit {
                file: archive.to_string(),
                limit: Limit::Entries,
                message: format!(
                    "{} entries, at most {} allowed",
                    zip.len(),
                    limits.max_entries
                ),
            });
        }
        // Declared sizes first: refuse a bomb before inflating any of it.
        let mut declared = 0u64;
        for i in 0..zip.len() {
            let entry = zip
                .by_index_raw(i)
                .map_err(|e| malformed(format!("entry {i}: {e}")))?;
            declared = declared.saturating_add(entry.size());
            check_ratio(
                archive,
                entry.name(),
                entry.size(),
                entry.compressed_size(),
                limits,
            )?;
        }
        if declared > limits.max_uncompressed_bytes {
            return Err(uncompressed_limit(archive, declared, limits));
        }

        let mut bundle = Bundle::default();
        let mut total = 0u64;
        for i in 0..zip.len() {
            let mut entry = zip
                .by_index(i)
                .map_err(|e| malformed(format!("entry {i}: {e}")))?;
            let name = entry.name().to_string();
            if entry.is_symlink() {
                return Err(ImportError::Reference {
                    file: archive.to_string(),
                    reference: name,
                    reason: "is a symbolic link; bundles may hold regular files only".into(),
                });
            }
            check_relative_reference(&name).map_err(|reason| ImportError::Reference {
                file: archive.to_string(),
                reference: name.clone(),
                reason,
            })?;
            if entry.is_dir() {
                continue;
            }
            if entry.encrypted() {
                return Err(malformed(format!("entry `{name}` is encrypted")));
            }
            budget.check_time(archive)?;
            let path = normalise(&name);
            // Actual bytes, capped at what the entry declares (the declared
            // total passed the limit above): one byte more proves a lie.
            let declared = entry.size();
            let remaining = limits.max_uncompressed_bytes.saturating_sub(total);
            let cap = declared.min(remaining);
            let mut data = Vec::with_capacity(usize::try_from(cap).unwrap_or(0));
            (&mut entry)
                .take(cap.saturating_add(1))
                .read_to_end(&mut data)
                .map_err(|e| malformed(format!("entry `{name}`: {e}")))?;
            if data.len() as u64 > declared {
                return Err(ImportError::Limit {
                    file: archive.to_string(),
                    limit: Limit::UncompressedBytes,
                    message: format!(
                        "entry `{name}` inflates to more than the {declared} bytes it declares \
                         (its header lies; the declared sizes are what the limit was checked against)"
                    ),
                });
            }
            total = total.saturating_add(data.len() as u64);
            if total > limits.max_uncompressed_bytes {
                return Err(uncompressed_limit(archive, total, limits));
            }
            check_ratio(
                archive,
                &name,
                data.len() as u64,
                entry.compressed_size(),
                limits,
            )?;
            if bundle.files.insert(path.clone(), data).is_some() {
                return Err(malformed(format!("entry `{name}` appears twice")));
            }
            bundle.order.push(path);
        }
        Ok(bundle)
    }

    /// The bytes of the file at `path` (relative to the bundle's root).
    pub fn get(&self, path: &str) -> Option<&[u8]> {
        self.files.get(&normalise(path)).map(Vec::as_slice)
    }

    /// Paths in archive order.
    pub fn paths(&self) -> impl Iterator<Item = &str> {
        self.order.iter().map(String::as_str)
    }

    /// Files in the bundle (directories not counted).
    pub fn file_count(&self) -> usize {
        self.order.len()
    }
}

fn uncompressed_limit(archive: &str, bytes: u64, limits: &ImportLimits) -> ImportError {
    ImportError::Limit {
        file: archive.to_string(),
        limit: Limit::UncompressedBytes,
        message: format!(
            "entries decompress to more than {} bytes (at least {bytes})",
            limits.max_uncompressed_bytes
        ),
    }
}

fn check_ratio(
    archive: &str,
    name: &str,
    size: u64,
    compressed: u64,
    limits: &ImportLimits,
) -> Result<(), ImportError> {
    // Tiny entries compress arbitrarily well (a 0-byte file "stores" in 2
    // bytes); only a ratio on something sizeable says bomb.
    const SMALL: u64 = 64 << 10;
    if size > SMALL && size / compressed.max(1) > limits.max_compression_ratio {
        return Err(ImportError::Limit {
            file: archive.to_string(),
            limit: Limit::CompressionRatio,
            message: format!(
                "entry `{name}` inflates {compressed} bytes to {size} (ratio over {})",
                limits.max_compression_ratio
            ),
        });
    }
    Ok(())
}

/// `a/./b//c` → `a/b/c`, `\` treated as `/` (zips made on Windows).
pub(crate) fn normalise(path: &str) -> String {
    path.replace('\\', "/")
        .split('/')
        .filter(|c| !c.is_empty() && *c != ".")
        .collect::<Vec<_>>()
        .join("/")
}

/// `reference` made relative to the bundle root, given the directory of the
/// file that names it; `None` when it would leave the bundle.
pub(crate) fn join(dir: &str, reference: &str) -> Option<String> {
    let mut parts: Vec<&str> = dir.split('/').filter(|c| !c.is_empty()).collect();
    for c in reference.split(['/', '\\']) {
        match c {
            "" | "." => {}
            ".." => {
                parts.pop()?;
            }
            c => parts.push(c),
        }
    }
    Some(parts.join("/"))
}

/// The directory part of a bundle path (`a/b/c.obj` → `a/b`).
pub(crate) fn parent(path: &str) -> &str {
    path.rsplit_once('/').map_or("", |(d, _)| d)
}

#[cfg(test)]
mod tests {
    use std::io::Write;

    use super::*;

    fn zip_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        for (name, data) in entries {
            w.start_file(*name, zip::write::SimpleFileOptions::default())
                .unwrap();
            w.write_all(data).unwrap();
        }
        w.finish().unwrap().into_inner()
    }

    #[test]
    fn bundle_entries_read_back_in_archive_order() {
        let z = zip_of(&[("scene.obj", b"v 0 0 0\n"), ("./tex/a.png", b"png")]);
        let b = Bundle::read("b.zip", &z, &ImportBudget::new(&ImportLimits::default())).unwrap();
        assert_eq!(b.paths().collect::<Vec<_>>(), ["scene.obj", "tex/a.png"]);
        assert_eq!(b.get("tex//a.png"), Some(&b"png"[..]));
    }

    #[test]
    fn escaping_entry_names_are_refused_by_name() {
        for bad in ["../evil.obj", "/etc/passwd", "a/../../b"] {
            let z = zip_of(&[(bad, b"x")]);
            let err = Bundle::read("b.zip", &z, &ImportBudget::new(&ImportLimits::default()))
                .unwrap_err();
            assert!(
                matches!(&err, ImportError::Reference { reference, .. } if reference == bad),
                "{bad}: {err}"
            );
        }
    }

    #[test]
    fn a_zip_bomb_is_refused_by_ratio_before_inflating() {
        let zeros = vec![0u8; 8 << 20];
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        w.start_file(
            "bomb.bin",
            zip::write::SimpleFileOptions::default()
                .compression_method(zip::CompressionMethod::Deflated),
        )
        .unwrap();
        w.write_all(&zeros).unwrap();
        let z = w.finish().unwrap().into_inner();
        let err =
            Bundle::read("b.zip", &z, &ImportBudget::new(&ImportLimits::default())).unwrap_err();
        assert!(
            matches!(
                err,
                ImportError::Limit {
                    limit: Limit::CompressionRatio,
                    ..
                }
            ),
            "{err}"
        );
        let limits = ImportLimits {
            max_compression_ratio: u64::MAX,
            max_uncompressed_bytes: 1 << 20,
            ..ImportLimits::default()
        };
        let err = Bundle::read("b.zip", &z, &ImportBudget::new(&limits)).unwrap_err();
        assert!(
            matches!(
                err,
                ImportError::Limit {
                    limit: Limit::UncompressedBytes,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn too_many_entries_are_refused() {
        let names: Vec<String> = (0..5).map(|i| format!("f{i}")).collect();
        let entries: Vec<(&str, &[u8])> = names.iter().map(|n| (n.as_str(), &b""[..])).collect();
        let limits = ImportLimits {
            max_entries: 4,
            ..ImportLimits::default()
        };
        let err =
            Bundle::read("b.zip", &zip_of(&entries), &ImportBudget::new(&limits)).unwrap_err();
        assert!(
            matches!(
                err,
                ImportError::Limit {
                    limit: Limit::Entries,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn joined_references_stay_inside_the_bundle() {
        assert_eq!(join("a/b", "c.png").as_deref(), Some("a/b/c.png"));
        assert_eq!(join("a/b", "../c.png").as_deref(), Some("a/c.png"));
        assert_eq!(join("", "../c.png"), None);
    }
}
