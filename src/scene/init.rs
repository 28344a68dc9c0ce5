//! Initial points (SfM from the train views, the scene's SfM, or random)
//! and the initial Gaussians built from them.

use super::{Scene, Split};
use crate::render::camera::Camera;
use crate::splat::{sh_coeffs, Splats};
use anyhow::{bail, ensure, Context, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Points with RGB colours in [0, 1].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    pub positions: Vec<[f32; 3]>,
    pub colors: Vec<[f32; 3]>,
}

/// Where the initial points come from (`--init`).
#[derive(Debug, Clone, PartialEq)]
pub enum InitPoints {
    /// `points_train_N.ply` triangulated from the N train views only,
    /// read from `cache_dir` (default ~/.cache/gsd/SCENE/).
    SfmTrain { cache_dir: Option<PathBuf> },
    /// The scene's own SfM points (they saw the test views too).
    SfmAll,
    /// Uniform in the union of the train frusta between near and far.
    Random { count: usize, seed: u64 },
}

/// The initial points a run asks for (`init` in the training config).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Init {
    /// The synthetic scene's own points; elsewhere the train-view SfM points when cached,
    /// else random points (with a note).
    #[default]
    Auto,
    SfmTrain,
    SfmAll,
    Random,
}

impl std::fmt::Display for Init {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(match self {
            Init::Auto => "auto",
            Init::SfmTrain => "sfm-train",
            Init::SfmAll => "sfm-all",
            Init::Random => "random",
        })
    }
}

/// The points of `init`, with `random_points` uniform points of `seed` where it asks for
/// (or falls back to) random ones.
pub fn points_for_init(
    scene: &Scene,
    split: &Split,
    init: Init,
    random_points: usize,
    seed: u64,
) -> Result<PointCloud> {
    let random = InitPoints::Random {
        count: random_points,
        seed,
    };
    let sfm_train = InitPoints::SfmTrain { cache_dir: None };
    match init {
        Init::Auto if scene.format == super::SceneFormat::Synthetic => scene
            .points
            .clone()
            .context("the synthetic scene has no points"),
        Init::Auto => match initial_points(scene, split, &sfm_train) {
            Ok(p) => Ok(p),
            Err(e) => {
                eprintln!(
                    "note: init auto: {} (falling back to {random_points} random points)",
                    e.to_string().lines().next().unwrap_or("")
                );
                initial_points(scene, split, &random)
            }
        },
        Init::SfmTrain => initial_points(scene, split, &sfm_train),
        Init::SfmAll => initial_points(scene, split, &InitPoints::SfmAll),
        Init::Random => initial_points(scene, split, &random),
    }
}

/// 3DGS's SH band-0 constant.
pub const SH_C0: f32 = 0.282_094_8;

pub fn initial_points(scene: &Scene, split: &Split, init: &InitPoints) -> Result<PointCloud> {
    match init {
        InitPoints::SfmTrain { cache_dir } => {
            let dir = cache_dir
                .clone()
                .unwrap_or_else(|| default_cache_dir(&scene.name));
            let path = dir.join(format!("points_train_{}.ply", split.train.len()));
            if !path.exists() {
                // One line: `init auto` prints the first line of this error before falling back
                // to random points, and the command must survive whole.
                bail!(
                    "{} is missing: make the SfM points of the {n} train views with \
                     `scripts/triangulate_train_views.sh {} {n} {}` (needs colmap: apt-get \
                     install -y colmap); with random points (--init random) results will \
                     differ from the paper's tables",
                    path.display(),
                    scene.root.display(),
                    dir.display(),
                    n = split.train.len(),
                );
            }
            read_points_ply(&path)
        }
        InitPoints::SfmAll => {
            let pts = scene.points.clone().with_context(|| {
                format!("scene {} has no SfM points (sparse/0/points3D)", scene.name)
            })?;
            if split.train.len() + split.test.len() < scene.views.len() {
                eprintln!(
                    "WARNING: --init sfm-all uses SfM points triangulated from ALL {} views, \
                     test views included: few-shot results with it are not comparable \
                     (use --init sfm-train)",
                    scene.views.len()
                );
            }
            Ok(pts)
        }
        InitPoints::Random { count, seed } => random_in_frusta(scene, &split.train, *count, *seed),
    }
}

/// ~/.cache/gsd/SCENE/
pub fn default_cache_dir(scene_name: &str) -> PathBuf {
    let home = std::env::var_os("HOME")
        .map(PathBuf::from)
        .unwrap_or_default();
    home.join(".cache/gsd").join(scene_name)
}

pub use crate::rng::Rng;

