//! INRIA 3DGS PLY import/export.
//!
//! The INRIA layout is one `vertex` element whose properties are
//! `x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3`.
//! Values are stored exactly as the optimiser keeps them (log-scales, opacity
//! logits, unnormalised (w,x,y,z) quaternions), so no transform is applied
//! except the SH reordering: INRIA writes `f_rest` channel-major (all R
//! coefficients, then G, then B) while [`Splats::sh`] is coefficient-major.
//!
//! The reader treats its input as untrusted: every length is checked before it
//! is used, claimed counts are compared with the data actually present before
//! anything is allocated, and every failure is an `Err` naming the file.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::anyhow;

use super::{sh_coeffs, Splats};

/// Parse-internal error: a plain message; the public functions prefix the file name.
type PResult<T> = Result<T, String>;

/// Reads an INRIA-layout 3DGS PLY file (ASCII or binary, either endianness).
pub fn read_ply(path: &Path) -> anyhow::Result<Splats> {
    let name = path.display().to_string();
    let bytes = fs::read(path).map_err(|e| anyhow!("{name}: cannot read PLY file: {e}"))?;
    parse_ply(&bytes, &name)
}

/// Parses PLY bytes; `name` is only used to label error messages.
pub fn parse_ply(bytes: &[u8], name: &str) -> anyhow::Result<Splats> {
    parse(bytes).map_err(|e| anyhow!("{name}: {e}"))
}

/// Writes `s` as binary little-endian PLY in the exact INRIA property order.
///
/// The bytes go to a temporary file in the destination directory which is then
/// renamed over `path`, so a crash never leaves a half-written PLY behind (the
/// rename is atomic because both names are on the same filesystem).
pub fn write_ply(path: &Path, s: &Splats) -> anyhow::Result<()> {
    let name = path.display().to_string();
    s.validate().map_err(|e| anyhow!("{name}: {e}"))?;
    let tmp = temp_path(path).ok_or_else(|| anyhow!("{name}: path has no file name"))?;
    let result = write_atomically(&tmp, path, &ply_bytes(s));
    if result.is_err() {
        // Best effort: the temp file is garbage either way.
        let _ = fs::remove_file(&tmp);
    }
    result.map_err(|e| anyhow!("{name}: cannot write PLY file: {e}"))
}

/// Serialises `s` as a binary little-endian INRIA PLY (normals written as 0).
///
/// # Panics
/// If the arrays of `s` are inconsistent (see [`Splats::validate`]);
/// [`write_ply`] checks this first and returns an error instead.
pub fn ply_bytes(s: &Splats) -> Vec<u8> {
    if let Err(e) = s.validate() {
        panic!("ply_bytes: {e}");
    }
    let n = s.len();
    let k = s.coeffs_per_channel();
    let header = inria_header(n, k);
    let floats_per_vertex = 14 + 3 * k;
    let mut out = Vec::with_capacity(header.len() + n * floats_per_vertex * 4);
    out.extend_from_slice(header.as_bytes());
    let mut row = Vec::with_capacity(floats_per_vertex);
    for g in 0..n {
        row.clear();
        inria_row(s, g, k, &mut row);
        for v in &row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

fn temp_path(path: &Path) -> Option<PathBuf> {
    let file = path.file_name()?.to_string_lossy();
    // The pid keeps concurrent writers of the same target from sharing a temp file.
    Some(path.with_file_name(format!(".{file}.tmp{}", std::process::id())))
}

fn write_atomically(tmp: &Path, dest: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut f = fs::File::create(tmp)?;
    f.write_all(bytes)?;
    // Data must be on disk before the rename makes it visible under the real name.
    f.sync_all()?;
    drop(f);
    fs::rename(tmp, dest)
}

fn inria_header(n: usize, k: usize) -> String {
    let mut h = String::from("ply\nformat binary_little_endian 1.0\n");
    h += "comment 3D Gaussian Splatting (INRIA layout), written by gsd\n";
    h += &format!("element vertex {n}\n");
    for name in inria_property_names(k) {
        h += &format!("property float {name}\n");
    }
    h += "end_header\n";
    h
}

fn inria_property_names(k: usize) -> Vec<String> {
    let mut names: Vec<String> = ["x", "y", "z", "nx", "ny", "nz"].map(String::from).into();
    names.extend((0..3).map(|c| format!("f_dc_{c}")));
    names.extend((0..3 * (k - 1)).map(|j| format!("f_rest_{j}")));
    names.push("opacity".into());
    names.extend((0..3).map(|i| format!("scale_{i}")));
    names.extend((0..4).map(|i| format!("rot_{i}")));
    names
}

/// One vertex's values in INRIA property order.
fn inria_row(s: &Splats, g: usize, k: usize, row: &mut Vec<f32>) {
    row.extend_from_slice(&s.means[g * 3..g * 3 + 3]);
    row.extend_from_slice(&[0.0; 3]);
    let sh = &s.sh[g * k * 3..(g + 1) * k * 3];
    row.extend_from_slice(&sh[0..3]);
    for c in 0..3 {
        row.extend((1..k).map(|coef| sh[coef * 3 + c]));
    }
    row.push(s.opacities[g]);
    row.extend_from_slice(&s.log_scales[g * 3..g * 3 + 3]);
    row.extend_from_slice(&s.quats[g * 4..g * 4 + 4]);
}

// ---------------------------------------------------------------------------
// Header

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    Ascii,
    BinaryLe,
    BinaryBe,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Self::F32 | Self::F64)
    }
}

