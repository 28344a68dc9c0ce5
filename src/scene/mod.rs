//! Scene loaders, cameras, few-shot splits and initial points.
//!
//! Every loader produces the same [`Scene`]: a list of [`View`]s, each a
//! pinhole [`Camera`] in OpenCV axes with its linear RGB image (and an
//! optional object mask), plus the scene's own SfM points when it has them.

pub mod blender;
pub mod colmap;
pub mod colmap_scene;
pub mod dtu;
pub mod image_io;
pub mod init;
pub mod llff;
pub mod npy;
pub mod split;
pub mod synthetic;

pub use init::{init_splats, initial_points, points_for_init, Init, InitPoints, PointCloud};
pub use split::{make_split, Split, ViewCount};

use crate::render::camera::Camera;
use anyhow::{bail, ensure, Context, Result};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SceneFormat {
    Llff,
    /// COLMAP sparse model (Mip-NeRF360 and other captures).
    Colmap,
    Dtu,
    Blender,
    /// Built in memory (e.g. rendered from known Gaussians).
    Synthetic,
}

impl SceneFormat {
    pub fn name(self) -> &'static str {
        match self {
            SceneFormat::Llff => "LLFF",
            SceneFormat::Colmap => "COLMAP",
            SceneFormat::Dtu => "DTU",
            SceneFormat::Blender => "Blender",
            SceneFormat::Synthetic => "synthetic",
        }
    }
}

/// Which part of the dataset's own split a view came from (Blender ships
/// separate train/val/test files; the other formats are one pool).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subset {
    All,
    Train,
    Val,
    Test,
}

#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// Image file name (without folders).
    pub name: String,
    /// Index in the dataset's own numbering (DTU id, position in a Blender
    /// split file, sorted position otherwise).
    pub id: usize,
    pub subset: Subset,
    pub camera: Camera,
    /// Linear RGB in \[0, 1\], row-major \[H*W*3\] (no gamma conversion).
    pub image: Vec<f32>,
    /// Object mask \[H*W\], 1 = object, 0 = background (DTU evaluation).
    pub mask: Option<Vec<f32>>,
    /// Near/far depth bounds of this view, when known.
    pub bounds: Option<[f32; 2]>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub name: String,
    pub format: SceneFormat,
    /// Folder the scene was read from (empty for in-memory scenes).
    pub root: PathBuf,
    pub views: Vec<View>,
    /// The scene's own SfM points (seen from ALL views), when present.
    pub points: Option<PointCloud>,
    /// Things the loader did that the user should know (also printed).
    pub notes: Vec<String>,
}

impl Scene {
    /// A scene built from in-memory views (e.g. the synthetic scene).
    pub fn from_views(name: &str, format: SceneFormat, views: Vec<View>) -> Result<Scene> {
        let scene = Scene {
            name: name.to_string(),
            format,
            root: PathBuf::new(),
            views,
            points: None,
            notes: Vec::new(),
        };
        scene.validate()?;
        Ok(scene)
    }

    /// Checks image/mask sizes against the cameras and that poses are finite.
    pub fn validate(&self) -> Result<()> {
        ensure!(!self.views.is_empty(), "scene {} has no views", self.name);
        for v in &self.views {
            let c = &v.camera;
            c.validate()
                .with_context(|| format!("view {} ({})", v.id, v.name))?;
            let px = c.width as usize * c.height as usize;
            ensure!(
                v.image.len() == px * 3,
                "view {} ({}): image has {} values, expected {}x{}x3",
                v.id,
                v.name,
                v.image.len(),
                c.width,
                c.height
            );
            if let Some(m) = &v.mask {
                ensure!(
                    m.len() == px,
                    "view {} ({}): mask has {} values, expected {}x{}",
                    v.id,
                    v.name,
                    m.len(),
                    c.width,
                    c.height
                );
            }
        }
        Ok(())
    }

    /// Records a note; `load_scene` prints them.
    pub fn note(&mut self, msg: String) {
        self.notes.push(msg);
    }
}

/// How to read a scene.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadOptions {
    /// Downsampling factor (LLFF/Mip-NeRF360: images_N); `None` = the
    /// format's few-shot default (LLFF 8, COLMAP 4, DTU 4, Blender 2, synthetic 1).
    pub resolution: Option<u32>,
    /// Background that RGBA images are composited on.
    pub background: [f32; 3],
    /// Force a format instead of detecting it.
    pub format: Option<SceneFormat>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            resolution: None,
            background: [1.0; 3],
            format: None,
        }
    }
}

