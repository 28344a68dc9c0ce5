//! The render half of the GSD prior (src/prior/gsd_render.rs) against independent references:
//! exact sizes and an f64 projection for the prior camera, the host copy of every frame,
//! the host alignment (`align_scale_shift`) and CPU warp (`warp_depth_cpu`) for the warped
//! targets, `depth_loss_f64` for L_depth, and central differences of the f64 reference
//! renderer for the whole way back into the Gaussians.

mod common;

use common::{rel_err, to_f64};
use gsd::gpu::Gpu;
use gsd::loss::depth::{depth_loss_f64, DepthLossConfig, DepthSpace, MonoDepth};
use gsd::prior::gsd_render::{
    prior_camera, prior_size, read_alignment, trajectory_cameras, GsdRender, TrajectoryDepthConfig,
    TrajectoryRender,
};
use gsd::prior::mono_depth::MonoMap;
use gsd::prior::warp::{align_scale_shift, warp_depth_cpu};
use gsd::render::raster::{GpuGrads, GpuSplats, Rasterizer};
use gsd::render::reference::{render_params, RefParams};
use gsd::render::{Camera, RenderSettings};
use gsd::splat::Splats;

/// Train size of the test scene and its prior size (long side 128).
const TRAIN: (u32, u32) = (120, 60);
const PRIOR: (u32, u32) = (128, 64);
const FRAMES: usize = 4;

/// A scene seen from v_j (the demo camera) with big, half-transparent footprints, so every
/// parameter matters and pixels see several Gaussians, and a second view v_k beside it.
fn scene(seed: u64, n: usize) -> (Splats, Camera, Camera) {
    let (mut s, vj) = gsd::render::demo::random_scene(seed, n, TRAIN.0, TRAIN.1);
    let mut rng = gsd::rng::Rng::new(seed + 1);
    for i in 0..n {
        for c in 0..3 {
            s.log_scales[3 * i + c] += 2.2;
        }
        let o = rng.range(0.5, 0.95);
        s.opacities[i] = (o / (1.0 - o)).ln();
    }
    let mut vk = vj;
    // a camera 0.25 to the right, turned 2° about y
    let (sn, cs) = 0.035f32.sin_cos();
    vk.world_to_camera = [
        [cs, 0.0, -sn, -0.25],
        [0.0, 1.0, 0.0, 0.0],
        [sn, 0.0, cs, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    (s, vj, vk)
}

fn cams(vj: &Camera, vk: &Camera) -> Vec<Camera> {
    trajectory_cameras(vj, vk, FRAMES, 3, PRIOR).unwrap()
}

fn render(gpu: &Gpu, g: &GsdRender, gs: &GpuSplats, cams: &[Camera]) -> TrajectoryRender {
    let rast = Rasterizer::new(gpu);
    g.render(gpu, &rast, gs, cams, &RenderSettings::default())
        .unwrap()
}

#[test]
fn prior_size_and_camera() {
    assert_eq!(prior_size(504, 378, 512), (512, 384));
    assert_eq!(prior_size(378, 504, 512), (384, 512));
    assert_eq!(prior_size(1008, 756, 512), (512, 384));
    assert_eq!(prior_size(640, 480, 256), (256, 192));
    assert_eq!(prior_size(1000, 100, 512), (512, 64));
    assert_eq!(prior_size(TRAIN.0, TRAIN.1, 128), PRIOR);
    assert_eq!(prior_size(96, 72, 64), (64, 64));
    assert_eq!(prior_size(64, 64, 64), (64, 64));
    // a long side that is not a multiple of 64 rounds like the short one
    assert_eq!(prior_size(500, 500, 500), (512, 512));

    let (_, vj, vk) = scene(1, 4);
    let mut cam = vk;
    cam.cx = 50.3;
    cam.fy = 0.9 * cam.fx;
    let (w, h) = PRIOR;
    let p = prior_camera(&cam, w, h);
    assert_eq!((p.width, p.height), (w, h));
    assert_eq!(p.world_to_camera, cam.world_to_camera);
    let (sx, sy) = (w as f64 / TRAIN.0 as f64, h as f64 / TRAIN.1 as f64);
    let project = |c: &Camera, x: [f64; 3]| {
        let m = c.world_to_camera;
        let v: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| m[i][j] as f64 * x[j]).sum::<f64>() + m[i][3] as f64)
            .collect();
        [
            c.fx as f64 * v[0] / v[2] + c.cx as f64,
            c.fy as f64 * v[1] / v[2] + c.cy as f64,
        ]
    };
    for x in [[0.3, -0.2, 4.0], [-1.0, 0.7, 7.5], [0.0, 0.0, 2.0]] {
        let (a, b) = (project(&cam, x), project(&p, x));
        assert!(
            (b[0] - sx * a[0]).abs() < 1e-4,
            "{x:?}: u {} vs {}",
            b[0],
            sx * a[0]
        );
        assert!(
            (b[1] - sy * a[1]).abs() < 1e-4,
            "{x:?}: v {} vs {}",
            b[1],
            sy * a[1]
        );
    }
    // the trajectory starts at v_j and passes v_k at frame s, at the prior size
    let t = cams(&vj, &vk);
    assert_eq!(t.len(), FRAMES);
    assert!(t.iter().all(|c| (c.width, c.height) == PRIOR));
    let pk = prior_camera(&vk, w, h);
    for (a, b) in t[2]
        .world_to_camera
        .iter()
        .flatten()
        .zip(pk.world_to_camera.iter().flatten())
    {
        assert!((a - b).abs() < 1e-5);
    }
    assert!(trajectory_cameras(&vj, &vk, 4, 5, PRIOR).is_err());
}

