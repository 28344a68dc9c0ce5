//! INRIA PLY import/export: round trips, layout conversions, tolerance of
//! foreign files, error reporting and robustness against corrupt input.

use std::path::PathBuf;

use gsd::splat::ply::{parse_ply, ply_bytes, read_ply, write_ply};
use gsd::splat::{sh_coeffs, Splats};

/// Tiny deterministic PRNG so tests need no crates and are reproducible.
struct XorShift(u64);

impl XorShift {
    fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    fn f32(&mut self) -> f32 {
        // Uniform in [-4, 4): wide enough to exercise signs and exponents.
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32 * 8.0 - 4.0
    }
}

fn random_splats(n: usize, degree: u32, rng: &mut XorShift) -> Splats {
    let mut v = |len: usize| (0..len).map(|_| rng.f32()).collect::<Vec<f32>>();
    Splats {
        means: v(3 * n),
        log_scales: v(3 * n),
        quats: v(4 * n),
        opacities: v(n),
        sh: v(3 * sh_coeffs(degree) * n),
        sh_degree: degree,
    }
}

/// Bit patterns, so comparisons are exact (and would distinguish -0.0 from 0.0).
fn bits(s: &Splats) -> Vec<Vec<u32>> {
    [&s.means, &s.log_scales, &s.quats, &s.opacities, &s.sh]
        .iter()
        .map(|a| a.iter().map(|f| f.to_bits()).collect())
        .collect()
}

fn assert_same(a: &Splats, b: &Splats) {
    assert_eq!(a.sh_degree, b.sh_degree);
    assert_eq!(bits(a), bits(b));
}

fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gsd-ply-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// INRIA property names in file order for `k` coefficients per channel.
fn inria_names(k: usize) -> Vec<String> {
    let mut n: Vec<String> = ["x", "y", "z", "nx", "ny", "nz"].map(String::from).into();
    n.extend((0..3).map(|c| format!("f_dc_{c}")));
    n.extend((0..3 * (k - 1)).map(|j| format!("f_rest_{j}")));
    n.push("opacity".into());
    n.extend((0..3).map(|i| format!("scale_{i}")));
    n.extend((0..4).map(|i| format!("rot_{i}")));
    n
}

// ---------------------------------------------------------------------------
// A small PLY writer for arbitrary layouts, independent of the code under test.

#[derive(Clone)]
enum Prop {
    Scalar(&'static str, String),
    List(&'static str, &'static str, String),
}

fn scalar(ty: &'static str, name: &str) -> Prop {
    Prop::Scalar(ty, name.to_string())
}

fn encode(ty: &str, v: f64, be: bool) -> Vec<u8> {
    macro_rules! enc {
        ($t:ty) => {
            if be {
                (v as $t).to_be_bytes().to_vec()
            } else {
                (v as $t).to_le_bytes().to_vec()
            }
        };
    }
    match ty {
        "char" | "int8" => enc!(i8),
        "uchar" | "uint8" => enc!(u8),
        "short" | "int16" => enc!(i16),
        "ushort" | "uint16" => enc!(u16),
        "int" | "int32" => enc!(i32),
        "uint" | "uint32" => enc!(u32),
        "float" | "float32" => enc!(f32),
        "double" | "float64" => enc!(f64),
        _ => panic!("test bug: type {ty}"),
    }
}

struct El {
    name: &'static str,
    count: usize,
    props: Vec<Prop>,
}

/// Value of property `name` in row `row`: exactly representable in every type used.
fn value(row: usize, name: &str) -> f64 {
    let h = name
        .bytes()
        .fold(7u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64))
        % 97;
    (row * 100 + h as usize) as f64 * 0.25
}

fn list_len(row: usize) -> usize {
    row % 3
}

fn build(format: &str, elements: &[El]) -> Vec<u8> {
    let mut out = format!("ply\nformat {format} 1.0\ncomment test file\n");
    for el in elements {
        out += &format!("element {} {}\n", el.name, el.count);
        for p in &el.props {
            out += &match p {
                Prop::Scalar(t, n) => format!("property {t} {n}\n"),
                Prop::List(c, i, n) => format!("property list {c} {i} {n}\n"),
            };
        }
    }
    out += "end_header\n";
    let mut bytes = out.into_bytes();
    for el in elements {
        for row in 0..el.count {
            bytes.extend(build_row(format, el, row));
        }
    }
    bytes
}

