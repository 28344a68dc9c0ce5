//! gsplat's parameter regularisers (`param_reg`): the gradient they add against finite
//! differences of an f64 copy of the loss, a step along it lowers the loss (and one against
//! it raises it), and training with them leaves the Gaussians more transparent and smaller
//! than training without.

mod common;

use gsd::render::raster::{GpuGrads, GpuSplats};
use gsd::rng::Rng;
use gsd::splat::Splats;
use gsd::train::param_reg::{add_param_reg, ParamRegConfig};
use std::path::{Path, PathBuf};
use std::process::Command;

fn splats(n: usize, rng: &mut Rng) -> Splats {
    let mut u = |lo: f32, hi: f32, k: usize| -> Vec<f32> {
        (0..k).map(|_| lo + (hi - lo) * rng.uniform()).collect()
    };
    Splats {
        means: u(-1.0, 1.0, 3 * n),
        log_scales: u(-4.0, 0.5, 3 * n),
        quats: u(-1.0, 1.0, 4 * n),
        opacities: u(-3.0, 3.0, n),
        sh: u(-0.5, 0.5, 3 * n),
        sh_degree: 0,
    }
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// L_reg in f64, from its definition.
fn loss_f64(cfg: &ParamRegConfig, opacities: &[f64], log_scales: &[f64]) -> f64 {
    let mo = opacities.iter().map(|&o| sigmoid(o)).sum::<f64>() / opacities.len() as f64;
    let ms = log_scales.iter().map(|s| s.exp()).sum::<f64>() / log_scales.len() as f64;
    cfg.opacity as f64 * mo + cfg.scale as f64 * ms
}

/// Central differences of [`loss_f64`] in every opacity and log scale.
fn fd_grads(cfg: &ParamRegConfig, o: &[f64], s: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let h = 1e-5;
    let go = (0..o.len())
        .map(|i| {
            let (mut p, mut m) = (o.to_vec(), o.to_vec());
            p[i] += h;
            m[i] -= h;
            (loss_f64(cfg, &p, s) - loss_f64(cfg, &m, s)) / (2.0 * h)
        })
        .collect();
    let gs = (0..s.len())
        .map(|i| {
            let (mut p, mut m) = (s.to_vec(), s.to_vec());
            p[i] += h;
            m[i] -= h;
            (loss_f64(cfg, o, &p) - loss_f64(cfg, o, &m)) / (2.0 * h)
        })
        .collect();
    (go, gs)
}

/// `n` random Gaussians of `seed`, uploaded, with zero gradients.
fn on_device(gpu: &gsd::gpu::Gpu, n: usize, seed: u64) -> (Splats, GpuSplats, GpuGrads) {
    let s = splats(n, &mut Rng::new(seed));
    let gs = GpuSplats::upload(gpu, &s).unwrap();
    let grads = GpuGrads::new(gpu, &gs);
    (s, gs, grads)
}

#[test]
fn the_gradient_matches_finite_differences_and_adds_into_the_existing_one() {
    let (gpu, ctx) = (common::gpu(), common::ctx());
    let n = 300;
    let (s, gs, grads) = on_device(&gpu, n, 7);
    let cfg = ParamRegConfig {
        opacity: 0.3,
        scale: 0.7,
    };
    // gradients already there (the render's) stay: the term adds to them (a prior value of
    // the gradients' own size, so that f32 keeps the sum's digits)
    let prior = 1e-3f32;
    gpu.queue
        .write_buffer(&grads.opacities, 0, bytemuck::cast_slice(&vec![prior; n]));
    let loss = add_param_reg(&ctx, &cfg, &gs, &grads).unwrap();
    let (o, sc) = (common::to_f64(&s.opacities), common::to_f64(&s.log_scales));
    let want = loss_f64(&cfg, &o, &sc);
    let got = ctx.scalar(&loss).unwrap() as f64;
    assert!((got - want).abs() < 1e-6 * want, "loss {got} vs {want}");
    let (go, gsc) = fd_grads(&cfg, &o, &sc);
    let got_o: Vec<f32> = gpu.read::<f32>(&grads.opacities, n);
    let got_o: Vec<f64> = got_o.iter().map(|&g| (g - prior) as f64).collect();
    let got_s: Vec<f32> = gpu.read(&grads.log_scales, 3 * n);
    assert!(common::rel_err(&got_o, &go) < 2e-5, "opacity grads");
    assert!(common::rel_err(&got_s, &gsc) < 2e-5, "scale grads");
}

#[test]
fn a_step_along_the_gradient_lowers_the_loss_and_one_against_it_raises_it() {
    let (gpu, ctx) = (common::gpu(), common::ctx());
    let n = 200;
    let (s, gs, grads) = on_device(&gpu, n, 11);
    let cfg = ParamRegConfig {
        opacity: 1.0,
        scale: 1.0,
    };
    let l0 = ctx
        .scalar(&add_param_reg(&ctx, &cfg, &gs, &grads).unwrap())
        .unwrap() as f64;
    let go: Vec<f32> = gpu.read(&grads.opacities, n);
    let gsc: Vec<f32> = gpu.read(&grads.log_scales, 3 * n);
    let moved = |sign: f32| {
        let lr = 20.0 * sign;
        let o: Vec<f64> = (0..n)
            .map(|i| (s.opacities[i] - lr * go[i]) as f64)
            .collect();
        let sc: Vec<f64> = (0..3 * n)
            .map(|i| (s.log_scales[i] - lr * gsc[i]) as f64)
            .collect();
        loss_f64(&cfg, &o, &sc)
    };
    assert!(moved(1.0) < l0 - 1e-4, "descent {} vs {l0}", moved(1.0));
    assert!(moved(-1.0) > l0 + 1e-4, "ascent {} vs {l0}", moved(-1.0));
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_param_reg_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Trains the synthetic scene for 150 steps; the final Gaussians' mean σ(opacity) and mean
/// scale.
fn train(out: &Path, extra: &[&str]) -> (f64, f64) {
    let o = Command::new(env!("CARGO_BIN_EXE_gsd"))
        .args([
            "train",
            "--scene",
            "synthetic",
            "--views",
            "3",
            "--iters",
            "150",
        ])
        .args(["--quiet", "--set", "densify.enabled=false"])
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ck = gsd::train::checkpoint::load(&out.join("ckpt_000150.safetensors")).unwrap();
    let s = &ck.splats;
    let mo = s.opacities.iter().map(|&o| sigmoid(o as f64)).sum::<f64>() / s.len() as f64;
    let ms = s.log_scales.iter().map(|&v| (v as f64).exp()).sum::<f64>() / (3 * s.len()) as f64;
    std::fs::remove_dir_all(out).ok();
    (mo, ms)
}

#[test]
fn training_with_it_leaves_the_gaussians_more_transparent_and_smaller() {
    let (o0, s0) = train(&tmp("off"), &[]);
    let (o1, _) = train(&tmp("opacity"), &["--set", "param_reg.opacity=0.2"]);
    let (_, s1) = train(&tmp("scale"), &["--set", "param_reg.scale=2.0"]);
    eprintln!("mean opacity {o0:.4} -> {o1:.4}; mean scale {s0:.5} -> {s1:.5}");
    assert!(o1 < o0 - 0.02, "opacity {o0} -> {o1}");
    assert!(s1 < 0.95 * s0, "scale {s0} -> {s1}");
}
