//! Monocular depth maps for the depth correlation loss (paper Eq. 13-14,
//! [`crate::loss::depth`]): one map per train view, matched by image file stem
//! (`IMG_4026.JPG` ↔ `IMG_4026.npy` or `IMG_4026.png`).
//!
//! Accepted files: `.npy` (any float or int dtype, shape H×W, 1×H×W or H×W×1) and 16-bit
//! grayscale `.png` (values read as u16 → f32, unscaled: the loss ignores scale and shift).
//! A map of another size than the train image is resized bilinearly (pixel centres aligned,
//! as `align_corners=False`) when the aspect ratios agree within 1%, and rejected otherwise.
//! A value of exactly 0 means "no depth here" (`gsd render --path views` and the 16-bit depth
//! PNGs of `gsd render --depth` write 0 where the model is empty): such pixels are left out of
//! the loss, and resizing interpolates only between non-zero samples. Non-finite values are
//! errors.
//!
//! The maps of a run are converted once into `RUN/mono_depth/STEM.npy` (float32, H×W at the
//! train resolution), which is what training (and `--resume`) reads: a run folder is
//! self-contained. [`MonoDepthSource`] is the one place a new source plugs in (a DPT network
//! estimating the maps from the train images inside the trainer, later; today `gsd depth`
//! writes such a folder from the images, named by the same stems).

use crate::gpu::Gpu;
use crate::nets::dpt::{estimate_depth, DptForDepthEstimation};
use crate::nn::Ctx;
use crate::scene::npy::{read_npy, save_npy_f32};
use crate::scene::Scene;
use anyhow::{bail, ensure, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Folder of a run's converted maps.
pub const CACHE_DIR: &str = "mono_depth";

/// Where the maps of a run come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MonoDepthSource {
    /// A folder of maps named by image stem (`gsd train --mono-depth DIR`); converted into the
    /// run folder.
    Dir(PathBuf),
    /// The run folder's own converted copy (`RUN/mono_depth`, written from a `Dir` source or
    /// by [`estimate_with_dpt`]).
    Cached,
}

/// The DPT checkpoint `--mono-depth dpt` means.
pub const DPT_DEFAULT: &str = "Intel/dpt-hybrid-midas";

/// The model of a `dpt` / `dpt:MODEL` spec (`--mono-depth`, `depth.maps`), or None for a folder.
pub fn dpt_model(spec: &str) -> Option<&str> {
    match spec {
        "dpt" => Some(DPT_DEFAULT),
        _ => spec.strip_prefix("dpt:").filter(|m| !m.is_empty()),
    }
}

/// One map per train view (scene view index → `[H*W]` at that view's camera size).
pub type MonoDepthMaps = BTreeMap<usize, Vec<f32>>;

/// The maps of `views` of `scene` from `source`; a `Dir` source is also converted into
/// `run_dir/mono_depth` (see the module docs). Errors name the file and what is wrong.
pub fn load(
    source: &MonoDepthSource,
    run_dir: &Path,
    scene: &Scene,
    views: &[usize],
) -> Result<MonoDepthMaps> {
    let stems = view_stems(scene, views)?;
    let cache = run_dir.join(CACHE_DIR);
    let mut maps = MonoDepthMaps::new();
    match source {
        MonoDepthSource::Dir(dir) => {
            ensure!(dir.is_dir(), "--mono-depth {}: not a folder", dir.display());
            std::fs::create_dir_all(&cache)
                .with_context(|| format!("creating {}", cache.display()))?;
            for (&v, stem) in views.iter().zip(&stems) {
                let cam = &scene.views[v].camera;
                let path = find_map(dir, stem, &scene.views[v].name)?;
                let map = read_map(&path, cam.width, cam.height)?;
                let out = cache.join(format!("{stem}.npy"));
                save_npy_f32(&out, &[cam.height as usize, cam.width as usize], &map)?;
                maps.insert(v, map);
            }
        }
        MonoDepthSource::Cached => {
            for (&v, stem) in views.iter().zip(&stems) {
                let cam = &scene.views[v].camera;
                let path = cache.join(format!("{stem}.npy"));
                ensure!(
                    path.is_file(),
                    "{}: missing the run's monocular depth map of train view {} (the run was \
                     started without --mono-depth, or its folder is incomplete)",
                    path.display(),
                    scene.views[v].name
                );
                maps.insert(v, read_map(&path, cam.width, cam.height)?);
            }
        }
    }
    Ok(maps)
}

