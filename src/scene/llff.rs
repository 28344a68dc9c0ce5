//! LLFF scenes: `poses_bounds.npy` + `images/` or `images_N/`.

use super::image_io::{self, ImageF32};
use super::{
    camera_from_rt, colmap, invert_c2w, npy, PointCloud, Scene, SceneFormat, Subset, View,
};
use anyhow::{bail, ensure, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// One row of poses_bounds.npy: a 3×5 [R | c | hwf] (camera-to-world,
/// columns [down, right, backwards]) and near/far bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LlffPose {
    pub mat: [[f64; 5]; 3],
    pub bounds: [f64; 2],
}

impl LlffPose {
    /// (height, width, focal) at the resolution the poses were made for.
    pub fn hwf(&self) -> [f64; 3] {
        [self.mat[0][4], self.mat[1][4], self.mat[2][4]]
    }

    /// OpenCV world-to-camera: camera x = LLFF right (column 1),
    /// y = down (column 0), z = forward = −backwards (column 2).
    pub fn world_to_camera(&self) -> ([[f64; 3]; 3], [f64; 3]) {
        let m = &self.mat;
        let rot = [0, 1, 2].map(|i| [m[i][1], m[i][0], -m[i][2]]);
        let center = [m[0][3], m[1][3], m[2][3]];
        invert_c2w(rot, center)
    }
}

/// Parses poses_bounds.npy into poses; NaN/inf or a wrong shape is an error.
pub fn read_poses_bounds(path: &Path) -> Result<Vec<LlffPose>> {
    let arr = npy::read_npy(path)?;
    ensure!(
        arr.shape.len() == 2 && arr.shape[1] == 17,
        "{}: shape {:?}, expected (N, 17)",
        path.display(),
        arr.shape
    );
    let mut poses = Vec::with_capacity(arr.shape[0]);
    for (i, row) in arr.data.chunks_exact(17).enumerate() {
        if let Some(k) = row.iter().position(|v| !v.is_finite()) {
            bail!(
                "{}: pose {i} has a non-finite value {} at column {k}",
                path.display(),
                row[k]
            );
        }
        let mat = [0, 1, 2].map(|r| [0, 1, 2, 3, 4].map(|c| row[r * 5 + c]));
        let pose = LlffPose {
            mat,
            bounds: [row[15], row[16]],
        };
        let [h, w, f] = pose.hwf();
        ensure!(
            h > 0.0 && w > 0.0 && f > 0.0,
            "{}: pose {i} has a bad hwf ({h}, {w}, {f})",
            path.display()
        );
        poses.push(pose);
    }
    Ok(poses)
}

/// The folder to read and the extra downsampling factor to apply.
/// `images_N` is used when present; otherwise the largest images whose
/// factor divides N are downsampled (and a note says so).
pub fn pick_image_dir(dir: &Path, factor: u32) -> Result<(PathBuf, u32, Option<String>)> {
    let factor = factor.max(1);
    let wanted = folder_for(dir, factor);
    if wanted.is_dir() {
        return Ok((wanted, 1, None));
    }
    for k in 1..factor {
        let src = folder_for(dir, k);
        if factor.is_multiple_of(k) && src.is_dir() {
            let note = format!(
                "{} is missing: downsampling {} by {}",
                wanted.display(),
                src.display(),
                factor / k
            );
            return Ok((src, factor / k, Some(note)));
        }
    }
    bail!(
        "{}: no {} and no larger images (images/ or images_K with K dividing {factor}) to downsample",
        dir.display(),
        wanted.display()
    )
}

fn folder_for(dir: &Path, factor: u32) -> PathBuf {
    if factor == 1 {
        dir.join("images")
    } else {
        dir.join(format!("images_{factor}"))
    }
}

/// Reads and downsamples all images in parallel; sizes must agree.
pub fn read_images(paths: &[PathBuf], extra: u32) -> Result<Vec<ImageF32>> {
    let images: Vec<(PathBuf, ImageF32)> = paths
        .par_iter()
        .map(|p| {
            Ok((
                p.clone(),
                image_io::downsample(&image_io::read_rgb(p)?, extra),
            ))
        })
        .collect::<Result<_>>()?;
    image_io::check_same_size(&images)?;
    Ok(images.into_iter().map(|(_, i)| i).collect())
}

pub fn load(dir: &Path, factor: u32) -> Result<Scene> {
    let pb = dir.join("poses_bounds.npy");
    let poses = read_poses_bounds(&pb)?;
    let (img_dir, extra, note) = pick_image_dir(dir, factor)?;
    let paths = image_io::list_images(&img_dir)?;
    ensure!(
        paths.len() == poses.len(),
        "{}: {} images but {} has {} poses",
        img_dir.display(),
        paths.len(),
        pb.display(),
        poses.len()
    );
    let images = read_images(&paths, extra)?;
    let mut views = Vec::with_capacity(poses.len());
    for (i, ((pose, img), path)) in poses.iter().zip(images).zip(&paths).enumerate() {
        views.push(make_view(i, pose, img, path)?);
    }
    let mut scene = Scene {
        name: super::scene_name(dir),
        format: SceneFormat::Llff,
        root: dir.to_path_buf(),
        views,
        points: read_scene_points(dir)?,
        notes: Vec::new(),
    };
    if let Some(n) = note {
        scene.note(n);
    }
    Ok(scene)
}

/// Focal from hwf scaled by the width actually read; principal point at
/// the image centre (LLFF's convention).
fn make_view(i: usize, pose: &LlffPose, img: ImageF32, path: &Path) -> Result<View> {
    let [h, w, f] = pose.hwf();
    let sx = img.width as f64 / w;
    let sy = img.height as f64 / h;
    ensure!(
        (sx / sy - 1.0).abs() < 0.02,
        "{}: image {}x{} does not have the aspect of the poses' {w}x{h}",
        path.display(),
        img.width,
        img.height
    );
    let k = [
        f * sx,
        f * sy,
        img.width as f64 / 2.0,
        img.height as f64 / 2.0,
    ];
    let (r, t) = pose.world_to_camera();
    let camera = camera_from_rt(r, t, (img.width, img.height), k);
    Ok(View {
        name: file_name(path),
        id: i,
        subset: Subset::All,
        camera,
        image: img.data,
        mask: None,
        bounds: Some([pose.bounds[0] as f32, pose.bounds[1] as f32]),
    })
}

pub(crate) fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default()
}

/// The scene's SfM points (sparse/0/points3D.*), when present.
pub(crate) fn read_scene_points(dir: &Path) -> Result<Option<PointCloud>> {
    let Some(model) = colmap::find_model_dir(dir) else {
        return Ok(None);
    };
    Ok(colmap::read_points3d(&model)?.map(|p| PointCloud {
        positions: p.xyz,
        colors: p.rgb,
    }))
}
