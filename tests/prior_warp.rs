//! Depth warping (paper Eq. 12) and monocular depth alignment.

mod common;

use common::gpu;
use gsd::gpu::Gpu;
use gsd::prior::warp::{align_scale_shift, warp_depth_cpu, DepthWarp};
use gsd::render::demo::demo_camera;
use gsd::render::raster::{GpuSplats, Rasterizer};
use gsd::render::Camera;
use gsd::rng::Rng;
use gsd::splat::Splats;

const SH_C0: f32 = 0.282_094_8;

fn push(s: &mut Splats, mean: [f32; 3], scale: [f32; 3], rgb: [f32; 3]) {
    s.means.extend_from_slice(&mean);
    s.log_scales.extend(scale.iter().map(|v| v.ln()));
    s.quats.extend_from_slice(&[1.0, 0.0, 0.0, 0.0]);
    let o: f32 = 0.99;
    s.opacities.push((o / (1.0 - o)).ln());
    s.sh.extend(rgb.iter().map(|c| (c - 0.5) / SH_C0));
}

/// Large opaque Gaussians: a dense fronto-parallel backdrop at z = 6 that covers the view,
/// and five big round blobs in front of it.
fn opaque_scene() -> Splats {
    let mut s = Splats {
        sh_degree: 0,
        ..Default::default()
    };
    for iy in -15..=15 {
        for ix in -19..=19 {
            let (x, y) = (ix as f32 * 0.25, iy as f32 * 0.25);
            push(&mut s, [x, y, 6.0], [0.2, 0.2, 0.01], [0.5, 0.4, 0.3]);
        }
    }
    let blobs = [
        [-1.2, -0.5, 3.5],
        [0.8, 0.6, 3.0],
        [0.2, -0.9, 4.0],
        [-0.4, 1.0, 4.5],
        [1.6, -0.3, 3.8],
    ];
    for m in blobs {
        push(&mut s, m, [0.3, 0.3, 0.3], [0.9, 0.2, 0.1]);
    }
    s
}

/// `base` moved by `t` (camera frame) and turned by `angle` about the camera's y axis.
fn moved(base: &Camera, t: [f32; 3], angle: f32) -> Camera {
    let (sn, c) = angle.sin_cos();
    let mut cam = *base;
    cam.world_to_camera = [
        [c, 0.0, sn, -t[0]],
        [0.0, 1.0, 0.0, -t[1]],
        [-sn, 0.0, c, -t[2]],
        [0.0, 0.0, 0.0, 1.0],
    ];
    cam
}

struct Render {
    /// normalised depth (0 where alpha ≤ 0.5), computed on the GPU
    depth: Vec<f32>,
    alpha: Vec<f32>,
    buffer: wgpu::Buffer,
}

fn render(gpu: &Gpu, gs: &GpuSplats, cam: &Camera) -> Render {
    let f = Rasterizer::new(gpu)
        .forward(gpu, gs, cam, &Default::default())
        .unwrap();
    let px = (cam.width * cam.height) as usize;
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    let buffer = DepthWarp::new(gpu)
        .normalised_depth(gpu, &mut enc, &f.depth, &f.img, cam.width, cam.height, 0.5)
        .unwrap();
    gpu.queue.submit(Some(enc.finish()));
    let img: Vec<f32> = gpu.read(&f.img, 4 * px);
    let raw: Vec<f32> = gpu.read(&f.depth, px);
    let depth: Vec<f32> = gpu.read(&buffer, px);
    let alpha: Vec<f32> = img.chunks(4).map(|p| p[3]).collect();
    for p in 0..px {
        let want = if alpha[p] > 0.5 {
            raw[p] / alpha[p]
        } else {
            0.0
        };
        assert_eq!(depth[p], want, "normalised depth at {p}");
    }
    Render {
        depth,
        alpha,
        buffer,
    }
}

