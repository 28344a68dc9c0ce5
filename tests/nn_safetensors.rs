//! Loading f32 / f16 / bf16 safetensors into nn tensors (f16 storage where asked and
//! supported, exact widening otherwise).

mod common;

use gsd::nn::DType;
use safetensors::tensor::TensorView;
use safetensors::Dtype;

#[test]
fn loads_f32_f16_and_bf16() {
    let ctx = common::ctx();
    let vals = [0.5f32, -1.25, 3.0, 1024.0, -0.0078125, 7.5];
    let f32_bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
    let f16_bytes: Vec<u8> = vals
        .iter()
        .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
        .collect();
    let bf16_bytes: Vec<u8> = vals
        .iter()
        .flat_map(|&v| half::bf16::from_f32(v).to_le_bytes())
        .collect();
    let file = safetensors::serialize(
        [
            (
                "a",
                TensorView::new(Dtype::F32, vec![2, 3], &f32_bytes).unwrap(),
            ),
            (
                "b",
                TensorView::new(Dtype::F16, vec![6], &f16_bytes).unwrap(),
            ),
            (
                "c",
                TensorView::new(Dtype::BF16, vec![3, 2], &bf16_bytes).unwrap(),
            ),
        ],
        None,
    )
    .unwrap();
    // these values are exact in f16 and bf16
    for f16 in [false, true] {
        let t = ctx.load_safetensors(&file, f16).unwrap();
        for (name, shape) in [("a", vec![2, 3]), ("b", vec![6]), ("c", vec![3, 2])] {
            let x = &t[name];
            assert_eq!(x.shape(), shape.as_slice(), "{name}");
            let want = if f16 && ctx.f16_weights() {
                DType::F16
            } else {
                DType::F32
            };
            assert_eq!(x.dtype(), want, "{name} with f16={f16}");
            assert_eq!(ctx.to_vec(x), vals, "{name} with f16={f16}");
        }
    }
    assert!(ctx
        .load_safetensors(b"not a safetensors file", false)
        .is_err());
}
