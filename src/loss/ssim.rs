//! CPU SSIM and PSNR in f64: the evaluation metrics (scikit-image definitions) and a reference
//! of the training loss (3DGS definition) with its analytic gradient, for testing the GPU kernel.
//!
//! Images are interleaved row-major `[H*W*C]` (channel last).

/// Gaussian window radius: scipy's `int(truncate * sigma + 0.5)` with truncate 3.5, σ 1.5.
pub const SSIM_RADIUS: usize = 5;
/// Gaussian window width (11).
pub const SSIM_WINDOW: usize = 2 * SSIM_RADIUS + 1;
pub const SSIM_SIGMA: f64 = 1.5;
/// (K1·data_range)² and (K2·data_range)² with K1 = 0.01, K2 = 0.03, data_range = 1.
pub const SSIM_C1: f64 = 0.01 * 0.01;
pub const SSIM_C2: f64 = 0.03 * 0.03;

/// The normalised 11-tap Gaussian, exp(−x²/2σ²) / Σ for x in −5..=5. It is the same window in
/// scipy's `gaussian_filter(sigma=1.5, truncate=3.5)` and in 3DGS's `create_window(11, 1.5)`.
pub fn gaussian_window() -> [f64; SSIM_WINDOW] {
    let mut w = [0.0; SSIM_WINDOW];
    for (i, v) in w.iter_mut().enumerate() {
        let x = i as f64 - SSIM_RADIUS as f64;
        *v = (-x * x / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp();
    }
    let sum: f64 = w.iter().sum();
    w.map(|v| v / sum)
}

/// How a filter reads outside the image.
#[derive(Clone, Copy)]
enum Border {
    /// Zeros (torch `conv2d(padding=5)`, used by 3DGS).
    Zero,
    /// scipy.ndimage `mode='reflect'`: d c b a | a b c d | d c b a.
    Reflect,
}

/// The in-image index for `i` (may be out of range) under `border`, or None for a zero.
fn border_index(i: isize, n: usize, border: Border) -> Option<usize> {
    let n = n as isize;
    if (0..n).contains(&i) {
        return Some(i as usize);
    }
    match border {
        Border::Zero => None,
        Border::Reflect => {
            // Period 2n; the second half mirrors (repeats the edge sample).
            let m = i.rem_euclid(2 * n);
            Some(if m < n { m } else { 2 * n - 1 - m } as usize)
        }
    }
}

/// Separable Gaussian filter of one `w`×`h` plane (same size output).
fn blur(img: &[f64], w: usize, h: usize, border: Border) -> Vec<f64> {
    let k = gaussian_window();
    let r = SSIM_RADIUS as isize;
    let mut rows = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (j, kj) in k.iter().enumerate() {
                if let Some(xx) = border_index(x as isize + j as isize - r, w, border) {
                    s += kj * img[y * w + xx];
                }
            }
            rows[y * w + x] = s;
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (j, kj) in k.iter().enumerate() {
                if let Some(yy) = border_index(y as isize + j as isize - r, h, border) {
                    s += kj * rows[yy * w + x];
                }
            }
            out[y * w + x] = s;
        }
    }
    out
}

/// Channel `c` of an interleaved image as an f64 plane.
fn plane<T: Copy + Into<f64>>(img: &[T], channels: usize, c: usize) -> Vec<f64> {
    img.iter()
        .skip(c)
        .step_by(channels)
        .map(|&v| v.into())
        .collect()
}

/// The Gaussian-filtered moments of one channel pair and the SSIM map built from them.
struct SsimMaps {
    mu_x: Vec<f64>,
    mu_y: Vec<f64>,
    /// 2μxμy + C1, 2σxy + C2, μx² + μy² + C1, σx² + σy² + C2
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    d: Vec<f64>,
    s: Vec<f64>,
}