/// Loads a scene by bare name (under the data root) or by path.
pub fn load_scene(name_or_path: &str, opts: &LoadOptions) -> Result<Scene> {
    if is_synthetic_name(name_or_path) || opts.format == Some(SceneFormat::Synthetic) {
        return synthetic::load(synthetic_seed(name_or_path)?, opts.resolution);
    }
    let dir = resolve_scene_dir(name_or_path)?;
    let format = match opts.format {
        Some(f) => f,
        None => detect_format(&dir)?,
    };
    let mut scene = match format {
        SceneFormat::Llff => llff::load(&dir, opts.resolution.unwrap_or(8))?,
        SceneFormat::Colmap => colmap_scene::load(&dir, opts.resolution.unwrap_or(4))?,
        SceneFormat::Dtu => dtu::load(&dir, opts.resolution.unwrap_or(4))?,
        SceneFormat::Blender => blender::load(&dir, opts.resolution.unwrap_or(2), opts.background)?,
        SceneFormat::Synthetic => synthetic::load(0, opts.resolution)?,
    };
    if scene.name.is_empty() {
        scene.name = scene_name(&dir);
    }
    for n in scene.notes.clone() {
        eprintln!("note: {n}");
    }
    scene.validate()?;
    Ok(scene)
}

/// `synthetic` or `synthetic:SEED`, unless a folder of that name exists.
pub fn is_synthetic_name(name: &str) -> bool {
    (name == "synthetic" || name.starts_with("synthetic:")) && !Path::new(name).is_dir()
}

/// The seed of `synthetic:SEED` (0 for plain `synthetic`).
pub fn synthetic_seed(name: &str) -> Result<u64> {
    match name.strip_prefix("synthetic:") {
        None => Ok(0),
        Some(s) => s.parse().with_context(|| {
            format!("scene {name:?}: the seed after \"synthetic:\" must be a number")
        }),
    }
}

/// Last path component, used as the scene name (cache folder key).
pub fn scene_name(dir: &Path) -> String {
    dir.file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "scene".to_string())
}

/// The data root: `$GSD_DATA`, else `./data`.
pub fn data_root() -> PathBuf {
    std::env::var_os("GSD_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("data"))
}

/// Folder names datasets are usually unpacked under.
const DATASET_FOLDERS: [&str; 7] = [
    "nerf_llff_data",
    "llff",
    "360_v2",
    "mip360",
    "dtu",
    "nerf_synthetic",
    "blender",
];

/// A path that exists is used as is; a bare name is looked up under the
/// data root and its usual dataset folders.
pub fn resolve_scene_dir(name_or_path: &str) -> Result<PathBuf> {
    resolve_scene_dir_in(name_or_path, &data_root())
}

pub fn resolve_scene_dir_in(name_or_path: &str, root: &Path) -> Result<PathBuf> {
    let p = PathBuf::from(name_or_path);
    if p.is_dir() {
        return Ok(p);
    }
    // joining an absolute path to a root gives the path itself: there is nothing to search
    if p.is_absolute() {
        bail!("scene {name_or_path:?} not found: no such folder");
    }
    let mut tried = vec![root.join(name_or_path)];
    tried.extend(
        DATASET_FOLDERS
            .iter()
            .map(|f| root.join(f).join(name_or_path)),
    );
    if let Some(found) = tried.iter().find(|d| d.is_dir()) {
        return Ok(found.clone());
    }
    let list: Vec<String> = tried.iter().map(|d| d.display().to_string()).collect();
    bail!(
        "scene {name_or_path:?} not found: not a folder, and none of {} exists \
         (set GSD_DATA to the data root)",
        list.join(", ")
    )
}

/// Detects the format from the files present.
pub fn detect_format(dir: &Path) -> Result<SceneFormat> {
    if dir.join("cameras.npz").exists() {
        return Ok(SceneFormat::Dtu);
    }
    if dir.join("transforms_train.json").exists() || dir.join("transforms.json").exists() {
        return Ok(SceneFormat::Blender);
    }
    let model = colmap::find_model_dir(dir);
    let has_images_model = model
        .as_ref()
        .is_some_and(|m| m.join("images.bin").exists() || m.join("images.txt").exists());
    let has_poses_bounds = dir.join("poses_bounds.npy").exists();
    if has_images_model && (!has_poses_bounds || colmap_is_pinhole(model.as_deref().unwrap())) {
        // Mip-NeRF360 ships both; its undistorted COLMAP model is the reference.
        return Ok(SceneFormat::Colmap);
    }
    if has_poses_bounds {
        return Ok(SceneFormat::Llff);
    }
    bail!(
        "{}: unknown scene format (expected poses_bounds.npy, sparse/0/{{cameras,images}}.bin|txt, \
         cameras.npz, or transforms_train.json)",
        dir.display()
    )
}

/// True when every camera of the model is distortion-free.
fn colmap_is_pinhole(model_dir: &Path) -> bool {
    matches!(colmap::read_cameras(model_dir), Ok(Some(cams))
        if cams.iter().all(|c| c.pinhole().is_ok()))
}

/// Camera from a row-major world-to-camera rotation and translation.
pub fn camera_from_rt(r: [[f64; 3]; 3], t: [f64; 3], size: (u32, u32), k: [f64; 4]) -> Camera {
    let mut m = [[0.0f32; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[i][j] as f32;
        }
        m[i][3] = t[i] as f32;
    }
    m[3][3] = 1.0;
    Camera {
        width: size.0,
        height: size.1,
        fx: k[0] as f32,
        fy: k[1] as f32,
        cx: k[2] as f32,
        cy: k[3] as f32,
        world_to_camera: m,
    }
}

/// World-to-camera (R, t) of a camera-to-world rotation (columns = camera
/// axes in world) and centre: R = Cᵀ, t = −Cᵀ c.
pub fn invert_c2w(c2w_rot: [[f64; 3]; 3], center: [f64; 3]) -> ([[f64; 3]; 3], [f64; 3]) {
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = c2w_rot[j][i];
        }
    }
    let t = [0, 1, 2].map(|i| -(r[i][0] * center[0] + r[i][1] * center[1] + r[i][2] * center[2]));
    (r, t)
}