fn build_row(format: &str, el: &El, row: usize) -> Vec<u8> {
    if format == "ascii" {
        let mut words = Vec::new();
        for p in &el.props {
            match p {
                Prop::Scalar(_, n) => words.push(value(row, n).to_string()),
                Prop::List(_, _, n) => {
                    words.push(list_len(row).to_string());
                    words.extend((0..list_len(row)).map(|i| value(row + i, n).to_string()));
                }
            }
        }
        return format!("{}\n", words.join(" ")).into_bytes();
    }
    let be = format == "binary_big_endian";
    let mut b = Vec::new();
    for p in &el.props {
        match p {
            Prop::Scalar(t, n) => b.extend(encode(t, value(row, n), be)),
            Prop::List(c, i, n) => {
                b.extend(encode(c, list_len(row) as f64, be));
                for j in 0..list_len(row) {
                    b.extend(encode(i, value(row + j, n), be));
                }
            }
        }
    }
    b
}

/// The Splats that `value` describes, in our coefficient-major layout.
fn expected(n: usize, degree: u32) -> Splats {
    let k = sh_coeffs(degree);
    let f = |g: usize, name: String| value(g, &name) as f32;
    let mut s = Splats {
        sh_degree: degree,
        ..Default::default()
    };
    for g in 0..n {
        s.means.extend(["x", "y", "z"].map(|a| f(g, a.into())));
        s.log_scales
            .extend((0..3).map(|i| f(g, format!("scale_{i}"))));
        s.quats.extend((0..4).map(|i| f(g, format!("rot_{i}"))));
        s.opacities.push(f(g, "opacity".into()));
        s.sh.extend((0..3).map(|c| f(g, format!("f_dc_{c}"))));
        for coef in 1..k {
            for c in 0..3 {
                s.sh.push(f(g, format!("f_rest_{}", c * (k - 1) + coef - 1)));
            }
        }
    }
    s
}

/// A foreign-looking file: shuffled property order, doubles, junk properties,
/// and extra elements (with list properties) before and after the vertices.
fn foreign_file(format: &str, n: usize, degree: u32) -> Vec<u8> {
    let k = sh_coeffs(degree);
    let mut props: Vec<Prop> = inria_names(k)
        .iter()
        .filter(|n| !n.starts_with('n'))
        .enumerate()
        .map(|(i, name)| scalar(if i % 3 == 0 { "double" } else { "float32" }, name))
        .collect();
    props.reverse();
    props.insert(3, scalar("uchar", "red"));
    props.insert(7, scalar("int16", "junk"));
    props.insert(1, Prop::List("uint8", "float", "tags".into()));
    props.push(scalar("uint", "id"));
    let camera = El {
        name: "camera",
        count: 3,
        props: vec![
            scalar("char", "kind"),
            Prop::List("ushort", "double", "params".into()),
            scalar("float64", "fov"),
        ],
    };
    let empty = El {
        name: "nothing",
        count: 5,
        props: vec![],
    };
    let vertex = El {
        name: "vertex",
        count: n,
        props,
    };
    let face = El {
        name: "face",
        count: 2,
        props: vec![Prop::List("uchar", "int", "vertex_indices".into())],
    };
    build(format, &[camera, empty, vertex, face])
}

// ---------------------------------------------------------------------------
// Round trips and layout

#[test]
fn binary_round_trip_is_bit_exact_for_all_degrees() {
    let mut rng = XorShift(0x9e37_79b9_7f4a_7c15);
    for degree in 0..=3 {
        let s = random_splats(37, degree, &mut rng);
        let back = parse_ply(&ply_bytes(&s), "mem.ply").unwrap();
        assert_same(&s, &back);
    }
}

