//! SSIM / PSNR against scikit-image fixtures, and the GPU L1+SSIM loss and gradient against the
//! f64 CPU reference and finite differences.

mod common;

use gsd::gpu::Gpu;
use gsd::loss::ssim::{l1_ssim_grad_f64, l1_ssim_loss_f64, ssim_3dgs};
use gsd::loss::{psnr, read_loss, shader_sources, ssim_skimage, PhotometricLoss, DEFAULT_LAMBDA};
use std::path::PathBuf;

fn fixture_dir() -> PathBuf {
    common::fixture("ssim")
}

fn read_f32(name: &str) -> Vec<f32> {
    let bytes = std::fs::read(fixture_dir().join(name)).expect("fixture image");
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

struct Case {
    name: String,
    w: usize,
    h: usize,
    c: usize,
    a: Vec<f32>,
    b: Vec<f32>,
    ssim: f64,
    ssim_3dgs: f64,
    psnr: f64,
}

fn cases() -> Vec<Case> {
    let text = std::fs::read_to_string(fixture_dir().join("fixtures.json")).expect("fixtures");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    v["cases"]
        .as_array()
        .expect("cases")
        .iter()
        .map(|c| {
            let u = |k: &str| c[k].as_u64().expect(k) as usize;
            Case {
                name: c["name"].as_str().unwrap().to_string(),
                w: u("width"),
                h: u("height"),
                c: u("channels"),
                a: read_f32(c["a"].as_str().unwrap()),
                b: read_f32(c["b"].as_str().unwrap()),
                ssim: c["ssim"].as_f64().unwrap(),
                ssim_3dgs: c["ssim_3dgs"].as_f64().unwrap(),
                psnr: c["psnr"].as_f64().unwrap(),
            }
        })
        .collect()
}

#[test]
fn ssim_matches_skimage() {
    let cases = cases();
    assert!(cases.len() >= 3);
    for c in &cases {
        assert_eq!(c.a.len(), c.w * c.h * c.c, "{}", c.name);
        let got = ssim_skimage(&c.a, &c.b, c.w, c.h, c.c);
        let err = (got - c.ssim).abs();
        eprintln!(
            "{}: ssim {got:.12} skimage {:.12} err {err:.2e}",
            c.name, c.ssim
        );
        assert!(err < 1e-9, "{}: {got} vs {}", c.name, c.ssim);
    }
}

/// The training SSIM against scipy (gaussian_filter mode='constant', uncropped mean).
#[test]
fn ssim_3dgs_matches_scipy() {
    for c in &cases() {
        let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
        let got = ssim_3dgs(&f64s(&c.a), &f64s(&c.b), c.w, c.h, c.c);
        eprintln!("{}: ssim_3dgs {got:.12} scipy {:.12}", c.name, c.ssim_3dgs);
        assert!((got - c.ssim_3dgs).abs() < 1e-9, "{}", c.name);
    }
}

#[test]
fn psnr_matches_skimage() {
    for c in &cases() {
        let got = psnr(&c.a, &c.b);
        eprintln!("{}: psnr {got:.10} skimage {:.10}", c.name, c.psnr);
        assert!(
            (got - c.psnr).abs() < 1e-9,
            "{}: {got} vs {}",
            c.name,
            c.psnr
        );
    }
    assert!(psnr(&[0.5, 0.25], &[0.5, 0.25]).is_infinite());
    // MSE 0.01 → 20 dB
    assert!((psnr(&[0.1], &[0.2]) - 20.0).abs() < 1e-5);
}

#[test]
fn ssim_identical_is_one() {
    let img = lcg_image(20, 17, 3, 7);
    let f: Vec<f32> = img.iter().map(|&v| v as f32).collect();
    assert!((ssim_skimage(&f, &f, 20, 17, 3) - 1.0).abs() < 1e-12);
    assert!((ssim_3dgs(&img, &img, 20, 17, 3) - 1.0).abs() < 1e-12);
}

/// Deterministic pseudo-random values in [0, 1).
fn lcg_image(w: usize, h: usize, c: usize, seed: u64) -> Vec<f64> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..w * h * c)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f64 / (1u64 << 24) as f64
        })
        .collect()
}

