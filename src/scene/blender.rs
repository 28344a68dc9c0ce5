//! Blender (NeRF synthetic) and nerfstudio `transforms*.json` scenes.
//!
//! Poses are OpenGL camera-to-world (x right, y up, z backwards);
//! intrinsics come from `camera_angle_x` or `fl_x/fl_y/cx/cy` (+ `w/h`).

use super::image_io::{self, ImageF32};
use super::llff::file_name;
use super::{camera_from_rt, invert_c2w, Scene, SceneFormat, Subset, View};
use anyhow::{ensure, Context, Result};
use rayon::prelude::*;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// Intrinsics as written in the json (any of them may be missing).
#[derive(Debug, Clone, Copy, Default)]
struct JsonIntrinsics {
    angle_x: Option<f64>,
    angle_y: Option<f64>,
    fl_x: Option<f64>,
    fl_y: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    w: Option<f64>,
    h: Option<f64>,
}

impl JsonIntrinsics {
    fn read(v: &Value) -> JsonIntrinsics {
        let f = |k: &str| v.get(k).and_then(Value::as_f64);
        JsonIntrinsics {
            angle_x: f("camera_angle_x"),
            angle_y: f("camera_angle_y"),
            fl_x: f("fl_x"),
            fl_y: f("fl_y"),
            cx: f("cx"),
            cy: f("cy"),
            w: f("w"),
            h: f("h"),
        }
    }

    /// Per-frame values override the file's.
    fn or(self, base: JsonIntrinsics) -> JsonIntrinsics {
        JsonIntrinsics {
            angle_x: self.angle_x.or(base.angle_x),
            angle_y: self.angle_y.or(base.angle_y),
            fl_x: self.fl_x.or(base.fl_x),
            fl_y: self.fl_y.or(base.fl_y),
            cx: self.cx.or(base.cx),
            cy: self.cy.or(base.cy),
            w: self.w.or(base.w),
            h: self.h.or(base.h),
        }
    }

    /// (fx, fy, cx, cy) for an image of `size` that was `raw` before downsampling.
    fn resolve(&self, raw: (u32, u32), size: (u32, u32)) -> Result<[f64; 4]> {
        let (w, h) = (size.0 as f64, size.1 as f64);
        if let Some(ax) = self.angle_x {
            let fx = 0.5 * w / (0.5 * ax).tan();
            let fy = self
                .angle_y
                .map(|ay| 0.5 * h / (0.5 * ay).tan())
                .unwrap_or(fx);
            return Ok([fx, fy, w / 2.0, h / 2.0]);
        }
        let fl_x = self
            .fl_x
            .context("no camera_angle_x and no fl_x in the json")?;
        let sx = w / self.w.unwrap_or(raw.0 as f64);
        let sy = h / self.h.unwrap_or(raw.1 as f64);
        Ok([
            fl_x * sx,
            self.fl_y.unwrap_or(fl_x) * sy,
            self.cx.map(|c| c * sx).unwrap_or(w / 2.0),
            self.cy.map(|c| c * sy).unwrap_or(h / 2.0),
        ])
    }
}

/// One frame before its image is read.
struct Frame {
    path: PathBuf,
    c2w: [[f64; 4]; 4],
    intr: JsonIntrinsics,
    subset: Subset,
    id: usize,
}

fn read_frames(json: &Path, subset: Subset) -> Result<Vec<Frame>> {
    let text =
        std::fs::read_to_string(json).with_context(|| format!("reading {}", json.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("{}: invalid JSON", json.display()))?;
    let base = JsonIntrinsics::read(&v);
    let frames = v
        .get("frames")
        .and_then(Value::as_array)
        .with_context(|| format!("{}: no \"frames\" list", json.display()))?;
    let dir = json.parent().unwrap_or(Path::new("."));
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            parse_frame(f, dir, base, subset, i)
                .with_context(|| format!("{}: frame {i}", json.display()))
        })
        .collect()
}

