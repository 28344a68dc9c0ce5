//! Binocular3DGS's binocular consistency loss as an [`Objective`]: a second render, from the
//! train camera shifted along its x axis ([`crate::loss::binocular`] has the kernels).

use super::config::{Check, Range};
use super::log::LogRecord;
use super::objective::{BySize, ImageGrads, Objective, ObjectiveDef, Setup, StepCtx, StepInfo};
use super::section::{Section, SectionDef};
use crate::gpu::Gpu;
use crate::loss::binocular::{
    read_binocular_loss, shifted_camera, BinocularLoss, BinocularOutput, BinocularParams,
};
use crate::render::grads::ScratchGrads;
use crate::render::raster::{Frame, GpuGrads};
use crate::rng::Rng;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use wgpu::Buffer;

/// Its registration: the `binocular` section and [`make`].
pub const OBJECTIVE: ObjectiveDef = ObjectiveDef {
    make,
    section: Some(SectionDef::of::<BinocularConfig>()),
};

/// Binocular consistency (Binocular3DGS, Han et al. 2024; [`crate::loss::binocular`]): at
/// every step from `from_step` the train camera is moved by b = `max_shift`·extent·u (u uniform
/// in [−1, 1], seeded) along its own x axis and rendered there; that render, warped back into
/// the train view with the disparity f_x·b / D of the train view's rendered depth D, is compared
/// (L1) with the train image. Total loss += `weight`·L_bino. It costs a second render and
/// backward per step; the shifted render does not feed the densification statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BinocularConfig {
    /// λ_bino (0 = off).
    pub weight: f32,
    /// Largest shift, in units of the scene extent.
    pub max_shift: f32,
    /// First step (1-based) with the loss.
    pub from_step: u32,
    /// Pixels of the train view with alpha at or below this are left out.
    pub alpha_min: f32,
    /// Treat the shifted render as a fixed second view: no gradient (and no second backward)
    /// through it, so the loss can only act on the train view's depth and alpha.
    pub detach_shifted: bool,
}

impl Default for BinocularConfig {
    fn default() -> Self {
        BinocularConfig {
            weight: 0.0,
            max_shift: 0.2,
            from_step: 1,
            alpha_min: 0.5,
            detach_shifted: false,
        }
    }
}

impl BinocularConfig {
    /// Whether the loss acts at step `it`.
    pub fn active(&self, it: u32) -> bool {
        self.weight > 0.0 && it >= self.from_step
    }
}

impl Section for BinocularConfig {
    const KEY: &'static str = "binocular";

    fn checks(&self, iters: u32) -> Vec<Check> {
        use Range::*;
        vec![
            Check::new("binocular.weight", self.weight, AtLeast(0.0)),
            Check::new("binocular.max_shift", self.max_shift, Above(0.0)),
            Check::new(
                "binocular.from_step",
                self.from_step,
                Closed(0.0, iters as f64),
            ),
            Check::new("binocular.alpha_min", self.alpha_min, ClosedOpen(0.0, 1.0)),
        ]
    }
}

/// Binocular3DGS's consistency loss: the train view's render warped by its own depth into the
/// camera shifted by b along its x axis, against the shifted render (b drawn each step it acts,
/// from the trainer's stream).
pub struct Binocular {
    cfg: BinocularConfig,
    loss: BinocularLoss,
    out: BySize<BinocularOutput>,
    zero_depth: BySize<Buffer>,
    scratch: Option<ScratchGrads>,
    shift: f32,
    shifted: Option<Frame>,
    size: (u32, u32),
}

impl Binocular {
    pub fn new(gpu: &Gpu, cfg: &BinocularConfig) -> Binocular {
        Binocular {
            cfg: cfg.clone(),
            loss: BinocularLoss::new(gpu),
            out: BySize::default(),
            zero_depth: BySize::default(),
            scratch: None,
            shift: 0.0,
            shifted: None,
            size: (0, 0),
        }
    }
}

/// Always in the run: it is on at steps where its weight is.
pub fn make(s: &Setup) -> Result<Option<Box<dyn Objective>>> {
    let cfg = s.cfg.section::<BinocularConfig>();
    Ok(Some(Box::new(Binocular::new(s.gpu, cfg))))
}

impl Objective for Binocular {
    fn name(&self) -> &'static str {
        "binocular"
    }

    fn prepare(&mut self, info: &StepInfo, rng: &mut Rng) -> Result<bool> {
        let on = self.cfg.active(info.it);
        if on {
            self.shift = (2.0 * rng.uniform() - 1.0) * self.cfg.max_shift * info.extent;
        }
        Ok(on)
    }

    fn render(&mut self, cx: &StepCtx) -> Result<()> {
        let cam = shifted_camera(cx.cam, self.shift);
        self.shifted = Some(cx.rast.forward_with_opacity_mult(
            cx.gpu,
            cx.splats,
            &cam,
            cx.settings,
            cx.opacity_mult,
        )?);
        Ok(())
    }

    fn loss(
        &mut self,
        cx: &StepCtx,
        enc: &mut wgpu::CommandEncoder,
        grads: &mut ImageGrads,
    ) -> Result<()> {
        let out = self.out.for_view(cx, &mut self.size, BinocularOutput::new);
        let params = BinocularParams {
            fb: cx.cam.fx * self.shift,
            weight: self.cfg.weight,
            alpha_min: self.cfg.alpha_min,
        };
        let shifted = self.shifted.as_ref().expect("rendered before the loss");
        self.loss.forward_backward_into(
            cx.gpu,
            enc,
            &cx.frame.depth,
            &cx.frame.img,
            &shifted.img,
            cx.target,
            &params,
            out,
        )?;
        grads.add_img(cx, enc, &out.grad_img);
        grads.add_depth(cx, enc, &out.grad_depth);
        Ok(())
    }

    fn backward(&mut self, cx: &StepCtx, grads: &GpuGrads) -> Result<()> {
        if self.cfg.detach_shifted {
            return Ok(());
        }
        let (w, h) = self.size;
        let (Some(out), Some(fr)) = (self.out.get(w, h), self.shifted.as_ref()) else {
            return Ok(());
        };
        let px = w as u64 * h as u64;
        let gpu = cx.gpu;
        let zero = self
            .zero_depth
            .get_or_make(w, h, || gpu.buffer("zero_v_depth", 4 * px));
        ScratchGrads::for_splats(&mut self.scratch, gpu, cx.splats).backward_into(
            gpu,
            cx.rast,
            cx.splats,
            fr,
            &out.grad_img_shifted,
            zero,
            grads,
        );
        Ok(())
    }

    /// `binocular_loss`: L_bino, unweighted (`loss` includes λ_bino·L_bino).
    fn record(&self, gpu: &Gpu, r: &mut LogRecord) {
        let (w, h) = self.size;
        if let Some(out) = self.out.get(w, h) {
            let l = read_binocular_loss(gpu, out) as f32;
            r.loss += l;
            r.set("binocular_loss", l / self.cfg.weight);
        }
    }
}