/// The maps of `views` estimated by DPT (`model`: a folder or Hub id, see
/// [`crate::nets::ModelDir`]) from the train images at network input size `size`, written into
/// `run_dir/mono_depth` like a converted `Dir` source: relative inverse depth, as DPT gives it
/// (read with `depth.mono = negated`, FSGS's convention).
pub fn estimate_with_dpt(
    gpu: &Gpu,
    model: &str,
    size: u32,
    run_dir: &Path,
    scene: &Scene,
    views: &[usize],
) -> Result<MonoDepthMaps> {
    let stems = view_stems(scene, views)?;
    let cache = run_dir.join(CACHE_DIR);
    let ctx = Ctx::new(Arc::new(gpu.share()));
    let dpt = DptForDepthEstimation::from_pretrained(&ctx, model)
        .with_context(|| format!("--mono-depth dpt:{model}"))?;
    std::fs::create_dir_all(&cache).with_context(|| format!("creating {}", cache.display()))?;
    let mut maps = MonoDepthMaps::new();
    for (&v, stem) in views.iter().zip(&stems) {
        let view = &scene.views[v];
        let (w, h) = (view.camera.width as usize, view.camera.height as usize);
        let map = estimate_depth(&ctx, &dpt, &view.image, w, h, size as usize)
            .with_context(|| format!("DPT depth of train view {}", view.name))?;
        save_npy_f32(&cache.join(format!("{stem}.npy")), &[h, w], &map)?;
        maps.insert(v, map);
    }
    Ok(maps)
}

/// The file stems of `views`, which must be distinct (they name the maps).
fn view_stems(scene: &Scene, views: &[usize]) -> Result<Vec<String>> {
    let mut seen = BTreeMap::new();
    let mut out = Vec::new();
    for &v in views {
        let name = &scene.views[v].name;
        let stem = stem_of(name);
        if let Some(other) = seen.insert(stem.clone(), name.clone()) {
            bail!("views {other} and {name} have the same file stem {stem:?}: their monocular depth maps cannot be told apart");
        }
        out.push(stem);
    }
    Ok(out)
}

/// The file stem of an image name (`IMG_4026.JPG` → `IMG_4026`).
pub fn stem_of(name: &str) -> String {
    Path::new(name)
        .file_stem()
        .map_or_else(|| name.to_string(), |s| s.to_string_lossy().to_string())
}

/// `dir/STEM.npy`, else `dir/STEM.png`.
fn find_map(dir: &Path, stem: &str, view: &str) -> Result<PathBuf> {
    for ext in ["npy", "png"] {
        let p = dir.join(format!("{stem}.{ext}"));
        if p.is_file() {
            return Ok(p);
        }
    }
    bail!(
        "{}: no monocular depth map for train view {view} (expected {stem}.npy or {stem}.png)",
        dir.display()
    )
}

/// Reads one map (`.npy` or 16-bit `.png`) and brings it to `width`×`height`.
pub fn read_map(path: &Path, width: u32, height: u32) -> Result<Vec<f32>> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let (w, h, data) = match ext.as_str() {
        "npy" => read_npy_map(path)?,
        "png" => read_png_map(path)?,
        _ => bail!("{}: expected a .npy or .png depth map", path.display()),
    };
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        let bad = data.iter().filter(|v| !v.is_finite()).count();
        bail!(
            "{}: {bad} non-finite values (NaN or infinite), the first at pixel ({}, {})",
            path.display(),
            i % w as usize,
            i / w as usize
        );
    }
    if (w, h) == (width, height) {
        return Ok(data);
    }
    let (ra, rb) = (w as f64 / h as f64, width as f64 / height as f64);
    ensure!(
        (ra / rb - 1.0).abs() <= 0.01,
        "{}: a {w}x{h} map for a {width}x{height} train image: the aspect ratios differ \
         ({ra:.3} vs {rb:.3}), so it is not a map of this image",
        path.display()
    );
    Ok(resize_bilinear(&data, w, h, width, height))
}

fn read_npy_map(path: &Path) -> Result<(u32, u32, Vec<f32>)> {
    let a = read_npy(path)?;
    let (h, w) = match a.shape[..] {
        [h, w] | [1, h, w] | [h, w, 1] => (h, w),
        _ => bail!(
            "{}: shape {:?}: expected a depth map of shape (H, W) or (1, H, W)",
            path.display(),
            a.shape
        ),
    };
    ensure!(
        h > 0 && w > 0 && h <= u32::MAX as usize && w <= u32::MAX as usize,
        "{}: empty or oversized shape {:?}",
        path.display(),
        a.shape
    );
    let data = a.data.iter().map(|&v| v as f32).collect();
    Ok((w as u32, h as u32, data))
}

