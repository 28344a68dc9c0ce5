//! DPT (HF DPTForDepthEstimation: dpt-large layout and the BiT hybrid) against the PyTorch
//! fixtures: every intermediate the fixtures hold (embeddings, neck inputs, reassembled
//! maps, fusion outputs) and `predicted_depth` within 1e-4, the input gradient of
//! Σ depth·proj within 1e-3. Plus non-square inputs (which HF cannot run: checked by
//! transposition equivariance), the banded conv, and config errors.

mod common;

use common::nets::*;
use common::{ctx, rel_err};
use gsd::nets::{DPTConfig, DptForDepthEstimation, ModelDir, Weights};
use gsd::nn::{Ctx, Tensor};

const FWD: f64 = 1e-4;
const BWD: f64 = 1e-3;

/// The fixture folder (committed: a missing file fails the test with its path).
fn fixture_dir(name: &str) -> String {
    for file in ["config.json", "model.safetensors"] {
        nn_fixture(&format!("{name}/{file}"));
    }
    nn_fixture(name).to_str().unwrap().to_string()
}

fn io(case: &str) -> Io {
    Io::load(case)
}

fn load(ctx: &Ctx, name: &str) -> DptForDepthEstimation {
    DptForDepthEstimation::from_pretrained(ctx, &fixture_dir(name)).unwrap()
}

fn parity(ctx: &Ctx, model: &DptForDepthEstimation, case: &str) -> (f64, f64) {
    let io = io(case);
    let x = io.upload(ctx, "input").with_grad();
    let out = model.forward_all(ctx, &x).unwrap();
    let mut worst: (f64, String) = (0.0, String::new());
    let mut check = |what: String, t: &Tensor| {
        let e = compare(ctx, &format!("{case} {what}"), t, io.host(&what));
        if e > worst.0 {
            worst = (e, what);
        }
    };
    check("embeddings".into(), &out.embeddings);
    for (i, t) in out.neck_inputs.iter().enumerate() {
        check(format!("neck_in_{i}"), t);
    }
    for (i, t) in out.reassembled.iter().enumerate() {
        check(format!("reassembled_{i}"), t);
    }
    for (i, t) in out.fused.iter().enumerate() {
        check(format!("fused_{i}"), t);
    }
    assert_eq!(out.neck_inputs.len(), 4);
    assert_eq!(out.fused.len(), 4);
    assert!(
        worst.0 <= FWD,
        "{case}: intermediate {} rel err {:.2e} > {FWD:.0e}",
        worst.1,
        worst.0
    );
    let e_out = compare(
        ctx,
        &format!("{case} predicted_depth"),
        &out.predicted_depth,
        io.host("output"),
    );
    assert!(
        e_out <= FWD,
        "{case}: predicted_depth rel err {e_out:.2e} > {FWD:.0e}"
    );
    let proj = io.upload(ctx, "proj");
    let grads = ctx.backward_with(&[(&out.predicted_depth, &proj)]).unwrap();
    let g = grads.get(&x).expect("input gradient");
    let e_g = compare(ctx, &format!("{case} grad_input"), g, io.host("grad_input"));
    assert!(
        e_g <= BWD,
        "{case}: input gradient rel err {e_g:.2e} > {BWD:.0e}"
    );
    (e_out, e_g)
}

#[test]
fn dpt_large_matches_pytorch() {
    let ctx = ctx();
    let model = load(&ctx, "dpt_large");
    for case in ["io_64x64", "io_48x48", "io_96x96"] {
        let (f, b) = parity(&ctx, &model, &format!("dpt_large/{case}.safetensors"));
        eprintln!("SUMMARY dpt_large/{case}: depth {f:.2e}, grad {b:.2e}");
        ctx.trim_pool();
    }
}

#[test]
fn dpt_hybrid_matches_pytorch() {
    let ctx = ctx();
    let model = load(&ctx, "dpt_hybrid");
    for case in ["io_64x64", "io_96x96"] {
        let (f, b) = parity(&ctx, &model, &format!("dpt_hybrid/{case}.safetensors"));
        eprintln!("SUMMARY dpt_hybrid/{case}: depth {f:.2e}, grad {b:.2e}");
        ctx.trim_pool();
    }
}