/// A train frustum between near and far.
struct Frustum {
    cam: Camera,
    near: f64,
    far: f64,
    volume: f64,
}

impl Frustum {
    fn contains(&self, p: [f64; 3]) -> bool {
        let m = &self.cam.world_to_camera;
        let x = [0, 1, 2].map(|i| {
            m[i][0] as f64 * p[0] + m[i][1] as f64 * p[1] + m[i][2] as f64 * p[2] + m[i][3] as f64
        });
        if x[2] < self.near || x[2] > self.far {
            return false;
        }
        let c = &self.cam;
        let u = c.fx as f64 * x[0] / x[2] + c.cx as f64;
        let v = c.fy as f64 * x[1] / x[2] + c.cy as f64;
        (0.0..=c.width as f64).contains(&u) && (0.0..=c.height as f64).contains(&v)
    }

    /// Uniform in the frustum: depth with density ∝ z², pixel uniform.
    fn sample(&self, rng: &mut Rng) -> [f64; 3] {
        let (n3, f3) = (self.near.powi(3), self.far.powi(3));
        let z = (n3 + rng.uniform_f64() * (f3 - n3)).cbrt();
        let c = &self.cam;
        let u = rng.uniform_f64() * c.width as f64;
        let v = rng.uniform_f64() * c.height as f64;
        let xc = [
            (u - c.cx as f64) / c.fx as f64 * z,
            (v - c.cy as f64) / c.fy as f64 * z,
            z,
        ];
        let m = &c.world_to_camera;
        let d = [0, 1, 2].map(|i| xc[i] - m[i][3] as f64);
        // world = Rᵀ (x − t)
        [0, 1, 2].map(|j| (0..3).map(|i| m[i][j] as f64 * d[i]).sum())
    }
}

/// Uniform points in the union of the train frusta: a frustum is picked by
/// volume, a point drawn in it, and kept with probability 1/(number of
/// frusta containing it), which makes the density flat over the union.
pub fn random_in_frusta(
    scene: &Scene,
    train: &[usize],
    count: usize,
    seed: u64,
) -> Result<PointCloud> {
    ensure!(!train.is_empty(), "random init needs train views");
    let frusta: Vec<Frustum> = train
        .iter()
        .map(|&i| {
            let v = &scene.views[i];
            let [near, far] = v.bounds.with_context(|| {
                format!("view {} has no near/far bounds for random init", v.name)
            })?;
            ensure!(
                near > 0.0 && far > near,
                "view {}: bad bounds {near}..{far}",
                v.name
            );
            let c = v.camera;
            let (n, f) = (near as f64, far as f64);
            let area = (c.width as f64 / c.fx as f64) * (c.height as f64 / c.fy as f64);
            Ok(Frustum {
                cam: c,
                near: n,
                far: f,
                volume: area * (f.powi(3) - n.powi(3)) / 3.0,
            })
        })
        .collect::<Result<_>>()?;
    let total: f64 = frusta.iter().map(|f| f.volume).sum();
    let mut rng = Rng::new(seed);
    let mut pts = PointCloud::default();
    let mut tries = 0usize;
    while pts.positions.len() < count {
        tries += 1;
        ensure!(
            tries < count.saturating_mul(1000).max(1000),
            "random init: rejection sampling does not converge"
        );
        let mut pick = rng.uniform_f64() * total;
        let f = frusta
            .iter()
            .find(|f| {
                pick -= f.volume;
                pick < 0.0
            })
            .unwrap_or(&frusta[frusta.len() - 1]);
        let p = f.sample(&mut rng);
        let inside = frusta.iter().filter(|g| g.contains(p)).count().max(1);
        if rng.uniform_f64() * inside as f64 >= 1.0 {
            continue;
        }
        pts.positions.push(p.map(|v| v as f32));
        // 3DGS's random init: grey with a little noise.
        pts.colors
            .push([0, 1, 2].map(|_| 0.5 + (rng.uniform_f64() as f32 - 0.5) * 0.02));
    }
    Ok(pts)
}

