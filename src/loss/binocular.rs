//! Binocular consistency loss (Binocular3DGS, Han et al., NeurIPS 2024): a self-supervised
//! geometry term that needs no network. The train camera is shifted by `b` (scene units) along
//! its own x axis; the render I_r there is warped back into the train view with the disparity
//! f_x·b / D that the train view's rendered depth D implies, and compared with the train image:
//!
//! L_bino = weight · 1/(3·W·H) · Σ_valid Σ_c |I_r(x − f_x·b/D(x, y), y)_c − I_c(x, y)|
//!
//! - D is the normalised rendered depth Σwz / alpha; pixels with alpha ≤ `alpha_min`, D ≤ 0, or
//!   a sample whose two bilinear taps are not both inside the image are invalid and add 0 (the
//!   normaliser is all H·W·3 values, so the kernel needs no reduction).
//! - A point at camera depth Z seen at x by the train camera is at x − f_x·b/Z in a camera
//!   moved by +b along its x axis (same rotation and intrinsics): the shift is horizontal, so
//!   I_r is interpolated linearly along the row.
//! - Gradients go to both renders: ∂L/∂I_r (rgb; it reaches the Gaussians through the shifted
//!   camera's backward) and, through the sampling position, ∂L/∂depth and ∂L/∂alpha of the
//!   train view (that is what constrains the geometry). The sign of 0 is 0 (L1's subgradient).
//!
//! [`binocular_loss_f64`] is the CPU reference; the GPU kernel (one invocation per row, fixed
//! order) is deterministic.

use super::DimsCoef;
use crate::gpu::{dispatch, Gpu};
use crate::render::Camera;
use anyhow::{ensure, Result};
use wgpu::Buffer;

const WGSL: &str = include_str!("../../shaders/loss/binocular.wgsl");
const SHADER: &str = "loss/binocular";

/// The WGSL source, for validation.
pub fn shader_source() -> (&'static str, String) {
    (SHADER, WGSL.to_string())
}

/// `cam` moved by `b` along its own x axis (rotation and intrinsics kept): world-to-camera
/// t' = t − b·eₓ.
pub fn shifted_camera(cam: &Camera, b: f32) -> Camera {
    let mut c = *cam;
    c.world_to_camera[0][3] -= b;
    c
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BinocularParams {
    /// f_x · b: the disparity (px) of a point at unit depth.
    pub fb: f32,
    pub weight: f32,
    pub alpha_min: f32,
}

/// What one evaluation leaves on the GPU.
pub struct BinocularOutput {
    /// `[H*W]` each pixel's share of the loss (sum it with [`read_binocular_loss`]).
    pub loss_px: Buffer,
    /// `[H*W]` ∂L/∂depth of the train view (its alpha-weighted Σwz).
    pub grad_depth: Buffer,
    /// `[H*W*4]` ∂L/∂img of the train view: ∂L/∂alpha in channel 3, 0 in rgb.
    pub grad_img: Buffer,
    /// `[H*W*4]` ∂L/∂img of the shifted render (rgb; 0 in channel 3).
    pub grad_img_shifted: Buffer,
    pub width: u32,
    pub height: u32,
}

impl BinocularOutput {
    pub fn new(gpu: &Gpu, width: u32, height: u32) -> BinocularOutput {
        let px = width as u64 * height as u64;
        BinocularOutput {
            loss_px: gpu.buffer("bino_loss_px", 4 * px),
            grad_depth: gpu.buffer("bino_grad_depth", 4 * px),
            grad_img: gpu.buffer("bino_grad_img", 16 * px),
            grad_img_shifted: gpu.buffer("bino_grad_img_shifted", 16 * px),
            width,
            height,
        }
    }
}

/// Sums the per-pixel losses (blocking; for logging and tests).
pub fn read_binocular_loss(gpu: &Gpu, out: &BinocularOutput) -> f64 {
    let px = (out.width * out.height) as usize;
    let v: Vec<f32> = gpu.read(&out.loss_px, px);
    v.iter().map(|&x| x as f64).sum()
}

pub struct BinocularLoss {
    rows: wgpu::ComputePipeline,
}

impl BinocularLoss {
    pub fn new(gpu: &Gpu) -> BinocularLoss {
        BinocularLoss {
            rows: gpu.pipeline(SHADER, WGSL, "binocular_rows"),
        }
    }

    /// Records the loss of the train view's render (`depth` `[H*W]` Σwz, `img` `[H*W*4]`) and
    /// the shifted camera's render `img_shifted` against `target` (`[H*W*4]`) into `out`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_backward_into(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        depth: &Buffer,
        img: &Buffer,
        img_shifted: &Buffer,
        target: &Buffer,
        p: &BinocularParams,
        out: &BinocularOutput,
    ) -> Result<()> {
        let (w, h) = (out.width, out.height);
        ensure!(w > 1 && h > 0, "binocular loss: image {w}x{h} is too small");
        let px = w as u64 * h as u64;
        ensure!(
            depth.size() >= 4 * px
                && img.size() >= 16 * px
                && img_shifted.size() >= 16 * px
                && target.size() >= 16 * px,
            "binocular loss: buffers too small for {w}x{h}"
        );
        gpu.check_binding("the binocular loss gradient", 16 * px)?;
        let params = DimsCoef {
            dims: [w, h, 0, 0],
            coef: [p.fb, p.weight / (3.0 * px as f32), p.alpha_min, 0.0],
        };
        let u = gpu.params("bino_params", &params);
        dispatch(
            gpu,
            enc,
            &self.rows,
            &[
                (0, u.as_entire_binding()),
                (1, depth.as_entire_binding()),
                (2, img.as_entire_binding()),
                (3, img_shifted.as_entire_binding()),
                (4, target.as_entire_binding()),
                (5, out.loss_px.as_entire_binding()),
                (6, out.grad_depth.as_entire_binding()),
                (7, out.grad_img.as_entire_binding()),
                (8, out.grad_img_shifted.as_entire_binding()),
            ],
            h.div_ceil(64),
        );
        Ok(())
    }
}