/// The fixture weights mirrored: every conv kernel transposed (kh ↔ kw) and the position
/// grid transposed. Such a model on a transposed image must give the transposed depth, which
/// only holds if the H×W token grid is laid out right for non-square inputs.
fn transposed(w: &Weights, side: usize) -> Weights {
    let mut out = Weights::new("transposed");
    for (k, t) in &w.tensors {
        let data = if t.shape.len() == 4 && t.shape[2] > 1 {
            let (a, b, kh, kw) = (t.shape[0], t.shape[1], t.shape[2], t.shape[3]);
            assert_eq!(kh, kw, "{k}");
            let mut d = vec![0f32; t.data.len()];
            for o in 0..a * b {
                for y in 0..kh {
                    for x in 0..kw {
                        d[o * kh * kw + x * kh + y] = t.data[o * kh * kw + y * kw + x];
                    }
                }
            }
            d
        } else if k == "dpt.embeddings.position_embeddings" {
            let dim = t.shape[2];
            let mut d = t.data.clone();
            for y in 0..side {
                for x in 0..side {
                    let (src, dst) = (1 + y * side + x, 1 + x * side + y);
                    d[dst * dim..][..dim].copy_from_slice(&t.data[src * dim..][..dim]);
                }
            }
            d
        } else {
            t.data.clone()
        };
        out.insert(k, &t.shape, data).unwrap();
    }
    out
}

fn non_square(name: &str, sizes: &[(usize, usize, usize, usize)]) {
    let ctx = ctx();
    let dir = ModelDir::resolve(&fixture_dir(name)).unwrap();
    let cfg = gsd::nets::hub::read_config(&dir.config_path(), DPTConfig::from_json).unwrap();
    let w = dir.weights().unwrap();
    let model = DptForDepthEstimation::new(&ctx, &cfg, &w).unwrap();
    let mirror =
        DptForDepthEstimation::new(&ctx, &cfg, &transposed(&w, cfg.image_size / 16)).unwrap();
    let _ng = ctx.no_grad();
    for &(h, wd, oh, ow) in sizes {
        let data: Vec<f32> = (0..3 * h * wd)
            .map(|i| ((i as f32 * 0.618).fract() * 2.0 - 1.0) * 0.9)
            .collect();
        let x = ctx.from_slice(&data, &[1, 3, h, wd]).unwrap();
        let y = model.forward(&ctx, &x).unwrap();
        assert_eq!(y.shape(), [1, oh, ow], "{name} {h}×{wd}");
        let xt = ctx.transpose(&x, 2, 3).unwrap();
        let yt = mirror.forward(&ctx, &xt).unwrap();
        let back = ctx.transpose(&yt, 1, 2).unwrap();
        let e = rel_err(&ctx.to_vec(&back), &ctx.to_vec(&y));
        eprintln!("{name} {h}×{wd} → {oh}×{ow}: transposed-model rel err {e:.2e}");
        assert!(e <= 1e-5, "{name} {h}×{wd}: transposition rel err {e:.2e}");
    }
}

#[test]
fn non_square_inputs_run_and_are_laid_out_right() {
    // grids 4×6, 3×5 (odd: the depth is 32·⌈g/2⌉ per axis) and 2×4
    non_square(
        "dpt_large",
        &[(64, 96, 64, 96), (48, 80, 64, 96), (32, 64, 32, 64)],
    );
    non_square("dpt_hybrid", &[(64, 96, 64, 96), (96, 64, 96, 64)]);
}

#[test]
fn square_input_equals_fixture_through_transposed_weights() {
    // the mirrored model on the transposed fixture input reproduces the transposed fixture
    // depth: the square case of the same check, against PyTorch's numbers
    let ctx = ctx();
    let dir = ModelDir::resolve(&fixture_dir("dpt_large")).unwrap();
    let cfg = gsd::nets::hub::read_config(&dir.config_path(), DPTConfig::from_json).unwrap();
    let mirror =
        DptForDepthEstimation::new(&ctx, &cfg, &transposed(&dir.weights().unwrap(), 4)).unwrap();
    let io = io("dpt_large/io_64x64.safetensors");
    let _ng = ctx.no_grad();
    let x = ctx.transpose(&io.upload(&ctx, "input"), 2, 3).unwrap();
    let y = ctx
        .transpose(&mirror.forward(&ctx, &x).unwrap(), 1, 2)
        .unwrap();
    let e = compare(&ctx, "mirrored 64×64", &y, io.host("output"));
    assert!(e <= FWD, "{e:.2e}");
}

type Edit = Box<dyn Fn(&mut serde_json::Value)>;