/// A target and a prediction near it, with structure: a smooth pattern plus noise, so SSIM is
/// well inside (0, 1). Values are f32-representable so the GPU sees the same numbers.
fn image_pair(w: usize, h: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let noise_t = lcg_image(w, h, 3, seed);
    let noise_p = lcg_image(w, h, 3, seed + 1);
    let mut target = vec![0.0; w * h * 3];
    let mut pred = vec![0.0; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let i = 3 * (y * w + x) + c;
                let base = 0.5 + 0.3 * ((0.3 + 0.1 * c as f64) * x as f64 + 0.2 * y as f64).sin();
                target[i] = (base + 0.1 * (noise_t[i] - 0.5)) as f32 as f64;
                pred[i] = (0.9 * base + 0.05 + 0.2 * (noise_p[i] - 0.5)) as f32 as f64;
            }
        }
    }
    (pred, target)
}

fn rgba(rgb: &[f64]) -> Vec<f32> {
    rgb.chunks_exact(3)
        .flat_map(|p| [p[0] as f32, p[1] as f32, p[2] as f32, 0.75])
        .collect()
}

/// Runs the GPU loss; returns (loss, l1, ssim) and the [H*W*4] gradient.
fn gpu_loss(gpu: &Gpu, pred: &[f64], target: &[f64], w: u32, h: u32) -> ([f32; 3], Vec<f32>) {
    let loss = PhotometricLoss::new(gpu);
    let p = gpu.buffer_from("pred", &rgba(pred));
    let t = gpu.buffer_from("target", &rgba(target));
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    let out = loss
        .forward_backward(gpu, &mut enc, &p, &t, w, h, DEFAULT_LAMBDA)
        .expect("loss");
    gpu.queue.submit(Some(enc.finish()));
    let v = read_loss(gpu, &out);
    let grad = gpu.read::<f32>(&out.grad, (w * h * 4) as usize);
    ([v.loss, v.l1, v.ssim], grad)
}

fn check_gpu_against_cpu(gpu: &Gpu, w: usize, h: usize, seed: u64) {
    let lambda = DEFAULT_LAMBDA as f64;
    let (pred, target) = image_pair(w, h, seed);
    let ([loss, l1, ssim], grad) = gpu_loss(gpu, &pred, &target, w as u32, h as u32);
    let (cpu_loss, cpu_grad) = l1_ssim_grad_f64(&pred, &target, w, h, lambda);
    let cpu_ssim = ssim_3dgs(&pred, &target, w, h, 3);
    let cpu_l1 = pred
        .iter()
        .zip(&target)
        .map(|(a, b)| (a - b).abs())
        .sum::<f64>()
        / pred.len() as f64;
    let rel = |a: f32, b: f64| (a as f64 - b).abs() / b.abs();
    eprintln!(
        "{w}x{h}: loss gpu {loss:.7} cpu {cpu_loss:.7} (rel {:.1e}); ssim {ssim:.7} vs {cpu_ssim:.7} \
         (rel {:.1e}); l1 rel {:.1e}",
        rel(loss, cpu_loss),
        rel(ssim, cpu_ssim),
        rel(l1, cpu_l1)
    );
    assert!(rel(loss, cpu_loss) < 1e-5);
    assert!(rel(ssim, cpu_ssim) < 1e-5);
    assert!(rel(l1, cpu_l1) < 1e-5);
    assert!((cpu_loss - l1_ssim_loss_f64(&pred, &target, w, h, lambda)).abs() < 1e-14);

    // Every pixel against the f64 analytic gradient; alpha slots are 0.
    let scale = cpu_grad.iter().map(|g| g.abs()).fold(0.0, f64::max);
    let mut worst = 0.0f64;
    for i in 0..w * h {
        assert_eq!(grad[4 * i + 3], 0.0);
        for c in 0..3 {
            let e = (grad[4 * i + c] as f64 - cpu_grad[3 * i + c]).abs() / scale;
            worst = worst.max(e);
        }
    }
    eprintln!("{w}x{h}: gpu vs f64 analytic gradient, max err / max |g| = {worst:.1e}");
    assert!(worst < 1e-4);

    check_finite_differences(&pred, &target, w, h, &grad, seed);
}

