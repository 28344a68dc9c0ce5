//! `gsd depth`: monocular depth maps with DPT for `gsd train --mono-depth DIR`. Per image
//! `OUT/STEM.npy` (float32 H×W at the image's own size: DPT's relative inverse depth as it
//! comes, which `depth.mono = "negated"`, the default, expects) and `OUT/STEM.png` (16-bit,
//! the same map min-max normalised to 1..65535). The stem is the image's file stem, which
//! is how [`crate::prior::mono_depth`] matches maps to train views.

use super::DepthArgs;
use crate::gpu::Gpu;
use crate::nets::dpt::{estimate_depth, midas_input_size};
use crate::nets::DptForDepthEstimation;
use crate::nn::Ctx;
use crate::prior::mono_depth::stem_of;
use anyhow::{bail, ensure, Context, Result};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// The map as 16-bit levels: min → 1, max → 65535. 0 is left out because the mono-depth
/// loader (and `gsd render --depth`) read 0 as "no depth here".
pub fn to_u16_levels(map: &[f32]) -> Vec<u16> {
    let (lo, hi) = map
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let span = if hi > lo { (hi - lo) as f64 } else { 1.0 };
    map.iter()
        .map(|&v| (1.0 + (v - lo) as f64 / span * 65534.0).round() as u16)
        .collect()
}

pub fn run(adapter: Option<&str>, a: &DepthArgs) -> Result<()> {
    ensure!(a.size >= 32, "--size {} must be at least 32", a.size);
    let mut stems: BTreeMap<String, &Path> = BTreeMap::new();
    for img in &a.images {
        ensure!(img.is_file(), "{}: no such image file", img.display());
        let name = img
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let stem = stem_of(&name);
        if let Some(other) = stems.insert(stem.clone(), img) {
            bail!(
                "{} and {} have the same file stem {stem:?}: their maps would overwrite each other",
                other.display(),
                img.display()
            );
        }
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("creating output folder {}", a.out.display()))?;
    let ctx = Ctx::new(Arc::new(Gpu::new(adapter)?));
    let model = DptForDepthEstimation::from_pretrained(&ctx, &a.weights)
        .with_context(|| format!("loading DPT weights {}", a.weights))?;
    let size = a.size as usize;
    for (stem, img) in &stems {
        let rgb = crate::scene::image_io::read_rgb(img)?;
        let (w, h) = (rgb.width as usize, rgb.height as usize);
        let (iw, ih) = midas_input_size(w, h, size);
        let t = std::time::Instant::now();
        let map = estimate_depth(&ctx, &model, &rgb.data, w, h, size)
            .with_context(|| format!("{}: depth estimation", img.display()))?;
        let npy = a.out.join(format!("{stem}.npy"));
        crate::scene::npy::save_npy_f32(&npy, &[h, w], &map)
            .with_context(|| format!("{}: writing its depth map", img.display()))?;
        let png = a.out.join(format!("{stem}.png"));
        crate::render::image::save_gray16(&png, to_u16_levels(&map), w as u32, h as u32)
            .with_context(|| format!("{}: writing its depth map", img.display()))?;
        let (lo, hi) = map
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
                (l.min(v), h.max(v))
            });
        eprintln!(
            "{}: {w}x{h} (net {iw}x{ih}, {:.1} s) → {} (+ .png), inverse depth {lo:.4}..{hi:.4}",
            img.display(),
            t.elapsed().as_secs_f64(),
            npy.display()
        );
    }
    eprintln!(
        "{} map(s) in {}: pass it as `gsd train --mono-depth {}` (relative inverse depth: \
         the default depth.mono = negated)",
        stems.len(),
        a.out.display(),
        a.out.display()
    );
    Ok(())
}