fn config_with(name: &str, edit: &dyn Fn(&mut serde_json::Value)) -> anyhow::Result<DPTConfig> {
    let text = std::fs::read_to_string(nn_fixture(&format!("{name}/config.json"))).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    edit(&mut v);
    DPTConfig::from_json(&v.to_string())
}

#[test]
fn unsupported_configs_are_clear_errors() {
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "dpt_large",
            Box::new(|v| v["use_batch_norm_in_fusion_residual"] = true.into()),
            "batch norm",
        ),
        (
            "dpt_large",
            Box::new(|v| v["readout_type"] = "mean".into()),
            "readout_type",
        ),
        (
            "dpt_hybrid",
            Box::new(|v| v["readout_type"] = "add".into()),
            "only supports \"project\"",
        ),
        (
            "dpt_large",
            Box::new(|v| v["backbone_config"] = serde_json::json!({"model_type": "dinov2"})),
            "not supported",
        ),
        (
            "dpt_large",
            Box::new(|v| v["backbone_out_indices"] = serde_json::json!([1, 2, 4, 9])),
            "backbone_out_indices",
        ),
        (
            "dpt_hybrid",
            Box::new(|v| v["backbone_config"]["layer_type"] = "preactivation".into()),
            "bottleneck",
        ),
        (
            "dpt_hybrid",
            Box::new(|v| v["neck_hidden_sizes"] = serde_json::json!([16, 64, 48, 56])),
            "BiT stage widths",
        ),
        (
            "dpt_large",
            Box::new(|v| v["add_projection"] = true.into()),
            "256",
        ),
    ];
    for (name, edit, want) in cases {
        let e = format!("{:#}", config_with(name, &*edit).unwrap_err());
        eprintln!("{name}: {e}");
        assert!(e.contains(want), "{want:?} not in {e}");
    }
    // a non-hybrid file's neck_ignore_stages is ignored, as transformers does
    let c = config_with("dpt_large", &|v| {
        v["neck_ignore_stages"] = serde_json::json!([0, 1])
    })
    .unwrap();
    assert!(c.neck_ignore_stages.is_empty());
}

#[test]
fn readout_add_and_ignore_run_without_projection_weights() {
    let ctx = ctx();
    let dir = ModelDir::resolve(&fixture_dir("dpt_large")).unwrap();
    let mut w = dir.weights().unwrap();
    w.tensors
        .retain(|k, _| !k.starts_with("neck.reassemble_stage.readout_projects."));
    let _ng = ctx.no_grad();
    let x = ctx.full(&[1, 3, 64, 64], 0.25).unwrap();
    for r in ["add", "ignore"] {
        let c = config_with("dpt_large", &|v| v["readout_type"] = r.into()).unwrap();
        let m = DptForDepthEstimation::new(&ctx, &c, &w).unwrap();
        let y = m.forward(&ctx, &x).unwrap();
        assert_eq!(y.shape(), [1, 64, 64], "{r}");
        assert!(ctx.to_vec(&y).iter().all(|v| v.is_finite()), "{r}");
    }
    // with "project" the missing weights are reported by name
    let e = DptForDepthEstimation::new(&ctx, &config_with("dpt_large", &|_| {}).unwrap(), &w)
        .err()
        .expect("must fail");
    assert!(
        format!("{e:#}").contains("readout_projects.0.0.weight"),
        "{e:#}"
    );
}

#[test]
fn hybrid_rejects_sizes_off_the_patch_grid() {
    let ctx = ctx();
    let model = load(&ctx, "dpt_hybrid");
    let _ng = ctx.no_grad();
    let x = ctx.zeros(&[1, 3, 64, 72]).unwrap();
    let e = format!("{:#}", model.forward(&ctx, &x).expect_err("must fail"));
    assert!(e.contains("multiples of 16"), "{e}");
}

/// The real DPT-Hybrid config (presets) parses into the Intel/dpt-hybrid-midas layout the
/// bench builds: ViT-B/16 on BiT stages of 256/512/1024 channels.
#[test]
fn hybrid_preset_is_the_real_layout() {
    let c = DPTConfig::from_json(gsd::nets::presets::DPT_HYBRID_MIDAS).unwrap();
    assert_eq!((c.hidden_size, c.num_hidden_layers), (768, 12));
    let bit = c.bit_config().unwrap();
    assert_eq!(bit.stage_channels(0), 256);
    assert_eq!(bit.stage_channels(2), 1024);
}
