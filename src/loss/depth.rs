//! Depth correlation loss (paper Eq. 13-14; FSGS, SparseGS): L_depth = w·(1 − PCC(d, m)),
//! the Pearson correlation of the rendered depth d and a monocular depth map m over the valid
//! pixels. PCC is invariant to the unknown scale and shift of the monocular map, which is why
//! it can use relative depth from a DPT-like model.
//!
//! Choices, both in [`DepthLossConfig`]:
//! - [`DepthSpace`]: d is either the normalised depth Σwᵢzᵢ / alpha (a depth in scene units,
//!   valid where alpha > `alpha_min`; the default) or the raw alpha-weighted Σwᵢzᵢ the
//!   rasterizer outputs (defined everywhere, but it mixes coverage into the depth: a
//!   half-transparent pixel reads as half as deep).
//! - [`MonoDepth`]: DPT predicts relative *inverse* depth (disparity). FSGS correlates the
//!   rendered depth with the DPT output directly, without inverting it: its loss is
//!   min(1 − PCC(−m, d), 1 − PCC(1/(m + 200), d)), whose first term is [`MonoDepth::Negated`]
//!   (PCC ignores any positive scale and shift of m, so only the sign matters: negated
//!   disparity, like depth, is small for near pixels).
//!   [`MonoDepth::AsGiven`] correlates with m itself (for a map that is already depth), and
//!   [`MonoDepth::Inverse`] with 1/m, the geometrically consistent reading of a disparity map.
//!   The default is `Negated`, FSGS's choice for DPT output.
//!
//! The gradient is returned with respect to the rasterizer's outputs: ∂L/∂depth `[H*W]` and
//! ∂L/∂img `[H*W*4]` with ∂L/∂alpha in channel 3 (rgb 0; all 0 with [`DepthSpace::Raw`]), for
//! the caller to add to the photometric gradients. Deterministic: fixed-order reductions, no
//! atomics. Where PCC is undefined (fewer than two valid pixels, or either map constant over
//! them) the loss and gradient are 0. Which pixels are valid is not differentiated.
//! [`depth_loss_f64`] is the CPU reference.

use super::DimsCoef;
use crate::gpu::{dispatch, Gpu};
use anyhow::{ensure, Result};
use wgpu::{BindingResource, Buffer};

const DEPTH_WGSL: &str = include_str!("../../shaders/loss/depth.wgsl");
const SHADER: &str = "loss/depth";
/// Pixels per workgroup of the reduction kernels.
const WG: u32 = 256;

/// The WGSL source of the depth loss, for validation.
pub fn shader_source() -> (&'static str, String) {
    (SHADER, DEPTH_WGSL.to_string())
}

/// Which rendered depth is correlated (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthSpace {
    /// Σwz / alpha, pixels with alpha ≤ `alpha_min` excluded.
    Normalised,
    /// Σwz as rendered.
    Raw,
}

/// How the monocular map is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MonoDepth {
    /// Correlate with the map as given (a depth map).
    AsGiven,
    /// Correlate with −m: a disparity map read as given up to its sign (FSGS with DPT).
    Negated,
    /// The map is inverse depth: correlate with 1/m (pixels with m ≤ 1e-8 excluded).
    Inverse,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthLossConfig {
    pub space: DepthSpace,
    /// Alpha threshold of [`DepthSpace::Normalised`].
    pub alpha_min: f32,
    pub mono: MonoDepth,
    /// Scales the loss and its gradient.
    pub weight: f32,
}

impl Default for DepthLossConfig {
    fn default() -> Self {
        DepthLossConfig {
            space: DepthSpace::Normalised,
            alpha_min: 0.5,
            mono: MonoDepth::Negated,
            weight: 1.0,
        }
    }
}

/// Monocular values at or below this are not inverted.
const MONO_MIN: f32 = 1e-8;

/// What one evaluation leaves on the GPU.
pub struct DepthLossOutput {
    /// `[4]` f32: loss, PCC, valid pixels, 0. Read it with [`read_depth_loss`].
    pub loss: Buffer,
    /// `[H*W]` ∂L/∂depth (the rasterizer's alpha-weighted depth).
    pub grad_depth: Buffer,
    /// `[H*W*4]` ∂L/∂img: ∂L/∂alpha in channel 3, 0 in rgb.
    pub grad_img: Buffer,
    pub width: u32,
    pub height: u32,
}

