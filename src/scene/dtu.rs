//! DTU in the IDR/NeuS layout: cameras.npz (world_mat_i, scale_mat_i),
//! image/, mask/.

use super::image_io::{self, ImageF32};
use super::llff::file_name;
use super::{camera_from_rt, npy, Scene, SceneFormat, Subset, View};
use anyhow::{bail, ensure, Context, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Full DTU resolution, which the world_mat intrinsics refer to.
pub const DTU_WIDTH: u32 = 1600;
pub const DTU_HEIGHT: u32 = 1200;

/// RegNeRF protocol: the first n of these are the n training views.
pub const TRAIN_IDS: [usize; 9] = [25, 22, 28, 40, 44, 48, 0, 8, 13];
/// Views never used for testing (RegNeRF: they show mostly background).
pub const EXCLUDED_IDS: [usize; 15] = [3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 36, 37, 38, 39];
/// Views in the protocol (ids 0..49).
pub const NUM_IDS: usize = 49;

/// Decomposes a 3×4 P = K [R | t] into (K, R, t), with K upper triangular,
/// positive diagonal, `K[2][2]` = 1 and det R = +1 (an RQ decomposition by
/// Gram–Schmidt from the last row up).
/// (K, R, t) of a decomposed projection matrix.
pub type Krt = ([[f64; 3]; 3], [[f64; 3]; 3], [f64; 3]);

pub fn decompose_projection(p: [[f64; 4]; 3]) -> Result<Krt> {
    let m = [0, 1, 2].map(|i| [p[i][0], p[i][1], p[i][2]]);
    let det = det3(m);
    ensure!(
        det.is_finite() && det.abs() > 1e-12,
        "projection matrix is singular or not finite"
    );
    // P is defined up to scale; flip it so that det(M) > 0, i.e. det R = +1.
    let s = det.signum();
    let m = m.map(|r| r.map(|v| v * s));
    let p4 = [p[0][3] * s, p[1][3] * s, p[2][3] * s];
    let mut k = [[0.0; 3]; 3];
    let mut r = [[0.0; 3]; 3];
    k[2][2] = norm(m[2]);
    r[2] = m[2].map(|v| v / k[2][2]);
    k[1][2] = dot(m[1], r[2]);
    let r1 = sub(m[1], r[2].map(|v| v * k[1][2]));
    k[1][1] = norm(r1);
    r[1] = r1.map(|v| v / k[1][1]);
    k[0][2] = dot(m[0], r[2]);
    k[0][1] = dot(m[0], r[1]);
    let r0 = sub(
        sub(m[0], r[2].map(|v| v * k[0][2])),
        r[1].map(|v| v * k[0][1]),
    );
    k[0][0] = norm(r0);
    r[0] = r0.map(|v| v / k[0][0]);
    if det3(r) < 0.0 {
        // k00 was chosen positive, so fix the handedness through row 0 of R.
        bail!("projection matrix decomposes to a reflection");
    }
    // t = K⁻¹ p4 (back substitution), then normalise K so `K[2][2]` = 1.
    let t2 = p4[2] / k[2][2];
    let t1 = (p4[1] - k[1][2] * t2) / k[1][1];
    let t0 = (p4[0] - k[0][1] * t1 - k[0][2] * t2) / k[0][0];
    let scale = k[2][2];
    let k = k.map(|row| row.map(|v| v / scale));
    Ok((k, r, [t0, t1, t2]))
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn det3(m: [[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

fn mat4(arr: &npy::NpyArray, what: &str) -> Result<[[f64; 4]; 4]> {
    ensure!(
        arr.shape == [4, 4] || arr.shape == [3, 4],
        "{what} has shape {:?}, expected (4, 4)",
        arr.shape
    );
    ensure!(
        arr.data.iter().all(|v| v.is_finite()),
        "{what} has non-finite values"
    );
    let mut m = [[0.0; 4]; 4];
    m[3][3] = 1.0;
    for (i, row) in arr.data.chunks_exact(4).enumerate() {
        m[i].copy_from_slice(row);
    }
    Ok(m)
}

fn matmul4(a: [[f64; 4]; 4], b: [[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut c = [[0.0; 4]; 4];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// P = world_mat_i · scale_mat_i (3×4) for every view i, as IDR/NeuS load them.
pub fn read_projections(path: &Path, count: usize) -> Result<Vec<[[f64; 4]; 3]>> {
    let arrays = npy::read_npz(path)?;
    (0..count)
        .map(|i| {
            let get = |key: String| -> Result<[[f64; 4]; 4]> {
                let arr = arrays
                    .get(&key)
                    .with_context(|| format!("{}: no {key}", path.display()))?;
                mat4(arr, &key).with_context(|| path.display().to_string())
            };
            let world = get(format!("world_mat_{i}"))?;
            let scale = match arrays.contains_key(&format!("scale_mat_{i}")) {
                true => get(format!("scale_mat_{i}"))?,
                false => identity4(),
            };
            let p = matmul4(world, scale);
            Ok([p[0], p[1], p[2]])
        })
        .collect()
}

fn identity4() -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

fn cameras_file(dir: &Path) -> Result<PathBuf> {
    ["cameras.npz", "cameras_sphere.npz"]
        .iter()
        .map(|n| dir.join(n))
        .find(|p| p.exists())
        .with_context(|| format!("{}: no cameras.npz", dir.display()))
}

fn image_folder(dir: &Path) -> Result<PathBuf> {
    ["image", "images", "rgb"]
        .iter()
        .map(|n| dir.join(n))
        .find(|p| p.is_dir())
        .with_context(|| format!("{}: no image/ folder", dir.display()))
}

/// Loads a scan. Images of any size are accepted: K (made for 1600×1200)
/// is scaled to the size read; `factor` downsamples full-size images to
/// 1600/factor wide (RegNeRF uses 4 → 400×300).
pub fn load(dir: &Path, factor: u32) -> Result<Scene> {
    let img_paths = image_io::list_images(&image_folder(dir)?)?;
    ensure!(!img_paths.is_empty(), "{}: no images", dir.display());
    let mask_dir = dir.join("mask");
    let mask_paths = if mask_dir.is_dir() {
        let m = image_io::list_images(&mask_dir)?;
        ensure!(
            m.len() == img_paths.len(),
            "{}: {} masks for {} images",
            mask_dir.display(),
            m.len(),
            img_paths.len()
        );
        Some(m)
    } else {
        None
    };
    let projections = read_projections(&cameras_file(dir)?, img_paths.len())?;
    let target_w = (DTU_WIDTH / factor.max(1)).max(1);
    let loaded: Vec<(ImageF32, Option<ImageF32>)> = (0..img_paths.len())
        .into_par_iter()
        .map(|i| {
            load_pair(
                &img_paths[i],
                mask_paths.as_ref().map(|m| m[i].as_path()),
                target_w,
            )
        })
        .collect::<Result<_>>()?;
    let pairs: Vec<(PathBuf, ImageF32)> = img_paths
        .iter()
        .cloned()
        .zip(loaded.iter().map(|(i, _)| i.clone()))
        .collect();
    image_io::check_same_size(&pairs)?;
    let mut views = Vec::with_capacity(img_paths.len());
    for (i, ((img, mask), p)) in loaded.into_iter().zip(projections).enumerate() {
        views.push(make_view(i, &img_paths[i], img, mask, p)?);
    }
    Ok(Scene {
        name: super::scene_name(dir),
        format: SceneFormat::Dtu,
        root: dir.to_path_buf(),
        views,
        points: None,
        notes: Vec::new(),
    })
}

/// Image (and mask) downsampled towards `target_w`; the mask must match.
fn load_pair(
    img_path: &Path,
    mask_path: Option<&Path>,
    target_w: u32,
) -> Result<(ImageF32, Option<ImageF32>)> {
    let raw = image_io::read_rgb(img_path)?;
    let extra = if raw.width > target_w && raw.width % target_w == 0 {
        raw.width / target_w
    } else {
        1
    };
    let img = image_io::downsample(&raw, extra);
    let mask = match mask_path {
        None => None,
        Some(mp) => {
            let m = image_io::read_gray(mp)?;
            ensure!(
                m.width == raw.width && m.height == raw.height,
                "{}: mask is {}x{} but its image {} is {}x{}",
                mp.display(),
                m.width,
                m.height,
                img_path.display(),
                raw.width,
                raw.height
            );
            Some(image_io::downsample(&m, extra))
        }
    };
    Ok((img, mask))
}

fn make_view(
    i: usize,
    path: &Path,
    img: ImageF32,
    mask: Option<ImageF32>,
    p: [[f64; 4]; 3],
) -> Result<View> {
    let (k, r, t) = decompose_projection(p)
        .with_context(|| format!("camera {i} (world_mat_{i}) for {}", path.display()))?;
    let s = img.width as f64 / DTU_WIDTH as f64;
    let sy = img.height as f64 / DTU_HEIGHT as f64;
    ensure!(
        (s / sy - 1.0).abs() < 0.02,
        "{}: {}x{} is not 4:3 like DTU's 1600x1200",
        path.display(),
        img.width,
        img.height
    );
    // K's skew is ignored: DTU cameras have none worth modelling.
    let intr = [k[0][0] * s, k[1][1] * s, k[0][2] * s, k[1][2] * s];
    let camera = camera_from_rt(r, t, (img.width, img.height), intr);
    // scale_mat maps the object into the unit sphere around the origin.
    let c = camera.center();
    let d = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
    Ok(View {
        name: file_name(path),
        id: i,
        subset: Subset::All,
        camera,
        image: img.data,
        mask: mask.map(|m| m.data),
        bounds: Some([(d - 1.0).max(0.05), d + 1.0]),
    })
}