fn ssim_maps(x: &[f64], y: &[f64], w: usize, h: usize, border: Border) -> SsimMaps {
    let prod = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(a, b)| a * b).collect::<Vec<_>>();
    let mu_x = blur(x, w, h, border);
    let mu_y = blur(y, w, h, border);
    let xx = blur(&prod(x, x), w, h, border);
    let yy = blur(&prod(y, y), w, h, border);
    let xy = blur(&prod(x, y), w, h, border);
    let n = w * h;
    let (mut a, mut b, mut c, mut d, mut s) = (
        vec![0.0; n],
        vec![0.0; n],
        vec![0.0; n],
        vec![0.0; n],
        vec![0.0; n],
    );
    for i in 0..n {
        let (mx, my) = (mu_x[i], mu_y[i]);
        let vx = xx[i] - mx * mx;
        let vy = yy[i] - my * my;
        let vxy = xy[i] - mx * my;
        a[i] = 2.0 * mx * my + SSIM_C1;
        b[i] = 2.0 * vxy + SSIM_C2;
        c[i] = mx * mx + my * my + SSIM_C1;
        d[i] = vx + vy + SSIM_C2;
        s[i] = a[i] * b[i] / (c[i] * d[i]);
    }
    SsimMaps {
        mu_x,
        mu_y,
        a,
        b,
        c,
        d,
        s,
    }
}

/// PSNR in dB of two images with values in [0, 1] (data range 1): 10·log10(1 / MSE), the MSE
/// taken in f64 over every element. Equals scikit-image
/// `peak_signal_noise_ratio(a, b, data_range=1)` on the images promoted to f64; +∞ when equal.
pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "psnr: images differ in size");
    assert!(!a.is_empty(), "psnr: empty images");
    let se: f64 = a
        .iter()
        .zip(b)
        .map(|(&p, &q)| (p as f64 - q as f64).powi(2))
        .sum();
    10.0 * (1.0 / (se / a.len() as f64)).log10()
}

/// Mean SSIM, the scikit-image definition, averaged over channels:
/// `structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
/// data_range=1, channel_axis=-1)` evaluated in f64.
///
/// Per channel: μ, σ², σxy are `scipy.ndimage.gaussian_filter(sigma=1.5, truncate=3.5,
/// mode='reflect')` of x, y, x², y², xy (11-tap window) minus the products of means
/// (population covariance); SSIM = (2μxμy+C1)(2σxy+C2) / ((μx²+μy²+C1)(σx²+σy²+C2)) with
/// C1 = 0.01², C2 = 0.03²; the map is cropped by 5 pixels on every side (skimage's
/// `pad = (win_size-1)//2`) and averaged. Images are `[H*W*channels]` interleaved and must be at
/// least 11×11 (skimage raises otherwise). (skimage given float32 arrays filters in float32;
/// that differs from this by ~1e-7 on the fixtures.)
pub fn ssim_skimage(a: &[f32], b: &[f32], width: usize, height: usize, channels: usize) -> f64 {
    assert_eq!(a.len(), width * height * channels, "ssim: size of a");
    assert_eq!(b.len(), a.len(), "ssim: size of b");
    assert!(
        width >= SSIM_WINDOW && height >= SSIM_WINDOW && channels > 0,
        "ssim: images must be at least {SSIM_WINDOW}×{SSIM_WINDOW} (got {width}×{height})"
    );
    let pad = SSIM_RADIUS;
    let per_channel = |c: usize| {
        let m = ssim_maps(
            &plane(a, channels, c),
            &plane(b, channels, c),
            width,
            height,
            Border::Reflect,
        );
        let mut sum = 0.0;
        for y in pad..height - pad {
            for x in pad..width - pad {
                sum += m.s[y * width + x];
            }
        }
        sum / ((width - 2 * pad) * (height - 2 * pad)) as f64
    };
    (0..channels).map(per_channel).sum::<f64>() / channels as f64
}