/// Initial Gaussians as 3DGS makes them: scale = sqrt(mean squared
/// distance to the 3 nearest neighbours) (log, clamped away from 0),
/// colour in SH DC, opacity 0.1, identity rotation.
pub fn init_splats(points: &[[f32; 3]], colors: &[[f32; 3]], sh_degree: u32) -> Splats {
    let n = points.len();
    let k = sh_coeffs(sh_degree.min(3));
    let d2 = mean_sq_dist_3nn(points);
    let mut sh = vec![0.0f32; n * k * 3];
    for i in 0..n {
        let c = colors.get(i).copied().unwrap_or([0.5; 3]);
        for ch in 0..3 {
            sh[i * k * 3 + ch] = (c[ch] - 0.5) / SH_C0;
        }
    }
    let opacity_logit = (0.1f32 / 0.9).ln();
    Splats {
        means: points.iter().flatten().copied().collect(),
        log_scales: d2
            .iter()
            .flat_map(|&d| [0.5 * d.max(1e-7).ln(); 3])
            .collect(),
        quats: (0..n).flat_map(|_| [1.0, 0.0, 0.0, 0.0]).collect(),
        opacities: vec![opacity_logit; n],
        sh,
        sh_degree: sh_degree.min(3),
    }
}

/// Mean squared distance to the 3 nearest other points (3DGS's distCUDA2).
pub fn mean_sq_dist_3nn(points: &[[f32; 3]]) -> Vec<f32> {
    let tree = KdTree::build(points);
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            let best = tree.nearest3(i);
            let found: Vec<f32> = best
                .iter()
                .filter(|b| b.1 != u32::MAX)
                .map(|b| b.0)
                .collect();
            if found.is_empty() {
                1.0 // a lone point: any positive scale will do
            } else {
                found.iter().sum::<f32>() / found.len() as f32
            }
        })
        .collect()
}

/// Implicit balanced k-d tree: the node over idx[lo..hi] stores its median
/// at (lo+hi)/2, split along axis depth % 3.
struct KdTree<'a> {
    pts: &'a [[f32; 3]],
    idx: Vec<u32>,
}

