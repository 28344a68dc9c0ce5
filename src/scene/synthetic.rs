//! A procedural scene that needs no files (`--scene synthetic`): ground-truth Gaussians (a
//! checkered backdrop, a striped sphere, a box with coloured faces and a ring) rendered by our
//! own rasterizer from a forward-facing 6×4 rig. Deterministic for a seed, so tests and a fresh
//! machine can train and evaluate end to end, and the depth is known exactly.

use super::{PointCloud, Scene, SceneFormat, Subset, View};
use crate::gpu::Gpu;
use crate::render::camera::Camera;
use crate::render::path::look_at;
use crate::render::raster::{GpuSplats, Rasterizer};
use crate::render::RenderSettings;
use crate::rng::Rng;
use crate::splat::Splats;
use anyhow::{Context, Result};

pub const WIDTH: u32 = 256;
pub const HEIGHT: u32 = 192;
/// Rig: COLS × ROWS cameras on the z = 0 plane, all aimed at [`TARGET`].
pub const COLS: usize = 6;
pub const ROWS: usize = 4;
pub const TARGET: [f32; 3] = [0.0, 0.0, 4.0];
/// Near/far of every view (the backdrop is at z = 5).
pub const BOUNDS: [f32; 2] = [2.0, 6.0];

const SH_C0: f32 = 0.282_094_8;
const OPACITY: f32 = 0.97;
/// Depth step between light and dark backdrop cells (see [`backdrop`]).
const RELIEF: f32 = 0.1;
/// The backdrop's Gaussians come first in [`ground_truth`].
pub const BACKDROP_GAUSSIANS: usize = 48 * 36;

/// The rig's cameras, row by row (left to right, top to bottom).
pub fn cameras() -> Vec<Camera> {
    rig(WIDTH, HEIGHT)
}

/// The rig's cameras at 1/`resolution` of [`WIDTH`] × [`HEIGHT`]; an error names the factors
/// that divide both.
pub fn cameras_at(resolution: u32) -> Result<Vec<Camera>> {
    if resolution == 0 || !WIDTH.is_multiple_of(resolution) || !HEIGHT.is_multiple_of(resolution) {
        anyhow::bail!(
            "scene synthetic: resolution {resolution} must divide its {WIDTH}×{HEIGHT} images \
             (1, 2, 4, 8, 16, 32 or 64)"
        );
    }
    Ok(rig(WIDTH / resolution, HEIGHT / resolution))
}

fn rig(width: u32, height: u32) -> Vec<Camera> {
    let f = 0.5 * width as f32 / 32f32.to_radians().tan();
    let mut cams = Vec::with_capacity(COLS * ROWS);
    for r in 0..ROWS {
        for c in 0..COLS {
            let x = -0.5 + c as f32 / (COLS - 1) as f32;
            let y = -0.3 + 0.6 * r as f32 / (ROWS - 1) as f32;
            let mut cam = look_at([x, y, 0.0], TARGET, [0.0, 1.0, 0.0]);
            cam.width = width;
            cam.height = height;
            cam.fx = f;
            cam.fy = f;
            cam.cx = 0.5 * width as f32;
            cam.cy = 0.5 * height as f32;
            cams.push(cam);
        }
    }
    cams
}

/// The ground-truth Gaussians (SH degree 0) for `seed` (jitter of positions and colours).
pub fn ground_truth(seed: u64) -> Splats {
    let mut rng = Rng::new(seed);
    let mut s = Splats::default();
    backdrop(&mut s, &mut rng);
    sphere(&mut s, &mut rng, [-0.9, 0.15, 3.2], 0.55);
    cube(&mut s, &mut rng, [0.95, 0.3, 3.6], 0.4);
    ring(&mut s, &mut rng, [0.1, -0.75, 2.7], 0.45, 0.1);
    s
}

fn push(s: &mut Splats, mean: [f32; 3], scale: [f32; 3], quat: [f32; 4], rgb: [f32; 3]) {
    s.means.extend_from_slice(&mean);
    s.log_scales.extend(scale.iter().map(|v| v.ln()));
    s.quats.extend_from_slice(&quat);
    s.opacities.push((OPACITY / (1.0 - OPACITY)).ln());
    s.sh.extend(rgb.iter().map(|c| (c.clamp(0.0, 1.0) - 0.5) / SH_C0));
}

fn jitter(rng: &mut Rng, c: [f32; 3], amount: f32) -> [f32; 3] {
    c.map(|v| v + amount * (rng.uniform() - 0.5))
}