impl DepthLossOutput {
    pub fn new(gpu: &Gpu, width: u32, height: u32) -> DepthLossOutput {
        let px = width as u64 * height as u64;
        DepthLossOutput {
            loss: gpu.buffer("depth_loss", 16),
            grad_depth: gpu.buffer("depth_loss_grad_depth", 4 * px),
            grad_img: gpu.buffer("depth_loss_grad_img", 16 * px),
            width,
            height,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthLossValue {
    pub loss: f32,
    pub pcc: f32,
    /// Pixels that entered the correlation.
    pub valid: u32,
}

/// Reads the loss buffer (blocking; for logging and tests).
pub fn read_depth_loss(gpu: &Gpu, out: &DepthLossOutput) -> DepthLossValue {
    let v: Vec<f32> = gpu.read(&out.loss, 3);
    DepthLossValue {
        loss: v[0],
        pcc: v[1],
        valid: v[2] as u32,
    }
}

/// The fused depth loss: five dispatches (sums, means, centred moments, finish, gradient).
pub struct DepthLoss {
    sums: wgpu::ComputePipeline,
    means: wgpu::ComputePipeline,
    moments: wgpu::ComputePipeline,
    finish: wgpu::ComputePipeline,
    grad: wgpu::ComputePipeline,
}

impl DepthLoss {
    pub fn new(gpu: &Gpu) -> DepthLoss {
        let p = |entry| gpu.pipeline(SHADER, DEPTH_WGSL, entry);
        DepthLoss {
            sums: p("depth_sums"),
            means: p("depth_means"),
            moments: p("depth_moments"),
            finish: p("depth_finish"),
            grad: p("depth_grad"),
        }
    }

    /// Records the loss of the rendered `depth` (`[H*W]`, Σwz) and `img` (`[H*W*4]`, alpha in
    /// channel 3) against `mono` (`[H*W]`), over the pixels where `mask` (`[H*W]`, optional) is
    /// > 0.5, into `out` (sized by [`DepthLossOutput::new`]).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_backward_into(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        depth: &Buffer,
        img: &Buffer,
        mono: &Buffer,
        mask: Option<&Buffer>,
        cfg: &DepthLossConfig,
        out: &DepthLossOutput,
    ) -> Result<()> {
        let (w, h) = (out.width, out.height);
        ensure!(w > 0 && h > 0, "depth loss: empty image {w}x{h}");
        let px = w as u64 * h as u64;
        ensure!(
            depth.size() >= 4 * px && img.size() >= 16 * px && mono.size() >= 4 * px,
            "depth loss: buffers too small for {w}x{h}"
        );
        ensure!(
            mask.is_none_or(|m| m.size() >= 4 * px),
            "depth loss: mask too small for {w}x{h}"
        );
        gpu.check_binding("the depth loss gradient", 16 * px)?;
        let groups = px.div_ceil(WG as u64) as u32;
        let params = gpu.params(
            "depth_loss_params",
            &params(w, h, groups, mask.is_some(), cfg),
        );
        let partials = gpu.buffer("depth_partials", 16 * groups as u64);
        let stats = gpu.buffer("depth_stats", 32);
        let dummy;
        let mask = match mask {
            Some(m) => m,
            None => {
                dummy = gpu.buffer("depth_no_mask", 4);
                &dummy
            }
        };
        let u = params.as_entire_binding();
        let inputs = [
            (0, u.clone()),
            (1, depth.as_entire_binding()),
            (2, img.as_entire_binding()),
            (3, mono.as_entire_binding()),
            (4, mask.as_entire_binding()),
        ];
        let (part, st) = (partials.as_entire_binding(), stats.as_entire_binding());
        dispatch(
            gpu,
            enc,
            &self.sums,
            &joined(&inputs, &[(5, part.clone())]),
            groups,
        );
        dispatch(
            gpu,
            enc,
            &self.means,
            &[(0, u.clone()), (5, part.clone()), (6, st.clone())],
            1,
        );
        dispatch(
            gpu,
            enc,
            &self.moments,
            &joined(&inputs, &[(5, part.clone()), (6, st.clone())]),
            groups,
        );
        dispatch(
            gpu,
            enc,
            &self.finish,
            &[
                (0, u),
                (5, part),
                (6, st.clone()),
                (9, out.loss.as_entire_binding()),
            ],
            1,
        );
        dispatch(
            gpu,
            enc,
            &self.grad,
            &joined(
                &inputs,
                &[
                    (6, st),
                    (7, out.grad_depth.as_entire_binding()),
                    (8, out.grad_img.as_entire_binding()),
                ],
            ),
            groups,
        );
        Ok(())
    }

    /// As [`Self::forward_backward_into`], into new output buffers.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_backward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        depth: &Buffer,
        img: &Buffer,
        mono: &Buffer,
        mask: Option<&Buffer>,
        width: u32,
        height: u32,
        cfg: &DepthLossConfig,
    ) -> Result<DepthLossOutput> {
        let out = DepthLossOutput::new(gpu, width, height);
        self.forward_backward_into(gpu, enc, depth, img, mono, mask, cfg, &out)?;
        Ok(out)
    }
}

fn joined<'a>(
    a: &[(u32, BindingResource<'a>)],
    b: &[(u32, BindingResource<'a>)],
) -> Vec<(u32, BindingResource<'a>)> {
    a.iter().chain(b).cloned().collect()
}

fn params(w: u32, h: u32, groups: u32, masked: bool, cfg: &DepthLossConfig) -> DimsCoef {
    let (normalised, alpha_min) = match cfg.space {
        DepthSpace::Normalised => (1, cfg.alpha_min),
        DepthSpace::Raw => (0, 0.0),
    };
    // flag bits as in depth.wgsl
    let mono = match cfg.mono {
        MonoDepth::AsGiven => 0,
        MonoDepth::Inverse => 2,
        MonoDepth::Negated => 8,
    };
    DimsCoef {
        dims: [w, h, groups, normalised | mono | (masked as u32) << 2],
        coef: [alpha_min, cfg.weight, MONO_MIN, 0.0],
    }
}

/// The result of [`depth_loss_f64`]: loss, PCC, valid pixels and the gradients ∂L/∂depth `[H*W]` and
/// ∂L/∂alpha `[H*W]` (the latter 0 for [`DepthSpace::Raw`]). `img` is `[H*W*4]`.
pub struct DepthLossF64 {
    pub loss: f64,
    pub pcc: f64,
    pub valid: usize,
    pub grad_depth: Vec<f64>,
    pub grad_alpha: Vec<f64>,
}

/// The loss of [`DepthLoss`] in f64 on the CPU, with the same validity rules.
pub fn depth_loss_f64(
    depth: &[f64],
    img: &[f64],
    mono: &[f64],
    mask: Option<&[f64]>,
    cfg: &DepthLossConfig,
) -> DepthLossF64 {
    let px = depth.len();
    // (pixel, d, m, alpha) of each valid pixel
    let samples: Vec<(usize, f64, f64, f64)> = (0..px)
        .filter_map(|p| sample_f64(p, depth, img, mono, mask, cfg))
        .collect();
    let n = samples.len() as f64;
    let mut out = DepthLossF64 {
        loss: 0.0,
        pcc: 0.0,
        valid: samples.len(),
        grad_depth: vec![0.0; px],
        grad_alpha: vec![0.0; px],
    };
    if samples.len() < 2 {
        return out;
    }
    let mu_d = samples.iter().map(|s| s.1).sum::<f64>() / n;
    let mu_m = samples.iter().map(|s| s.2).sum::<f64>() / n;
    let (mut vd, mut vm, mut c) = (0.0, 0.0, 0.0);
    for &(_, d, m, _) in &samples {
        vd += (d - mu_d) * (d - mu_d);
        vm += (m - mu_m) * (m - mu_m);
        c += (d - mu_d) * (m - mu_m);
    }
    if vd <= 0.0 || vm <= 0.0 {
        return out;
    }
    let (ivd, ivm) = (1.0 / vd.sqrt(), 1.0 / vm.sqrt());
    let w = cfg.weight as f64;
    out.pcc = c * ivd * ivm;
    out.loss = w * (1.0 - out.pcc);
    for &(p, d, m, alpha) in &samples {
        let g = -w * ivd * ((m - mu_m) * ivm - out.pcc * (d - mu_d) * ivd);
        match cfg.space {
            DepthSpace::Normalised => {
                out.grad_depth[p] = g / alpha;
                out.grad_alpha[p] = -g * d / alpha;
            }
            DepthSpace::Raw => out.grad_depth[p] = g,
        }
    }
    out
}

fn sample_f64(
    p: usize,
    depth: &[f64],
    img: &[f64],
    mono: &[f64],
    mask: Option<&[f64]>,
    cfg: &DepthLossConfig,
) -> Option<(usize, f64, f64, f64)> {
    // NaN counts as invalid, as in the kernel's `!(x > t)`.
    if mask.is_some_and(|m| m[p].is_nan() || m[p] <= 0.5) {
        return None;
    }
    let (d, alpha) = match cfg.space {
        DepthSpace::Normalised => {
            let a = img[4 * p + 3];
            if a.is_nan() || a <= cfg.alpha_min as f64 {
                return None;
            }
            (depth[p] / a, a)
        }
        DepthSpace::Raw => (depth[p], 1.0),
    };
    let m = match cfg.mono {
        MonoDepth::AsGiven => mono[p],
        MonoDepth::Negated => -mono[p],
        MonoDepth::Inverse if mono[p] > MONO_MIN as f64 => 1.0 / mono[p],
        MonoDepth::Inverse => return None,
    };
    (d.is_finite() && m.is_finite()).then_some((p, d, m, alpha))
}
