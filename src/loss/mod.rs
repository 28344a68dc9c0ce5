//! Photometric losses and image metrics.
//!
//! Training (GPU, [`PhotometricLoss`]): L = (1−λ)·L1 + λ·(1 − SSIM), λ = 0.2 by default, where
//! L1 = mean |pred − target| over H·W·3 and SSIM is the 3DGS definition
//! (`utils/loss_utils.py::ssim`): an 11-tap Gaussian window with σ = 1.5 applied separably with
//! zero padding (torch `conv2d(padding=5)`, same-size map), μ/σ²/σxy from the filtered
//! x, y, x², y², xy (population moments), C1 = 0.01², C2 = 0.03²,
//! SSIM map = (2μxμy+C1)(2σxy+C2) / ((μx²+μy²+C1)(σx²+σy²+C2)), averaged over every pixel and
//! the three channels (no crop). The gradient is exact: the map's partials with respect to the
//! filtered moments are filtered back with the same window. [`ssim::l1_ssim_grad_f64`] is the
//! CPU f64 reference.
//!
//! Evaluation (CPU, f64): [`psnr`] and [`ssim_skimage`] (scikit-image's definition, which
//! differs from the training one at the borders: reflect padding and a 5-pixel crop).

pub mod binocular;
pub mod depth;
pub mod ssim;

pub use ssim::{psnr, ssim_3dgs, ssim_skimage};

use crate::gpu::layout::host_struct;
use crate::gpu::{dispatch, specialise, Gpu};
use anyhow::{ensure, Result};
use std::sync::Mutex;
use wgpu::Buffer;

/// The SSIM weight of the 3DGS loss.
pub const DEFAULT_LAMBDA: f32 = 0.2;

const SSIM_WGSL: &str = include_str!("../../shaders/loss/ssim.wgsl");
const SHADER: &str = "loss/ssim";

/// Outputs per invocation in the SSIM blur passes on CPU adapters (lavapipe): each
/// workgroup-memory read is a per-lane gather there, and a run of 16 reads 26 inputs per 16
/// outputs (kept in registers) instead of 11 per output. GPUs keep one output per invocation.
const CPU_RUN: u32 = 16;

/// The WGSL sources of the loss kernels as compiled, every SSIM tile and run length
/// included, for validation.
pub fn shader_sources() -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = [depth::shader_source(), binocular::shader_source()]
        .into_iter()
        .map(|(name, src)| (name.to_string(), src))
        .collect();
    for tile in [16, 8] {
        let runs = [1, 2, 4, 8, 16].into_iter().filter(|&run| run <= tile);
        v.extend(runs.map(|run| ssim_variant(run, tile)));
    }
    v
}

/// Workgroup memory of the SSIM forward (the larger kernel) with `tile`×`tile` tiles: four
/// vec4 per horizontally blurred cell plus the reduction.
fn workgroup_bytes(run: u32, tile: u32) -> u32 {
    let rows = tile + 10;
    4 * rows * tile * 16 + 8 * workgroup_size(run, tile)
}

fn workgroup_size(run: u32, tile: u32) -> u32 {
    (tile * (tile / run)).max(32)
}

/// The cache name and SSIM source with `tile`×`tile` output tiles (16 or 8) and `run`
/// outputs per invocation (a power of two dividing the tile).
fn ssim_variant(run: u32, tile: u32) -> (String, String) {
    assert!(
        matches!(tile, 8 | 16) && run.is_power_of_two() && tile.is_multiple_of(run),
        "SSIM run length {run} must be a power of two dividing the tile {tile} (8 or 16)"
    );
    let runs = tile / run;
    let rows = tile + 10;
    let src = specialise(
        SSIM_WGSL,
        &[
            ("const T", format!("{tile}u")),
            ("const S", format!("{rows}u")),
            ("const ROWS_PX", format!("{}u", rows * tile)),
            ("const L", format!("{run}u")),
            ("const RUNS", format!("{runs}u")),
            ("const ACTIVE", format!("{}u", tile * runs)),
            ("const WG", format!("{}u", workgroup_size(run, tile))),
        ],
    );
    (format!("{SHADER}_run{run}_tile{tile}"), src)
}

/// `[H*W*3]` rgb as the `[H*W*4]` layout the loss reads its target in (4th channel 0).
pub fn rgba_target(rgb: &[f32]) -> Vec<f32> {
    rgb.chunks_exact(3)
        .flat_map(|p| [p[0], p[1], p[2], 0.0])
        .collect()
}

host_struct! {
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct Params {
        dims: [u32; 4],
        coef: [f32; 4],
        win: [f32; 12],
    }
}

