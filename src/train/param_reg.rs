//! gsplat's parameter regularisers (its trainer's `opacity_reg` and `scale_reg`, which its
//! MCMC strategy turns on) as an [`Objective`]: at every step,
//! L_reg = `opacity`·mean_i σ(o_i) + `scale`·mean_{i,k} exp(s_ik) over every Gaussian i (and
//! each of its three axes k), added to the total loss. It pulls Gaussians that the images do
//! not need toward transparency and small size, so pruning can remove them. Its gradient
//! goes straight into the parameters' gradients (no render of its own), by the tensor
//! runtime's autodiff on the parameter buffers.

use super::config::{Check, Range};
use super::log::LogRecord;
use super::objective::{Objective, ObjectiveDef, Setup, StepCtx, StepInfo};
use super::section::{Section, SectionDef};
use crate::gpu::Gpu;
use crate::nn::{Ctx, Tensor};
use crate::render::raster::{GpuGrads, GpuSplats};
use crate::rng::Rng;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Its registration: the `param_reg` section and [`make`].
pub const OBJECTIVE: ObjectiveDef = ObjectiveDef {
    make,
    section: Some(SectionDef::of::<ParamRegConfig>()),
};

/// The weights of the two terms (0 = off; gsplat's MCMC runs use 0.01 for both).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ParamRegConfig {
    /// λ of mean σ(opacity).
    pub opacity: f32,
    /// λ of mean exp(log scale).
    pub scale: f32,
}

impl Section for ParamRegConfig {
    const KEY: &'static str = "param_reg";

    fn checks(&self, _iters: u32) -> Vec<Check> {
        vec![
            Check::new("param_reg.opacity", self.opacity, Range::AtLeast(0.0)),
            Check::new("param_reg.scale", self.scale, Range::AtLeast(0.0)),
        ]
    }
}

/// In the run when either weight is above 0.
pub fn make(s: &Setup) -> Result<Option<Box<dyn Objective>>> {
    let cfg = s.cfg.section::<ParamRegConfig>().clone();
    if cfg.opacity <= 0.0 && cfg.scale <= 0.0 {
        return Ok(None);
    }
    let ctx = Ctx::new(Arc::new(s.gpu.share()));
    Ok(Some(Box::new(ParamReg {
        cfg,
        ctx,
        loss: None,
    })))
}

pub struct ParamReg {
    cfg: ParamRegConfig,
    ctx: Ctx,
    /// This step's L_reg (weighted), read back only for the log.
    loss: Option<Tensor>,
}

/// L_reg of `splats` (module docs), its gradient added into `grads`; the weighted loss, a
/// scalar tensor.
pub fn add_param_reg(
    ctx: &Ctx,
    cfg: &ParamRegConfig,
    splats: &GpuSplats,
    grads: &GpuGrads,
) -> Result<Tensor> {
    let n = splats.n as usize;
    let _g = ctx.enable_grad();
    let o = ctx
        .tensor_from_buffer(&splats.opacities, 0, &[n])?
        .with_grad();
    let s = ctx
        .tensor_from_buffer(&splats.log_scales, 0, &[n, 3])?
        .with_grad();
    let lo = ctx.scale(&ctx.mean_all(&ctx.sigmoid(&o)?)?, cfg.opacity)?;
    let ls = ctx.scale(&ctx.mean_all(&ctx.exp(&s)?)?, cfg.scale)?;
    let loss = ctx.add(&lo, &ls)?;
    let g = ctx.backward(&loss)?;
    if let Some(go) = g.get(&o) {
        ctx.add_into_buffer(go, &grads.opacities, 0)?;
    }
    if let Some(gs) = g.get(&s) {
        ctx.add_into_buffer(gs, &grads.log_scales, 0)?;
    }
    Ok(loss.detach())
}

impl Objective for ParamReg {
    fn name(&self) -> &'static str {
        "param_reg"
    }

    fn prepare(&mut self, _info: &StepInfo, _rng: &mut Rng) -> Result<bool> {
        Ok(true)
    }

    fn backward(&mut self, cx: &StepCtx, grads: &GpuGrads) -> Result<()> {
        self.loss = Some(add_param_reg(&self.ctx, &self.cfg, cx.splats, grads)?);
        Ok(())
    }

    /// `param_reg_loss`: L_reg, weighted (its share of `loss`).
    fn record(&self, _gpu: &Gpu, r: &mut LogRecord) {
        if let Some(l) = &self.loss {
            if let Ok(v) = self.ctx.scalar(l) {
                r.loss += v;
                r.set("param_reg_loss", v);
            }
        }
    }
}
