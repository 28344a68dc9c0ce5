//! Antialiased resizes against PyTorch (fixture from scripts/make_resize_fixtures.py):
//! `resize_antialias` = F.interpolate(antialias=True, align_corners=False) for bilinear and
//! bicubic, down- and upscaling; `resize_svd` = diffusers' `_resize_with_antialiasing` (what
//! SVD applies before CLIP). Both are linear maps run as matmuls, so their gradient is the
//! transposed map: checked against finite differences of the forward.

mod common;

use common::{ctx, fixture, max_abs_diff};
use gsd::nets::Weights;
use gsd::nn::{AaFilter, Ctx, Tensor};

fn resize_fixture() -> Weights {
    Weights::from_file(&fixture("nn/resize/resize.safetensors")).unwrap()
}

fn upload(ctx: &Ctx, w: &Weights, name: &str) -> Tensor {
    let t = w
        .get(name)
        .unwrap_or_else(|| panic!("fixture tensor {name}"));
    ctx.from_slice(&t.data, &t.shape).unwrap()
}

/// Inputs are in [-1, 1]; torch computes the sample positions and weights in f32 (positions
/// off by ~3e-6 px at 50 px, times image slopes up to ~2 per pixel), we in f64: agreement to
/// 1e-5 absolute is float rounding, a wrong tap or weight shows as ≥ 1e-2.
const TOL: f64 = 1e-5;

fn sizes(w: &Weights, prefix: &str) -> Vec<(String, usize, usize)> {
    let v: Vec<_> = w
        .tensors
        .iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(k, t)| (k.clone(), t.shape[2], t.shape[3]))
        .collect();
    assert!(!v.is_empty(), "no {prefix}* tensors in the fixture");
    v
}

#[test]
fn antialias_resizes_match_pytorch() {
    let ctx = ctx();
    let w = resize_fixture();
    let x = upload(&ctx, &w, "input");
    for (prefix, filter) in [
        ("aa_bilinear_", AaFilter::Bilinear),
        ("aa_bicubic_", AaFilter::Bicubic),
    ] {
        for (key, h, wd) in sizes(&w, prefix) {
            let y = ctx.resize_antialias(&x, h, wd, filter).unwrap();
            assert_eq!(y.shape(), [1, 3, h, wd]);
            let e = max_abs_diff(&ctx.to_vec(&y), &w.get(&key).unwrap().data);
            eprintln!("{key}: max |ours − torch| {e:.2e}");
            assert!(e <= TOL, "{key}: {e:.2e}");
        }
    }
}

#[test]
fn svd_resize_matches_diffusers() {
    let ctx = ctx();
    let w = resize_fixture();
    let x = upload(&ctx, &w, "input");
    for (key, h, wd) in sizes(&w, "svd_") {
        let y = ctx.resize_svd(&x, h, wd).unwrap();
        let e = max_abs_diff(&ctx.to_vec(&y), &w.get(&key).unwrap().data);
        eprintln!("{key}: max |ours − diffusers| {e:.2e}");
        assert!(e <= TOL, "{key}: {e:.2e}");
    }
}

/// The gradient of Σ y·g equals the finite difference of the forward (exact for a linear
/// map up to rounding), for a few input pixels.
#[test]
fn resize_gradients_are_the_transposed_maps() {
    let ctx = ctx();
    let (h, w) = (11, 13);
    let xs: Vec<f32> = (0..3 * h * w)
        .map(|i| ((i * 37 % 101) as f32) / 50.0 - 1.0)
        .collect();
    type Op = dyn Fn(&Ctx, &Tensor) -> Tensor;
    let ops: [(&str, Box<Op>); 2] = [
        (
            "antialias bicubic",
            Box::new(|c: &Ctx, x: &Tensor| c.resize_antialias(x, 5, 6, AaFilter::Bicubic).unwrap()),
        ),
        (
            "svd",
            Box::new(|c: &Ctx, x: &Tensor| c.resize_svd(x, 4, 7).unwrap()),
        ),
    ];
    for (name, op) in ops {
        let x = ctx.from_slice(&xs, &[1, 3, h, w]).unwrap().with_grad();
        let y = op(&ctx, &x);
        let g: Vec<f32> = (0..y.numel())
            .map(|i| ((i * 13 % 7) as f32) - 3.0)
            .collect();
        let gt = ctx.from_slice(&g, y.shape()).unwrap();
        let grads = ctx.backward_with(&[(&y, &gt)]).unwrap();
        let dx = ctx.to_vec(grads.get(&x).unwrap());
        let f = |v: &[f32]| -> f64 {
            let _ng = ctx.no_grad();
            let t = ctx.from_slice(v, &[1, 3, h, w]).unwrap();
            let y = ctx.to_vec(&op(&ctx, &t));
            y.iter()
                .zip(&g)
                .map(|(a, b)| (*a as f64) * (*b as f64))
                .sum()
        };
        for i in [0, 17, 3 * h * w / 2, 3 * h * w - 1] {
            let (mut p, mut m) = (xs.clone(), xs.clone());
            p[i] += 0.5;
            m[i] -= 0.5;
            let fd = f(&p) - f(&m);
            assert!(
                (fd - dx[i] as f64).abs() <= 1e-4 * (1.0 + fd.abs()),
                "{name} pixel {i}: autograd {} vs finite difference {fd}",
                dx[i]
            );
        }
    }
}
