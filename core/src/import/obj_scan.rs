//! What `tobj` (4.0.5) assumes of OBJ and MTL text and does not check,
//! checked before it parses.
//!
//! The fuzzer (`fuzz/`, target `obj`) found tobj panicking on:
//! - an MTL colour with fewer than three numbers (`Kd 0.5`): it unwraps a
//!   conversion to `[f32; 3]`. The MTL specification allows it ("g and b
//!   are optional; if only r is specified, then g and b are assumed to be
//!   equal to r"), so [`mtl`] writes such a colour out in full, and names
//!   the forms we do not read (`spectral`, `xyz`);
//! - a face index near `isize::MIN` or `isize::MAX`: relative-index and
//!   bounds arithmetic overflows (a panic with debug assertions, a wrapped
//!   index that reads another vertex without them). [`obj`] refuses every
//!   index that names no element, with the line it is on: 0 (OBJ counts
//!   from 1), a relative index reaching before the first element, or an
//!   absolute one past the last element of the file.

use std::borrow::Cow;

use super::ImportError;

fn malformed(file: &str, message: impl Into<String>) -> ImportError {
    ImportError::Malformed {
        file: file.to_string(),
        message: message.into(),
    }
}

/// The element kinds a face vertex refers to, in `v/vt/vn` order.
const KINDS: [(&str, &str); 3] = [
    ("v", "vertex position"),
    ("vt", "texture coordinate"),
    ("vn", "normal"),
];

/// `bytes` as tobj reads it: lines split at `\n`, each UTF-8 or not (tobj
/// stops at the first line that is not, after acting on those before it).
fn lines(bytes: &[u8]) -> impl Iterator<Item = Option<&str>> {
    bytes
        .split_inclusive(|&b| b == b'\n')
        .map(|line| std::str::from_utf8(line).ok())
}

/// Checks every face and line element's indices in `bytes` (an OBJ file).
/// Text tobj cannot parse is left for tobj to refuse.
pub(super) fn obj(file_name: &str, bytes: &[u8]) -> Result<(), ImportError> {
    // tobj stops reading at the first line that is not UTF-8.
    let text: Vec<&str> = lines(bytes).map_while(|l| l).collect();
    let mut total = [0u64; 3];
    for line in text.iter().copied() {
        if let Some(kind) = element_kind(line) {
            total[kind] += 1;
        }
    }
    let mut so_far = [0u64; 3];
    for (number, line) in text.iter().copied().enumerate() {
        if let Some(kind) = element_kind(line) {
            so_far[kind] += 1;
            continue;
        }
        let mut words = line.split_whitespace();
        if !matches!(words.next(), Some("f" | "l")) {
            continue;
        }
        for vertex in words {
            for (kind, part) in vertex.split('/').enumerate().take(3) {
                let Ok(index) = part.parse::<i64>() else {
                    continue; // empty (`1//3`) or not a number: tobj's to judge
                };
                let (_, name) = KINDS[kind];
                let problem = if index == 0 {
                    Some("0, but OBJ indices start at 1".to_string())
                } else if index < 0 && index.unsigned_abs() > so_far[kind] {
                    Some(format!(
                        "{index}, reaching before the first; {} are defined above it",
                        so_far[kind]
                    ))
                } else if index > 0 && index as u64 > total[kind] {
                    Some(format!("{index}, but the file defines {}", total[kind]))
                } else {
                    None
                };
                if let Some(problem) = problem {
                    return Err(malformed(
                        file_name,
                        format!("line {}: {name} index {problem}", number + 1),
                    ));
                }
            }
        }
    }
    Ok(())
}

/// Which element list a line adds to (as tobj counts them), if any.
fn element_kind(line: &str) -> Option<usize> {
    let first = line.split_whitespace().next()?;
    KINDS.iter().position(|(keyword, _)| *keyword == first)
}