host_struct! {
    /// The uniform of the depth and binocular loss kernels: sizes and flags, and four constants.
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct DimsCoef {
        pub dims: [u32; 4],
        pub coef: [f32; 4],
    }
}

/// What one loss evaluation leaves on the GPU.
pub struct LossOutput {
    /// \[4\] f32: total loss, L1, SSIM, 0. Read it with [`read_loss`].
    pub loss: Buffer,
    /// \[H*W*4\] ∂L/∂pred for the rasterizer's image layout (0 in the alpha slot).
    pub grad: Buffer,
    pub width: u32,
    pub height: u32,
}

impl LossOutput {
    /// Output buffers for a `width`×`height` image (reusable across steps of that size).
    pub fn new(gpu: &Gpu, width: u32, height: u32) -> LossOutput {
        let pixels = width as u64 * height as u64;
        LossOutput {
            loss: gpu.buffer("loss", 16),
            grad: gpu.buffer("loss_grad", 16 * pixels),
            width,
            height,
        }
    }
}

/// The loss terms read back for logging.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossValue {
    /// (1−λ)·l1 + λ·(1 − ssim)
    pub loss: f32,
    pub l1: f32,
    pub ssim: f32,
}

/// Reads the loss buffer of a [`LossOutput`] (blocking; for logging, not every step).
pub fn read_loss(gpu: &Gpu, out: &LossOutput) -> LossValue {
    let v: Vec<f32> = gpu.read(&out.loss, 3);
    LossValue {
        loss: v[0],
        l1: v[1],
        ssim: v[2],
    }
}

/// The fused L1 + SSIM loss and its backward: three dispatches (moments + SSIM map + partials,
/// transpose blur into the gradient, fixed-order loss reduction). Deterministic: no atomics.
pub struct PhotometricLoss {
    /// Output tile edge of the SSIM kernels (16, or 8 on adapters with little workgroup memory).
    tile: u32,
    forward: wgpu::ComputePipeline,
    backward: wgpu::ComputePipeline,
    reduce: wgpu::ComputePipeline,
    scratch: Mutex<Option<Scratch>>,
}

/// Intermediate buffers, kept between calls of one size. Reusing them across calls recorded
/// into one encoder is safe: passes run in order, and each call's backward has read them
/// before the next call's forward writes them.
struct Scratch {
    width: u32,
    height: u32,
    partials: Buffer,
    tile_sums: Buffer,
}

impl PhotometricLoss {
    pub fn new(gpu: &Gpu) -> PhotometricLoss {
        let run = if gpu.info.device_type == "Cpu" {
            CPU_RUN
        } else {
            1
        };
        PhotometricLoss::with_run(gpu, run)
    }

    /// As [`Self::new`] with `run` outputs per invocation in the blur passes (1, 2, 4, 8 or
    /// 16); every choice gives the same per-pixel arithmetic. For tests and benchmarks.
    pub fn with_run(gpu: &Gpu, run: u32) -> PhotometricLoss {
        let tile = if workgroup_bytes(run, 16) <= gpu.info.max_workgroup_storage {
            16
        } else {
            8
        };
        PhotometricLoss::with_tile(gpu, run, tile)
    }

    /// As [`Self::with_run`] with `tile`×`tile` output tiles (16 or 8; `run` ≤ `tile`).
    pub fn with_tile(gpu: &Gpu, run: u32, tile: u32) -> PhotometricLoss {
        let run = run.min(tile);
        let (name, src) = ssim_variant(run, tile);
        PhotometricLoss {
            tile,
            forward: gpu.pipeline(&name, &src, "ssim_forward"),
            backward: gpu.pipeline(&name, &src, "ssim_backward"),
            reduce: gpu.pipeline(&name, &src, "loss_reduce"),
            scratch: Mutex::new(None),
        }
    }