/// Mean SSIM, the 3DGS training definition (`utils/loss_utils.py::ssim`): the same 11-tap
/// σ = 1.5 window and constants as [`ssim_skimage`], but filtered as torch
/// `conv2d(padding=5)` (zero padding, same-size map) and averaged over the whole map and all
/// channels, no crop. Images are `[H*W*channels]` interleaved.
pub fn ssim_3dgs(a: &[f64], b: &[f64], width: usize, height: usize, channels: usize) -> f64 {
    assert_eq!(a.len(), width * height * channels, "ssim: size of a");
    assert_eq!(b.len(), a.len(), "ssim: size of b");
    let sum: f64 = (0..channels)
        .map(|c| {
            let m = ssim_maps(
                &plane(a, channels, c),
                &plane(b, channels, c),
                width,
                height,
                Border::Zero,
            );
            m.s.iter().sum::<f64>()
        })
        .sum();
    sum / a.len() as f64
}

/// The training loss (1−λ)·L1 + λ·(1 − SSIM) in f64, with L1 = mean |pred − target| and SSIM
/// from [`ssim_3dgs`]. `pred` and `target` are RGB `[H*W*3]`.
pub fn l1_ssim_loss_f64(
    pred: &[f64],
    target: &[f64],
    width: usize,
    height: usize,
    lambda: f64,
) -> f64 {
    let l1 = mean_abs_diff(pred, target);
    let ssim = ssim_3dgs(pred, target, width, height, 3);
    (1.0 - lambda) * l1 + lambda * (1.0 - ssim)
}

fn mean_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(p, q)| (p - q).abs()).sum::<f64>() / a.len() as f64
}

/// [`l1_ssim_loss_f64`] and its analytic gradient with respect to `pred` (`[H*W*3]`), computed
/// the way the GPU kernel does it: per-pixel partials of the SSIM map with respect to the
/// filtered moments (E\[x\], E\[x²\], E\[xy\]) filtered back with the same (symmetric, zero-padded)
/// window. ∂|d|/∂d at d = 0 is taken as 0 (as torch does).
pub fn l1_ssim_grad_f64(
    pred: &[f64],
    target: &[f64],
    width: usize,
    height: usize,
    lambda: f64,
) -> (f64, Vec<f64>) {
    let n3 = pred.len() as f64;
    let mut grad = vec![0.0; pred.len()];
    let mut ssim_sum = 0.0;
    for c in 0..3 {
        let x = plane(pred, 3, c);
        let y = plane(target, 3, c);
        let m = ssim_maps(&x, &y, width, height, Border::Zero);
        ssim_sum += m.s.iter().sum::<f64>();
        let (da, db, dc) = moment_partials(&m);
        let (ga, gb, gc) = (
            blur(&da, width, height, Border::Zero),
            blur(&db, width, height, Border::Zero),
            blur(&dc, width, height, Border::Zero),
        );
        for i in 0..width * height {
            let dssim = ga[i] + 2.0 * x[i] * gb[i] + y[i] * gc[i];
            let sign = (x[i] - y[i]).signum() * ((x[i] != y[i]) as u8 as f64);
            grad[3 * i + c] = ((1.0 - lambda) * sign - lambda * dssim) / n3;
        }
    }
    let loss = (1.0 - lambda) * mean_abs_diff(pred, target) + lambda * (1.0 - ssim_sum / n3);
    (loss, grad)
}

/// ∂S/∂E[x], ∂S/∂E[x²], ∂S/∂E[xy] per pixel, with σx² = E[x²] − μx², σxy = E[xy] − μxμy.
fn moment_partials(m: &SsimMaps) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let n = m.s.len();
    let (mut da, mut db, mut dc) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    for i in 0..n {
        let (mx, my, s) = (m.mu_x[i], m.mu_y[i], m.s[i]);
        let cd = m.c[i] * m.d[i];
        da[i] = 2.0 * my * (m.b[i] - m.a[i]) / cd + 2.0 * mx * s * (1.0 / m.d[i] - 1.0 / m.c[i]);
        db[i] = -s / m.d[i];
        dc[i] = 2.0 * m.a[i] / cd;
    }
    (da, db, dc)
}
