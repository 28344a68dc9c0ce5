//! `.npy` / `.npz` arrays in Fortran order (as numpy writes a transposed matrix, e.g. the
//! cameras.npz of DTU's IDR/NeuS release): read back in C order for every dtype the reader
//! accepts. Fixtures: scripts/make_npy_fixtures.py (numpy).

mod common;

use gsd::scene::npy::{self, parse_npy};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    common::fixture(&format!("npy/{name}"))
}

const DTYPES: [&str; 11] = [
    "f8", "f4", "i8", "u8", "i4", "u4", "i2", "u2", "u1", "i1", "b1",
];

#[test]
fn numpy_fortran_arrays_of_every_dtype_read_in_c_order() {
    for file in ["fortran.npz", "fortran_compressed.npz"] {
        let arrays = npy::read_npz(&fixture(file)).unwrap();
        for name in DTYPES {
            let a = &arrays[name];
            assert_eq!(a.shape, vec![2, 3, 4], "{file} {name}");
            let m = if name == "b1" { 2 } else { 24 };
            let want: Vec<f64> = (0..24).map(|i| (i % m) as f64).collect();
            assert_eq!(a.data, want, "{file} {name}");
        }
        // a transposed matrix: Fortran-ordered by numpy, equal to its C-order copy
        assert_eq!(arrays["t"].shape, vec![4, 3]);
        assert_eq!(arrays["t"], arrays["c"], "{file}");
        assert_eq!(arrays["t"].data[..4], [0.0, 4.0, 8.0, 1.0]);
    }
}

/// `.npy` bytes with the given header fields and raw little-endian data.
fn npy_bytes(descr: &str, fortran: &str, shape: &str, data: &[u8]) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': {fortran}, 'shape': {shape}, }}");
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

#[test]
fn hand_built_fortran_arrays_transpose() {
    // [[1, 2, 3], [4, 5, 6]] stored column by column
    let cols: Vec<u8> = [1i32, 4, 2, 5, 3, 6]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let a = parse_npy(&npy_bytes("<i4", "True", "(2, 3)", &cols)).unwrap();
    assert_eq!(a.shape, vec![2, 3]);
    assert_eq!(a.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    // 1-D and 0-D arrays are the same in both orders
    let v: Vec<u8> = [7.5f64, -1.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let a = parse_npy(&npy_bytes("<f8", "True", "(2,)", &v)).unwrap();
    assert_eq!(a.data, vec![7.5, -1.0]);
    let a = parse_npy(&npy_bytes("<f8", "True", "()", &v[..8])).unwrap();
    assert_eq!((a.shape.len(), a.data.clone()), (0, vec![7.5]));
    // empty dimension
    let a = parse_npy(&npy_bytes("<f4", "True", "(0, 3)", &[])).unwrap();
    assert!(a.data.is_empty());
}

#[test]
fn bad_fortran_order_value_is_an_error() {
    let e = parse_npy(&npy_bytes("<f8", "1", "(1,)", &[0; 8])).unwrap_err();
    assert!(format!("{e:#}").contains("fortran_order"), "{e:#}");
    // truncated Fortran data is refused like C-order data
    let e = parse_npy(&npy_bytes("<f8", "True", "(2, 2)", &[0; 24])).unwrap_err();
    assert!(format!("{e:#}").contains("truncated data"), "{e:#}");
}
