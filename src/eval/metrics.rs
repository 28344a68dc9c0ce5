//! What `gsd eval --run DIR` measures: each view rendered from the run's checkpoint and scored
//! (PSNR, SSIM, LPIPS, the synthetic scene's depth error), prediction and ground truth saved
//! as PNGs, and the contents of `metrics.json` (the run folder's side, which checkpoint and
//! where the files go, is [`crate::train::evaluate`]).

use super::lpips::LpipsScorer;
pub use crate::eval::score::{composite_on_white, Score};
use crate::eval::score::{render_test_view, score_masked};
use crate::gpu::Gpu;
use crate::loss::{psnr, ssim_skimage};
use crate::render::raster::{GpuSplats, Rasterizer};
use crate::render::RenderSettings;
use crate::scene::{Scene, SceneFormat, View};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Printed wherever LPIPS would be: we never report a number we did not compute.
pub const LPIPS_NOTE: &str = "LPIPS n/a (no weights: pass --lpips-weights)";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageMetrics {
    /// Index of the view in the scene.
    pub view: usize,
    pub name: String,
    pub psnr: f64,
    pub ssim: f64,
    /// null unless evaluated with LPIPS weights.
    pub lpips: Option<f64>,
    /// Synthetic scene only (its depth is known): mean |rendered − true| camera depth and the
    /// mean signed error (negative = closer than the truth), over pixels the truth covers and
    /// the render covers with alpha > 0.5; rendered depth is Σwz/α.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_error: Option<DepthError>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthError {
    pub mean_abs: f64,
    pub mean_signed: f64,
}

/// Contents of `metrics.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub method: String,
    pub dataset: String,
    pub scene: String,
    /// `--views` as trained ("3", "all").
    pub views: String,
    pub step: u32,
    pub gaussians: u32,
    /// DTU's object-mask protocol ([`score_masked`]): true when every view was scored with
    /// its mask, false when scored on the full images.
    pub masked: bool,
    pub psnr: f64,
    pub ssim: f64,
    pub lpips: Option<f64>,
    /// The LPIPS trunk ("alex", "vgg") when `lpips` is set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lpips_net: Option<String>,
    /// Mean of the images' depth errors (synthetic scene only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_error: Option<DepthError>,
    /// The split's train views were evaluated instead of its test views (`--train-views`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub train_views: bool,
    pub images: Vec<ImageMetrics>,
}

impl Metrics {
    /// `images`' means; `lpips_net` names the LPIPS trunk when the images were scored with
    /// it. The run's fields (method … gaussians, `train_views`) are left empty for the caller
    /// to fill ([`crate::train::evaluate`]).
    pub fn of_images(
        images: Vec<ImageMetrics>,
        masked: bool,
        lpips_net: Option<String>,
    ) -> Metrics {
        let n = images.len() as f64;
        let mean = |f: &dyn Fn(&ImageMetrics) -> f64| images.iter().map(f).sum::<f64>() / n;
        Metrics {
            method: String::new(),
            dataset: String::new(),
            scene: String::new(),
            views: String::new(),
            step: 0,
            gaussians: 0,
            masked,
            psnr: mean(&|m| m.psnr),
            ssim: mean(&|m| m.ssim),
            lpips: lpips_net
                .as_ref()
                .map(|_| mean(&|m| m.lpips.unwrap_or(0.0))),
            lpips_net,
            depth_error: mean_depth_error(&images),
            train_views: false,
            images,
        }
    }
}

/// What [`score_views`] scores: these views of the scene, rendered with these settings.
pub struct ViewScoring<'a> {
    pub scene: &'a Scene,
    pub views: &'a [usize],
    pub settings: &'a RenderSettings,
    /// LPIPS per image, when given.
    pub lpips: Option<&'a LpipsScorer>,
    /// `gsd eval --masks DIR`: the views are scored with the object masks of that folder
    /// ([`load_mask`]); without it with the scene's own masks when it is a DTU scan that has
    /// them (its `mask/` folder), otherwise on the full images.
    pub masks: Option<&'a Path>,
    /// The synthetic scene's seed: its true depth is rendered and the depth error scored.
    pub synthetic_seed: Option<u64>,
    /// Where each view's prediction and ground truth PNGs go.
    pub out_dir: &'a Path,
}