fn read_png_map(path: &Path) -> Result<(u32, u32, Vec<f32>)> {
    let img = image::ImageReader::open(path)
        .with_context(|| format!("reading {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("reading {}", path.display()))?
        .decode()
        .with_context(|| format!("{}: not a readable PNG", path.display()))?;
    let color = img.color();
    let image::DynamicImage::ImageLuma16(g) = img else {
        bail!(
            "{}: a {color:?} PNG: expected 16-bit grayscale (or a .npy of floats)",
            path.display()
        );
    };
    let (w, h) = g.dimensions();
    Ok((w, h, g.into_raw().into_iter().map(f32::from).collect()))
}

/// Bilinear resize with pixel centres aligned (`align_corners=False`, edge samples clamped),
/// interpolating only between non-zero samples (0 = no depth; all four 0 gives 0).
pub fn resize_bilinear(src: &[f32], sw: u32, sh: u32, dw: u32, dh: u32) -> Vec<f32> {
    let (sx, sy) = (sw as f64 / dw as f64, sh as f64 / dh as f64);
    let at = |x: i64, y: i64| {
        let x = x.clamp(0, sw as i64 - 1) as usize;
        let y = y.clamp(0, sh as i64 - 1) as usize;
        src[y * sw as usize + x] as f64
    };
    let mut out = Vec::with_capacity(dw as usize * dh as usize);
    for y in 0..dh {
        let fy = ((y as f64 + 0.5) * sy - 0.5).max(0.0);
        let (y0, ty) = (fy.floor() as i64, fy - fy.floor());
        for x in 0..dw {
            let fx = ((x as f64 + 0.5) * sx - 0.5).max(0.0);
            let (x0, tx) = (fx.floor() as i64, fx - fx.floor());
            let taps = [
                (at(x0, y0), (1.0 - tx) * (1.0 - ty)),
                (at(x0 + 1, y0), tx * (1.0 - ty)),
                (at(x0, y0 + 1), (1.0 - tx) * ty),
                (at(x0 + 1, y0 + 1), tx * ty),
            ];
            let (sum, wsum) = taps
                .iter()
                .filter(|(v, _)| *v != 0.0)
                .fold((0.0, 0.0), |(s, ws), (v, w)| (s + v * w, ws + w));
            out.push(if wsum > 0.0 { (sum / wsum) as f32 } else { 0.0 });
        }
    }
    out
}

/// `[H*W]` 1 where the map has depth, 0 where it is exactly 0; None when every pixel has depth.
pub fn valid_mask(map: &[f32]) -> Option<Vec<f32>> {
    map.contains(&0.0)
        .then(|| map.iter().map(|&v| (v != 0.0) as u32 as f32).collect())
}

/// A monocular depth map on the device: `[H*W]`, 0 = no depth, with its valid-pixel mask when
/// it has pixels without depth. `inverse`: the map is inverse depth (DPT's relative
/// disparity), so depth is fitted to its reciprocal ([`super::warp`]). The trainer keeps one
/// per train view at the train resolution (the depth loss); the GSD prior one of y^j at the
/// prior size.
pub struct MonoMap {
    pub map: wgpu::Buffer,
    pub mask: Option<wgpu::Buffer>,
    pub width: u32,
    pub height: u32,
    pub inverse: bool,
}

impl MonoMap {
    /// Uploads a `w`×`h` map (finite values; errors name the pixel).
    pub fn upload(gpu: &Gpu, map: &[f32], (w, h): (u32, u32), inverse: bool) -> Result<MonoMap> {
        check_map(map, w, h)?;
        Ok(MonoMap {
            map: gpu.buffer_from("mono_depth", map),
            mask: valid_mask(map).map(|m| gpu.buffer_from("mono_mask", &m)),
            width: w,
            height: h,
            inverse,
        })
    }

    /// A `map_w`×`map_h` map resized to `w`×`h` with [`resize_bilinear`] (pixel centres
    /// aligned, zeros = no depth), then uploaded.
    pub fn resized(
        gpu: &Gpu,
        map: &[f32],
        (map_w, map_h): (u32, u32),
        (w, h): (u32, u32),
        inverse: bool,
    ) -> Result<MonoMap> {
        // checked before resizing, which would spread a non-finite value
        check_map(map, map_w, map_h)?;
        ensure!(
            w > 0 && h > 0,
            "monocular depth map: empty target size {w}x{h}"
        );
        MonoMap::upload(
            gpu,
            &resize_bilinear(map, map_w, map_h, w, h),
            (w, h),
            inverse,
        )
    }
}

/// A `w`×`h` map has `w·h` finite values (errors name the first bad pixel).
fn check_map(map: &[f32], w: u32, h: u32) -> Result<()> {
    ensure!(
        w > 0 && h > 0 && map.len() == w as usize * h as usize,
        "monocular depth map: {} values for a {w}x{h} image",
        map.len()
    );
    if let Some(i) = map.iter().position(|v| !v.is_finite()) {
        bail!(
            "monocular depth map: non-finite value at pixel ({}, {})",
            i % w as usize,
            i / w as usize
        );
    }
    Ok(())
}