#[test]
fn frames_tensor_is_each_frames_rgb() {
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    let (s, vj, vk) = scene(2, 30);
    let gs = GpuSplats::upload(gpu, &s).unwrap();
    let g = GsdRender::new(gpu);
    let r = render(gpu, &g, &gs, &cams(&vj, &vk));
    let t = g.frames_tensor(&ctx, &r).unwrap();
    let (w, h) = (PRIOR.0 as usize, PRIOR.1 as usize);
    assert_eq!(t.shape(), [FRAMES, 3, h, w]);
    let got = ctx.to_vec(&t);
    for (f, frame) in r.frames.iter().enumerate() {
        let img: Vec<f32> = gpu.read(&frame.img, 4 * w * h);
        for c in 0..3 {
            for p in 0..w * h {
                assert_eq!(
                    got[(f * 3 + c) * w * h + p],
                    img[4 * p + c],
                    "frame {f} c {c} px {p}"
                );
            }
        }
    }
    assert!(got.iter().any(|&v| v > 0.05), "the frames are not empty");
}

/// The normalised depth Σwz / alpha of frame 0 read back (0 where alpha ≤ 0.5).
fn normalised(gpu: &Gpu, r: &TrajectoryRender) -> Vec<f32> {
    let px = (r.width * r.height) as usize;
    let d: Vec<f32> = gpu.read(&r.frames[0].depth, px);
    let img: Vec<f32> = gpu.read(&r.frames[0].img, 4 * px);
    (0..px)
        .map(|p| {
            let a = img[4 * p + 3];
            if a > 0.5 {
                d[p] / a
            } else {
                0.0
            }
        })
        .collect()
}

/// The GPU warp of each frame against the f64 CPU warp of the same aligned map.
fn check_warps(gpu: &Gpu, r: &TrajectoryRender, t: &gsd::prior::gsd_render::WarpedTargets) {
    let px = (r.width * r.height) as usize;
    let aligned: Vec<f32> = gpu.read(&t.aligned, px);
    for (i, w) in t.warps.iter().enumerate() {
        let (cd, cm) = warp_depth_cpu(&aligned, &r.cams[0], &r.cams[i]);
        let (gd, gm): (Vec<f32>, Vec<f32>) = (gpu.read(&w.depth, px), gpu.read(&w.mask, px));
        let same = (0..px)
            .filter(|&q| cm[q] == gm[q] && (cd[q] - gd[q]).abs() <= 1e-5 * cd[q].abs().max(1.0))
            .count();
        println!(
            "frame {i}: {same}/{px} pixels as the CPU warp, {} valid",
            cm.iter().sum::<f32>()
        );
        assert!(
            same as f64 >= 0.995 * px as f64,
            "frame {i}: {same} of {px}"
        );
    }
}