/// Renders and scores the views of `s` from `gs`: each image's metrics, and whether every
/// view was scored with its mask.
pub fn score_views(
    gpu: &Gpu,
    gs: &GpuSplats,
    s: &ViewScoring,
) -> Result<(Vec<ImageMetrics>, bool)> {
    let rast = Rasterizer::new(gpu);
    let mut images = Vec::new();
    let mut masked = true;
    for &i in s.views {
        let view = &s.scene.views[i];
        let cam = view.camera;
        let (w, h) = (cam.width, cam.height);
        let mask = match s.masks {
            Some(d) => Some(load_mask(d, view, i)?),
            None if s.scene.format == SceneFormat::Dtu => view.mask.clone(),
            None => None,
        };
        masked &= mask.is_some();
        let mut r = render_test_view(gpu, &rast, gs, view, s.settings)?;
        let score = match &mask {
            Some(m) => score_masked(&r.pred, &r.gt, m, w as usize, h as usize)
                .with_context(|| format!("masked metrics of {}", view.name))?,
            None => Score {
                psnr: psnr(&r.pred, &r.gt),
                ssim: ssim_skimage(&r.pred, &r.gt, w as usize, h as usize, 3),
            },
        };
        if let Some(m) = &mask {
            // saved and scored by LPIPS as composited, like the SSIM
            r.pred = composite_on_white(&r.pred, m);
            r.gt = composite_on_white(&r.gt, m);
        }
        let (pred, gt) = (&r.pred, &r.gt);
        let depth_error = match s.synthetic_seed {
            Some(seed) => {
                let truth = crate::scene::synthetic::render_depth(gpu, seed, &cam)?;
                depth_error_of(&r.rgba, &r.wz, &truth)
            }
            None => None,
        };
        let stem = Path::new(&view.name)
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| format!("view{i}"));
        let out = s.out_dir;
        crate::render::image::save_rgb(&out.join(format!("{stem}_pred.png")), pred, w, h, 3)?;
        crate::render::image::save_rgb(&out.join(format!("{stem}_gt.png")), gt, w, h, 3)?;
        images.push(ImageMetrics {
            view: i,
            name: view.name.clone(),
            psnr: score.psnr,
            ssim: score.ssim,
            lpips: s
                .lpips
                .map(|l| l.score(pred, gt, w as usize, h as usize))
                .transpose()
                .with_context(|| format!("LPIPS of {}", view.name))?,
            depth_error,
        });
    }
    Ok((images, masked))
}

/// [`ImageMetrics::depth_error`] of one render (`rgba`, `wz` = Σwz) against `truth` (0 = empty).
fn depth_error_of(rgba: &[f32], wz: &[f32], truth: &[f32]) -> Option<DepthError> {
    let (mut abs, mut signed, mut n) = (0.0f64, 0.0f64, 0usize);
    for ((p, &z), &t) in rgba.chunks_exact(4).zip(wz).zip(truth) {
        if t > 0.0 && p[3] > 0.5 {
            let d = (z / p[3] - t) as f64;
            abs += d.abs();
            signed += d;
            n += 1;
        }
    }
    (n > 0).then(|| DepthError {
        mean_abs: abs / n as f64,
        mean_signed: signed / n as f64,
    })
}

fn mean_depth_error(images: &[ImageMetrics]) -> Option<DepthError> {
    let es: Vec<DepthError> = images.iter().filter_map(|m| m.depth_error).collect();
    (!es.is_empty()).then(|| {
        let n = es.len() as f64;
        DepthError {
            mean_abs: es.iter().map(|e| e.mean_abs).sum::<f64>() / n,
            mean_signed: es.iter().map(|e| e.mean_signed).sum::<f64>() / n,
        }
    })
}

