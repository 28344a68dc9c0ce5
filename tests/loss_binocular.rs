//! Binocular consistency loss: the GPU kernel against the CPU f64 reference, the reference
//! against finite differences, the shifted camera, and the geometry on the synthetic scene
//! (the loss of ground-truth renders is smallest at the true depth).

mod common;

use common::{gpu, rel_err, to_f64 as f64s};
use gsd::gpu::Gpu;
use gsd::loss::binocular::{
    binocular_loss_f64, read_binocular_loss, shifted_camera, BinocularLoss, BinocularOutput,
    BinocularParams,
};
use gsd::render::raster::{GpuSplats, Rasterizer};
use gsd::render::RenderSettings;
use gsd::rng::Rng;
use gsd::scene::synthetic;

struct Case {
    depth: Vec<f32>,
    img: Vec<f32>,
    shifted: Vec<f32>,
    target: Vec<f32>,
}

/// Smooth depth (disparities of a few pixels at fb = 6), alpha in (0, 1] with some pixels
/// below the threshold, smooth images so that the warp's derivative is informative.
fn case(w: usize, h: usize, seed: u64) -> Case {
    let mut rng = Rng::new(seed);
    let (mut depth, mut img, mut shifted, mut target) = (vec![], vec![], vec![], vec![]);
    for p in 0..w * h {
        let (x, y) = ((p % w) as f32, (p / w) as f32);
        let z = 2.0 + (0.17 * x).sin() + 0.5 * (0.11 * y).cos() + 0.1 * rng.normal();
        let a = if rng.uniform() < 0.1 {
            rng.range(0.0, 0.4)
        } else {
            rng.range(0.6, 1.0)
        };
        depth.push(a * z);
        img.extend_from_slice(&[rng.uniform(), rng.uniform(), rng.uniform(), a]);
        for c in 0..3 {
            let f = 0.3 + 0.05 * c as f32;
            shifted.push(0.5 + 0.4 * (f * x + 0.2 * y + c as f32).sin());
            target.push(0.5 + 0.4 * (f * x + 0.2 * y + c as f32 + 0.3).sin() + 0.02 * rng.normal());
        }
        shifted.push(1.0);
        target.push(1.0);
    }
    Case {
        depth,
        img,
        shifted,
        target,
    }
}

struct GpuResult {
    loss: f64,
    grad_depth: Vec<f64>,
    grad_img: Vec<f64>,
    grad_shifted: Vec<f64>,
}

#[allow(clippy::too_many_arguments)]
fn run_gpu(
    gpu: &Gpu,
    w: usize,
    h: usize,
    depth: &[f32],
    img: &[f32],
    shifted: &[f32],
    target: &[f32],
    p: &BinocularParams,
) -> GpuResult {
    let l = BinocularLoss::new(gpu);
    let out = BinocularOutput::new(gpu, w as u32, h as u32);
    let b = |name, v: &[f32]| gpu.buffer_from(name, v);
    let (d, i, s, t) = (
        b("depth", depth),
        b("img", img),
        b("shifted", shifted),
        b("target", target),
    );
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    l.forward_backward_into(gpu, &mut enc, &d, &i, &s, &t, p, &out)
        .unwrap();
    gpu.queue.submit(Some(enc.finish()));
    let px = w * h;
    GpuResult {
        loss: read_binocular_loss(gpu, &out),
        grad_depth: f64s(&gpu.read(&out.grad_depth, px)),
        grad_img: f64s(&gpu.read(&out.grad_img, 4 * px)),
        grad_shifted: f64s(&gpu.read(&out.grad_img_shifted, 4 * px)),
    }
}

/// Pixels whose sample position is not within 1e-3 px of a tap boundary and whose per-channel
/// differences are not within 1e-4 of 0 (in f64).
fn away_from_kinks(c: &Case, w: usize, p: &BinocularParams) -> Vec<bool> {
    (0..c.depth.len())
        .map(|pix| {
            let (x, row) = (pix % w, pix - pix % w);
            let a = c.img[4 * pix + 3] as f64;
            let d = c.depth[pix] as f64 / a;
            let xs = x as f64 - p.fb as f64 / d;
            let t = xs - xs.floor();
            if !(t > 1e-3 && t < 1.0 - 1e-3) {
                return false;
            }
            let x0 = xs.floor() as isize;
            if x0 < 0 || x0 + 1 >= w as isize {
                return true;
            }
            let (r0, r1) = (4 * (row + x0 as usize), 4 * (row + x0 as usize + 1));
            (0..3).all(|k| {
                let v = (1.0 - t) * c.shifted[r0 + k] as f64 + t * c.shifted[r1 + k] as f64;
                (v - c.target[4 * pix + k] as f64).abs() > 1e-4
            })
        })
        .collect()
}