impl<'a> KdTree<'a> {
    fn build(pts: &'a [[f32; 3]]) -> KdTree<'a> {
        let mut idx: Vec<u32> = (0..pts.len() as u32).collect();
        build_rec(pts, &mut idx, 0);
        KdTree { pts, idx }
    }

    /// Three nearest (squared distance, index) of point `q`, excluding itself.
    fn nearest3(&self, q: usize) -> [(f32, u32); 3] {
        let mut best = [(f32::INFINITY, u32::MAX); 3];
        self.search(0, self.idx.len(), 0, q, &mut best);
        best
    }

    fn search(&self, lo: usize, hi: usize, depth: usize, q: usize, best: &mut [(f32, u32); 3]) {
        if lo >= hi {
            return;
        }
        let mid = (lo + hi) / 2;
        let pi = self.idx[mid];
        let (p, qp) = (self.pts[pi as usize], self.pts[q]);
        if pi as usize != q {
            let d = (p[0] - qp[0]).powi(2) + (p[1] - qp[1]).powi(2) + (p[2] - qp[2]).powi(2);
            insert(best, (d, pi));
        }
        let axis = depth % 3;
        let diff = qp[axis] - p[axis];
        let (first, second) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(first.0, first.1, depth + 1, q, best);
        if diff * diff < best[2].0 {
            self.search(second.0, second.1, depth + 1, q, best);
        }
    }
}

fn build_rec(pts: &[[f32; 3]], idx: &mut [u32], depth: usize) {
    if idx.len() <= 1 {
        return;
    }
    let axis = depth % 3;
    let mid = idx.len() / 2;
    idx.select_nth_unstable_by(mid, |&a, &b| {
        pts[a as usize][axis].total_cmp(&pts[b as usize][axis])
    });
    let (left, right) = idx.split_at_mut(mid);
    build_rec(pts, left, depth + 1);
    build_rec(pts, &mut right[1..], depth + 1);
}

/// Keeps `best` sorted ascending by distance.
fn insert(best: &mut [(f32, u32); 3], cand: (f32, u32)) {
    if cand.0.is_nan() || cand.0 >= best[2].0 {
        return;
    }
    best[2] = cand;
    for i in (1..3).rev() {
        if best[i].0 < best[i - 1].0 {
            best.swap(i, i - 1);
        }
    }
}

/// Writes `x y z red green blue` ASCII PLY (colours as 0..255 bytes).
pub fn write_points_ply(path: &Path, pts: &PointCloud) -> Result<()> {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = write!(
        s,
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\n\
         property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
         end_header\n",
        pts.positions.len()
    );
    for (p, c) in pts.positions.iter().zip(&pts.colors) {
        let c = c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
        let _ = writeln!(s, "{} {} {} {} {} {}", p[0], p[1], p[2], c[0], c[1], c[2]);
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// Reads x, y, z and red, green, blue of the first element of a PLY
/// (ascii or binary_little_endian; float/double/uchar/… scalar properties).
pub fn read_points_ply(path: &Path) -> Result<PointCloud> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    parse_points_ply(&bytes).with_context(|| format!("{}: not a valid point PLY", path.display()))
}

pub fn parse_points_ply(bytes: &[u8]) -> Result<PointCloud> {
    let end = find_subslice(bytes, b"end_header\n").context("no end_header")? + 11;
    let header = std::str::from_utf8(&bytes[..end]).context("header is not text")?;
    let mut lines = header.lines();
    ensure!(lines.next() == Some("ply"), "missing 'ply' magic");
    let mut format = "";
    let mut count = None;
    let mut props: Vec<(String, String)> = Vec::new();
    let mut in_first = false;
    for line in lines {
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            ["format", f, ..] => format = f,
            ["element", _, n] if count.is_none() => {
                count = Some(n.parse::<usize>().context("bad element count")?);
                in_first = true;
            }
            ["element", ..] => in_first = false,
            ["property", "list", ..] if in_first => bail!("list properties are not supported"),
            ["property", t, name] if in_first => props.push((t.to_string(), name.to_string())),
            _ => {}
        }
    }
    let count = count.context("no element")?;
    let col = |n: &str| props.iter().position(|(_, p)| p == n);
    let xyz = ["x", "y", "z"].map(col);
    let rgb = ["red", "green", "blue"].map(col);
    ensure!(xyz.iter().all(Option::is_some), "no x, y, z properties");
    let rows = match format {
        "ascii" => ascii_rows(&bytes[end..], count, props.len())?,
        "binary_little_endian" => binary_rows(&bytes[end..], count, &props)?,
        f => bail!("unsupported PLY format {f:?}"),
    };
    let mut pts = PointCloud::default();
    for row in rows {
        let p = xyz.map(|c| row[c.unwrap()] as f32);
        ensure!(p.iter().all(|v| v.is_finite()), "non-finite point");
        pts.positions.push(p);
        let c = rgb.map(|c| match c {
            Some(k) if props[k].0.contains("char") || props[k].0.contains("int8") => {
                row[k] as f32 / 255.0
            }
            Some(k) => row[k] as f32,
            None => 0.5,
        });
        pts.colors.push(c);
    }
    Ok(pts)
}

fn find_subslice(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

fn ascii_rows(body: &[u8], count: usize, nprops: usize) -> Result<Vec<Vec<f64>>> {
    let text = std::str::from_utf8(body).context("body is not text")?;
    let mut rows = Vec::with_capacity(count.min(text.len() / 2));
    for (i, line) in text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .take(count)
        .enumerate()
    {
        let row: Vec<f64> = line
            .split_whitespace()
            .map(|v| v.parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("vertex {i}: bad number"))?;
        ensure!(row.len() >= nprops, "vertex {i}: {} values", row.len());
        rows.push(row);
    }
    ensure!(
        rows.len() == count,
        "{} vertices, header says {count}",
        rows.len()
    );
    Ok(rows)
}

fn binary_rows(body: &[u8], count: usize, props: &[(String, String)]) -> Result<Vec<Vec<f64>>> {
    let sizes: Vec<usize> = props
        .iter()
        .map(|(t, _)| match t.as_str() {
            "char" | "uchar" | "int8" | "uint8" => Ok(1),
            "short" | "ushort" | "int16" | "uint16" => Ok(2),
            "int" | "uint" | "float" | "int32" | "uint32" | "float32" => Ok(4),
            "double" | "float64" => Ok(8),
            t => bail!("unknown property type {t}"),
        })
        .collect::<Result<_>>()?;
    let stride: usize = sizes.iter().sum();
    ensure!(
        body.len() >= count.saturating_mul(stride),
        "truncated: {} bytes for {count} vertices of {stride}",
        body.len()
    );
    let rows = body
        .chunks_exact(stride.max(1))
        .take(count)
        .map(|rec| {
            let mut off = 0;
            props
                .iter()
                .zip(&sizes)
                .map(|((t, _), &s)| {
                    let b = &rec[off..off + s];
                    off += s;
                    scalar(t, b)
                })
                .collect()
        })
        .collect();
    Ok(rows)
}

fn scalar(t: &str, b: &[u8]) -> f64 {
    match t {
        "char" | "int8" => b[0] as i8 as f64,
        "uchar" | "uint8" => b[0] as f64,
        "short" | "int16" => i16::from_le_bytes([b[0], b[1]]) as f64,
        "ushort" | "uint16" => u16::from_le_bytes([b[0], b[1]]) as f64,
        "int" | "int32" => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        "uint" | "uint32" => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        "float" | "float32" => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        _ => f64::from_le_bytes(b.try_into().unwrap_or([0; 8])),
    }
}