#[derive(Clone, Copy, Debug)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
}

#[derive(Debug)]
struct Header {
    format: Format,
    elements: Vec<Element>,
    /// Byte offset of the first data byte.
    data_start: usize,
    /// Number of header lines, so ASCII errors can report file line numbers.
    lines: usize,
}

fn parse_header(bytes: &[u8]) -> PResult<Header> {
    if !(bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r\n")) {
        return Err("not a PLY file (it does not start with the 'ply' magic line)".into());
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut pos = 0;
    let mut line_no = 0;
    loop {
        if pos >= bytes.len() {
            return Err("missing 'end_header': the PLY header is not terminated".into());
        }
        let rest = &bytes[pos..];
        // A file may legitimately end right after "end_header" with no newline.
        let len = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
        pos += (len + 1).min(rest.len());
        line_no += 1;
        let line = std::str::from_utf8(&rest[..len]).map_err(|_| {
            format!("header line {line_no} is not valid text (missing 'end_header'?)")
        })?;
        let words: Vec<&str> = line.split_ascii_whitespace().collect();
        let at = |msg: String| format!("header line {line_no}: {msg}");
        match words.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["ply"] if line_no == 1 => {}
            ["end_header"] => break,
            ["format", f, ..] => format = Some(parse_format(f).map_err(at)?),
            ["element", name, count] => elements.push(parse_element(name, count).map_err(at)?),
            ["property", rest @ ..] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| at("property before any element".into()))?;
                add_property(el, rest).map_err(at)?;
            }
            _ => return Err(at(format!("unrecognised line '{}'", truncate(line, 60)))),
        }
    }
    let format = format.ok_or("header has no 'format' line")?;
    Ok(Header {
        format,
        elements,
        data_start: pos,
        lines: line_no,
    })
}

/// Shortens `s` for error messages (garbage headers can be arbitrarily long).
fn truncate(s: &str, max: usize) -> String {
    match s.char_indices().nth(max) {
        Some((i, _)) => format!("{}...", &s[..i]),
        None => s.to_string(),
    }
}

fn parse_format(f: &str) -> PResult<Format> {
    match f {
        "ascii" => Ok(Format::Ascii),
        "binary_little_endian" => Ok(Format::BinaryLe),
        "binary_big_endian" => Ok(Format::BinaryBe),
        other => Err(format!(
            "unsupported format '{}' (expected ascii, binary_little_endian or binary_big_endian)",
            truncate(other, 40)
        )),
    }
}

fn parse_element(name: &str, count: &str) -> PResult<Element> {
    let count = count
        .parse::<u64>()
        .map_err(|_| format!("bad count '{}' for element '{name}'", truncate(count, 40)))?;
    Ok(Element {
        name: name.to_string(),
        count,
        props: Vec::new(),
    })
}

