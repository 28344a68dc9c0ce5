//! Image files to linear f32 buffers (no gamma conversion, as the papers do).

use anyhow::{ensure, Context, Result};
use std::path::{Path, PathBuf};

/// An image as f32 in [0, 1], row-major, `channels` values per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageF32 {
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    pub data: Vec<f32>,
}

fn open(path: &Path) -> Result<image::DynamicImage> {
    ensure!(path.exists(), "image {} is missing", path.display());
    image::open(path).with_context(|| format!("{}: cannot decode image", path.display()))
}

fn to_f32(bytes: &[u8], width: u32, height: u32, channels: usize) -> ImageF32 {
    ImageF32 {
        width,
        height,
        channels,
        data: bytes.iter().map(|&b| b as f32 / 255.0).collect(),
    }
}

/// RGB, alpha dropped.
pub fn read_rgb(path: &Path) -> Result<ImageF32> {
    let img = open(path)?.to_rgb8();
    Ok(to_f32(img.as_raw(), img.width(), img.height(), 3))
}

/// RGBA (opaque alpha added when the file has none).
pub fn read_rgba(path: &Path) -> Result<ImageF32> {
    let img = open(path)?.to_rgba8();
    Ok(to_f32(img.as_raw(), img.width(), img.height(), 4))
}

/// One channel (luma of RGB files).
pub fn read_gray(path: &Path) -> Result<ImageF32> {
    let img = open(path)?.to_luma8();
    Ok(to_f32(img.as_raw(), img.width(), img.height(), 1))
}

/// Box-filter downsampling by an integer factor (area average; sizes are
/// floored, the remainder rows/columns dropped).
pub fn downsample(img: &ImageF32, factor: u32) -> ImageF32 {
    if factor <= 1 {
        return img.clone();
    }
    let (w, h) = (img.width / factor, img.height / factor);
    let c = img.channels;
    let f = factor as usize;
    let mut out = vec![0.0f32; w as usize * h as usize * c];
    let norm = 1.0 / (f * f) as f32;
    for y in 0..h as usize {
        for x in 0..w as usize {
            for dy in 0..f {
                let row = (y * f + dy) * img.width as usize;
                for dx in 0..f {
                    let src = (row + x * f + dx) * c;
                    let dst = (y * w as usize + x) * c;
                    for k in 0..c {
                        out[dst + k] += img.data[src + k] * norm;
                    }
                }
            }
        }
    }
    ImageF32 {
        width: w,
        height: h,
        channels: c,
        data: out,
    }
}

/// RGBA composited over a background: rgb·a + bg·(1 − a).
pub fn composite(img: &ImageF32, background: [f32; 3]) -> ImageF32 {
    if img.channels == 3 {
        return img.clone();
    }
    let data = img
        .data
        .chunks_exact(4)
        .flat_map(|p| {
            let a = p[3];
            [0, 1, 2].map(|k| p[k] * a + background[k] * (1.0 - a))
        })
        .collect();
    ImageF32 {
        width: img.width,
        height: img.height,
        channels: 3,
        data,
    }
}

/// Image files of a folder (png/jpg/jpeg, any case), sorted by name.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))?;
    let mut files = Vec::new();
    for entry in rd {
        let p = entry
            .with_context(|| format!("listing {}", dir.display()))?
            .path();
        let ext = p
            .extension()
            .map(|e| e.to_string_lossy().to_lowercase())
            .unwrap_or_default();
        if matches!(ext.as_str(), "png" | "jpg" | "jpeg") {
            files.push(p);
        }
    }
    files.sort();
    Ok(files)
}

/// Checks that every image has the first one's size.
pub fn check_same_size(images: &[(PathBuf, ImageF32)]) -> Result<()> {
    if let Some((p0, first)) = images.first() {
        for (p, img) in images {
            ensure!(
                img.width == first.width && img.height == first.height,
                "{}: size {}x{} differs from {} ({}x{}); all images of a scene must have one size",
                p.display(),
                img.width,
                img.height,
                p0.display(),
                first.width,
                first.height
            );
        }
    }
    Ok(())
}