/// The object mask of scene view `index` from `dir` (`gsd eval --masks DIR`): `DIR/NNN.png`
/// (the view's index, as RegNeRF's idrmasks name them) or the file named like the view's
/// image. A mask larger than the view by a whole factor (masks of the full-size images) is
/// box-downsampled like the scene loader downsamples images; any other size is refused.
pub fn load_mask(dir: &Path, view: &View, index: usize) -> Result<Vec<f32>> {
    let stem = Path::new(&view.name)
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let candidates = [
        dir.join(format!("{index:03}.png")),
        dir.join(format!("{stem}.png")),
    ];
    let path = candidates.iter().find(|p| p.is_file()).with_context(|| {
        format!(
            "no object mask for view {index} ({}): {} is missing",
            view.name,
            candidates[0].display()
        )
    })?;
    let m = crate::scene::image_io::read_gray(path)?;
    let (w, h) = (view.camera.width, view.camera.height);
    let factor = m.width / w.max(1);
    anyhow::ensure!(
        factor >= 1 && m.width == factor * w && m.height == factor * h,
        "{}: mask is {}x{}, not the {w}x{h} of view {} or a whole multiple of it",
        path.display(),
        m.width,
        m.height,
        view.name
    );
    Ok(crate::scene::image_io::downsample(&m, factor).data)
}

/// Reads `dir/metrics.json`.
pub fn read_metrics(dir: &Path) -> Result<Metrics> {
    let p: PathBuf = dir.join("metrics.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

/// Per-image lines and the mean, for the terminal.
pub fn summary(m: &Metrics) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let lp = |v: Option<f64>| v.map_or(String::new(), |v| format!("  LPIPS {v:.4}"));
    for im in &m.images {
        let _ = writeln!(
            s,
            "{:<24} PSNR {:7.3}  SSIM {:.4}{}",
            im.name,
            im.psnr,
            im.ssim,
            lp(im.lpips)
        );
    }
    let _ = write!(
        s,
        "mean ({} {} views{}) PSNR {:.3}  SSIM {:.4}{}",
        m.images.len(),
        if m.train_views { "train" } else { "test" },
        if m.masked { ", masked" } else { "" },
        m.psnr,
        m.ssim,
        lp(m.lpips)
    );
    if let Some(e) = m.depth_error {
        let _ = write!(
            s,
            "\ndepth vs ground truth: mean |error| {:.4}, mean signed {:+.4}",
            e.mean_abs, e.mean_signed
        );
    }
    match (&m.lpips, &m.lpips_net) {
        (Some(_), Some(net)) => {
            let _ = write!(s, " (LPIPS v0.1 {net})");
        }
        _ => {
            let _ = write!(s, "\n{LPIPS_NOTE}");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::depth_error_of;

    #[test]
    fn depth_error_normalises_by_alpha_and_skips_uncovered_pixels() {
        // pixel 0: alpha 0.8, Σwz 3.2 → z 4.0 vs 5.0 (−1); pixel 1: z 6.0 vs 5.0 (+1);
        // pixel 2: alpha 0.4 (skipped); pixel 3: truth empty (skipped)
        let rgba = [
            0.0, 0.0, 0.0, 0.8, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.4, 0.0, 0.0, 0.0, 1.0,
        ];
        let wz = [3.2, 6.0, 2.0, 9.0];
        let truth = [5.0, 5.0, 5.0, 0.0];
        let e = depth_error_of(&rgba, &wz, &truth).unwrap();
        assert!(
            (e.mean_abs - 1.0).abs() < 1e-6 && e.mean_signed.abs() < 1e-6,
            "{e:?}"
        );
        assert!(depth_error_of(&rgba, &wz, &[0.0; 4]).is_none());
    }
}