#[test]
fn warped_targets_recover_the_rendered_depth() {
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    let (s, vj, vk) = scene(3, 40);
    let gs = GpuSplats::upload(gpu, &s).unwrap();
    let g = GsdRender::new(gpu);
    let r = render(gpu, &g, &gs, &cams(&vj, &vk));
    let d = normalised(gpu, &r);
    // an inverse-depth map of the Gaussians' own depth: m = (1/d − b)/a, 0 where none
    let (a, b) = (0.37f64, 0.05f64);
    let mono: Vec<f32> = d
        .iter()
        .map(|&z| {
            if z > 0.0 {
                ((1.0 / z as f64 - b) / a) as f32
            } else {
                0.0
            }
        })
        .collect();
    let pm = MonoMap::resized(gpu, &mono, PRIOR, PRIOR, true).unwrap();
    let cfg = TrajectoryDepthConfig::default();
    let t = g.warped_targets(gpu, &ctx, &r, &pm, &cfg).unwrap();
    let (fit, pixels) = read_alignment(gpu, &t, true).expect("a fit");
    let valid = d.iter().filter(|&&z| z > 0.0).count();
    println!("fit {fit:?} over {pixels} of {valid} pixels");
    assert_eq!(pixels as usize, valid);
    assert!(valid > 1000, "only {valid} pixels have depth");
    assert!(
        (fit.scale - a).abs() < 1e-4 * a && (fit.shift - b).abs() < 1e-4,
        "{fit:?}"
    );
    let px = d.len();
    let aligned: Vec<f32> = gpu.read(&t.aligned, px);
    for p in 0..px {
        assert!(
            (aligned[p] - d[p]).abs() <= 1e-4 * d[p],
            "px {p}: {} vs {}",
            aligned[p],
            d[p]
        );
    }
    // frame 1 is v_j: its target is the aligned map itself
    let m0: Vec<f32> = gpu.read(&t.warps[0].mask, px);
    let d0: Vec<f32> = gpu.read(&t.warps[0].depth, px);
    for p in 0..px {
        assert_eq!(m0[p], (d[p] > 0.0) as u8 as f32, "mask at {p}");
        assert!((d0[p] - d[p]).abs() <= 1e-4 * d[p], "depth at {p}");
    }
    check_warps(gpu, &r, &t);
}