fn add_property(el: &mut Element, words: &[&str]) -> PResult<()> {
    let scalar = |t: &str| {
        Scalar::parse(t).ok_or_else(|| format!("unsupported property type '{}'", truncate(t, 40)))
    };
    let (name, kind) = match words {
        ["list", count, item, name] => {
            let count = scalar(count)?;
            if count.is_float() {
                return Err(format!(
                    "list property '{name}' has a floating-point count type"
                ));
            }
            let item = scalar(item)?;
            (*name, Kind::List { count, item })
        }
        [ty, name] => (*name, Kind::Scalar(scalar(ty)?)),
        _ => return Err("malformed property line".into()),
    };
    if el.props.iter().any(|p| p.name == name) {
        return Err(format!(
            "duplicate property '{name}' in element '{}'",
            el.name
        ));
    }
    el.props.push(Property {
        name: name.to_string(),
        kind,
    });
    Ok(())
}

// ---------------------------------------------------------------------------
// Vertex layout: where each PLY property lands in a per-vertex scratch row.
//
// Scratch layout (r = number of f_rest properties):
//   0..3 xyz | 3..6 f_dc | 6..6+r f_rest (INRIA order) | 6+r opacity
//   | 7+r..10+r scale | 10+r..14+r rot

struct Layout {
    /// Per vertex property: the scratch slot it fills, or None if ignored.
    slots: Vec<Option<usize>>,
    rest: usize,
    degree: u32,
}

impl Layout {
    fn width(&self) -> usize {
        14 + self.rest
    }
}

fn vertex_layout(el: &Element) -> PResult<Layout> {
    let rest = el
        .props
        .iter()
        .filter(|p| p.name.starts_with("f_rest_"))
        .count();
    let degree = degree_from_rest(rest)?;
    let slots = el
        .props
        .iter()
        .map(|p| slot_for(p, rest))
        .collect::<PResult<Vec<_>>>()?;
    let layout = Layout {
        slots,
        rest,
        degree,
    };
    check_all_slots_present(&layout)?;
    Ok(layout)
}

fn degree_from_rest(rest: usize) -> PResult<u32> {
    match rest {
        0 => Ok(0),
        9 => Ok(1),
        24 => Ok(2),
        45 => Ok(3),
        n => Err(format!(
            "vertex element has {n} f_rest_* properties; expected 0, 9, 24 or 45 (SH degree 0-3)"
        )),
    }
}

/// Maps a property name to its scratch slot; errors on required names with a bad type.
fn slot_for(p: &Property, rest: usize) -> PResult<Option<usize>> {
    let Some(slot) = slot_by_name(&p.name, rest)? else {
        return Ok(None);
    };
    match p.kind {
        Kind::Scalar(t) if t.is_float() => Ok(Some(slot)),
        _ => Err(format!(
            "property '{}' must be a float or double scalar",
            p.name
        )),
    }
}

fn slot_by_name(name: &str, rest: usize) -> PResult<Option<usize>> {
    let indexed = |prefix: &str, n: usize| {
        name.strip_prefix(prefix)
            .and_then(|s| s.parse::<usize>().ok())
            .filter(|&i| i < n)
    };
    let slot = match name {
        "x" => 0,
        "y" => 1,
        "z" => 2,
        "opacity" => 6 + rest,
        _ => {
            if let Some(c) = indexed("f_dc_", 3) {
                3 + c
            } else if let Some(i) = indexed("scale_", 3) {
                7 + rest + i
            } else if let Some(i) = indexed("rot_", 4) {
                10 + rest + i
            } else if name.starts_with("f_rest_") {
                // Names are unique, so `rest` names all below `rest` means exactly 0..rest.
                6 + indexed("f_rest_", rest).ok_or_else(|| {
                    format!(
                        "property '{name}' does not fit f_rest_0..f_rest_{}",
                        rest - 1
                    )
                })?
            } else {
                return Ok(None);
            }
        }
    };
    Ok(Some(slot))
}

fn check_all_slots_present(layout: &Layout) -> PResult<()> {
    let mut seen = vec![false; layout.width()];
    for s in layout.slots.iter().flatten() {
        seen[*s] = true;
    }
    match seen.iter().position(|&s| !s) {
        Some(missing) => Err(format!(
            "vertex element lacks required property '{}'",
            slot_name(missing, layout.rest)
        )),
        None => Ok(()),
    }
}

