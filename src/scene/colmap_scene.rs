//! Scenes stored as a COLMAP sparse model (Mip-NeRF360: sparse/0 + images_N/).

use super::colmap::{self, ColmapCamera, ColmapImage};
use super::llff::{file_name, pick_image_dir, read_images};
use super::{camera_from_rt, PointCloud, Scene, SceneFormat, Subset, View};
use crate::render::camera::Camera;
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::Path;

pub fn load(dir: &Path, factor: u32) -> Result<Scene> {
    let model = colmap::find_model_dir(dir)
        .with_context(|| format!("{}: no COLMAP model (sparse/0)", dir.display()))?;
    let cams = colmap::read_cameras(&model)?
        .with_context(|| format!("{}: no cameras.bin or cameras.txt", model.display()))?;
    let mut images = colmap::read_images(&model)?
        .with_context(|| format!("{}: no images.bin or images.txt", model.display()))?;
    // 3DGS and the few-shot papers order views by file name.
    images.sort_by(|a, b| a.name.cmp(&b.name));
    let cams: HashMap<u32, ColmapCamera> = cams.into_iter().map(|c| (c.id, c)).collect();
    let (img_dir, extra, note) = pick_image_dir(dir, factor)?;
    let paths: Vec<_> = images.iter().map(|im| img_dir.join(&im.name)).collect();
    let pixels = read_images(&paths, extra)?;
    let points = colmap::read_points3d(&model)?.map(|p| PointCloud {
        positions: p.xyz,
        colors: p.rgb,
    });
    let mut views = Vec::with_capacity(images.len());
    for (i, (im, img)) in images.iter().zip(pixels).enumerate() {
        let cam = cams.get(&im.camera_id).with_context(|| {
            format!(
                "{}: image {} uses camera {} which is not in cameras",
                model.display(),
                im.name,
                im.camera_id
            )
        })?;
        let camera = make_camera(im, cam, (img.width, img.height))
            .with_context(|| format!("{}: image {}", model.display(), im.name))?;
        views.push(View {
            name: file_name(Path::new(&im.name)),
            id: i,
            subset: Subset::All,
            bounds: points.as_ref().and_then(|p| bounds_from_points(&camera, p)),
            camera,
            image: img.data,
            mask: None,
        });
    }
    let mut scene = Scene {
        name: super::scene_name(dir),
        format: SceneFormat::Colmap,
        root: dir.to_path_buf(),
        views,
        points,
        notes: Vec::new(),
    };
    if let Some(n) = note {
        scene.note(n);
    }
    Ok(scene)
}

/// Intrinsics scaled from the model's resolution to the image read.
pub fn make_camera(im: &ColmapImage, cam: &ColmapCamera, size: (u32, u32)) -> Result<Camera> {
    if im.qvec.iter().chain(&im.tvec).any(|v| !v.is_finite()) {
        bail!("pose has non-finite values");
    }
    let [fx, fy, cx, cy] = cam.pinhole()?;
    let sx = size.0 as f64 / cam.width as f64;
    let sy = size.1 as f64 / cam.height as f64;
    let r = colmap::qvec_to_rotmat(im.qvec);
    Ok(camera_from_rt(
        r,
        im.tvec,
        size,
        [fx * sx, fy * sy, cx * sx, cy * sy],
    ))
}

/// Near/far from the depths of the SfM points in front of the camera
/// (1st and 99th percentile, widened), as LLFF's imgs2poses does.
pub fn bounds_from_points(cam: &Camera, pts: &PointCloud) -> Option<[f32; 2]> {
    let m = &cam.world_to_camera;
    let mut z: Vec<f32> = pts
        .positions
        .iter()
        .map(|p| m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3])
        .filter(|&z| z > 0.0 && z.is_finite())
        .collect();
    if z.len() < 10 {
        return None;
    }
    z.sort_by(f32::total_cmp);
    let lo = z[z.len() / 100];
    let hi = z[z.len() * 99 / 100];
    Some([lo * 0.9, hi * 1.1])
}