#[test]
fn warped_targets_match_the_host_alignment_and_warp() {
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    let (s, vj, vk) = scene(4, 40);
    let gs = GpuSplats::upload(gpu, &s).unwrap();
    let g = GsdRender::new(gpu);
    let r = render(gpu, &g, &gs, &cams(&vj, &vk));
    let (tw, th) = TRAIN;
    // a map at train resolution, not the rendered depth: a smooth disparity with holes
    let mono: Vec<f32> = (0..tw * th)
        .map(|p| {
            let (x, y) = ((p % tw) as f32 / tw as f32, (p / tw) as f32 / th as f32);
            if (p * 7919) % 23 == 0 {
                0.0
            } else {
                0.2 + x * 0.8 + 0.3 * (5.0 * y).sin()
            }
        })
        .collect();
    let cfg = TrajectoryDepthConfig::default();
    let pm = MonoMap::resized(gpu, &mono, TRAIN, PRIOR, true).unwrap();
    let t = g.warped_targets(gpu, &ctx, &r, &pm, &cfg).unwrap();
    let resized = gsd::prior::mono_depth::resize_bilinear(&mono, tw, th, PRIOR.0, PRIOR.1);
    assert_eq!(gpu.read::<f32>(&pm.map, resized.len()), resized);
    let d = normalised(gpu, &r);
    let valid: Vec<bool> = resized.iter().map(|&m| m != 0.0).collect();
    let host = align_scale_shift(&resized, &d, &valid, true).expect("host fit");
    let (fit, _) = read_alignment(gpu, &t, true).expect("device fit");
    println!("device {fit:?}\nhost   {host:?}");
    assert!(
        (fit.scale - host.scale).abs() <= 1e-5 * host.scale.abs(),
        "scale"
    );
    assert!(
        (fit.shift - host.shift).abs() <= 1e-5 * host.shift.abs().max(host.scale.abs()),
        "shift"
    );
    let px = d.len();
    let aligned: Vec<f32> = gpu.read(&t.aligned, px);
    let mut compared = 0;
    for p in 0..px {
        let want = if resized[p] == 0.0 {
            0.0
        } else {
            host.depth(resized[p]).unwrap_or(0.0)
        };
        assert!(
            (aligned[p] - want).abs() <= 1e-4 * want,
            "px {p}: {} vs {want}",
            aligned[p]
        );
        compared += (want > 0.0) as usize;
    }
    assert!(compared > px / 2, "only {compared} aligned pixels");
    check_warps(gpu, &r, &t);
    // the stacked tensors are the buffers; the share is the valid fraction
    let (dt, mt) = (ctx.to_vec(&t.depth), ctx.to_vec(&t.mask));
    let mut ones = 0.0f64;
    for (i, w) in t.warps.iter().enumerate() {
        assert_eq!(dt[i * px..(i + 1) * px], gpu.read::<f32>(&w.depth, px)[..]);
        let m: Vec<f32> = gpu.read(&w.mask, px);
        assert_eq!(mt[i * px..(i + 1) * px], m[..]);
        ones += m.iter().map(|&v| v as f64).sum::<f64>();
    }
    let share = ctx.scalar(&t.share).unwrap() as f64;
    assert!(
        (share - ones / (FRAMES * px) as f64).abs() < 1e-6,
        "share {share}"
    );
    assert!(share > 0.3 && share < 1.0, "share {share}");

    // a constant map has no fit: every target is empty
    let flat = MonoMap::resized(gpu, &vec![0.5; px], PRIOR, PRIOR, true).unwrap();
    let t = g.warped_targets(gpu, &ctx, &r, &flat, &cfg).unwrap();
    assert!(read_alignment(gpu, &t, true).is_none());
    assert_eq!(ctx.scalar(&t.share).unwrap(), 0.0);
    // bad input: errors, not panics
    assert!(MonoMap::resized(gpu, &[1.0; 5], (2, 2), PRIOR, true).is_err());
    assert!(MonoMap::resized(gpu, &[1.0, f32::NAN, 1.0, 1.0], (2, 2), PRIOR, true).is_err());
    let small = MonoMap::resized(gpu, &[1.0; 4], (2, 2), (2, 2), true).unwrap();
    assert!(g.warped_targets(gpu, &ctx, &r, &small, &cfg).is_err());
}

/// rgba [H*W*4] of an f64 reference render.
fn rgba(out: &gsd::render::reference::RefOutput) -> Vec<f64> {
    out.rgb
        .chunks_exact(3)
        .zip(&out.alpha)
        .flat_map(|(c, &a)| [c[0], c[1], c[2], a])
        .collect()
}

/// Parameters of a few kinds as (name, flat index into its buffer), for finite differences.
#[derive(Clone, Copy, Debug)]
enum Param {
    Mean(usize),
    Opacity(usize),
    ShDc(usize),
    LogScale(usize),
}

fn param_mut(p: &mut RefParams, which: Param) -> &mut f64 {
    let k = 3 * gsd::splat::sh_coeffs(p.sh_degree);
    match which {
        Param::Mean(i) => &mut p.means[i],
        Param::Opacity(i) => &mut p.opacities[i],
        // channel c of Gaussian g: [g][coef 0][c]
        Param::ShDc(i) => &mut p.sh[(i / 3) * k + i % 3],
        Param::LogScale(i) => &mut p.log_scales[i],
    }
}

fn gpu_grad(g: &Splats, which: Param) -> f64 {
    let k = 3 * gsd::splat::sh_coeffs(g.sh_degree);
    (match which {
        Param::Mean(i) => g.means[i],
        Param::Opacity(i) => g.opacities[i],
        Param::ShDc(i) => g.sh[(i / 3) * k + i % 3],
        Param::LogScale(i) => g.log_scales[i],
    }) as f64
}

