//! Kernel variants made by rewriting declarations in the WGSL text: naga 30's SPIR-V writer
//! cannot take `override` expressions in our kernels, so a variant rewrites `const` and
//! `alias` lines instead.

/// `src` with new values for some of its declarations: for each `(decl, value)`, the one line
/// that starts with `decl` (`const PPT`, `alias BT`) gets `value` between its `=` and its
/// `;`; the rest of the line (a trailing comment) is kept.
///
/// Panics, naming `decl`, where no line or more than one declares it. A panic rather than a
/// `Result`: every source is compiled into the binary, so a missing line is a disagreement
/// between a shader and its host code, the same on every machine, and the shader test builds
/// every variant and fails on it; the callers fill pipeline caches from closures that have
/// no error path, and a `Result` would only move the same panic into each of them.
pub fn specialise(src: &str, values: &[(&str, String)]) -> String {
    values.iter().fold(src.to_string(), |s, (decl, value)| {
        set_value(&s, decl, value)
    })
}

fn set_value(src: &str, decl: &str, value: &str) -> String {
    let (start, line) = declaration(src, decl);
    let (eq, end) = match (line.find('='), line.find(';')) {
        (Some(eq), Some(end)) if eq < end => (start + eq, start + end),
        _ => panic!(
            "shader line `{}` is not `{decl} ... = ...;`",
            line.trim_end()
        ),
    };
    format!("{}= {value}{}", &src[..eq], &src[end..])
}

/// The byte offset and text of the one line of `src` that declares `decl`.
fn declaration<'a>(src: &'a str, decl: &str) -> (usize, &'a str) {
    let mut found = lines(src).filter(|(_, line)| declares(line, decl));
    let first = found
        .next()
        .unwrap_or_else(|| panic!("shader has no line `{decl} ... = ...;` to specialise"));
    assert!(
        found.next().is_none(),
        "shader has more than one line `{decl} ...`: which to specialise is ambiguous"
    );
    first
}

fn lines(src: &str) -> impl Iterator<Item = (usize, &str)> {
    src.split_inclusive('\n').scan(0, |at, line| {
        let start = *at;
        *at += line.len();
        Some((start, line))
    })
}

/// Whether `line` declares `decl` itself (`const T` declares T, not TM).
fn declares(line: &str, decl: &str) -> bool {
    line.strip_prefix(decl)
        .is_some_and(|rest| !rest.starts_with(|c: char| c.is_alphanumeric() || c == '_'))
}
