//! COLMAP sparse models (.bin and .txt): cameras, images, points3D.
//!
//! Layouts follow COLMAP's `read_write_model.py`. Every read is bounds
//! checked so corrupt files give errors, never panics.

use anyhow::{bail, ensure, Context, Result};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    pub model: String,
    pub width: u32,
    pub height: u32,
    pub params: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    /// World-to-camera rotation quaternion (w, x, y, z).
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct ColmapPoints {
    pub xyz: Vec<[f32; 3]>,
    /// RGB in [0, 1].
    pub rgb: Vec<[f32; 3]>,
}

/// (model name, number of parameters) by COLMAP model id.
const MODELS: [(&str, usize); 11] = [
    ("SIMPLE_PINHOLE", 3),
    ("PINHOLE", 4),
    ("SIMPLE_RADIAL", 4),
    ("RADIAL", 5),
    ("OPENCV", 8),
    ("OPENCV_FISHEYE", 8),
    ("FULL_OPENCV", 12),
    ("FOV", 5),
    ("SIMPLE_RADIAL_FISHEYE", 4),
    ("RADIAL_FISHEYE", 5),
    ("THIN_PRISM_FISHEYE", 12),
];

fn param_count(model: &str) -> Option<usize> {
    MODELS.iter().find(|(m, _)| *m == model).map(|(_, n)| *n)
}

impl ColmapCamera {
    /// Pinhole intrinsics (fx, fy, cx, cy) at the model's own resolution.
    /// Models with non-zero distortion are refused: our rasterizer is pinhole.
    pub fn pinhole(&self) -> Result<[f64; 4]> {
        let p = &self.params;
        ensure!(
            param_count(&self.model) == Some(p.len()),
            "camera {}: model {} with {} parameters",
            self.id,
            self.model,
            p.len()
        );
        let (k, dist): ([f64; 4], &[f64]) = match self.model.as_str() {
            "SIMPLE_PINHOLE" => ([p[0], p[0], p[1], p[2]], &[]),
            "PINHOLE" => ([p[0], p[1], p[2], p[3]], &[]),
            "SIMPLE_RADIAL" => ([p[0], p[0], p[1], p[2]], &p[3..4]),
            "RADIAL" => ([p[0], p[0], p[1], p[2]], &p[3..5]),
            "OPENCV" => ([p[0], p[1], p[2], p[3]], &p[4..8]),
            m => bail!(
                "camera {}: model {m} is not supported (use SIMPLE_PINHOLE, PINHOLE, \
                 or undistort with `colmap image_undistorter`)",
                self.id
            ),
        };
        if dist.iter().any(|&d| d != 0.0) {
            bail!(
                "camera {}: model {} has lens distortion {:?}; gsd renders pinhole cameras only. \
                 Undistort first: `colmap image_undistorter --image_path IMAGES --input_path \
                 sparse/0 --output_path OUT --output_type COLMAP`, then use OUT as the scene",
                self.id,
                self.model,
                dist
            );
        }
        Ok(k)
    }
}

/// Little-endian cursor with checked reads.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).context("offset overflow")?;
        let s = self.bytes.get(self.pos..end).with_context(|| {
            format!(
                "truncated at byte {} (need {n} more, file has {})",
                self.pos,
                self.bytes.len()
            )
        })?;
        self.pos = end;
        Ok(s)
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }
    /// A count read from the file, refused when the rest cannot hold it
    /// (so a corrupt count cannot trigger a huge allocation).
    fn count(&mut self, min_item_bytes: usize) -> Result<usize> {
        let n = self.u64()?;
        ensure!(
            n.saturating_mul(min_item_bytes as u64) <= self.remaining() as u64,
            "count {n} at byte {} does not fit in the file",
            self.pos - 8
        );
        Ok(n as usize)
    }
}

pub fn parse_cameras_bin(bytes: &[u8]) -> Result<Vec<ColmapCamera>> {
    let mut r = Reader { bytes, pos: 0 };
    let n = r.count(24)?;
    let mut cams = Vec::with_capacity(n);
    for _ in 0..n {
        let id = r.u32()?;
        let model_id = r.i32()?;
        let (model, np) = *usize::try_from(model_id)
            .ok()
            .and_then(|m| MODELS.get(m))
            .with_context(|| format!("camera {id}: unknown model id {model_id}"))?;
        let width = r.u64()?;
        let height = r.u64()?;
        let params = (0..np).map(|_| r.f64()).collect::<Result<Vec<_>>>()?;
        cams.push(ColmapCamera {
            id,
            model: model.to_string(),
            width: dim(width)?,
            height: dim(height)?,
            params,
        });
    }
    Ok(cams)
}