/// Central difference of `f` at `which` with step `h` (f64).
fn central(p: &RefParams, which: Param, h: f64, f: &dyn Fn(&RefParams) -> f64) -> f64 {
    let (mut a, mut b) = (p.clone(), p.clone());
    *param_mut(&mut a, which) += h;
    *param_mut(&mut b, which) -= h;
    (f(&a) - f(&b)) / (2.0 * h)
}

/// One parameter of each Gaussian per kind: a mean component, the opacity, and an SH DC
/// coefficient (`colour`) or a log-scale component (the depth loss ignores colour).
fn params_to_check(n: usize, colour: bool) -> Vec<Vec<Param>> {
    let third = |i: usize| {
        if colour {
            Param::ShDc(3 * i + (i + 1) % 3)
        } else {
            Param::LogScale(3 * i + (i + 2) % 3)
        }
    };
    vec![
        (0..n).map(|i| Param::Mean(3 * i + i % 3)).collect(),
        (0..n).map(Param::Opacity).collect(),
        (0..n).map(third).collect(),
    ]
}

/// Compares the GPU gradient with finite differences per parameter kind (relative error of
/// the vector over all Gaussians, as tests/raster.rs does). The validity rules (alpha >
/// alpha_min, the tile rectangles) make the loss piecewise smooth: a parameter whose central
/// differences at steps h and h/4 disagree sits on a jump and is left out (at most 2 of each
/// kind), since no gradient describes a jump.
fn compare(
    grads: &Splats,
    p: &RefParams,
    checks: &[Vec<Param>],
    tol: f64,
    f: &dyn Fn(&RefParams) -> f64,
) {
    for sel in checks {
        let name = format!("{:?}", sel[0])
            .split('(')
            .next()
            .unwrap()
            .to_string();
        let (mut ours, mut fd, mut jumps) = (Vec::new(), Vec::new(), 0);
        for &q in sel {
            let (a, b) = (central(p, q, 1e-5, f), central(p, q, 2.5e-6, f));
            if (a - b).abs() > 1e-4 * a.abs().max(b.abs()).max(1e-3) {
                println!("{name}: {q:?} sits on a jump (fd {a:.6e} vs {b:.6e} at h/4)");
                jumps += 1;
                continue;
            }
            ours.push(gpu_grad(grads, q));
            fd.push(b);
        }
        let e = rel_err(&ours, &fd);
        println!(
            "{name}: rel err {e:.2e} over {} parameters (|fd| max {:.3e})",
            fd.len(),
            fd.iter().fold(0.0f64, |m, v| m.max(v.abs()))
        );
        assert!(jumps <= 2, "{name}: {jumps} parameters on jumps");
        assert!(
            fd.iter().any(|v| v.abs() > 1e-4),
            "{name}: no gradient to compare"
        );
        assert!(
            e <= tol,
            "{name}: relative error {e:.3e} > {tol:.0e} vs finite differences"
        );
    }
}