fn slot_name(slot: usize, rest: usize) -> String {
    match slot {
        0..=2 => ["x", "y", "z"][slot].to_string(),
        3..=5 => format!("f_dc_{}", slot - 3),
        s if s < 6 + rest => format!("f_rest_{}", s - 6),
        s if s == 6 + rest => "opacity".to_string(),
        s if s < 10 + rest => format!("scale_{}", s - 7 - rest),
        s => format!("rot_{}", s - 10 - rest),
    }
}

// ---------------------------------------------------------------------------
// Assembling Splats

fn empty_splats(n: usize, degree: u32) -> Splats {
    let k = sh_coeffs(degree);
    Splats {
        means: Vec::with_capacity(3 * n),
        log_scales: Vec::with_capacity(3 * n),
        quats: Vec::with_capacity(4 * n),
        opacities: Vec::with_capacity(n),
        sh: Vec::with_capacity(3 * k * n),
        sh_degree: degree,
    }
}

/// Appends one scratch row, converting INRIA's channel-major f_rest to coefficient-major.
fn push_vertex(s: &mut Splats, v: &[f32], rest: usize, index: u64) -> PResult<()> {
    let xyz = &v[0..3];
    if !xyz.iter().all(|c| c.is_finite()) {
        return Err(format!(
            "vertex {index} has a non-finite position ({}, {}, {})",
            xyz[0], xyz[1], xyz[2]
        ));
    }
    s.means.extend_from_slice(xyz);
    s.sh.extend_from_slice(&v[3..6]);
    let per_channel = rest / 3;
    for coef in 0..per_channel {
        s.sh.extend((0..3).map(|c| v[6 + c * per_channel + coef]));
    }
    s.opacities.push(v[6 + rest]);
    s.log_scales.extend_from_slice(&v[7 + rest..10 + rest]);
    s.quats.extend_from_slice(&v[10 + rest..14 + rest]);
    Ok(())
}

fn parse(bytes: &[u8]) -> PResult<Splats> {
    let header = parse_header(bytes)?;
    let vi = header
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or("no 'vertex' element in the header")?;
    let layout = vertex_layout(&header.elements[vi])?;
    let data = &bytes[header.data_start..];
    match header.format {
        Format::Ascii => read_ascii(data, &header, vi, &layout),
        Format::BinaryLe => read_binary(data, &header.elements, vi, &layout, false),
        Format::BinaryBe => read_binary(data, &header.elements, vi, &layout, true),
    }
}

// ---------------------------------------------------------------------------
// Binary data

struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
    big_endian: bool,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> PResult<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or("unexpected end of data")?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn read_float(&mut self, t: Scalar) -> PResult<f32> {
        let b = self.take(t.size())?;
        let be = self.big_endian;
        Ok(match t {
            Scalar::F32 => {
                let a = [b[0], b[1], b[2], b[3]];
                if be {
                    f32::from_be_bytes(a)
                } else {
                    f32::from_le_bytes(a)
                }
            }
            Scalar::F64 => {
                let a: [u8; 8] = b.try_into().map_err(|_| "bad double")?;
                (if be {
                    f64::from_be_bytes(a)
                } else {
                    f64::from_le_bytes(a)
                }) as f32
            }
            _ => return Err("internal: non-float required property".into()),
        })
    }

    /// Reads a list length; negative lengths are corruption.
    fn read_count(&mut self, t: Scalar) -> PResult<u64> {
        let b = self.take(t.size())?;
        let be = self.big_endian;
        let v: i64 = match t {
            Scalar::I8 => b[0] as i8 as i64,
            Scalar::U8 => b[0] as i64,
            Scalar::I16 | Scalar::U16 => {
                let a = [b[0], b[1]];
                let u = if be {
                    u16::from_be_bytes(a)
                } else {
                    u16::from_le_bytes(a)
                };
                if t == Scalar::I16 {
                    u as i16 as i64
                } else {
                    u as i64
                }
            }
            Scalar::I32 | Scalar::U32 => {
                let a = [b[0], b[1], b[2], b[3]];
                let u = if be {
                    u32::from_be_bytes(a)
                } else {
                    u32::from_le_bytes(a)
                };
                if t == Scalar::I32 {
                    u as i32 as i64
                } else {
                    u as i64
                }
            }
            Scalar::F32 | Scalar::F64 => return Err("floating-point list count".into()),
        };
        u64::try_from(v).map_err(|_| format!("negative list length {v}"))
    }

    fn skip_property(&mut self, kind: Kind) -> PResult<()> {
        match kind {
            Kind::Scalar(t) => self.take(t.size()).map(|_| ()),
            Kind::List { count, item } => {
                let n = self.read_count(count)?;
                let bytes = usize::try_from(n)
                    .ok()
                    .and_then(|n| n.checked_mul(item.size()))
                    .ok_or("list too long")?;
                self.take(bytes).map(|_| ())
            }
        }
    }
}

