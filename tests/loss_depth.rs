//! Depth correlation loss (paper Eq. 13-14) on the GPU against the CPU f64 reference and
//! finite differences of it.

mod common;

use common::{gpu, rel_err};
use gsd::gpu::Gpu;
use gsd::loss::depth::{
    depth_loss_f64, read_depth_loss, DepthLoss, DepthLossConfig, DepthSpace, MonoDepth,
};
use gsd::rng::Rng;

struct Case {
    w: u32,
    h: u32,
    depth: Vec<f32>,
    img: Vec<f32>,
    mono: Vec<f32>,
    mask: Vec<f32>,
}

/// A smooth depth field correlated (not perfectly) with an inverse-depth-like mono map;
/// alpha in (0, 1], some pixels below the threshold; a random mask.
fn case(w: u32, h: u32, seed: u64) -> Case {
    let mut rng = Rng::new(seed);
    let px = (w * h) as usize;
    let (mut depth, mut img, mut mono, mut mask) = (vec![], vec![], vec![], vec![]);
    for p in 0..px {
        let (x, y) = ((p % w as usize) as f32, (p / w as usize) as f32);
        let z = 3.0 + (0.21 * x).sin() + 0.7 * (0.13 * y).cos() + 0.2 * rng.normal();
        let a = if rng.uniform() < 0.1 {
            rng.range(0.0, 0.4)
        } else {
            rng.range(0.6, 1.0)
        };
        depth.push(a * z);
        img.extend_from_slice(&[rng.uniform(), rng.uniform(), rng.uniform(), a]);
        mono.push(1.0 / z + 0.02 * rng.normal() + 0.5);
        mask.push((rng.uniform() > 0.15) as u8 as f32);
    }
    Case {
        w,
        h,
        depth,
        img,
        mono,
        mask,
    }
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

struct GpuResult {
    loss: f32,
    pcc: f32,
    valid: u32,
    grad_depth: Vec<f32>,
    grad_img: Vec<f32>,
}

fn run(gpu: &Gpu, c: &Case, masked: bool, cfg: &DepthLossConfig) -> GpuResult {
    let l = DepthLoss::new(gpu);
    let d = gpu.buffer_from("depth", &c.depth);
    let i = gpu.buffer_from("img", &c.img);
    let m = gpu.buffer_from("mono", &c.mono);
    let k = gpu.buffer_from("mask", &c.mask);
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    let out = l
        .forward_backward(
            gpu,
            &mut enc,
            &d,
            &i,
            &m,
            masked.then_some(&k),
            c.w,
            c.h,
            cfg,
        )
        .unwrap();
    gpu.queue.submit(Some(enc.finish()));
    let v = read_depth_loss(gpu, &out);
    let px = (c.w * c.h) as usize;
    GpuResult {
        loss: v.loss,
        pcc: v.pcc,
        valid: v.valid,
        grad_depth: gpu.read(&out.grad_depth, px),
        grad_img: gpu.read(&out.grad_img, 4 * px),
    }
}

fn configs() -> Vec<DepthLossConfig> {
    let mut v = vec![];
    for space in [DepthSpace::Normalised, DepthSpace::Raw] {
        for mono in [MonoDepth::AsGiven, MonoDepth::Negated, MonoDepth::Inverse] {
            v.push(DepthLossConfig {
                space,
                alpha_min: 0.5,
                mono,
                weight: 0.7,
            });
        }
    }
    v
}

#[test]
fn value_and_gradient_match_the_f64_reference() {
    let gpu = gpu();
    for (w, h) in [(37, 23), (64, 64), (301, 211), (509, 263)] {
        let c = case(w, h, (w * h) as u64);
        for masked in [false, true] {
            for cfg in configs() {
                let g = run(&gpu, &c, masked, &cfg);
                let mask = masked.then(|| f64s(&c.mask));
                let r = depth_loss_f64(
                    &f64s(&c.depth),
                    &f64s(&c.img),
                    &f64s(&c.mono),
                    mask.as_deref(),
                    &cfg,
                );
                let what = format!("{w}x{h} masked={masked} {cfg:?}");
                assert_eq!(g.valid as usize, r.valid, "{what}: valid pixels");
                assert!(
                    (g.loss as f64 - r.loss).abs() < 1e-5 + 1e-4 * r.loss.abs(),
                    "{what}: loss {} vs {}",
                    g.loss,
                    r.loss
                );
                assert!((g.pcc as f64 - r.pcc).abs() < 1e-5, "{what}: pcc");
                let e = rel_err(&f64s(&g.grad_depth), &r.grad_depth);
                assert!(e < 1e-3, "{what}: ∂L/∂depth rel err {e:.2e}");
                let ga: Vec<f64> = g.grad_img.chunks(4).map(|p| p[3] as f64).collect();
                assert!(
                    g.grad_img.chunks(4).all(|p| p[..3] == [0.0; 3]),
                    "{what}: rgb gradient"
                );
                if matches!(cfg.space, DepthSpace::Raw) {
                    assert!(ga.iter().all(|&v| v == 0.0), "{what}: alpha gradient");
                } else {
                    let e = rel_err(&ga, &r.grad_alpha);
                    assert!(e < 1e-3, "{what}: ∂L/∂alpha rel err {e:.2e}");
                }
                println!("{what}: loss {} pcc {} ok", g.loss, g.pcc);
            }
        }
    }
}

#[test]
fn gradient_matches_finite_differences() {
    let gpu = gpu();
    let c = case(19, 13, 3);
    for cfg in configs() {
        let g = run(&gpu, &c, true, &cfg);
        let (mut depth, mut img) = (f64s(&c.depth), f64s(&c.img));
        let (mono, mask) = (f64s(&c.mono), f64s(&c.mask));
        let loss = |d: &[f64], i: &[f64]| depth_loss_f64(d, i, &mono, Some(&mask), &cfg).loss;
        let eps = 1e-6;
        let px = depth.len();
        let (mut fd_d, mut fd_a) = (vec![0.0; px], vec![0.0; px]);
        for p in 0..px {
            let v = depth[p];
            depth[p] = v + eps;
            let up = loss(&depth, &img);
            depth[p] = v - eps;
            let dn = loss(&depth, &img);
            depth[p] = v;
            fd_d[p] = (up - dn) / (2.0 * eps);
            let a = img[4 * p + 3];
            img[4 * p + 3] = a + eps;
            let up = loss(&depth, &img);
            img[4 * p + 3] = a - eps;
            let dn = loss(&depth, &img);
            img[4 * p + 3] = a;
            fd_a[p] = (up - dn) / (2.0 * eps);
        }
        let e = rel_err(&f64s(&g.grad_depth), &fd_d);
        println!("{cfg:?}: ∂L/∂depth vs FD rel err {e:.2e}");
        assert!(e < 1e-3, "{cfg:?}: ∂L/∂depth vs FD rel err {e:.2e}");
        let ga: Vec<f64> = g.grad_img.chunks(4).map(|p| p[3] as f64).collect();
        let e = rel_err(&ga, &fd_a);
        if matches!(cfg.space, DepthSpace::Raw) {
            assert!(fd_a.iter().all(|&v| v == 0.0));
        } else {
            println!("{cfg:?}: ∂L/∂alpha vs FD rel err {e:.2e}");
            assert!(e < 1e-3, "{cfg:?}: ∂L/∂alpha vs FD rel err {e:.2e}");
        }
    }
}

#[test]
fn masked_pixels_do_not_count() {
    let gpu = gpu();
    let mut c = case(41, 17, 11);
    let cfg = DepthLossConfig::default();
    let before = run(&gpu, &c, true, &cfg);
    // Garbage where the mask is 0 must change nothing.
    for p in 0..c.mask.len() {
        if c.mask[p] == 0.0 {
            c.depth[p] = 1e6;
            c.mono[p] = -42.0;
        }
    }
    let after = run(&gpu, &c, true, &cfg);
    assert_eq!(before.loss, after.loss);
    assert_eq!(before.valid, after.valid);
    assert_eq!(before.grad_depth, after.grad_depth);
    for p in 0..c.mask.len() {
        if c.mask[p] == 0.0 {
            assert_eq!(after.grad_depth[p], 0.0);
            assert_eq!(after.grad_img[4 * p + 3], 0.0);
        }
    }
}

#[test]
fn perfect_correlation_and_degenerate_maps() {
    let gpu = gpu();
    let mut c = case(33, 9, 4);
    let cfg = DepthLossConfig {
        space: DepthSpace::Raw,
        mono: MonoDepth::AsGiven,
        weight: 1.0,
        ..Default::default()
    };
    // mono an affine function of the depth: PCC 1, loss 0
    c.mono = c.depth.iter().map(|d| 2.0 * d - 1.0).collect();
    let g = run(&gpu, &c, false, &cfg);
    assert!(
        g.loss.abs() < 1e-5 && (g.pcc - 1.0).abs() < 1e-5,
        "{} {}",
        g.loss,
        g.pcc
    );
    // a constant map: PCC undefined, no loss and no gradient
    c.mono = vec![0.3; c.mono.len()];
    let g = run(&gpu, &c, false, &cfg);
    assert_eq!(g.loss, 0.0);
    assert!(g.grad_depth.iter().all(|&v| v == 0.0));
}

#[test]
fn negated_mono_flips_the_correlation() {
    let gpu = gpu();
    let c = case(50, 30, 6);
    let cfg = |mono| DepthLossConfig {
        mono,
        ..Default::default()
    };
    let a = run(&gpu, &c, true, &cfg(MonoDepth::AsGiven));
    let n = run(&gpu, &c, true, &cfg(MonoDepth::Negated));
    let i = run(&gpu, &c, true, &cfg(MonoDepth::Inverse));
    // The synthetic mono map is an inverse depth: negated and inverted both correlate
    // positively with the rendered depth, as given negatively.
    assert!((a.pcc + n.pcc).abs() < 1e-5, "{} vs {}", a.pcc, n.pcc);
    assert!(n.pcc > 0.5 && i.pcc > 0.5 && a.pcc < -0.5);
}

#[test]
fn deterministic() {
    let gpu = gpu();
    let c = case(257, 129, 8);
    let cfg = DepthLossConfig::default();
    let a = run(&gpu, &c, true, &cfg);
    let b = run(&gpu, &c, true, &cfg);
    assert_eq!(a.loss.to_bits(), b.loss.to_bits());
    assert_eq!(a.grad_depth, b.grad_depth);
    assert_eq!(a.grad_img, b.grad_img);
}

/// One parameter array of the f64 reference.
type Field = fn(&mut gsd::render::reference::RefParams) -> &mut Vec<f64>;

/// The gradients handed to the rasterizer (∂L/∂depth and ∂L/∂alpha in channel 3) give the
/// Gaussians' gradients of the depth loss: GPU forward + loss + rasterizer backward against
/// finite differences of the f64 reference renderer + f64 loss.
#[test]
fn gradient_through_the_rasterizer_matches_finite_differences() {
    use gsd::render::raster::{new_stats, GpuGrads, GpuSplats, Rasterizer};
    use gsd::render::reference::{render_params, RefParams};
    use gsd::render::RenderSettings;
    let gpu = gpu();
    let (mut splats, cam) = gsd::render::demo::random_scene(5, 24, 40, 32);
    for v in splats.log_scales.iter_mut() {
        *v += 1.8;
    }
    for v in splats.opacities.iter_mut() {
        *v += 1.0;
    }
    let s = RenderSettings::default();
    let px = (cam.width * cam.height) as usize;
    // an unrelated smooth "mono" map
    let mono: Vec<f32> = (0..px)
        .map(|p| 0.3 + ((p % 40) as f32 * 0.2).sin() * 0.1 + (p / 40) as f32 * 0.01)
        .collect();
    for cfg in [
        DepthLossConfig {
            space: DepthSpace::Normalised,
            alpha_min: 0.3,
            mono: MonoDepth::Inverse,
            weight: 1.0,
        },
        DepthLossConfig {
            space: DepthSpace::Raw,
            mono: MonoDepth::Negated,
            weight: 1.0,
            ..Default::default()
        },
    ] {
        let r = Rasterizer::new(&gpu);
        let gs = GpuSplats::upload(&gpu, &splats).unwrap();
        let f = r.forward(&gpu, &gs, &cam, &s).unwrap();
        let m = gpu.buffer_from("mono", &mono);
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        let out = DepthLoss::new(&gpu)
            .forward_backward(
                &gpu, &mut enc, &f.depth, &f.img, &m, None, cam.width, cam.height, &cfg,
            )
            .unwrap();
        gpu.queue.submit(Some(enc.finish()));
        let grads = GpuGrads::new(&gpu, &gs);
        let stats = new_stats(&gpu, gs.n);
        r.backward(
            &gpu,
            &gs,
            &f,
            &out.grad_img,
            &out.grad_depth,
            &grads,
            &stats,
        );
        let g = grads.download(&gpu, &gs);

        let mono64 = f64s(&mono);
        let loss = |p: &RefParams| {
            let o = render_params(p, &cam, &s);
            let img: Vec<f64> = o
                .rgb
                .chunks(3)
                .zip(&o.alpha)
                .flat_map(|(c, &a)| [c[0], c[1], c[2], a])
                .collect();
            depth_loss_f64(&o.depth, &img, &mono64, None, &cfg).loss
        };
        let base = RefParams::from_splats(&splats);
        let h = 1e-5;
        let fd = |get: Field| {
            let mut work = base.clone();
            let n = get(&mut work).len();
            (0..n)
                .map(|e| {
                    let x0 = get(&mut work)[e];
                    get(&mut work)[e] = x0 + h;
                    let up = loss(&work);
                    get(&mut work)[e] = x0 - h;
                    let dn = loss(&work);
                    get(&mut work)[e] = x0;
                    (up - dn) / (2.0 * h)
                })
                .collect::<Vec<f64>>()
        };
        let checks: [(&str, &Vec<f32>, Field); 4] = [
            ("means", &g.means, |p| &mut p.means),
            ("log_scales", &g.log_scales, |p| &mut p.log_scales),
            ("quats", &g.quats, |p| &mut p.quats),
            ("opacities", &g.opacities, |p| &mut p.opacities),
        ];
        for (name, ours, get) in checks {
            let e = rel_err(&f64s(ours), &fd(get));
            println!("{cfg:?} {name}: rel err {e:.2e}");
            assert!(
                e < 1e-3,
                "{cfg:?} {name}: rel err {e:.2e} vs finite differences"
            );
        }
    }
}