#[test]
fn depth_loss_matches_f64_and_finite_differences() {
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    let n = 24;
    let (s, vj, vk) = scene(5, n);
    let gs = GpuSplats::upload(gpu, &s).unwrap();
    let g = GsdRender::new(gpu);
    let rast = Rasterizer::new(gpu);
    let cams = cams(&vj, &vk);
    let settings = RenderSettings::default();
    let r = g.render(gpu, &rast, &gs, &cams, &settings).unwrap();
    let px = (PRIOR.0 * PRIOR.1) as usize;
    // a disparity unrelated to the Gaussians' depth, so that 1 − PCC is far from 0
    let mono: Vec<f32> = (0..px)
        .map(|p| 0.3 + ((p % 128) as f32 / 128.0) + 0.5 * ((p / 128) as f32 / 10.0).cos())
        .collect();
    let pm = MonoMap::resized(gpu, &mono, PRIOR, PRIOR, true).unwrap();
    let cfg = TrajectoryDepthConfig {
        alpha_min: 0.5,
        weight: 0.7,
    };
    let t = g.warped_targets(gpu, &ctx, &r, &pm, &cfg).unwrap();
    let loss = g.depth_loss(gpu, &r, &t, &cfg).unwrap();
    let targets: Vec<(Vec<f64>, Vec<f64>)> = t
        .warps
        .iter()
        .map(|w| {
            (
                to_f64(&gpu.read(&w.depth, px)),
                to_f64(&gpu.read(&w.mask, px)),
            )
        })
        .collect();
    let f64_cfg = DepthLossConfig {
        space: DepthSpace::Normalised,
        alpha_min: 0.5,
        mono: MonoDepth::AsGiven,
        weight: cfg.weight / FRAMES as f32,
    };
    // forward: each frame against depth_loss_f64 on the GPU's own render
    let mut total = 0.0;
    for (i, f) in r.frames.iter().enumerate() {
        let d = to_f64(&gpu.read(&f.depth, px));
        let img = to_f64(&gpu.read(&f.img, 4 * px));
        let want = depth_loss_f64(&d, &img, &targets[i].0, Some(&targets[i].1), &f64_cfg);
        let got = gsd::loss::depth::read_depth_loss(gpu, &loss.frames[i]);
        println!(
            "frame {i}: loss {} vs {} ({} px)",
            got.loss, want.loss, want.valid
        );
        assert_eq!(got.valid as usize, want.valid);
        assert!(want.valid > 100);
        assert!(
            (got.loss as f64 - want.loss).abs() <= 1e-5 + 1e-4 * want.loss,
            "frame {i}"
        );
        total += want.loss;
    }
    let sum = loss.read(gpu) as f64;
    assert!((sum - total).abs() <= 1e-4 * total, "{sum} vs {total}");
    assert!(total > 0.01, "a loss worth differentiating: {total}");

    // gradient: the chain render → L_depth (targets held fixed) into the Gaussians
    let into = GpuGrads::new(gpu, &gs);
    g.backward(gpu, &ctx, &rast, &gs, &r, None, Some(&loss), &into)
        .unwrap();
    let grads = into.download(gpu, &gs);
    let p = RefParams::from_splats(&s);
    let f = |q: &RefParams| -> f64 {
        cams.iter()
            .zip(&targets)
            .map(|(c, (td, tm))| {
                let out = render_params(q, c, &settings);
                depth_loss_f64(&out.depth, &rgba(&out), td, Some(tm), &f64_cfg).loss
            })
            .sum()
    };
    compare(&grads, &p, &params_to_check(n, false), 2e-5, &f);
    assert!(
        grads.sh.iter().all(|&v| v == 0.0),
        "colour does not enter L_depth"
    );
}

#[test]
fn backward_matches_finite_differences_of_the_frames() {
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    let n = 24;
    let (s, vj, vk) = scene(6, n);
    let gs = GpuSplats::upload(gpu, &s).unwrap();
    let g = GsdRender::new(gpu);
    let rast = Rasterizer::new(gpu);
    let cams = cams(&vj, &vk);
    let settings = RenderSettings {
        background: [0.2, 0.5, 0.1],
        ..Default::default()
    };
    let r = g.render(gpu, &rast, &gs, &cams, &settings).unwrap();
    let (w, h) = (PRIOR.0 as usize, PRIOR.1 as usize);
    let px = w * h;
    let gv = common::nn::rand(FRAMES * 3 * px, 17, -1.0, 1.0);
    let gt = ctx
        .from_slice(
            &gv.iter().map(|&v| v as f32).collect::<Vec<_>>(),
            &[FRAMES, 3, h, w],
        )
        .unwrap();
    let into = GpuGrads::new(gpu, &gs);
    g.backward(gpu, &ctx, &rast, &gs, &r, Some(&gt), None, &into)
        .unwrap();
    let once = into.download(gpu, &gs);
    // the sum is added to what `into` holds
    g.backward(gpu, &ctx, &rast, &gs, &r, Some(&gt), None, &into)
        .unwrap();
    let twice = into.download(gpu, &gs);
    let doubled: Vec<f64> = once.means.iter().map(|&v| 2.0 * v as f64).collect();
    assert!(rel_err(&to_f64(&twice.means), &doubled) < 1e-6);
    let p = RefParams::from_splats(&s);
    // ⟨G, frames(θ)⟩ with the [F,3,H,W] layout of frames_tensor
    let f = |q: &RefParams| -> f64 {
        cams.iter()
            .enumerate()
            .map(|(fi, c)| {
                let out = render_params(q, c, &settings);
                (0..3)
                    .flat_map(|ch| (0..px).map(move |pp| (ch, pp)))
                    .map(|(ch, pp)| gv[(fi * 3 + ch) * px + pp] * out.rgb[3 * pp + ch])
                    .sum::<f64>()
            })
            .sum()
    };
    compare(&once, &p, &params_to_check(n, true), 2e-5, &f);
    assert!(g
        .backward(
            gpu,
            &ctx,
            &rast,
            &gs,
            &r,
            Some(&ctx.zeros(&[1, 3, h, w]).unwrap()),
            None,
            &into
        )
        .is_err());
}