    /// Records the loss of `pred` (\[H*W*4\] rgb+alpha, alpha ignored) against `target`
    /// (\[H*W*4\] rgb + an ignored channel, see [`rgba_target`]) and its gradient into new output
    /// buffers.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_backward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        pred: &Buffer,
        target: &Buffer,
        width: u32,
        height: u32,
        lambda: f32,
    ) -> Result<LossOutput> {
        let out = LossOutput::new(gpu, width, height);
        self.forward_backward_into(gpu, enc, pred, target, lambda, &out)?;
        Ok(out)
    }

    /// As [`Self::forward_backward`], writing into `out` (sized by [`LossOutput::new`]).
    pub fn forward_backward_into(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        pred: &Buffer,
        target: &Buffer,
        lambda: f32,
        out: &LossOutput,
    ) -> Result<()> {
        let (w, h) = (out.width, out.height);
        ensure!(w > 0 && h > 0, "loss: empty image {w}x{h}");
        let pixels = w as u64 * h as u64;
        ensure!(
            pred.size() >= 16 * pixels && target.size() >= 16 * pixels,
            "loss: buffers too small for {w}x{h} (pred {} B, target {} B)",
            pred.size(),
            target.size()
        );
        gpu.check_binding("the SSIM partials", 48 * pixels)?;
        gpu.check_binding("the loss gradient", 16 * pixels)?;
        let tiles_x = w.div_ceil(self.tile);
        let tiles = tiles_x * h.div_ceil(self.tile);
        let params = gpu.params("loss_params", &params(w, h, tiles_x, tiles, lambda));
        let mut scratch = self.scratch.lock().unwrap();
        if !matches!(&*scratch, Some(s) if s.width == w && s.height == h) {
            *scratch = Some(Scratch {
                width: w,
                height: h,
                partials: gpu.buffer("ssim_partials", 48 * pixels),
                tile_sums: gpu.buffer("ssim_tile_sums", 8 * tiles as u64),
            });
        }
        let Scratch {
            partials,
            tile_sums,
            ..
        } = scratch.as_ref().expect("scratch set above");

        let u = params.as_entire_binding();
        dispatch(
            gpu,
            enc,
            &self.forward,
            &[
                (0, u.clone()),
                (1, pred.as_entire_binding()),
                (2, target.as_entire_binding()),
                (3, partials.as_entire_binding()),
                (4, tile_sums.as_entire_binding()),
            ],
            tiles,
        );
        dispatch(
            gpu,
            enc,
            &self.backward,
            &[
                (0, u.clone()),
                (1, pred.as_entire_binding()),
                (2, target.as_entire_binding()),
                (5, out.grad.as_entire_binding()),
                (7, partials.as_entire_binding()),
            ],
            tiles,
        );
        dispatch(
            gpu,
            enc,
            &self.reduce,
            &[
                (0, u),
                (6, out.loss.as_entire_binding()),
                (8, tile_sums.as_entire_binding()),
            ],
            1,
        );
        Ok(())
    }
}

fn params(w: u32, h: u32, tiles_x: u32, tiles: u32, lambda: f32) -> Params {
    let mut win = [0.0f32; 12];
    for (dst, src) in win.iter_mut().zip(ssim::gaussian_window()) {
        *dst = src as f32;
    }
    Params {
        dims: [w, h, tiles_x, tiles],
        coef: [lambda, (1.0 / (3.0 * w as f64 * h as f64)) as f32, 0.0, 0.0],
        win,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(1664525).wrapping_add(1013904223);
                (s >> 8) as f32 / (1u32 << 24) as f32
            })
            .collect()
    }

    /// Every run length and tile size gives the same gradient and loss (up to rounding of the
    /// sums), on image sizes that leave partial tiles and partial runs.
    #[test]
    fn run_lengths_agree() {
        let gpu = Gpu::new(None).expect("a wgpu adapter");
        for (w, h) in [(37u32, 29u32), (16, 16), (50, 7)] {
            let px = (w * h) as usize;
            let pred = gpu.buffer_from("pred", &image(4 * px, w));
            let target = gpu.buffer_from("target", &rgba_target(&image(3 * px, h + 100)));
            let run = |r: u32, tile: u32| {
                let loss = PhotometricLoss::with_tile(&gpu, r, tile);
                let out = LossOutput::new(&gpu, w, h);
                let mut enc = gpu.device.create_command_encoder(&Default::default());
                loss.forward_backward_into(&gpu, &mut enc, &pred, &target, DEFAULT_LAMBDA, &out)
                    .unwrap();
                gpu.queue.submit(Some(enc.finish()));
                (read_loss(&gpu, &out), gpu.read::<f32>(&out.grad, 4 * px))
            };
            let (l1, g1) = run(1, 16);
            let scale = g1.iter().fold(0f32, |a, &b| a.max(b.abs()));
            for (r, tile) in [(2, 16), (4, 16), (8, 16), (16, 16), (1, 8), (8, 8)] {
                let (l, g) = run(r, tile);
                for (a, b) in [(l.loss, l1.loss), (l.l1, l1.l1), (l.ssim, l1.ssim)] {
                    assert!(
                        (a - b).abs() <= 1e-6 * b.abs(),
                        "{w}x{h} run {r} tile {tile}: {a} vs {b}"
                    );
                }
                let worst = g
                    .iter()
                    .zip(&g1)
                    .fold(0f32, |a, (x, y)| a.max((x - y).abs()));
                assert!(
                    worst <= 1e-6 * scale,
                    "{w}x{h} run {r} tile {tile}: gradient off by {worst}"
                );
            }
        }
    }
}