#[test]
fn value_and_gradient_match_the_f64_reference() {
    let gpu = gpu();
    for (w, h, fb) in [(37, 11, 6.0), (64, 48, -4.5), (301, 77, 9.0)] {
        let c = case(w, h, (w * h) as u64);
        let p = BinocularParams {
            fb,
            weight: 0.8,
            alpha_min: 0.5,
        };
        let g = run_gpu(&gpu, w, h, &c.depth, &c.img, &c.shifted, &c.target, &p);
        let r = binocular_loss_f64(
            &f64s(&c.depth),
            &f64s(&c.img),
            &f64s(&c.shifted),
            &f64s(&c.target),
            w,
            &p,
        );
        let what = format!("{w}x{h} fb={fb}");
        // most pixels valid, some not (alpha, and samples that leave the image)
        assert!(
            r.valid > w * h / 2 && r.valid < w * h,
            "{what}: {}",
            r.valid
        );
        assert!(
            (g.loss - r.loss).abs() < 1e-5 * r.loss,
            "{what}: loss {} vs {}",
            g.loss,
            r.loss
        );
        // f32 and f64 may put a sample on different sides of a kink (a pixel boundary of the
        // bilinear taps, or L1's zero): compare the depth gradients away from them
        let smooth = away_from_kinks(&c, w, &p);
        assert!(smooth.iter().filter(|&&s| s).count() > w * h / 2, "{what}");
        let keep = |v: &[f64]| -> Vec<f64> {
            v.iter()
                .zip(&smooth)
                .map(|(&x, &s)| if s { x } else { 0.0 })
                .collect()
        };
        let e = rel_err(&keep(&g.grad_depth), &keep(&r.grad_depth));
        assert!(e < 1e-5, "{what}: grad depth rel err {e}");
        let alpha: Vec<f64> = g.grad_img.chunks(4).map(|q| q[3]).collect();
        assert!(g.grad_img.chunks(4).all(|q| q[..3] == [0.0; 3]), "{what}");
        let e = rel_err(&keep(&alpha), &keep(&r.grad_alpha));
        assert!(e < 1e-5, "{what}: grad alpha rel err {e}");
        let e = rel_err(&g.grad_shifted, &r.grad_img_shifted);
        assert!(e < 1e-5, "{what}: grad shifted rel err {e}");
    }
}

/// (f(v + eps·e_i) − f(v − eps·e_i)) / (2·eps).
fn central(v: &[f64], i: usize, eps: f64, f: impl Fn(&[f64]) -> f64) -> f64 {
    let (mut p, mut m) = (v.to_vec(), v.to_vec());
    p[i] += eps;
    m[i] -= eps;
    (f(&p) - f(&m)) / (2.0 * eps)
}

/// Central differences of the f64 reference in depth, alpha and the shifted image (L1 and the
/// bilinear taps have kinks; with h = 1e-7 a random coordinate lands on one with probability
/// ~1e-6).
#[test]
fn reference_gradient_matches_finite_differences() {
    let (w, h) = (29, 9);
    let c = case(w, h, 7);
    let p = BinocularParams {
        fb: 5.0,
        weight: 1.3,
        alpha_min: 0.5,
    };
    let (depth, img, shifted, target) = (
        f64s(&c.depth),
        f64s(&c.img),
        f64s(&c.shifted),
        f64s(&c.target),
    );
    let r = binocular_loss_f64(&depth, &img, &shifted, &target, w, &p);
    let loss = |d: &[f64], i: &[f64], s: &[f64]| binocular_loss_f64(d, i, s, &target, w, &p).loss;
    let eps = 1e-7;
    let mut rng = Rng::new(3);
    let mut checked = [0usize; 3];
    for _ in 0..200 {
        let pix = (rng.uniform() * (w * h) as f32) as usize % (w * h);
        let close = |fd: f64, an: f64| (fd - an).abs() <= 1e-6 * an.abs().max(1e-3);
        // depth
        let fd = central(&depth, pix, eps, |d| loss(d, &img, &shifted));
        assert!(
            close(fd, r.grad_depth[pix]),
            "depth {pix}: fd {fd} vs {}",
            r.grad_depth[pix]
        );
        checked[0] += (r.grad_depth[pix] != 0.0) as usize;
        // alpha (only where it stays on the same side of the threshold)
        if (img[4 * pix + 3] - 0.5).abs() > 1e-3 {
            let fd = central(&img, 4 * pix + 3, eps, |i| loss(&depth, i, &shifted));
            assert!(
                close(fd, r.grad_alpha[pix]),
                "alpha {pix}: fd {fd} vs {}",
                r.grad_alpha[pix]
            );
            checked[1] += (r.grad_alpha[pix] != 0.0) as usize;
        }
        // shifted image, one channel
        let q = 4 * pix + (pix % 3);
        let fd = central(&shifted, q, eps, |s| loss(&depth, &img, s));
        assert!(
            close(fd, r.grad_img_shifted[q]),
            "shifted {q}: fd {fd} vs {}",
            r.grad_img_shifted[q]
        );
        checked[2] += (r.grad_img_shifted[q] != 0.0) as usize;
    }
    assert!(
        checked.iter().all(|&n| n > 100),
        "nonzero gradients checked: {checked:?}"
    );
}

