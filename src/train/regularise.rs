//! GPU kernels of the prior-free regularisers (`shaders/train/regularise.wgsl`) and their CPU
//! mirrors for tests:
//! - DropGaussian (Park et al., CVPR 2025): each training render drops each Gaussian with
//!   probability p and scales the kept ones' opacity by 1/(1 − p) (an expectation-preserving
//!   dropout), as a multiplier the rasterizer applies after the sigmoid
//!   ([`crate::render::raster::Rasterizer::forward_with_opacity_mult`]). The mask is a pure
//!   function of (seed, step, Gaussian index): nothing to checkpoint, and a resumed run draws
//!   the same masks as a straight one.
//! - Opacity decay (Binocular3DGS): opacity ← f·opacity in logit space.
//! - `add_assign`, for summing the depth and binocular losses' image gradients into the
//!   photometric one, and the shifted render's parameter gradients into the train view's.

use crate::gpu::layout::host_struct;
use crate::gpu::{dispatch, Gpu};
use wgpu::Buffer;

const WGSL: &str = include_str!("../../shaders/train/regularise.wgsl");
const SHADER: &str = "train/regularise";

/// The WGSL source of the regulariser kernels, for validation.
pub fn shader_source() -> (&'static str, &'static str) {
    (SHADER, WGSL)
}

host_struct! {
    #[repr(C)]
    #[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct Reg {
        n: u32,
        seed_lo: u32,
        seed_hi: u32,
        step: u32,
        p: f32,
        keep: f32,
        ln_f: f32,
        one_minus_f: f32,
    }
}

/// One DropGaussian draw: the run's seed, the step (1-based) and the drop probability p in
/// [0, 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DropDraw {
    pub seed: u64,
    pub step: u32,
    pub p: f32,
}

/// The three kernels.
pub struct Regularisers {
    drop_mask: wgpu::ComputePipeline,
    opacity_decay: wgpu::ComputePipeline,
    add_assign: wgpu::ComputePipeline,
}

impl Regularisers {
    pub fn new(gpu: &Gpu) -> Regularisers {
        let p = |entry| gpu.pipeline(SHADER, WGSL, entry);
        Regularisers {
            drop_mask: p("drop_mask"),
            opacity_decay: p("opacity_decay"),
            add_assign: p("add_assign"),
        }
    }

    /// Records DropGaussian's multiplier of `draw` into `mult` (`[n]` f32): 0 where
    /// [`drop_uniform`] < p, else 1/(1 − p).
    pub fn drop_mask(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        mult: &Buffer,
        n: u32,
        draw: &DropDraw,
    ) {
        let r = Reg {
            n,
            seed_lo: draw.seed as u32,
            seed_hi: (draw.seed >> 32) as u32,
            step: draw.step,
            p: draw.p,
            keep: keep_scale(draw.p),
            ..Default::default()
        };
        self.run(gpu, enc, &self.drop_mask, &r, mult, None);
    }

    /// Records opacity ← `factor`·opacity on the logits `opacities` (`[n]`); `factor` in (0, 1].
    pub fn opacity_decay(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        opacities: &Buffer,
        n: u32,
        factor: f32,
    ) {
        let f = factor as f64;
        let r = Reg {
            n,
            ln_f: f.ln() as f32,
            one_minus_f: (1.0 - f) as f32,
            ..Default::default()
        };
        self.run(gpu, enc, &self.opacity_decay, &r, opacities, None);
    }

    /// Records `dst[i] += src[i]` for i < `len`.
    pub fn add_assign(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        dst: &Buffer,
        src: &Buffer,
        len: u32,
    ) {
        let r = Reg {
            n: len,
            ..Default::default()
        };
        self.run(gpu, enc, &self.add_assign, &r, dst, Some(src));
    }

    fn run(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        pipeline: &wgpu::ComputePipeline,
        r: &Reg,
        dst: &Buffer,
        src: Option<&Buffer>,
    ) {
        if r.n == 0 {
            return;
        }
        let u = gpu.params("regularise", r);
        let mut bindings = vec![(0, u.as_entire_binding()), (1, dst.as_entire_binding())];
        if let Some(s) = src {
            bindings.push((2, s.as_entire_binding()));
        }
        dispatch(gpu, enc, pipeline, &bindings, r.n.div_ceil(256));
    }
}

/// The kept Gaussians' opacity multiplier 1/(1 − p).
pub fn keep_scale(p: f32) -> f32 {
    (1.0 / (1.0 - p as f64)) as f32
}

fn pcg(v: u32) -> u32 {
    let state = v.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

/// The uniform in [0, 1) that decides whether Gaussian `i` is dropped at `step` (the kernel's
/// `drop_uniform`, bit for bit).
pub fn drop_uniform(seed: u64, step: u32, i: u32) -> f32 {
    let mut h = pcg((seed >> 32) as u32 ^ pcg(seed as u32 ^ 0x4452_4f50));
    h = pcg(h ^ step);
    h = pcg(h ^ i);
    (h >> 8) as f32 / 16_777_216.0
}

/// The CPU mirror of [`Regularisers::drop_mask`].
pub fn drop_mask_cpu(n: u32, seed: u64, step: u32, p: f32) -> Vec<f32> {
    let keep = keep_scale(p);
    (0..n)
        .map(|i| {
            if drop_uniform(seed, step, i) < p {
                0.0
            } else {
                keep
            }
        })
        .collect()
}

/// logit(factor·sigmoid(logit)) in f64, the reference of [`Regularisers::opacity_decay`].
pub fn opacity_decay_f64(logit: f64, factor: f64) -> f64 {
    let o = factor / (1.0 + (-logit).exp());
    (o / (1.0 - o)).ln()
}
