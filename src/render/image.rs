//! Writing rendered frames to PNG (8-bit RGB, 16-bit normalised depth).

use anyhow::{Context, Result};
use std::path::Path;

/// Writes via a temporary file and a rename, so no half-written image is left behind.
fn save_atomic(path: &Path, save: impl FnOnce(&Path) -> image::ImageResult<()>) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating folder {}", dir.display()))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}.png", std::process::id()));
    if let Err(e) = save(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("writing {}", path.display()));
    }
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// RGB from an interleaved \[H*W*C\] buffer (C = 3 or 4), clamped to \[0,1\] and quantised.
pub fn save_rgb(path: &Path, data: &[f32], width: u32, height: u32, channels: usize) -> Result<()> {
    let bytes: Vec<u8> = data
        .chunks_exact(channels)
        .flat_map(|p| {
            p[..3]
                .iter()
                .map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
        })
        .collect();
    save_atomic(path, |p| {
        image::save_buffer_with_format(
            p,
            &bytes,
            width,
            height,
            image::ColorType::Rgb8,
            image::ImageFormat::Png,
        )
    })
}

/// Normalised depth (Σw·z / alpha where alpha > 1e-3) as 16-bit PNG: 0 = no depth, 1..65535 =
/// near..far of the valid range. Returns (near, far).
pub fn save_depth(
    path: &Path,
    depth: &[f32],
    alpha: &[f32],
    width: u32,
    height: u32,
) -> Result<(f32, f32)> {
    let d: Vec<Option<f32>> = depth
        .iter()
        .zip(alpha)
        .map(|(&z, &a)| (a > 1e-3).then(|| z / a))
        .collect();
    let (lo, hi) = d
        .iter()
        .flatten()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let span = if hi > lo { hi - lo } else { 1.0 };
    let px: Vec<u16> = d
        .iter()
        .map(|v| v.map_or(0, |z| (1.0 + (z - lo) / span * 65534.0).round() as u16))
        .collect();
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width, height, px)
        .context("depth image size")?;
    save_atomic(path, |p| img.save_with_format(p, image::ImageFormat::Png))?;
    Ok(if lo.is_finite() { (lo, hi) } else { (0.0, 0.0) })
}

/// A 16-bit grayscale PNG (written atomically).
pub fn save_gray16(path: &Path, px: Vec<u16>, width: u32, height: u32) -> Result<()> {
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width, height, px)
        .with_context(|| {
            format!(
                "{}: pixel count does not match {width}x{height}",
                path.display()
            )
        })?;
    save_atomic(path, |p| img.save_with_format(p, image::ImageFormat::Png))
}