/// Summary of a scene, a split and the initial points (`gsd info --scene`).
pub fn describe(scene: &Scene, split: &Split, points: &PointCloud) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "scene: {} ({})", scene.name, scene.format.name());
    if !scene.root.as_os_str().is_empty() {
        let _ = writeln!(s, "folder: {}", scene.root.display());
    }
    let _ = writeln!(s, "images: {}", scene.views.len());
    if let Some(v) = scene.views.first() {
        let c = &v.camera;
        let _ = writeln!(s, "image size: {}x{}", c.width, c.height);
        let _ = writeln!(
            s,
            "intrinsics (first view): fx {:.3} fy {:.3} cx {:.3} cy {:.3}",
            c.fx, c.fy, c.cx, c.cy
        );
    }
    let _ = writeln!(s, "split: {}", split.label);
    let _ = writeln!(s, "train views ({}): {:?}", split.train.len(), split.train);
    let _ = writeln!(s, "test views ({}): {:?}", split.test.len(), split.test);
    let _ = writeln!(s, "initial points: {}", points.positions.len());
    let _ = writeln!(
        s,
        "scene extent (1.1 x max train camera distance from their mean): {:.4}",
        camera_extent(scene, &split.train)
    );
    match depth_bounds(scene, &split.train) {
        Some([n, f]) => {
            let _ = writeln!(s, "bounds (train views): near {n:.4} far {f:.4}");
        }
        None => {
            let _ = writeln!(s, "bounds: unknown");
        }
    }
    for n in &scene.notes {
        let _ = writeln!(s, "note: {n}");
    }
    s
}

/// 3DGS's `getNerfppNorm` radius: 1.1 × the largest distance of the given
/// cameras' centres from their mean (all views when `indices` is empty).
pub fn camera_extent(scene: &Scene, indices: &[usize]) -> f32 {
    let centers: Vec<[f32; 3]> = if indices.is_empty() {
        scene.views.iter().map(|v| v.camera.center()).collect()
    } else {
        indices
            .iter()
            .filter_map(|&i| scene.views.get(i))
            .map(|v| v.camera.center())
            .collect()
    };
    if centers.is_empty() {
        return 0.0;
    }
    let n = centers.len() as f32;
    let mean = [0, 1, 2].map(|k| centers.iter().map(|c| c[k]).sum::<f32>() / n);
    let max_d = centers
        .iter()
        .map(|c| {
            let d = [c[0] - mean[0], c[1] - mean[1], c[2] - mean[2]];
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        })
        .fold(0.0f32, f32::max);
    1.1 * max_d
}

/// Smallest near and largest far over the given views, when known.
pub fn depth_bounds(scene: &Scene, indices: &[usize]) -> Option<[f32; 2]> {
    let b: Vec<[f32; 2]> = indices
        .iter()
        .filter_map(|&i| scene.views.get(i)?.bounds)
        .collect();
    if b.is_empty() {
        return None;
    }
    let near = b.iter().map(|v| v[0]).fold(f32::INFINITY, f32::min);
    let far = b.iter().map(|v| v[1]).fold(0.0f32, f32::max);
    Some([near, far])
}