fn dim(v: u64) -> Result<u32> {
    ensure!(v > 0 && v < 1 << 20, "bad image dimension {v}");
    Ok(v as u32)
}

pub fn parse_images_bin(bytes: &[u8]) -> Result<Vec<ColmapImage>> {
    let mut r = Reader { bytes, pos: 0 };
    let n = r.count(64)?;
    let mut images = Vec::with_capacity(n);
    for _ in 0..n {
        let id = r.u32()?;
        let qvec = [r.f64()?, r.f64()?, r.f64()?, r.f64()?];
        let tvec = [r.f64()?, r.f64()?, r.f64()?];
        let camera_id = r.u32()?;
        let mut name = Vec::new();
        loop {
            match r.u8()? {
                0 => break,
                c => name.push(c),
            }
        }
        let n2d = r.count(24)?;
        r.take(n2d * 24)?; // x, y (f64) and point3D id (i64) per observation
        images.push(ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name: String::from_utf8_lossy(&name).to_string(),
        });
    }
    Ok(images)
}

pub fn parse_points3d_bin(bytes: &[u8]) -> Result<ColmapPoints> {
    let mut r = Reader { bytes, pos: 0 };
    let n = r.count(43)?;
    let mut pts = ColmapPoints::default();
    for _ in 0..n {
        let _id = r.u64()?;
        let xyz = [r.f64()? as f32, r.f64()? as f32, r.f64()? as f32];
        let rgb = [r.u8()?, r.u8()?, r.u8()?];
        let _error = r.f64()?;
        let track = r.count(8)?;
        r.take(track * 8)?; // image id (i32) and point2D index (i32) per element
        pts.xyz.push(xyz);
        pts.rgb.push(rgb.map(|c| c as f32 / 255.0));
    }
    Ok(pts)
}

/// Non-comment, non-empty lines with their 1-based line numbers.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn field<T: std::str::FromStr>(parts: &[&str], i: usize, line: usize) -> Result<T> {
    let s = parts
        .get(i)
        .with_context(|| format!("line {line}: missing field {}", i + 1))?;
    s.parse::<T>()
        .ok()
        .with_context(|| format!("line {line}: cannot parse field {} ({s:?})", i + 1))
}

pub fn parse_cameras_txt(text: &str) -> Result<Vec<ColmapCamera>> {
    let mut cams = Vec::new();
    for (ln, line) in data_lines(text) {
        let parts: Vec<&str> = line.split_whitespace().collect();
        let model = parts.get(1).context("missing model")?.to_string();
        let np = param_count(&model)
            .with_context(|| format!("line {ln}: unknown camera model {model}"))?;
        let params = (0..np)
            .map(|k| field::<f64>(&parts, 4 + k, ln))
            .collect::<Result<Vec<_>>>()?;
        cams.push(ColmapCamera {
            id: field(&parts, 0, ln)?,
            model,
            width: dim(field(&parts, 2, ln)?).with_context(|| format!("line {ln}"))?,
            height: dim(field(&parts, 3, ln)?).with_context(|| format!("line {ln}"))?,
            params,
        });
    }
    Ok(cams)
}

/// images.txt: two lines per image; the second (2D points) may be empty,
/// so lines are taken in pairs over the raw text, skipping only comments.
pub fn parse_images_txt(text: &str) -> Result<Vec<ColmapImage>> {
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.starts_with('#'))
        .collect();
    let mut images = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let (ln, line) = lines[i];
        if line.is_empty() {
            i += 1;
            continue;
        }
        let p: Vec<&str> = line.split_whitespace().collect();
        ensure!(
            p.len() >= 10,
            "line {ln}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"
        );
        images.push(ColmapImage {
            id: field(&p, 0, ln)?,
            qvec: [
                field(&p, 1, ln)?,
                field(&p, 2, ln)?,
                field(&p, 3, ln)?,
                field(&p, 4, ln)?,
            ],
            tvec: [field(&p, 5, ln)?, field(&p, 6, ln)?, field(&p, 7, ln)?],
            camera_id: field(&p, 8, ln)?,
            name: p[9..].join(" "),
        });
        i += 2; // skip the POINTS2D line
    }
    Ok(images)
}

pub fn parse_points3d_txt(text: &str) -> Result<ColmapPoints> {
    let mut pts = ColmapPoints::default();
    for (ln, line) in data_lines(text) {
        let p: Vec<&str> = line.split_whitespace().collect();
        let xyz = [field(&p, 1, ln)?, field(&p, 2, ln)?, field(&p, 3, ln)?];
        let rgb: [u8; 3] = [field(&p, 4, ln)?, field(&p, 5, ln)?, field(&p, 6, ln)?];
        pts.xyz.push(xyz);
        pts.rgb.push(rgb.map(|c| c as f32 / 255.0));
    }
    Ok(pts)
}