#[test]
fn write_then_read_file_round_trip_leaves_no_temp_file() {
    let dir = temp_dir("roundtrip");
    let path = dir.join("model.ply");
    let mut rng = XorShift(42);
    for degree in 0..=3 {
        let s = random_splats(11, degree, &mut rng);
        write_ply(&path, &s).unwrap();
        assert_same(&s, &read_ply(&path).unwrap());
    }
    let files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(files, vec![std::ffi::OsString::from("model.ply")]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn written_header_has_exact_inria_property_order() {
    let s = random_splats(2, 2, &mut XorShift(5));
    let bytes = ply_bytes(&s);
    let text = String::from_utf8_lossy(&bytes);
    let header = &text[..text.find("end_header\n").unwrap()];
    assert!(header.starts_with("ply\nformat binary_little_endian 1.0\n"));
    assert!(header.contains("element vertex 2\n"));
    let props: Vec<&str> = header
        .lines()
        .filter_map(|l| l.strip_prefix("property float "))
        .collect();
    assert_eq!(props, inria_names(9));
    // Normals are written as zeros: bytes 12..24 of the first row.
    let data = &bytes[header.len() + "end_header\n".len()..];
    assert_eq!(&data[12..24], &[0u8; 12]);
    assert_eq!(data.len(), 2 * inria_names(9).len() * 4);
}

#[test]
fn empty_splats_round_trip() {
    for degree in 0..=3 {
        let s = Splats {
            sh_degree: degree,
            ..Default::default()
        };
        assert_same(&s, &parse_ply(&ply_bytes(&s), "empty.ply").unwrap());
    }
}

const CHANNEL_MAJOR_ASCII: &str = "ply
format ascii 1.0
comment degree 1: f_rest_0..2 = R, 3..5 = G, 6..8 = B
element vertex 2
property float x
property float y
property float z
property float nx
property float ny
property float nz
property float f_dc_0
property float f_dc_1
property float f_dc_2
property float f_rest_0
property float f_rest_1
property float f_rest_2
property float f_rest_3
property float f_rest_4
property float f_rest_5
property float f_rest_6
property float f_rest_7
property float f_rest_8
property float opacity
property float scale_0
property float scale_1
property float scale_2
property float rot_0
property float rot_1
property float rot_2
property float rot_3
end_header
1 2 3 0 0 0 0.5 0.6 0.7 10 11 12 13 14 15 16 17 18 -1.5 -2 -3 -4 1 0 0 0
-1 -2 -3.25 9 9 9 1.5 1.6 1.7 20 21 22 23 24 25 26 27 28 2.5 0.5 0.25 0.125 0.5 0.5 -0.5 0.5
";

#[test]
fn f_rest_channel_major_becomes_coefficient_major() {
    let s = parse_ply(CHANNEL_MAJOR_ASCII.as_bytes(), "hand.ply").unwrap();
    assert_eq!(s.sh_degree, 1);
    assert_eq!(s.means, [1.0, 2.0, 3.0, -1.0, -2.0, -3.25]);
    #[rustfmt::skip]
    let sh = [
        0.5, 0.6, 0.7, 10.0, 13.0, 16.0, 11.0, 14.0, 17.0, 12.0, 15.0, 18.0,
        1.5, 1.6, 1.7, 20.0, 23.0, 26.0, 21.0, 24.0, 27.0, 22.0, 25.0, 28.0,
    ];
    assert_eq!(s.sh, sh);
    assert_eq!(s.opacities, [-1.5, 2.5]);
    assert_eq!(s.log_scales, [-2.0, -3.0, -4.0, 0.5, 0.25, 0.125]);
    assert_eq!(s.quats, [1.0, 0.0, 0.0, 0.0, 0.5, 0.5, -0.5, 0.5]);
    // And back out: the writer must restore channel-major order.
    let again = parse_ply(&ply_bytes(&s), "hand2.ply").unwrap();
    assert_same(&s, &again);
}

#[test]
fn ascii_and_binary_of_same_data_agree() {
    for degree in 0..=3 {
        let k = sh_coeffs(degree);
        let props: Vec<Prop> = inria_names(k).iter().map(|n| scalar("float", n)).collect();
        let el = |props: Vec<Prop>| El {
            name: "vertex",
            count: 4,
            props,
        };
        let ascii = parse_ply(&build("ascii", &[el(props.clone())]), "a.ply").unwrap();
        let le = parse_ply(
            &build("binary_little_endian", &[el(props.clone())]),
            "l.ply",
        )
        .unwrap();
        let be = parse_ply(&build("binary_big_endian", &[el(props)]), "b.ply").unwrap();
        assert_same(&ascii, &expected(4, degree));
        assert_same(&le, &expected(4, degree));
        assert_same(&be, &expected(4, degree));
    }
}

#[test]
fn extra_properties_and_elements_are_ignored_in_every_format() {
    for format in ["ascii", "binary_little_endian", "binary_big_endian"] {
        for degree in 0..=3 {
            let bytes = foreign_file(format, 6, degree);
            let s = parse_ply(&bytes, "foreign.ply")
                .unwrap_or_else(|e| panic!("{format} degree {degree}: {e:#}"));
            assert_same(&s, &expected(6, degree));
        }
    }
}

#[test]
fn ascii_tolerates_crlf_and_irregular_whitespace() {
    let text = CHANNEL_MAJOR_ASCII
        .replace('\n', "\r\n")
        .replace(" 13 ", "\t 13\r\n  ");
    let a = parse_ply(text.as_bytes(), "crlf.ply").unwrap();
    let b = parse_ply(CHANNEL_MAJOR_ASCII.as_bytes(), "lf.ply").unwrap();
    assert_same(&a, &b);
}

#[test]
fn huge_count_of_propertyless_element_is_skipped_quickly() {
    let head = "element nothing 18446744073709551615\n";
    let text = CHANNEL_MAJOR_ASCII.replacen("element vertex", &format!("{head}element vertex"), 1);
    assert_eq!(parse_ply(text.as_bytes(), "h.ply").unwrap().len(), 2);
    let bytes = ply_bytes(&random_splats(2, 0, &mut XorShift(3)));
    let bin = splice_header(&bytes, "element vertex", &format!("{head}element vertex"));
    assert_eq!(parse_ply(&bin, "hb.ply").unwrap().len(), 2);
}

/// Replaces the first `from` in the header of a binary file, leaving the data intact.
fn splice_header(bytes: &[u8], from: &str, to: &str) -> Vec<u8> {
    let end = header_len(bytes);
    let header = std::str::from_utf8(&bytes[..end])
        .unwrap()
        .replacen(from, to, 1);
    [header.as_bytes(), &bytes[end..]].concat()
}

// ---------------------------------------------------------------------------
// Errors: each names the file and the problem.

fn err_of(bytes: &[u8], name: &str) -> String {
    let e = parse_ply(bytes, name).expect_err("expected an error");
    let msg = format!("{e:#}");
    assert!(msg.contains(name), "message does not name the file: {msg}");
    msg
}

fn assert_mentions(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "expected {p:?} in: {msg}");
    }
}

