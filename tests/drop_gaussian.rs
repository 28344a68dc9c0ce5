//! DropGaussian's opacity multiplier in the rasterizer (against the f64 reference and finite
//! differences; all ones = none, bit for bit), its GPU mask (against the CPU hash and the drop
//! rate), and the opacity decay kernel (against f64).

mod common;

use common::{gpu, max_abs_diff, rel_err, to_f64};
use gsd::gpu::Gpu;
use gsd::render::raster::{new_stats, GpuGrads, GpuSplats, Rasterizer};
use gsd::render::reference::RefParams;
use gsd::render::reference::{fd_gradients_with_opacity_mult, render_params_with_opacity_mult};
use gsd::render::{Camera, RenderSettings};
use gsd::splat::Splats;
use gsd::train::drop_gaussian::{DropConfig, DropSchedule};
use gsd::train::regularise::{self, DropDraw, Regularisers};

/// What a forward and backward with an optional multiplier produce.
struct Out {
    img: Vec<f32>,
    depth: Vec<f32>,
    grads: Splats,
    stats: Vec<f32>,
}

fn render(
    gpu: &Gpu,
    splats: &Splats,
    cam: &Camera,
    mult: Option<&[f32]>,
    v: (&[f32], &[f32]),
) -> Out {
    let r = Rasterizer::new(gpu);
    let gs = GpuSplats::upload(gpu, splats).unwrap();
    let mb = mult.map(|m| gpu.buffer_from("mult", m));
    let s = RenderSettings::default();
    let f = r
        .forward_with_opacity_mult(gpu, &gs, cam, &s, mb.as_ref())
        .unwrap();
    let px = (cam.width * cam.height) as usize;
    let (vi, vd) = (
        gpu.buffer_from("v_img", v.0),
        gpu.buffer_from("v_depth", v.1),
    );
    let g = GpuGrads::new(gpu, &gs);
    let stats = new_stats(gpu, gs.n);
    r.backward(gpu, &gs, &f, &vi, &vd, &g, &stats);
    Out {
        img: gpu.read(&f.img, 4 * px),
        depth: gpu.read(&f.depth, px),
        grads: g.download(gpu, &gs),
        stats: gpu.read(&stats, 3 * splats.len()),
    }
}

/// A fixed linear loss on rgb, alpha and depth: (v_img [H*W*4], v_depth [H*W]).
fn upstream(px: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = common::splat::Rng::new(seed);
    let img = (0..4 * px).map(|_| rng.range(-1.0, 1.0)).collect();
    let depth = (0..px).map(|_| 0.1 * rng.range(-1.0, 1.0)).collect();
    (img, depth)
}

/// Few, large, well-separated-in-depth Gaussians: every parameter matters.
fn smooth_scene(seed: u64, n: usize) -> (Splats, Camera) {
    let (mut s, cam) = gsd::render::demo::random_scene(seed, n, 48, 40);
    let mut rng = gsd::rng::Rng::new(seed + 1);
    for i in 0..n {
        for c in 0..3 {
            s.log_scales[3 * i + c] += 1.6;
        }
        let o = rng.range(0.2, 0.7);
        s.opacities[i] = (o / (1.0 - o)).ln();
    }
    (s, cam)
}