/// The folder holding the model: `sparse/0`, `sparse`, or the dir itself.
pub fn find_model_dir(scene_dir: &Path) -> Option<PathBuf> {
    let candidates = [
        scene_dir.join("sparse/0"),
        scene_dir.join("sparse"),
        scene_dir.to_path_buf(),
    ];
    candidates.into_iter().find(|d| {
        d.join("cameras.bin").exists()
            || d.join("cameras.txt").exists()
            || d.join("points3D.bin").exists()
            || d.join("points3D.txt").exists()
    })
}

/// Reads `NAME.bin` if present, else `NAME.txt`; `None` when neither exists.
fn read_either<T>(
    dir: &Path,
    name: &str,
    bin: fn(&[u8]) -> Result<T>,
    txt: fn(&str) -> Result<T>,
) -> Result<Option<T>> {
    let b = dir.join(format!("{name}.bin"));
    let t = dir.join(format!("{name}.txt"));
    if b.exists() {
        let bytes = std::fs::read(&b).with_context(|| format!("reading {}", b.display()))?;
        let v = bin(&bytes).with_context(|| format!("{}: corrupt COLMAP binary", b.display()))?;
        Ok(Some(v))
    } else if t.exists() {
        let text =
            std::fs::read_to_string(&t).with_context(|| format!("reading {}", t.display()))?;
        let v = txt(&text).with_context(|| format!("{}: corrupt COLMAP text", t.display()))?;
        Ok(Some(v))
    } else {
        Ok(None)
    }
}

pub fn read_cameras(dir: &Path) -> Result<Option<Vec<ColmapCamera>>> {
    read_either(dir, "cameras", parse_cameras_bin, parse_cameras_txt)
}

pub fn read_images(dir: &Path) -> Result<Option<Vec<ColmapImage>>> {
    read_either(dir, "images", parse_images_bin, parse_images_txt)
}

pub fn read_points3d(dir: &Path) -> Result<Option<ColmapPoints>> {
    read_either(dir, "points3D", parse_points3d_bin, parse_points3d_txt)
}

/// Rotation matrix (row-major) of a unit quaternion (w, x, y, z).
pub fn qvec_to_rotmat(q: [f64; 4]) -> [[f64; 3]; 3] {
    crate::splat::quat_to_rotmat(q)
}

/// Writes cameras/images/points3D in COLMAP binary (for tests and fixtures).
pub fn write_model_bin(
    cams: &[ColmapCamera],
    images: &[ColmapImage],
    pts: &ColmapPoints,
) -> Result<(Vec<u8>, Vec<u8>, Vec<u8>)> {
    let mut c = (cams.len() as u64).to_le_bytes().to_vec();
    for cam in cams {
        let model_id = MODELS
            .iter()
            .position(|(m, _)| *m == cam.model)
            .with_context(|| format!("unknown model {}", cam.model))?;
        c.extend_from_slice(&cam.id.to_le_bytes());
        c.extend_from_slice(&(model_id as i32).to_le_bytes());
        c.extend_from_slice(&(cam.width as u64).to_le_bytes());
        c.extend_from_slice(&(cam.height as u64).to_le_bytes());
        for p in &cam.params {
            c.extend_from_slice(&p.to_le_bytes());
        }
    }
    let mut im = (images.len() as u64).to_le_bytes().to_vec();
    for img in images {
        im.extend_from_slice(&img.id.to_le_bytes());
        for v in img.qvec.iter().chain(img.tvec.iter()) {
            im.extend_from_slice(&v.to_le_bytes());
        }
        im.extend_from_slice(&img.camera_id.to_le_bytes());
        im.extend_from_slice(img.name.as_bytes());
        im.push(0);
        im.extend_from_slice(&0u64.to_le_bytes());
    }
    let mut p = (pts.xyz.len() as u64).to_le_bytes().to_vec();
    for (i, (xyz, rgb)) in pts.xyz.iter().zip(&pts.rgb).enumerate() {
        p.extend_from_slice(&(i as u64 + 1).to_le_bytes());
        for v in xyz {
            p.extend_from_slice(&(*v as f64).to_le_bytes());
        }
        p.extend(rgb.iter().map(|c| (c * 255.0).round() as u8));
        p.extend_from_slice(&0.5f64.to_le_bytes());
        p.extend_from_slice(&0u64.to_le_bytes());
    }
    Ok((c, im, p))
}