#[test]
fn error_missing_header_end() {
    let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n";
    assert_mentions(&err_of(text.as_bytes(), "noend.ply"), &["end_header"]);
}

#[test]
fn error_not_a_ply() {
    assert_mentions(&err_of(b"GIF89a....", "image.ply"), &["not a PLY"]);
    assert_mentions(&err_of(b"", "empty.ply"), &["not a PLY"]);
}

#[test]
fn error_unsupported_format() {
    let text = CHANNEL_MAJOR_ASCII.replace("format ascii", "format binary_middle_endian");
    assert_mentions(
        &err_of(text.as_bytes(), "fmt.ply"),
        &["unsupported format", "binary_middle_endian"],
    );
}

#[test]
fn error_missing_required_property_is_named() {
    for missing in ["x", "f_dc_2", "opacity", "scale_1", "rot_3"] {
        let text = CHANNEL_MAJOR_ASCII.replace(&format!("property float {missing}\n"), "");
        let msg = err_of(text.as_bytes(), "missing.ply");
        assert_mentions(&msg, &[&format!("'{missing}'")]);
    }
}

#[test]
fn error_bad_f_rest_count() {
    let text = CHANNEL_MAJOR_ASCII.replace("property float f_rest_8\n", "");
    assert_mentions(
        &err_of(text.as_bytes(), "rest.ply"),
        &["8 f_rest", "0, 9, 24 or 45"],
    );
}

#[test]
fn error_truncated_binary_reports_expected_and_actual_bytes() {
    let s = random_splats(10, 1, &mut XorShift(8));
    let bytes = ply_bytes(&s);
    let row = inria_names(4).len() * 4;
    let cut = &bytes[..bytes.len() - 5];
    let msg = err_of(cut, "cut.ply");
    let actual = 10 * row - 5;
    assert_mentions(
        &msg,
        &[
            "truncated",
            &format!("{} bytes", 10 * row),
            &format!("{actual} bytes"),
        ],
    );
}

#[test]
fn error_huge_vertex_count_is_rejected_without_allocating() {
    let bytes = ply_bytes(&random_splats(3, 0, &mut XorShift(9)));
    let huge = splice_header(&bytes, "vertex 3", "vertex 18446744073709551615");
    assert_mentions(&err_of(&huge, "huge.ply"), &["truncated"]);
    let ascii = CHANNEL_MAJOR_ASCII.replace("element vertex 2", "element vertex 4000000000000");
    assert_mentions(&err_of(ascii.as_bytes(), "hugea.ply"), &["truncated"]);
    let overflow = CHANNEL_MAJOR_ASCII.replace("vertex 2", "vertex 99999999999999999999999");
    assert_mentions(&err_of(overflow.as_bytes(), "over.ply"), &["bad count"]);
}

#[test]
fn error_truncated_ascii() {
    let text = CHANNEL_MAJOR_ASCII.replace("element vertex 2", "element vertex 3");
    assert_mentions(
        &err_of(text.as_bytes(), "short.ply"),
        &["end of ASCII data"],
    );
}