#[test]
fn multiplied_opacity_matches_reference_and_finite_differences() {
    let gpu = gpu();
    let (splats, cam) = smooth_scene(5, 40);
    let p = 0.3;
    // DropGaussian's two values, plus the CPU mask of the GPU kernel
    let mult = regularise::drop_mask_cpu(splats.len() as u32, 7, 3, p);
    assert!(mult.contains(&0.0) && mult.iter().any(|&m| m > 1.0));
    let px = (cam.width * cam.height) as usize;
    let (v_img, v_depth) = upstream(px, 99);
    let out = render(&gpu, &splats, &cam, Some(&mult), (&v_img, &v_depth));

    let params = RefParams::from_splats(&splats);
    let m64 = to_f64(&mult);
    let s = RenderSettings::default();
    let r = render_params_with_opacity_mult(&params, &m64, &cam, &s);
    let rgb: Vec<f32> = out
        .img
        .chunks_exact(4)
        .flat_map(|p| p[..3].to_vec())
        .collect();
    let alpha: Vec<f32> = out.img.chunks_exact(4).map(|p| p[3]).collect();
    let e = max_abs_diff(&to_f64(&rgb), &r.rgb)
        .max(max_abs_diff(&to_f64(&alpha), &r.alpha))
        .max(max_abs_diff(&to_f64(&out.depth), &r.depth) / 10.0);
    println!("forward vs f64 reference: max abs err {e:.2e}");
    assert!(e <= 1e-4, "forward mismatch {e}");

    let v_rgb: Vec<f64> = v_img
        .chunks_exact(4)
        .flat_map(|p| p[..3].iter().map(|&v| v as f64))
        .collect();
    let v_a: Vec<f64> = v_img.chunks_exact(4).map(|p| p[3] as f64).collect();
    let fd = fd_gradients_with_opacity_mult(
        &params,
        Some(&m64),
        &cam,
        &s,
        &v_rgb,
        &v_a,
        &to_f64(&v_depth),
        1e-5,
    );
    let g = &out.grads;
    for (name, ours, reference) in [
        ("means", &g.means, &fd.means),
        ("log_scales", &g.log_scales, &fd.log_scales),
        ("quats", &g.quats, &fd.quats),
        ("opacities", &g.opacities, &fd.opacities),
        ("sh", &g.sh, &fd.sh),
    ] {
        let e = rel_err(&to_f64(ours), reference);
        println!("fd {name}: rel err {e:.2e}");
        assert!(e <= 1e-4, "{name}: rel err {e:.3e} vs finite differences");
    }
    // a dropped Gaussian has no gradient and is not counted as visible
    let k = gsd::splat::sh_coeffs(splats.sh_degree) * 3;
    for (i, _) in mult.iter().enumerate().filter(|(_, &m)| m == 0.0) {
        assert!(g.means[3 * i..3 * i + 3].iter().all(|&v| v == 0.0));
        assert!(g.sh[k * i..k * (i + 1)].iter().all(|&v| v == 0.0));
        assert_eq!(g.opacities[i], 0.0);
        assert_eq!(
            out.stats[3 * i + 1],
            0.0,
            "dropped Gaussian {i} counted visible"
        );
    }
}

#[test]
fn all_ones_multiplier_is_bit_identical_to_none() {
    let gpu = gpu();
    let (splats, cam) = common::splat::random_scene(21, 400, 100, 75);
    let px = (cam.width * cam.height) as usize;
    let (v_img, v_depth) = upstream(px, 5);
    let ones = vec![1.0f32; splats.len()];
    let a = render(&gpu, &splats, &cam, None, (&v_img, &v_depth));
    let b = render(&gpu, &splats, &cam, Some(&ones), (&v_img, &v_depth));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    assert_eq!(bits(&a.img), bits(&b.img), "images differ");
    assert_eq!(bits(&a.depth), bits(&b.depth), "depths differ");
    assert_eq!(bits(&a.stats), bits(&b.stats), "statistics differ");
    for (name, x, y) in [
        ("means", &a.grads.means, &b.grads.means),
        ("log_scales", &a.grads.log_scales, &b.grads.log_scales),
        ("quats", &a.grads.quats, &b.grads.quats),
        ("opacities", &a.grads.opacities, &b.grads.opacities),
        ("sh", &a.grads.sh, &b.grads.sh),
    ] {
        assert!(x.iter().any(|v| *v != 0.0), "{name}: all-zero gradient");
        assert_eq!(bits(x), bits(y), "{name}: gradients differ");
    }
}

fn gpu_drop_mask(gpu: &Gpu, reg: &Regularisers, n: u32, seed: u64, step: u32, p: f32) -> Vec<f32> {
    let buf = gpu.buffer("mult", 4 * n as u64);
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    reg.drop_mask(gpu, &mut enc, &buf, n, &DropDraw { seed, step, p });
    gpu.queue.submit(Some(enc.finish()));
    gpu.read(&buf, n as usize)
}