/// Central differences of the f64 loss at a few hundred pixels against the GPU gradient.
fn check_finite_differences(
    pred: &[f64],
    target: &[f64],
    w: usize,
    h: usize,
    grad: &[f32],
    seed: u64,
) {
    let lambda = DEFAULT_LAMBDA as f64;
    let eps = 1e-6;
    let picks = lcg_image(300, 1, 1, seed + 99);
    let mut worst = 0.0f64;
    let mut checked = 0;
    for r in picks {
        let i = ((r * pred.len() as f64) as usize).min(pred.len() - 1);
        // Stay off the |x - y| kink.
        if (pred[i] - target[i]).abs() < 10.0 * eps {
            continue;
        }
        let mut p = pred.to_vec();
        p[i] = pred[i] + eps;
        let up = l1_ssim_loss_f64(&p, target, w, h, lambda);
        p[i] = pred[i] - eps;
        let down = l1_ssim_loss_f64(&p, target, w, h, lambda);
        let fd = (up - down) / (2.0 * eps);
        let g = grad[4 * (i / 3) + i % 3] as f64;
        let rel = (g - fd).abs() / fd.abs().max(1e-2 / pred.len() as f64);
        worst = worst.max(rel);
        checked += 1;
        assert!(rel < 1e-3, "{w}x{h} element {i}: gpu {g:e} fd {fd:e}");
    }
    eprintln!("{w}x{h}: {checked} finite differences, worst rel err {worst:.1e}");
    assert!(checked > 250);
}

#[test]
fn gpu_loss_matches_cpu_and_finite_differences() {
    let gpu = common::gpu();
    check_gpu_against_cpu(&gpu, 37, 29, 1);
    check_gpu_against_cpu(&gpu, 50, 40, 2);
    // One tile and smaller than the window.
    check_gpu_against_cpu(&gpu, 7, 5, 3);
}

/// More tiles than the reduction workgroup has threads (20×15 = 300 tiles).
#[test]
fn gpu_loss_value_many_tiles() {
    let gpu = common::gpu();
    let (w, h) = (320, 240);
    let (pred, target) = image_pair(w, h, 11);
    let ([loss, _, ssim], _) = gpu_loss(&gpu, &pred, &target, w as u32, h as u32);
    let cpu_loss = l1_ssim_loss_f64(&pred, &target, w, h, DEFAULT_LAMBDA as f64);
    let cpu_ssim = ssim_3dgs(&pred, &target, w, h, 3);
    eprintln!("{w}x{h}: loss gpu {loss:.7} cpu {cpu_loss:.7}; ssim {ssim:.7} vs {cpu_ssim:.7}");
    assert!((loss as f64 - cpu_loss).abs() / cpu_loss < 1e-5);
    assert!((ssim as f64 - cpu_ssim).abs() / cpu_ssim < 1e-5);
}

#[test]
fn gpu_loss_is_deterministic() {
    let gpu = common::gpu();
    let (pred, target) = image_pair(61, 45, 5);
    let (a, ga) = gpu_loss(&gpu, &pred, &target, 61, 45);
    let (b, gb) = gpu_loss(&gpu, &pred, &target, 61, 45);
    assert_eq!(a, b);
    assert_eq!(ga, gb);
}

#[test]
fn loss_shaders_validate() {
    for (name, src) in shader_sources() {
        let module = naga::front::wgsl::parse_str(&src)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(&src)));
        let mut v = naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        );
        v.validate(&module)
            .unwrap_or_else(|e| panic!("{name}: {e:?}"));
    }
}