#[test]
fn shifted_camera_moves_the_centre_along_the_camera_x_axis() {
    let cam = synthetic::cameras()[7];
    let s = shifted_camera(&cam, 0.25);
    let (c0, c1) = (cam.center(), s.center());
    let r = &cam.world_to_camera;
    // the camera's x axis in world coordinates is the first row of R
    for k in 0..3 {
        assert!((c1[k] - c0[k] - 0.25 * r[0][k]).abs() < 1e-6, "axis {k}");
    }
    assert_eq!(
        s.world_to_camera[..3]
            .iter()
            .map(|m| &m[..3])
            .collect::<Vec<_>>(),
        cam.world_to_camera[..3]
            .iter()
            .map(|m| &m[..3])
            .collect::<Vec<_>>()
    );
}

/// Renders of the synthetic ground truth at a rig view and a camera shifted by b: with the
/// true depth the warped render matches the view (small loss); a depth 10% off either way
/// misaligns the backdrop texture and costs more. This pins the sign conventions (shift
/// direction, disparity sign) that the f64 comparison cannot.
#[test]
fn ground_truth_depth_minimises_the_loss_on_the_synthetic_scene() {
    let gpu = gpu();
    let gt = synthetic::ground_truth(0);
    let gs = GpuSplats::upload(&gpu, &gt).unwrap();
    let rast = Rasterizer::new(&gpu);
    let settings = RenderSettings {
        sh_degree: 0,
        ..Default::default()
    };
    let cam = synthetic::cameras()[9];
    let (w, h) = (cam.width as usize, cam.height as usize);
    let render = |c| {
        let f = rast.forward(&gpu, &gs, &c, &settings).unwrap();
        let img: Vec<f32> = gpu.read(&f.img, 4 * w * h);
        let depth: Vec<f32> = gpu.read(&f.depth, w * h);
        (img, depth)
    };
    let (img, depth) = render(cam);
    for b in [0.15f32, -0.15] {
        let (shifted, _) = render(shifted_camera(&cam, b));
        let p = BinocularParams {
            fb: cam.fx * b,
            weight: 1.0,
            alpha_min: 0.5,
        };
        let loss_at = |scale: f32| {
            let d: Vec<f32> = depth.iter().map(|z| z * scale).collect();
            run_gpu(&gpu, w, h, &d, &img, &shifted, &img, &p).loss
        };
        let scales = [
            0.8f32, 0.85, 0.9, 0.95, 0.97, 1.0, 1.03, 1.05, 1.1, 1.15, 1.2,
        ];
        let losses: Vec<f64> = scales.iter().map(|&k| loss_at(k)).collect();
        let what = format!(
            "b={b}: {:?}",
            scales.iter().zip(&losses).collect::<Vec<_>>()
        );
        // V-shaped around the truth: rising monotonically on both sides of scale 1
        let at1 = scales.iter().position(|&k| k == 1.0).unwrap();
        assert!(losses[..at1].windows(2).all(|p| p[0] > p[1]), "{what}");
        assert!(losses[at1..].windows(2).all(|p| p[0] < p[1]), "{what}");
        assert!(
            losses[2] > 1.5 * losses[at1] && losses[8] > 1.5 * losses[at1],
            "{what}"
        );
    }
}