#[test]
fn drop_mask_is_the_cpu_hash_and_drops_a_fraction_p() {
    let gpu = gpu();
    let reg = Regularisers::new(&gpu);
    let n = 200_000u32;
    for (seed, step, p) in [(0u64, 1u32, 0.1f32), (0xdead_beef_0000_0001, 977, 0.35)] {
        let g = gpu_drop_mask(&gpu, &reg, n, seed, step, p);
        assert_eq!(
            g,
            regularise::drop_mask_cpu(n, seed, step, p),
            "GPU mask ≠ CPU hash"
        );
        let keep = 1.0 / (1.0 - p);
        assert!(g.iter().all(|&m| m == 0.0 || m == keep));
        let dropped = g.iter().filter(|&&m| m == 0.0).count() as f64 / n as f64;
        // binomial: 5σ is ~0.003 here
        let sigma = (p as f64 * (1.0 - p as f64) / n as f64).sqrt();
        println!("p {p}: dropped {dropped:.4} (σ {sigma:.1e})");
        assert!(
            (dropped - p as f64).abs() < 5.0 * sigma,
            "dropped {dropped} for p {p}"
        );
        // the opacity sum is preserved in expectation
        let mean = g.iter().map(|&m| m as f64).sum::<f64>() / n as f64;
        assert!(
            (mean - 1.0).abs() < 6.0 * sigma * keep as f64,
            "mean multiplier {mean}"
        );
    }
    // steps and seeds give independent masks; a step gives the same one again
    let a = gpu_drop_mask(&gpu, &reg, 10_000, 1, 5, 0.5);
    let b = gpu_drop_mask(&gpu, &reg, 10_000, 1, 6, 0.5);
    let c = gpu_drop_mask(&gpu, &reg, 10_000, 2, 5, 0.5);
    assert_eq!(a, gpu_drop_mask(&gpu, &reg, 10_000, 1, 5, 0.5));
    for other in [&b, &c] {
        let same = a.iter().zip(other).filter(|(x, y)| x == y).count();
        assert!((4_500..5_500).contains(&same), "{same} of 10000 agree");
    }
    assert!(gpu_drop_mask(&gpu, &reg, 1000, 1, 5, 0.0)
        .iter()
        .all(|&m| m == 1.0));
}

#[test]
fn drop_schedules() {
    let c = DropConfig {
        rate: 0.1,
        schedule: DropSchedule::Constant,
        ramp_until: None,
    };
    assert_eq!(c.rate_at(1, 100), 0.1);
    assert_eq!(c.rate_at(100, 100), 0.1);
    let l = DropConfig {
        schedule: DropSchedule::Linear,
        ..c.clone()
    };
    assert!((l.rate_at(50, 100) - 0.05).abs() < 1e-7);
    assert_eq!(l.rate_at(100, 100), 0.1);
    let r = DropConfig {
        ramp_until: Some(20),
        ..l
    };
    assert!((r.rate_at(5, 100) - 0.025).abs() < 1e-7);
    assert_eq!(r.rate_at(60, 100), 0.1);
}

#[test]
fn opacity_decay_matches_f64() {
    let gpu = gpu();
    let reg = Regularisers::new(&gpu);
    let mut rng = common::splat::Rng::new(3);
    let mut logits: Vec<f32> = (0..5000).map(|_| rng.range(-12.0, 12.0)).collect();
    logits.extend([-80.0, -30.0, -1e-3, 0.0, 1e-3, 30.0, 80.0]);
    for factor in [0.995f32, 0.5, 1.0] {
        let buf = gpu.buffer_from("opacities", &logits);
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        reg.opacity_decay(&gpu, &mut enc, &buf, logits.len() as u32, factor);
        gpu.queue.submit(Some(enc.finish()));
        let out: Vec<f32> = gpu.read(&buf, logits.len());
        let mut worst = 0.0f64;
        for (&x, &y) in logits.iter().zip(&out) {
            assert!(
                y.is_finite() && y <= x + 1e-6 * x.abs().max(1.0),
                "logit {x} → {y}"
            );
            // the naive f64 formula is exact enough while 1 − sigmoid(x) ≫ f64 epsilon
            if x.abs() > 20.0 {
                continue;
            }
            let want = regularise::opacity_decay_f64(x as f64, factor as f64);
            let e = (y as f64 - want).abs() / (x.abs() as f64).max(1.0);
            worst = worst.max(e);
        }
        // far out: opacity 1·factor (logit(factor), or x itself for factor 1), and x + ln f
        let f = factor as f64;
        let (hi, lo) = (out[out.len() - 1] as f64, out[out.len() - 7] as f64);
        let hi_want = if factor < 1.0 {
            (f / (1.0 - f)).ln()
        } else {
            80.0
        };
        assert!(
            (hi - hi_want).abs() < 1e-5 * hi_want.abs().max(1.0),
            "logit 80 → {hi}"
        );
        assert!((lo - (-80.0 + f.ln())).abs() < 1e-4, "logit -80 → {lo}");
        println!("factor {factor}: worst scaled error {worst:.2e}");
        assert!(worst < 2e-6, "factor {factor}: error {worst}");
    }
}
