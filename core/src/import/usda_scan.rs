//! A lexical pre-scan of USDA text for how deeply its brackets nest,
//! before the `openusd` parser sees it. That parser is recursive descent
//! with no depth bound: a prim body `{`, a metadata block `(`, an array
//! `[`, a dictionary and a variant set each cost it a few stack frames
//! (`read_prim` → `read_prim_body` → `parse_block` → `read_prim`, and
//! `parse_dictionary` likewise), and a variable expression in a backquoted
//! string (`"`${A}`"`) is parsed recursively too. Every recursion there
//! opens a bracket, so bounding bracket nesting bounds its stack; this
//! scan is a loop with O(1) state, one pass over the bytes.
//!
//! A second scan ([`check_names`]) refuses what sends `openusd`'s path
//! arithmetic into an endless recursion: a prim name that is not an
//! identifier, or a path literal whose braces are not variant selections
//! (`/A}B`: its `Path::parent` of `/}` is `/}` itself, and composition walks
//! up parents forever). Found by the fuzzer; see `fuzz/regressions/`.

/// Where a layer's nesting first passes the limit.
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct TooDeep {
    /// 1-based line of the bracket that went one level too deep.
    pub line: usize,
    /// Whether it was inside a string (a variable expression).
    pub in_expression: bool,
}

/// Checks that brackets (`{`, `(`, `[`) nest at most `max` deep in the
/// USDA `text`, outside comments, strings and asset paths, and inside
/// backquoted expression strings (counted on their own, from zero).
pub(crate) fn check_nesting(text: &[u8], max: usize) -> Result<(), TooDeep> {
    let mut depth = 0usize;
    let mut line = 1usize;
    let mut i = 0usize;
    let n = text.len();
    while i < n {
        let c = text[i];
        match c {
            b'\n' => line += 1,
            b'#' => {
                // A comment (the `#usda 1.0` header is one) runs to the line's end.
                while i < n && text[i] != b'\n' {
                    i += 1;
                }
                continue;
            }
            b'"' | b'\'' => {
                let triple = i + 2 < n && text[i + 1] == c && text[i + 2] == c;
                let open = if triple { 3 } else { 1 };
                let start = i + open;
                let expression = text.get(start) == Some(&b'`');
                let mut inner = 0usize;
                let mut j = start;
                loop {
                    if j >= n {
                        return Ok(()); // unterminated: the parser reports it
                    }
                    let d = text[j];
                    if d == b'\\' {
                        j += 2;
                        continue;
                    }
                    if d == b'\n' {
                        line += 1;
                    }
                    let closes = if triple {
                        j + 2 < n && d == c && text[j + 1] == c && text[j + 2] == c
                    } else {
                        d == c
                    };
                    if closes {
                        i = j + open;
                        break;
                    }
                    if expression {
                        match d {
                            b'{' | b'(' | b'[' => {
                                inner += 1;
                                if inner > max {
                                    return Err(TooDeep {
                                        line,
                                        in_expression: true,
                                    });
                                }
                            }
                            b'}' | b')' | b']' => inner = inner.saturating_sub(1),
                            _ => {}
                        }
                    }
                    j += 1;
                }
                continue;
            }
            b'@' => {
                // An asset path: `@path@`, or `@@@path@@@` (which may hold `@`).
                let triple = text[i..].starts_with(b"@@@");
                let (open, close): (usize, &[u8]) = if triple { (3, b"@@@") } else { (1, b"@") };
                let mut j = i + open;
                while j < n && !text[j..].starts_with(close) {
                    if text[j] == b'\n' {
                        line += 1;
                    }
                    j += 1;
                }
                i = j + open;
                continue;
            }
            b'{' | b'(' | b'[' => {
                depth += 1;
                if depth > max {
                    return Err(TooDeep {
                        line,
                        in_expression: false,
                    });
                }
            }
            b'}' | b')' | b']' => depth = depth.saturating_sub(1),
            _ => {}
        }
        i += 1;
    }
    Ok(())
}

/// A prim name or a path that `openusd` cannot be trusted with.
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct BadName {
    /// 1-based line where it is.
    pub line: usize,
    /// The name or path, as written.
    pub text: String,
    /// What is wrong with it.
    pub why: &'static str,
}