fn parse_frame(
    f: &Value,
    dir: &Path,
    base: JsonIntrinsics,
    subset: Subset,
    id: usize,
) -> Result<Frame> {
    let fp = f
        .get("file_path")
        .and_then(Value::as_str)
        .context("no file_path")?;
    let mut path = dir.join(fp);
    if path.extension().is_none() {
        path.set_extension("png"); // NeRF synthetic omits it
    }
    let rows = f
        .get("transform_matrix")
        .and_then(Value::as_array)
        .context("no transform_matrix")?;
    ensure!(rows.len() >= 3, "transform_matrix has {} rows", rows.len());
    let mut c2w = [[0.0; 4]; 4];
    for (i, row) in rows.iter().take(4).enumerate() {
        let row = row
            .as_array()
            .context("transform_matrix row is not a list")?;
        ensure!(
            row.len() == 4,
            "transform_matrix row has {} values",
            row.len()
        );
        for (j, x) in row.iter().enumerate() {
            let x = x.as_f64().context("transform_matrix has a non-number")?;
            ensure!(x.is_finite(), "transform_matrix has a non-finite value");
            c2w[i][j] = x;
        }
    }
    Ok(Frame {
        path,
        c2w,
        intr: JsonIntrinsics::read(f).or(base),
        subset,
        id,
    })
}

/// Loads train and test splits (Blender) or transforms.json (nerfstudio);
/// images are downsampled by `factor` and composited on `background`.
pub fn load(dir: &Path, factor: u32, background: [f32; 3]) -> Result<Scene> {
    let mut frames = Vec::new();
    let single = dir.join("transforms.json");
    if dir.join("transforms_train.json").exists() {
        frames.extend(read_frames(
            &dir.join("transforms_train.json"),
            Subset::Train,
        )?);
        // The val split is not used by the few-shot protocol: not loaded.
        let test = dir.join("transforms_test.json");
        if test.exists() {
            frames.extend(read_frames(&test, Subset::Test)?);
        }
    } else {
        frames.extend(read_frames(&single, Subset::All)?);
    }
    ensure!(!frames.is_empty(), "{}: no frames", dir.display());
    let images: Vec<(PathBuf, (u32, u32), ImageF32)> = frames
        .par_iter()
        .map(|f| {
            let raw = image_io::read_rgba(&f.path)?;
            let small = image_io::downsample(&raw, factor.max(1));
            Ok((
                f.path.clone(),
                (raw.width, raw.height),
                image_io::composite(&small, background),
            ))
        })
        .collect::<Result<_>>()?;
    let pairs: Vec<(PathBuf, ImageF32)> = images
        .iter()
        .map(|(p, _, i)| (p.clone(), i.clone()))
        .collect();
    image_io::check_same_size(&pairs)?;
    let mut views = Vec::with_capacity(frames.len());
    for (f, (path, raw, img)) in frames.iter().zip(images) {
        views.push(make_view(f, &path, raw, img)?);
    }
    Ok(Scene {
        name: super::scene_name(dir),
        format: SceneFormat::Blender,
        root: dir.to_path_buf(),
        views,
        points: None,
        notes: Vec::new(),
    })
}

/// OpenGL → OpenCV: keep x, negate the y and z camera axes.
fn make_view(f: &Frame, path: &Path, raw: (u32, u32), img: ImageF32) -> Result<View> {
    let size = (img.width, img.height);
    let k = f
        .intr
        .resolve(raw, size)
        .with_context(|| path.display().to_string())?;
    let m = &f.c2w;
    let rot = [0, 1, 2].map(|i| [m[i][0], -m[i][1], -m[i][2]]);
    let (r, t) = invert_c2w(rot, [m[0][3], m[1][3], m[2][3]]);
    Ok(View {
        name: file_name(path),
        id: f.id,
        subset: f.subset,
        camera: camera_from_rt(r, t, size, k),
        image: img.data,
        mask: None,
        // NeRF's near/far for the synthetic scenes (cameras at radius ~4);
        // unknown for nerfstudio captures.
        bounds: (f.subset != Subset::All).then_some([2.0, 6.0]),
    })
}