/// A checkerboard with a colour gradient at z = 5, filling every view. The light cells stand
/// [`RELIEF`] behind the dark ones. A flat board made the ground truth unrecoverable: its
/// neighbouring Gaussians overlap at opacity 0.97, so where two cells meet the colour is that of
/// whichever splat sorts first, and on a plane seen almost head-on that order follows the
/// camera's tilt, not the geometry. Moving the backdrop's means by ±0.005 in depth (a quarter of
/// its own thickness) changed the central views to 28 dB, and trained models stopped at 29–30
/// dB there even with the right depth. With the relief the cell edges sort by depth in every rig
/// view (the test `ground_truth_is_robust_to_tiny_depth_changes`).
fn backdrop(s: &mut Splats, rng: &mut Rng) {
    let (nx, ny) = (48usize, 36usize);
    let (hx, hy, z) = (3.6f32, 2.7f32, 5.0f32);
    let step = 2.0 * hx / nx as f32;
    for j in 0..ny {
        for i in 0..nx {
            let x = -hx + (i as f32 + 0.5) * step;
            let y = -hy + (j as f32 + 0.5) * step;
            let check = ((i / 4) + (j / 4)) % 2 == 0;
            let u = i as f32 / nx as f32;
            let v = j as f32 / ny as f32;
            let base = if check {
                [0.85, 0.8 - 0.4 * v, 0.3 + 0.5 * u]
            } else {
                [0.15 + 0.3 * u, 0.25, 0.45 - 0.3 * v]
            };
            let relief = if check { RELIEF } else { 0.0 };
            let m = [x + 0.1 * step * (rng.uniform() - 0.5), y, z + relief];
            push(
                s,
                m,
                [0.6 * step, 0.6 * step, 0.02],
                [1.0, 0.0, 0.0, 0.0],
                jitter(rng, base, 0.06),
            );
        }
    }
}

/// Fibonacci-sphere surface Gaussians with latitude stripes.
fn sphere(s: &mut Splats, rng: &mut Rng, c: [f32; 3], r: f32) {
    let n = 700;
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    for k in 0..n {
        let y = 1.0 - 2.0 * (k as f32 + 0.5) / n as f32;
        let rad = (1.0 - y * y).sqrt();
        let th = golden * k as f32;
        let d = [rad * th.cos(), y, rad * th.sin()];
        let stripe = ((y + 1.0) * 4.0) as i32 % 2 == 0;
        let rgb = if stripe {
            [0.9, 0.2, 0.15]
        } else {
            [0.95, 0.9, 0.85]
        };
        push(
            s,
            [c[0] + r * d[0], c[1] + r * d[1], c[2] + r * d[2]],
            [0.05, 0.05, 0.05],
            [1.0, 0.0, 0.0, 0.0],
            jitter(rng, rgb, 0.05),
        );
    }
}

/// An axis-aligned cube, one colour per face, a darker grid line pattern.
fn cube(s: &mut Splats, rng: &mut Rng, c: [f32; 3], h: f32) {
    let colors = [
        [0.2, 0.7, 0.3],
        [0.2, 0.4, 0.9],
        [0.95, 0.75, 0.1],
        [0.6, 0.2, 0.7],
        [0.1, 0.75, 0.8],
        [0.9, 0.45, 0.1],
    ];
    let g = 10usize;
    let step = 2.0 * h / g as f32;
    for (face, col) in colors.iter().enumerate() {
        let axis = face / 2;
        let sign = if face % 2 == 0 { -1.0 } else { 1.0 };
        for a in 0..g {
            for b in 0..g {
                let u = -h + (a as f32 + 0.5) * step;
                let v = -h + (b as f32 + 0.5) * step;
                let mut p = [0.0f32; 3];
                p[axis] = sign * h;
                p[(axis + 1) % 3] = u;
                p[(axis + 2) % 3] = v;
                let mut sc = [0.6 * step; 3];
                sc[axis] = 0.01;
                let dark = a % 5 == 0 || b % 5 == 0;
                let rgb = col.map(|x| if dark { 0.4 * x } else { x });
                push(
                    s,
                    [c[0] + p[0], c[1] + p[1], c[2] + p[2]],
                    sc,
                    [1.0, 0.0, 0.0, 0.0],
                    jitter(rng, rgb, 0.04),
                );
            }
        }
    }
}

/// A ring (torus) facing the rig, hue by angle.
fn ring(s: &mut Splats, rng: &mut Rng, c: [f32; 3], big: f32, small: f32) {
    let (nu, nv) = (60usize, 6usize);
    for i in 0..nu {
        let u = i as f32 / nu as f32 * std::f32::consts::TAU;
        for j in 0..nv {
            let v = j as f32 / nv as f32 * std::f32::consts::TAU;
            let rr = big + small * v.cos();
            let p = [rr * u.cos(), rr * u.sin(), small * v.sin()];
            let rgb = [
                0.5 + 0.5 * u.cos(),
                0.5 + 0.5 * (u + 2.1).cos(),
                0.5 + 0.5 * (u + 4.2).cos(),
            ];
            push(
                s,
                [c[0] + p[0], c[1] + p[1], c[2] + p[2]],
                [0.04, 0.04, 0.04],
                [1.0, 0.0, 0.0, 0.0],
                jitter(rng, rgb, 0.03),
            );
        }
    }
}