/// Bytes a row needs at minimum (lists counted as empty): a lower bound used to
/// reject absurd counts before looping or allocating.
fn min_row_bytes(el: &Element) -> usize {
    el.props
        .iter()
        .map(|p| match p.kind {
            Kind::Scalar(t) => t.size(),
            Kind::List { count, .. } => count.size(),
        })
        .sum()
}

fn check_binary_size(el: &Element, available: usize) -> PResult<()> {
    let needed = u128::from(el.count) * min_row_bytes(el) as u128;
    if needed > available as u128 {
        let exact = el.props.iter().all(|p| matches!(p.kind, Kind::Scalar(_)));
        let qualifier = if exact { "" } else { "at least " };
        return Err(format!(
            "truncated: element '{}' claims {} rows, which need {qualifier}{needed} bytes, \
             but only {available} bytes of data remain",
            el.name, el.count
        ));
    }
    Ok(())
}

fn skip_binary_element(cur: &mut Cursor, el: &Element) -> PResult<()> {
    check_binary_size(el, cur.data.len() - cur.pos)?;
    // After the size check, count * min_row_bytes fits in the data, hence in usize.
    let all_scalar = el.props.iter().all(|p| matches!(p.kind, Kind::Scalar(_)));
    if all_scalar {
        return cur.take(el.count as usize * min_row_bytes(el)).map(|_| ());
    }
    for row in 0..el.count {
        for p in &el.props {
            cur.skip_property(p.kind)
                .map_err(|e| format!("element '{}' row {row}: {e}", el.name))?;
        }
    }
    Ok(())
}

fn read_binary(
    data: &[u8],
    elements: &[Element],
    vi: usize,
    layout: &Layout,
    big_endian: bool,
) -> PResult<Splats> {
    let mut cur = Cursor {
        data,
        pos: 0,
        big_endian,
    };
    for el in &elements[..vi] {
        skip_binary_element(&mut cur, el)?;
    }
    let el = &elements[vi];
    check_binary_size(el, data.len() - cur.pos)?;
    // The size check bounds count by the data length, so this allocation is safe.
    let mut s = empty_splats(el.count as usize, layout.degree);
    let mut row = vec![0.0f32; layout.width()];
    for i in 0..el.count {
        read_binary_vertex(&mut cur, el, layout, &mut row)
            .map_err(|e| format!("vertex {i}: {e}"))?;
        push_vertex(&mut s, &row, layout.rest, i)?;
    }
    Ok(s)
}