fn warp(gpu: &Gpu, depth: &wgpu::Buffer, src: &Camera, dst: &Camera) -> (Vec<f32>, Vec<f32>) {
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    let w = DepthWarp::new(gpu)
        .warp(gpu, &mut enc, depth, src, dst)
        .unwrap();
    gpu.queue.submit(Some(enc.finish()));
    let px = (dst.width * dst.height) as usize;
    (gpu.read(&w.depth, px), gpu.read(&w.mask, px))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

#[test]
fn warped_render_matches_the_target_render() {
    let gpu = gpu();
    let gs = GpuSplats::upload(&gpu, &opaque_scene()).unwrap();
    let src = demo_camera(128, 96);
    for (t, angle) in [
        ([0.15, 0.05, 0.1], 0.0),
        ([0.1, -0.05, -0.1], 0.03),
        ([-0.2, 0.0, 0.0], -0.02),
    ] {
        let dst = moved(&src, t, angle);
        let a = render(&gpu, &gs, &src);
        let b = render(&gpu, &gs, &dst);
        let (wd, wm) = warp(&gpu, &a.buffer, &src, &dst);
        let px = wd.len();
        let valid = wm.iter().filter(|&&m| m > 0.5).count();
        let errs: Vec<f64> = (0..px)
            .filter(|&q| wm[q] > 0.5 && b.alpha[q] > 0.5)
            .map(|q| ((wd[q] - b.depth[q]) / b.depth[q]).abs() as f64)
            .collect();
        let med = median(errs.clone());
        let p90 = {
            let mut e = errs.clone();
            e.sort_by(|x, y| x.partial_cmp(y).unwrap());
            e[e.len() * 9 / 10]
        };
        println!(
            "t={t:?} angle={angle}: {valid}/{px} valid, median rel err {med:.2e}, p90 {p90:.2e}"
        );
        assert!(valid as f64 > 0.8 * px as f64, "only {valid} of {px} valid");
        assert!(med < 0.01, "median relative error {med}");
        // The GPU warp agrees with the f64 CPU one (a few pixel-boundary cases aside).
        let (cd, cm) = warp_depth_cpu(&a.depth, &src, &dst);
        let same = (0..px)
            .filter(|&q| cm[q] == wm[q] && (cd[q] - wd[q]).abs() <= 1e-5 * cd[q].abs().max(1.0))
            .count();
        assert!(
            same as f64 > 0.995 * px as f64,
            "GPU vs CPU: {same} of {px}"
        );
    }
}

#[test]
fn warping_into_the_same_view_is_the_identity() {
    let gpu = gpu();
    let mut rng = Rng::new(3);
    // a generic pose and odd size
    let mut cam = moved(&demo_camera(77, 53), [0.3, -0.2, 1.0], 0.4);
    cam.cx = 40.3;
    cam.fy = cam.fx * 0.93;
    let px = (cam.width * cam.height) as usize;
    let depth: Vec<f32> = (0..px)
        .map(|_| {
            if rng.uniform() < 0.2 {
                0.0
            } else {
                rng.range(0.5, 20.0)
            }
        })
        .collect();
    let buf = gpu.buffer_from("depth", &depth);
    let (wd, wm) = warp(&gpu, &buf, &cam, &cam);
    for p in 0..px {
        assert_eq!(wm[p], (depth[p] > 0.0) as u8 as f32, "mask at {p}");
        assert!(
            (wd[p] - depth[p]).abs() <= 1e-6 * depth[p],
            "depth at {p}: {} vs {}",
            wd[p],
            depth[p]
        );
    }
}

#[test]
fn nearest_depth_wins_and_is_deterministic() {
    let gpu = gpu();
    // A source whose left half is near and right half far, warped to a camera moved left:
    // where both halves land on one pixel the near one must win, on every run.
    let src = demo_camera(64, 48);
    let dst = moved(&src, [-0.5, 0.0, 0.0], 0.0);
    let depth: Vec<f32> = (0..64 * 48)
        .map(|p| if p % 64 < 32 { 2.0 } else { 8.0 })
        .collect();
    let buf = gpu.buffer_from("depth", &depth);
    let (a, am) = warp(&gpu, &buf, &src, &dst);
    let (b, _) = warp(&gpu, &buf, &src, &dst);
    assert_eq!(a, b);
    let (c, cm) = warp_depth_cpu(&depth, &src, &dst);
    assert_eq!(am, cm);
    assert!(a
        .iter()
        .zip(&c)
        .all(|(x, y)| (x - y).abs() <= 1e-6 * y.abs()));
    assert!(a.contains(&2.0) && a.contains(&8.0));
}

#[test]
fn alignment_recovers_scale_and_shift() {
    let mut rng = Rng::new(1);
    let n = 5000;
    let depth: Vec<f32> = (0..n).map(|_| rng.range(1.0, 10.0)).collect();
    let mut valid = vec![true; n];
    // inverse-depth mono map: m = (1/d − b) / s, corrupted where invalid
    let (s, b) = (0.37, 0.05);
    let mut mono: Vec<f32> = depth
        .iter()
        .map(|&d| ((1.0 / d as f64 - b) / s) as f32)
        .collect();
    for i in (0..n).step_by(7) {
        valid[i] = false;
        mono[i] = 1e3;
    }
    let a = align_scale_shift(&mono, &depth, &valid, true).unwrap();
    assert!(
        (a.scale - s).abs() < 1e-5 && (a.shift - b).abs() < 1e-5,
        "{a:?}"
    );
    let back = a.apply(&mono);
    for i in 0..n {
        if valid[i] {
            assert!((back[i] - depth[i]).abs() < 1e-4 * depth[i], "{i}");
        }
    }
    // a depth-space map
    let mono: Vec<f32> = depth.iter().map(|&d| (d - 0.4) / 2.5).collect();
    let a = align_scale_shift(&mono, &depth, &valid, false).unwrap();
    assert!(
        (a.scale - 2.5).abs() < 1e-5 && (a.shift - 0.4).abs() < 1e-5,
        "{a:?}"
    );
    // fewer than two pixels or a constant map: no fit
    assert!(align_scale_shift(&mono, &depth, &vec![false; n], false).is_none());
    assert!(align_scale_shift(&vec![1.0; n], &depth, &valid, false).is_none());
}