#[test]
fn error_bad_ascii_token_reports_line() {
    // The second data row is file line 33 (31 header lines, then rows 0 and 1).
    let text = CHANNEL_MAJOR_ASCII.replace("-3.25", "-3.2.5");
    assert_mentions(&err_of(text.as_bytes(), "tok.ply"), &["line 33", "-3.2.5"]);
}

#[test]
fn error_non_finite_mean_names_vertex() {
    let text = CHANNEL_MAJOR_ASCII.replace("-1 -2 -3.25", "-1 NaN -3.25");
    assert_mentions(
        &err_of(text.as_bytes(), "nan.ply"),
        &["vertex 1", "non-finite"],
    );
    let mut s = random_splats(5, 0, &mut XorShift(10));
    s.means[3 * 4 + 2] = f32::INFINITY;
    assert_mentions(
        &err_of(&ply_bytes(&s), "inf.ply"),
        &["vertex 4", "non-finite"],
    );
}

#[test]
fn non_finite_values_elsewhere_are_kept() {
    let mut s = random_splats(3, 1, &mut XorShift(12));
    s.opacities[1] = f32::INFINITY;
    s.sh[5] = f32::NEG_INFINITY;
    assert_same(&s, &parse_ply(&ply_bytes(&s), "inf-ok.ply").unwrap());
}

#[test]
fn error_required_property_with_integer_type() {
    let text = CHANNEL_MAJOR_ASCII.replace("property float opacity", "property uchar opacity");
    assert_mentions(&err_of(text.as_bytes(), "int.ply"), &["'opacity'", "float"]);
}

#[test]
fn error_reading_missing_file_names_it() {
    let path = temp_dir("missing").join("does-not-exist.ply");
    let msg = format!("{:#}", read_ply(&path).unwrap_err());
    assert_mentions(&msg, &["does-not-exist.ply"]);
}

#[test]
fn error_writing_inconsistent_splats() {
    let mut s = random_splats(3, 1, &mut XorShift(13));
    s.sh.pop();
    let dir = temp_dir("badwrite");
    let path = dir.join("bad.ply");
    let msg = format!("{:#}", write_ply(&path, &s).unwrap_err());
    assert_mentions(&msg, &["bad.ply", "sh"]);
    assert!(!path.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---------------------------------------------------------------------------
// Robustness: corrupt input must give Ok or Err, never a panic or a hang.

fn corrupt(base: &[u8], header_len: usize, rng: &mut XorShift) -> Vec<u8> {
    let mut b = base.to_vec();
    match rng.below(4) {
        0 => b.truncate(rng.below(base.len() + 1)),
        1 | 2 => {
            for _ in 0..1 + rng.below(4) {
                // Half the mutations hit the header, where they are most interesting.
                let range = if rng.below(2) == 0 {
                    header_len
                } else {
                    b.len()
                };
                let i = rng.below(range);
                b[i] = rng.next_u64() as u8;
            }
        }
        _ => {
            // Lengthen a number in the header to provoke huge counts.
            let digits: Vec<usize> = (0..header_len).filter(|&i| b[i].is_ascii_digit()).collect();
            if !digits.is_empty() {
                let at = digits[rng.below(digits.len())];
                let extra: Vec<u8> = (0..1 + rng.below(20))
                    .map(|_| b'0' + rng.below(10) as u8)
                    .collect();
                b.splice(at..at, extra);
            }
        }
    }
    b
}

fn header_len(bytes: &[u8]) -> usize {
    bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11
}

#[test]
fn fuzz_truncations_and_mutations_never_panic() {
    let mut rng = XorShift(0x1234_5678_9abc_def1);
    let bases = [
        ply_bytes(&random_splats(8, 1, &mut rng)),
        foreign_file("binary_little_endian", 5, 2),
        foreign_file("binary_big_endian", 4, 0),
        foreign_file("ascii", 4, 1),
    ];
    let start = std::time::Instant::now();
    let (mut ok, mut err) = (0, 0);
    for i in 0..3000 {
        let base = &bases[i % bases.len()];
        let bytes = corrupt(base, header_len(base), &mut rng);
        let result = std::panic::catch_unwind(|| parse_ply(&bytes, "fuzz.ply").is_ok());
        match result {
            Ok(true) => ok += 1,
            Ok(false) => err += 1,
            Err(_) => panic!(
                "parse_ply panicked on case {i}: {:?}",
                String::from_utf8_lossy(&bytes)
            ),
        }
    }
    eprintln!("fuzz: {ok} ok, {err} err in {:?}", start.elapsed());
    assert!(
        err > 0 && ok > 0,
        "fuzz corpus is degenerate: {ok} ok / {err} err"
    );
}