/// The whole way back of Eq. 7 on the tiny backend: a fixed gradient G on the clean latent
/// z₀ = scaling·E(frames(θ)), through the VAE encoder's VJP and the rasterizer backward of
/// every frame, against central differences of ⟨G, z₀(θ)⟩ with GPU renders and the encoder.
#[test]
fn latent_gradient_reaches_the_gaussians_as_finite_differences_say() {
    use gsd::prior::backend::GsdNets;
    use gsd::prior::gsd_step::encode_latents;
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    let nets = GsdNets::tiny(&ctx, 3).unwrap();
    let n = 24;
    let (s, vj, vk) = scene(6, n);
    let cams = trajectory_cameras(&vj, &vk, FRAMES, 2, (32, 16)).unwrap();
    let g = GsdRender::new(gpu);
    let rast = Rasterizer::new(gpu);
    let rs = RenderSettings::default();
    let latent = |sp: &Splats, track: bool| {
        let gs = GpuSplats::upload(gpu, sp).unwrap();
        let r = g.render(gpu, &rast, &gs, &cams, &rs).unwrap();
        let frames = g.frames_tensor(&ctx, &r).unwrap();
        let frames = if track { frames.with_grad() } else { frames };
        let z = encode_latents(&ctx, &nets, &frames).unwrap();
        (gs, r, frames, z)
    };
    let _rec = ctx.enable_grad();
    let (gs, r, frames, z0) = latent(&s, true);
    let gv: Vec<f32> = common::nn::rand(z0.numel(), 23, -1.0, 1.0)
        .iter()
        .map(|&v| v as f32)
        .collect();
    let gz = ctx.from_slice(&gv, z0.shape()).unwrap();
    let grads = ctx.backward_with(&[(&z0, &gz)]).unwrap();
    let grad_frames = grads.get(&frames).expect("frames reach z0").clone();
    let into = GpuGrads::new(gpu, &gs);
    g.backward(gpu, &ctx, &rast, &gs, &r, Some(&grad_frames), None, &into)
        .unwrap();
    let got = into.download(gpu, &gs);
    let dot = |sp: &Splats| -> f64 {
        let _off = ctx.no_grad();
        let (_, _, _, z) = latent(sp, false);
        ctx.to_vec(&z)
            .iter()
            .zip(&gv)
            .map(|(&a, &b)| a as f64 * b as f64)
            .sum()
    };
    // the mean coordinate and the opacity with the largest gradients
    let argmax = |v: &[f32]| (0..v.len()).max_by(|&a, &b| v[a].abs().total_cmp(&v[b].abs()));
    let im = argmax(&got.means).unwrap();
    let io = argmax(&got.opacities).unwrap();
    for (name, h, analytic, field) in [
        ("mean", 5e-3f32, got.means[im] as f64, 0usize),
        ("opacity", 1e-2, got.opacities[io] as f64, 1),
    ] {
        let step = |sign: f32| {
            let mut q = s.clone();
            match field {
                0 => q.means[im] += sign * h,
                _ => q.opacities[io] += sign * h,
            }
            dot(&q)
        };
        let fd = (step(1.0) - step(-1.0)) / (2.0 * h as f64);
        let err = (fd - analytic).abs() / analytic.abs().max(1e-12);
        assert!(
            err < 2e-2,
            "{name}: analytic {analytic} vs finite differences {fd} (rel {err:.2e})"
        );
        assert!(
            analytic.abs() > 1e-6,
            "{name}: gradient vanishes ({analytic})"
        );
    }
}
