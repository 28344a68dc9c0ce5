//! LPIPS v0.1 (AlexNet, VGG16) against the lpips package: the distance, its five per-layer
//! terms and both input gradients of Σ output·proj, relative errors ≤ 1e-4 (forward) and
//! ≤ 1e-3 (gradients). The fixture trunks are not stored: they are generated here with the
//! splitmix64 recipe of tests/fixtures/nn/README.md, bounds from config.json.

mod common;

use common::ctx;
use common::nets::*;
use gsd::nets::{Lpips, LpipsNet};

const FWD: f64 = 1e-4;
const BWD: f64 = 1e-3;

#[test]
fn generator_check_values() {
    // the README's values, printed by Python as f64 (exact widenings of the f32 results)
    assert_eq!(fnv1a64("net.slice1.0.weight"), 0xa09b4ae3f8b162dd);
    let bound: f64 = 0.12856486439704895;
    let v = splitmix_uniform("net.slice1.0.weight", 3, bound as f32);
    let want: [f64; 3] = [
        -0.05365581810474396,
        -0.10791120678186417,
        -0.08090781420469284,
    ];
    for (a, b) in v.iter().zip(want) {
        assert_eq!(*a as f64, b);
    }
}

fn parity(name: &str, net: LpipsNet, cases: &[&str]) {
    let ctx = ctx();
    let w = lpips_fixture_weights(name);
    assert_eq!(LpipsNet::detect(&w), Some(net));
    let model = Lpips::new(&ctx, net, &w).unwrap();
    for case in cases {
        let io = Io::load(&format!("{name}/{case}"));
        let x0 = io.upload(&ctx, "input0").with_grad();
        let x1 = io.upload(&ctx, "input1").with_grad();
        let terms = model.layer_distances(&ctx, &x0, &x1).unwrap();
        for (k, t) in terms.iter().enumerate() {
            let e = compare(
                &ctx,
                &format!("{name} {case} layer_{k}"),
                t,
                io.host(&format!("layer_{k}")),
            );
            assert!(e <= FWD, "{name} {case}: layer {k} rel err {e:.2e}");
        }
        let out = model.forward(&ctx, &x0, &x1).unwrap();
        let e = compare(
            &ctx,
            &format!("{name} {case} output"),
            &out,
            io.host("output"),
        );
        assert!(
            e <= FWD,
            "{name} {case}: distance rel err {e:.2e} > {FWD:.0e}"
        );
        let proj = io.upload(&ctx, "proj");
        let grads = ctx.backward_with(&[(&out, &proj)]).unwrap();
        for (x, key) in [(&x0, "grad_input0"), (&x1, "grad_input1")] {
            let g = grads.get(x).expect("input gradient");
            let e = compare(&ctx, &format!("{name} {case} {key}"), g, io.host(key));
            assert!(e <= BWD, "{name} {case}: {key} rel err {e:.2e} > {BWD:.0e}");
        }
    }
}

#[test]
fn lpips_alex_matches_pytorch() {
    parity(
        "lpips_alex",
        LpipsNet::Alex,
        &["io_32x32.safetensors", "io_48x40.safetensors"],
    );
}

#[test]
fn lpips_vgg_matches_pytorch() {
    parity(
        "lpips_vgg",
        LpipsNet::Vgg,
        &["io_32x32.safetensors", "io_48x40.safetensors"],
    );
}

#[test]
fn lpips_wrong_trunk_is_reported() {
    let ctx = ctx();
    let w = lpips_fixture_weights("lpips_alex");
    let err = Lpips::new(&ctx, LpipsNet::Vgg, &w)
        .err()
        .expect("must fail");
    let msg = format!("{err:#}");
    assert!(
        msg.contains("missing") && msg.contains("unexpected") && msg.contains("mis-shaped"),
        "{msg}"
    );
}