/// Checks that every prim name (the string after `def`, `over` or `class`
/// and an optional type name) is an identifier, and that the braces of every
/// path literal (`<…>`) are variant selections `{set=variant}`, closed and
/// not nested. Comments, strings and asset paths are skipped as
/// [`check_nesting`] skips them.
pub(crate) fn check_names(text: &[u8]) -> Result<(), BadName> {
    let n = text.len();
    let (mut i, mut line) = (0usize, 1usize);
    // After `def`/`over`/`class`: the next string names a prim (a type name
    // may come between).
    let mut naming = false;
    while i < n {
        let c = text[i];
        match c {
            b'\n' => {
                line += 1;
                i += 1;
            }
            b'#' => {
                while i < n && text[i] != b'\n' {
                    i += 1;
                }
            }
            b'"' | b'\'' => {
                let triple = text[i..].starts_with(&[c, c, c]);
                let open = if triple { 3 } else { 1 };
                let (start, mut j) = (i + open, i + open);
                let (start_line, mut lines) = (line, 0);
                let end = loop {
                    if j >= n {
                        return Ok(()); // unterminated: the parser reports it
                    }
                    let d = text[j];
                    if d == b'\\' {
                        j += 2;
                        continue;
                    }
                    lines += (d == b'\n') as usize;
                    if (triple && text[j..].starts_with(&[c, c, c])) || (!triple && d == c) {
                        break j;
                    }
                    j += 1;
                };
                if std::mem::take(&mut naming) {
                    let name = String::from_utf8_lossy(&text[start..end]);
                    if !openusd::sdf::Path::is_valid_identifier(&name) {
                        return Err(BadName {
                            line: start_line,
                            text: name.into_owned(),
                            why: "a prim name must be an identifier (a letter or `_`, then letters, digits or `_`)",
                        });
                    }
                }
                line += lines;
                i = end + open;
            }
            b'@' => {
                let triple = text[i..].starts_with(b"@@@");
                let (open, close): (usize, &[u8]) = if triple { (3, b"@@@") } else { (1, b"@") };
                let mut j = i + open;
                while j < n && !text[j..].starts_with(close) {
                    line += (text[j] == b'\n') as usize;
                    j += 1;
                }
                i = j + open;
                naming = false;
            }
            b'<' => {
                let start = i + 1;
                let mut j = start;
                while j < n && text[j] != b'>' && text[j] != b'\n' {
                    j += 1;
                }
                let path = &text[start..j.min(n)];
                if j >= n || text[j] != b'>' {
                    return Err(BadName {
                        line,
                        text: String::from_utf8_lossy(path).into_owned(),
                        why: "a path `<…>` must close with `>` on its line",
                    });
                }
                if !variant_braces_close(path) {
                    return Err(BadName {
                        line,
                        text: String::from_utf8_lossy(path).into_owned(),
                        why: "a path's braces must be variant selections `{set=variant}`, closed and not nested",
                    });
                }
                i = j + 1;
                naming = false;
            }
            c if c.is_ascii_alphabetic() || c == b'_' => {
                let start = i;
                while i < n
                    && (text[i].is_ascii_alphanumeric() || matches!(text[i], b'_' | b':' | b'.'))
                {
                    i += 1;
                }
                let word = &text[start..i];
                if matches!(word, b"def" | b"over" | b"class") {
                    naming = true;
                }
                // Otherwise a type name keeps `naming` for the string after it.
            }
            c if c.is_ascii_whitespace() => i += 1,
            _ => {
                naming = false;
                i += 1;
            }
        }
    }
    Ok(())
}

/// Whether every brace of a path is in a `{…=…}` pair, closed and not nested.
fn variant_braces_close(path: &[u8]) -> bool {
    let mut open = false;
    for &b in path {
        match b {
            b'{' if open => return false,
            b'{' => open = true,
            b'}' if !open => return false,
            b'}' => open = false,
            _ => {}
        }
    }
    !open
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prim_names_must_be_identifiers_and_path_braces_variant_selections() {
        let good = "#usda 1.0\ndef Xform \"a_1\" (doc = \"}{\") {\n rel r = </a_1{v=s}b.x>\n over \"b\" {}\n class \"_c\" {}\n}\n";
        assert_eq!(check_names(good.as_bytes()), Ok(()));
        let name = "#usda 1.0\n\ndef Xform \"}ornell\" {}\n";
        assert_eq!(check_names(name.as_bytes()).unwrap_err().line, 3);
        let bare = "#usda 1.0\ndef \"}aterials\" {}\n";
        assert_eq!(check_names(bare.as_bytes()).unwrap_err().text, "}aterials");
        let open = "#usda 1.0\ndef \"a\" {\n rel r = </a/b.c<\n def \"x\" {}\n}\n";
        assert_eq!(check_names(open.as_bytes()).unwrap_err().line, 3);
        for path in ["</}a>", "</a/m}b>", "</a{v=s>", "</a{v={w}}>"] {
            let text = format!("#usda 1.0\ndef \"a\" {{ rel r = {path} }}\n");
            let e = check_names(text.as_bytes()).unwrap_err();
            assert!(e.why.contains("variant selections"), "{path}: {e:?}");
        }
    }

    fn nested_prims(n: usize) -> String {
        let mut s = String::from("#usda 1.0\n");
        for i in 0..n {
            s += &format!("def Xform \"x{i}\" {{\n");
        }
        s += &"}\n".repeat(n);
        s
    }

    #[test]
    fn nested_prim_blocks_count_one_level_each() {
        let text = nested_prims(10);
        assert_eq!(check_nesting(text.as_bytes(), 10), Ok(()));
        assert_eq!(
            check_nesting(text.as_bytes(), 9),
            Err(TooDeep {
                line: 11,
                in_expression: false
            })
        );
    }

    #[test]
    fn brackets_in_comments_strings_and_asset_paths_do_not_count() {
        let text = "#usda 1.0 ((((\n# {{{{\ndef \"a\" (doc = \"(((\" \n customData = { string s = '''{{\n{{''' }\n) {\n asset p = @a{b}.usda@\n asset q = @@@c(@)@@@\n}\n";
        assert_eq!(check_nesting(text.as_bytes(), 2), Ok(()));
        assert!(check_nesting(text.as_bytes(), 1).is_err());
    }

    #[test]
    fn expressions_in_backquoted_strings_are_bounded_too() {
        let deep = format!(
            "#usda 1.0\n(\n expressionVariables = {{ string A = \"`{}`\" }}\n)\n",
            "(".repeat(50)
        );
        assert_eq!(
            check_nesting(deep.as_bytes(), 49),
            Err(TooDeep {
                line: 3,
                in_expression: true
            })
        );
        assert_eq!(check_nesting(deep.as_bytes(), 50), Ok(()));
        // Parentheses in ordinary strings are prose.
        let prose = format!("#usda 1.0\n( doc = \"{}\" )\n", "(".repeat(50));
        assert_eq!(check_nesting(prose.as_bytes(), 1), Ok(()));
    }
}