/// `bytes` (an MTL file) with every one-number colour written as three,
/// as the MTL specification defines it; a colour tobj cannot read is
/// refused by name.
pub(super) fn mtl<'a>(file_name: &str, bytes: &'a [u8]) -> Result<Cow<'a, [u8]>, ImportError> {
    let mut out: Option<Vec<u8>> = None;
    let mut offset = 0;
    for (number, line) in lines(bytes).enumerate() {
        // What tobj reads of the file ends at its first non-UTF-8 line.
        let Some(line) = line else {
            break;
        };
        let start = offset;
        offset += line.len();
        let mut words = line.split_whitespace();
        let rewritten = match words.next() {
            Some(key @ ("Ka" | "Kd" | "Ks" | "Ke")) => {
                let values: Vec<&str> = words.collect();
                match values.as_slice() {
                    [form, ..] if *form == "spectral" || *form == "xyz" => {
                        return Err(malformed(
                            file_name,
                            format!(
                                "line {}: `{key} {form}` colours are not supported; \
                                 give the colour as `{key} r g b`",
                                number + 1
                            ),
                        ));
                    }
                    [r] => Some(format!("{key} {r} {r} {r}\n")),
                    [_, _] | [] => {
                        return Err(malformed(
                            file_name,
                            format!(
                                "line {}: `{key}` needs one number (grey) or three (r g b), \
                                 found {}",
                                number + 1,
                                values.len()
                            ),
                        ));
                    }
                    _ => None,
                }
            }
            _ => None,
        };
        match (rewritten, &mut out) {
            (Some(new), out) => out
                .get_or_insert_with(|| bytes[..start].to_vec())
                .extend_from_slice(new.as_bytes()),
            (None, Some(out)) => out.extend_from_slice(line.as_bytes()),
            (None, None) => {}
        }
    }
    Ok(match out {
        Some(mut s) => {
            s.extend_from_slice(&bytes[offset..]);
            Cow::Owned(s)
        }
        None => Cow::Borrowed(bytes),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(e: ImportError) -> String {
        e.to_string()
    }

    #[test]
    fn indices_that_name_an_element_pass() {
        let text =
            b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf -3 -2 -1\nf 1//1 2 3\nvn 0 0 1\n";
        assert!(obj("a.obj", text).is_ok());
    }

    #[test]
    fn index_zero_is_refused_with_its_line() {
        let e = message(obj("a.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n").unwrap_err());
        assert!(e.contains("line 4") && e.contains("start at 1"), "{e}");
    }

    #[test]
    fn relative_index_before_the_first_element_is_refused() {
        let e = message(obj("a.obj", b"v 0 0 0\nf -2 1 1\nv 1 0 0\n").unwrap_err());
        assert!(e.contains("line 2") && e.contains("-2"), "{e}");
    }

    #[test]
    fn extreme_indices_are_refused_not_wrapped() {
        for index in [i64::MIN, i64::MAX, -9223372036854775807] {
            let text = format!("v 0 0 0\nvt 0 0\nf 1/{index} 1/1 1/1\n");
            let e = message(obj("a.obj", text.as_bytes()).unwrap_err());
            assert!(e.contains("texture coordinate index"), "{e}");
        }
    }

    #[test]
    fn one_number_colour_means_grey() {
        let out = mtl("a.mtl", b"newmtl m\nKd 0.5\nKs 1 0 0\n").unwrap();
        assert_eq!(&*out, b"newmtl m\nKd 0.5 0.5 0.5\nKs 1 0 0\n");
    }

    #[test]
    fn lines_before_bytes_that_are_not_text_are_checked_too() {
        let e = message(mtl("a.mtl", b"newmtl m\nKd 1 0\n\x89PNG\xff\n").unwrap_err());
        assert!(e.contains("line 2"), "{e}");
        let out = mtl("a.mtl", b"Kd 1\n\x89PNG\xff\nKd 2\n").unwrap();
        assert_eq!(&*out, b"Kd 1 1 1\n\x89PNG\xff\nKd 2\n");
        let e = message(obj("a.obj", b"v 0 0 0\nf 1 2 3\n\xff\n").unwrap_err());
        assert!(e.contains("line 2"), "{e}");
    }

    #[test]
    fn three_number_colours_are_left_as_they_are() {
        let bytes = b"newmtl m\nKd 0.5 0.2 0.1\n";
        assert!(matches!(mtl("a.mtl", bytes).unwrap(), Cow::Borrowed(_)));
    }

    #[test]
    fn colour_forms_we_do_not_read_are_named() {
        let e = message(mtl("a.mtl", b"newmtl m\nKd spectral ident.rfl 1.0\n").unwrap_err());
        assert!(e.contains("`Kd spectral`") && e.contains("line 2"), "{e}");
        let e = message(mtl("a.mtl", b"newmtl m\nKa 0.1 0.2\n").unwrap_err());
        assert!(e.contains("found 2"), "{e}");
    }
}