/// The result of [`binocular_loss_f64`]: the loss and its gradients with respect to the train
/// view's depth `[H*W]` and alpha `[H*W]` and the shifted render `[H*W*4]`.
pub struct BinocularF64 {
    pub loss: f64,
    pub valid: usize,
    pub grad_depth: Vec<f64>,
    pub grad_alpha: Vec<f64>,
    pub grad_img_shifted: Vec<f64>,
}

/// The loss of [`BinocularLoss`] in f64 on the CPU, with the same validity rules.
pub fn binocular_loss_f64(
    depth: &[f64],
    img: &[f64],
    img_shifted: &[f64],
    target: &[f64],
    width: usize,
    p: &BinocularParams,
) -> BinocularF64 {
    let px = depth.len();
    let k = p.weight as f64 / (3.0 * px as f64);
    let fb = p.fb as f64;
    let mut out = BinocularF64 {
        loss: 0.0,
        valid: 0,
        grad_depth: vec![0.0; px],
        grad_alpha: vec![0.0; px],
        grad_img_shifted: vec![0.0; 4 * px],
    };
    for pix in 0..px {
        let (x, row) = (pix % width, pix - pix % width);
        let a = img[4 * pix + 3];
        // NaN is invalid, as in the kernel's `a > alpha_min`
        if a.is_nan() || a <= p.alpha_min as f64 {
            continue;
        }
        let d = depth[pix] / a;
        if d.is_nan() || d <= 1e-6 {
            continue;
        }
        let xs = x as f64 - fb / d;
        let x0 = xs.floor();
        if !(x0 >= 0.0 && x0 + 1.0 <= (width - 1) as f64) {
            continue;
        }
        out.valid += 1;
        let t = xs - x0;
        let (r0, r1) = (4 * (row + x0 as usize), 4 * (row + x0 as usize + 1));
        let mut dxs = 0.0;
        for c in 0..3 {
            let (v0, v1) = (img_shifted[r0 + c], img_shifted[r1 + c]);
            let diff = (1.0 - t) * v0 + t * v1 - target[4 * pix + c];
            out.loss += k * diff.abs();
            let g = if diff > 0.0 {
                k
            } else if diff < 0.0 {
                -k
            } else {
                0.0
            };
            out.grad_img_shifted[r0 + c] += g * (1.0 - t);
            out.grad_img_shifted[r1 + c] += g * t;
            dxs += g * (v1 - v0);
        }
        let v_d = dxs * fb / (d * d);
        out.grad_depth[pix] = v_d / a;
        out.grad_alpha[pix] = -v_d * d / a;
    }
    out
}