fn read_binary_vertex(
    cur: &mut Cursor,
    el: &Element,
    layout: &Layout,
    row: &mut [f32],
) -> PResult<()> {
    for (p, slot) in el.props.iter().zip(&layout.slots) {
        match (slot, p.kind) {
            (Some(s), Kind::Scalar(t)) => row[*s] = cur.read_float(t)?,
            _ => cur.skip_property(p.kind)?,
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// ASCII data

struct Tokens<'a> {
    data: &'a [u8],
    pos: usize,
    line: usize,
}

impl<'a> Tokens<'a> {
    /// Next whitespace-separated token and the file line it is on.
    fn next(&mut self) -> PResult<(&'a str, usize)> {
        while self.pos < self.data.len() && self.data[self.pos].is_ascii_whitespace() {
            if self.data[self.pos] == b'\n' {
                self.line += 1;
            }
            self.pos += 1;
        }
        let start = self.pos;
        while self.pos < self.data.len() && !self.data[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        if start == self.pos {
            return Err(format!(
                "unexpected end of ASCII data at line {}",
                self.line
            ));
        }
        let tok = std::str::from_utf8(&self.data[start..self.pos])
            .map_err(|_| format!("line {}: token is not valid text", self.line))?;
        Ok((tok, self.line))
    }

    fn float(&mut self) -> PResult<f32> {
        let (tok, line) = self.next()?;
        tok.parse::<f32>().map_err(|_| bad_token(tok, line))
    }

    fn count(&mut self) -> PResult<u64> {
        let (tok, line) = self.next()?;
        tok.parse::<u64>().map_err(|_| bad_token(tok, line))
    }

    /// Skips a value we ignore, still insisting it is a number so garbage is reported.
    fn skip_number(&mut self) -> PResult<()> {
        let (tok, line) = self.next()?;
        tok.parse::<f64>()
            .map(|_| ())
            .map_err(|_| bad_token(tok, line))
    }

    fn skip_property(&mut self, kind: Kind) -> PResult<()> {
        match kind {
            Kind::Scalar(_) => self.skip_number(),
            Kind::List { .. } => {
                for _ in 0..self.count()? {
                    self.skip_number()?;
                }
                Ok(())
            }
        }
    }
}

fn bad_token(tok: &str, line: usize) -> String {
    format!("line {line}: bad ASCII number '{}'", truncate(tok, 40))
}

/// Rejects counts that cannot fit: every value needs one character plus a separator.
fn check_ascii_size(el: &Element, available: usize) -> PResult<()> {
    let min_tokens = el.props.len() as u128;
    let needed = (u128::from(el.count) * min_tokens * 2).saturating_sub(1);
    if needed > available as u128 {
        return Err(format!(
            "truncated: element '{}' claims {} rows, which need at least {needed} bytes \
             of ASCII data, but only {available} bytes remain",
            el.name, el.count
        ));
    }
    Ok(())
}

fn read_ascii(data: &[u8], header: &Header, vi: usize, layout: &Layout) -> PResult<Splats> {
    let mut tok = Tokens {
        data,
        pos: 0,
        line: header.lines + 1,
    };
    for el in &header.elements[..vi] {
        check_ascii_size(el, data.len() - tok.pos)?;
        if el.props.is_empty() {
            // Rows without properties occupy no tokens; looping over a huge claimed count would hang.
            continue;
        }
        for _ in 0..el.count {
            for p in &el.props {
                tok.skip_property(p.kind)?;
            }
        }
    }
    let el = &header.elements[vi];
    check_ascii_size(el, data.len() - tok.pos)?;
    // Bounded by the data length via the size check above.
    let mut s = empty_splats(el.count as usize, layout.degree);
    let mut row = vec![0.0f32; layout.width()];
    for i in 0..el.count {
        for (p, slot) in el.props.iter().zip(&layout.slots) {
            match slot {
                Some(s) => row[*s] = tok.float()?,
                None => tok.skip_property(p.kind)?,
            }
        }
        push_vertex(&mut s, &row, layout.rest, i)?;
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn property_names_match_inria_order() {
        let names = inria_property_names(4);
        assert_eq!(names.len(), 6 + 3 + 9 + 1 + 3 + 4);
        assert_eq!(names[9], "f_rest_0");
        assert_eq!(names[18], "opacity");
        assert_eq!(names.last().unwrap(), "rot_3");
    }

    #[test]
    fn slot_names_cover_every_slot() {
        let rest = 9;
        for slot in 0..14 + rest {
            let name = slot_name(slot, rest);
            assert_eq!(slot_by_name(&name, rest).unwrap(), Some(slot), "{name}");
        }
    }

    #[test]
    fn header_without_vertex_is_rejected() {
        let err = parse(b"ply\nformat ascii 1.0\nelement face 0\nend_header\n").unwrap_err();
        assert!(err.contains("vertex"), "{err}");
    }
}
