//! Scores of renders against ground truth, the definitions `gsd eval` reports (PSNR, SSIM as
//! scikit-image computes it, DTU's masked variants). The trainer scores its test views with
//! them during training; this file depends on nothing else in `eval` nor on `train`.

use crate::gpu::Gpu;
use crate::loss::{psnr, ssim_skimage};
use crate::render::raster::{GpuSplats, Rasterizer};
use crate::render::RenderSettings;
use crate::scene::{Scene, SceneFormat, View};
use anyhow::{Context, Result};

/// One test view rendered for evaluation: RGB prediction and ground truth, the raw RGBA
/// render and its Σwz depth.
pub struct TestRender {
    pub pred: Vec<f32>,
    pub gt: Vec<f32>,
    pub rgba: Vec<f32>,
    pub wz: Vec<f32>,
}

pub fn render_test_view(
    gpu: &Gpu,
    rast: &Rasterizer,
    gs: &GpuSplats,
    view: &View,
    settings: &RenderSettings,
) -> Result<TestRender> {
    let cam = view.camera;
    let frame = rast.forward(gpu, gs, &cam, settings)?;
    let px = (cam.width * cam.height) as usize;
    let rgba: Vec<f32> = gpu.read(&frame.img, 4 * px);
    let wz: Vec<f32> = gpu.read(&frame.depth, px);
    let pred: Vec<f32> = rgba
        .chunks_exact(4)
        .flat_map(|p| [p[0], p[1], p[2]])
        .collect();
    let gt = view.image.clone();
    Ok(TestRender { pred, gt, rgba, wz })
}

/// Mean PSNR and SSIM (the definitions of `gsd eval`) of `gs` over the `views` of `scene`.
pub fn test_psnr_ssim(
    gpu: &Gpu,
    rast: &Rasterizer,
    gs: &GpuSplats,
    scene: &Scene,
    views: &[usize],
    settings: &RenderSettings,
) -> Result<(f64, f64)> {
    let (mut p, mut s) = (0.0, 0.0);
    for &i in views {
        let view = &scene.views[i];
        let r = render_test_view(gpu, rast, gs, view, settings)?;
        let (w, h) = (view.camera.width as usize, view.camera.height as usize);
        match (&view.mask, scene.format) {
            (Some(m), SceneFormat::Dtu) => {
                let sc = score_masked(&r.pred, &r.gt, m, w, h)
                    .with_context(|| format!("masked metrics of {}", view.name))?;
                p += sc.psnr;
                s += sc.ssim;
            }
            _ => {
                p += psnr(&r.pred, &r.gt);
                s += ssim_skimage(&r.pred, &r.gt, w, h, 3);
            }
        }
    }
    let n = views.len().max(1) as f64;
    Ok((p / n, s / n))
}

/// PSNR and SSIM of one view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    pub psnr: f64,
    pub ssim: f64,
}

/// `x·m + (1 − m)`: the image composited onto white by the object mask (RegNeRF's DTU
/// protocol, as DNGaussian's metrics_dtu.py scores it).
pub fn composite_on_white(rgb: &[f32], mask: &[f32]) -> Vec<f32> {
    rgb.chunks_exact(3)
        .zip(mask)
        .flat_map(|(p, &m)| {
            p.iter()
                .map(move |&x| x * m + (1.0 - m))
                .collect::<Vec<_>>()
        })
        .collect()
}

/// DTU's masked metrics: SSIM of the images composited onto white ([`composite_on_white`]),
/// PSNR over the pixels where the mask is 1 only (≥ 1 − 1e-4) (all three channels of each). Errors when
/// no pixel is fully inside the mask (its PSNR is undefined) or the sizes differ.
pub fn score_masked(pred: &[f32], gt: &[f32], mask: &[f32], w: usize, h: usize) -> Result<Score> {
    anyhow::ensure!(
        pred.len() == 3 * w * h && gt.len() == 3 * w * h && mask.len() == w * h,
        "image/mask sizes differ from {w}x{h} (pred {}, gt {}, mask {} values)",
        pred.len(),
        gt.len(),
        mask.len()
    );
    let (mut se, mut n) = (0.0f64, 0usize);
    for ((p, g), &m) in pred.chunks_exact(3).zip(gt.chunks_exact(3)).zip(mask) {
        // 1 up to the rounding of a box-downsampled mask
        if m >= 1.0 - 1e-4 {
            se += p
                .iter()
                .zip(g)
                .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
                .sum::<f64>();
            n += 3;
        }
    }
    anyhow::ensure!(
        n > 0,
        "the mask has no pixel equal to 1 (the object is not in view)"
    );
    let (cp, cg) = (composite_on_white(pred, mask), composite_on_white(gt, mask));
    Ok(Score {
        psnr: 10.0 * (1.0 / (se / n as f64)).log10(),
        ssim: ssim_skimage(&cp, &cg, w, h, 3),
    })
}