/// Builds the scene on `gpu`: renders every rig view of the ground truth; the scene's points
/// are a noisy subsample (every 3rd Gaussian, σ = 0.03) of the ground-truth means.
pub fn build(gpu: &Gpu, seed: u64) -> Result<Scene> {
    build_at(gpu, seed, 1)
}

/// [`build`] at 1/`resolution` of the full size (`resolution` in the config): the ground
/// truth rendered at that size (a procedural scene has no larger image to downsample).
pub fn build_at(gpu: &Gpu, seed: u64, resolution: u32) -> Result<Scene> {
    let gt = ground_truth(seed);
    let cams = cameras_at(resolution)?;
    let images = render_cameras(gpu, &gt, &cams).context("rendering the synthetic ground truth")?;
    let views = cams
        .into_iter()
        .zip(images)
        .enumerate()
        .map(|(id, (camera, image))| View {
            name: format!("synthetic_{id:02}"),
            id,
            subset: Subset::All,
            camera,
            image,
            mask: None,
            bounds: Some(BOUNDS),
        })
        .collect();
    let mut scene = Scene::from_views("synthetic", SceneFormat::Synthetic, views)?;
    scene.points = Some(noisy_points(&gt, seed));
    Ok(scene)
}

/// RGB renders (row-major, H·W·3) of `splats` from every rig camera, as the ground truth is
/// rendered (SH degree 0, black background).
pub fn render_rig(gpu: &Gpu, splats: &Splats) -> Result<Vec<Vec<f32>>> {
    render_cameras(gpu, splats, &cameras())
}

fn render_cameras(gpu: &Gpu, splats: &Splats, cams: &[Camera]) -> Result<Vec<Vec<f32>>> {
    let rast = Rasterizer::new(gpu);
    let gs = GpuSplats::upload(gpu, splats)?;
    let settings = RenderSettings {
        sh_degree: 0,
        ..Default::default()
    };
    cams.iter()
        .map(|cam| {
            let frame = rast.forward(gpu, &gs, cam, &settings)?;
            let px = (cam.width * cam.height) as usize;
            let rgba: Vec<f32> = gpu.read(&frame.img, 4 * px);
            Ok(rgba
                .chunks_exact(4)
                .flat_map(|p| [p[0], p[1], p[2]])
                .collect())
        })
        .collect()
}

/// Every 3rd ground-truth mean with Gaussian noise, colours from the DC term.
pub fn noisy_points(gt: &Splats, seed: u64) -> PointCloud {
    let mut rng = Rng::new(seed ^ 0x5eed_0f90_15ed);
    let mut pts = PointCloud::default();
    for i in (0..gt.len()).step_by(3) {
        let m = &gt.means[3 * i..3 * i + 3];
        pts.positions
            .push([0, 1, 2].map(|k| m[k] + 0.03 * rng.normal()));
        let sh = &gt.sh[3 * i..3 * i + 3];
        pts.colors
            .push([0, 1, 2].map(|k| (0.5 + SH_C0 * sh[k]).clamp(0.0, 1.0)));
    }
    pts
}

/// Ground-truth camera depth of a view (\[H*W\], 0 where nothing is hit).
pub fn render_depth(gpu: &Gpu, seed: u64, cam: &Camera) -> Result<Vec<f32>> {
    let gs = GpuSplats::upload(gpu, &ground_truth(seed))?;
    let settings = RenderSettings {
        sh_degree: 0,
        ..Default::default()
    };
    let frame = Rasterizer::new(gpu).forward(gpu, &gs, cam, &settings)?;
    let px = (cam.width * cam.height) as usize;
    let rgba: Vec<f32> = gpu.read(&frame.img, 4 * px);
    let depth: Vec<f32> = gpu.read(&frame.depth, px);
    Ok(depth
        .iter()
        .zip(rgba.chunks_exact(4))
        .map(|(&z, p)| if p[3] > 1e-3 { z / p[3] } else { 0.0 })
        .collect())
}

/// `gsd ... --scene synthetic` without a GPU at hand: opens one (GSD_ADAPTER honoured);
/// `resolution` as in [`build_at`] (`None`: full size).
pub fn load(seed: u64, resolution: Option<u32>) -> Result<Scene> {
    let gpu = Gpu::new(None)?;
    build_at(&gpu, seed, resolution.unwrap_or(1))
}
