//! The prior-free objectives of the training step ([`super::objective`]) that the trainer's
//! own config fields set: 3DGS's photometric loss and the depth correlation loss against
//! monocular maps (paper Eq. 13–14).

use super::config::DepthConfig;
use super::log::LogRecord;
use super::objective::{BySize, ImageGrads, Objective, ObjectiveDef, Setup, StepCtx, StepInfo};
use crate::gpu::Gpu;
use crate::loss::depth::{read_depth_loss, DepthLoss, DepthLossOutput};
use crate::loss::{read_loss, LossOutput, LossValue, PhotometricLoss};
use crate::rng::Rng;
use anyhow::{ensure, Result};
use wgpu::Buffer;

/// L_rgb = (1 − λ)·L1 + λ·(1 − SSIM) of the train view: always on, first, and the owner of
/// the train view's `v_img`.
pub struct Photometric {
    loss: PhotometricLoss,
    ssim_lambda: f32,
    out: BySize<LossOutput>,
    size: (u32, u32),
}

impl Photometric {
    pub fn new(gpu: &Gpu, ssim_lambda: f32) -> Photometric {
        Photometric {
            loss: PhotometricLoss::new(gpu),
            ssim_lambda,
            out: BySize::default(),
            size: (0, 0),
        }
    }

    /// Records the loss and its image gradient; returns the gradient sinks of this step.
    pub fn forward_backward(
        &mut self,
        cx: &StepCtx,
        enc: &mut wgpu::CommandEncoder,
    ) -> Result<ImageGrads> {
        let (w, h) = (cx.cam.width, cx.cam.height);
        let out = self.out.for_view(cx, &mut self.size, LossOutput::new);
        self.loss.forward_backward_into(
            cx.gpu,
            enc,
            &cx.frame.img,
            cx.target,
            self.ssim_lambda,
            out,
        )?;
        Ok(ImageGrads {
            v_img: out.grad.clone(),
            v_depth: None,
            px: w * h,
        })
    }

    fn output(&self) -> &LossOutput {
        let (w, h) = self.size;
        self.out.get(w, h).expect("made by forward_backward")
    }

    /// The loss buffer of the last step (for the divergence guard).
    pub fn loss_buffer(&self) -> &Buffer {
        &self.output().loss
    }

    pub fn read(&self, gpu: &Gpu) -> LossValue {
        read_loss(gpu, self.output())
    }
}

/// λ_depth·(1 − PCC(rendered depth, monocular map)) (Eq. 13–14) of the train view; its image
/// gradient (alpha channel only) joins the photometric one, its depth gradient is the first
/// claim on `v_depth`.
pub struct DepthCorrelation {
    cfg: DepthConfig,
    loss: DepthLoss,
    out: BySize<DepthLossOutput>,
    size: (u32, u32),
}

impl DepthCorrelation {
    pub fn new(gpu: &Gpu, cfg: &DepthConfig) -> DepthCorrelation {
        DepthCorrelation {
            cfg: cfg.clone(),
            loss: DepthLoss::new(gpu),
            out: BySize::default(),
            size: (0, 0),
        }
    }
}

/// Always in the run: it is on at steps where its weight is (and then needs the maps).
/// Its registration: its settings are the config's own `depth` field (`--mono-depth` turns
/// it on).
pub const DEPTH: ObjectiveDef = ObjectiveDef {
    make: make_depth,
    section: None,
};

pub fn make_depth(s: &Setup) -> Result<Option<Box<dyn Objective>>> {
    Ok(Some(Box::new(DepthCorrelation::new(s.gpu, &s.cfg.depth))))
}

impl Objective for DepthCorrelation {
    fn name(&self) -> &'static str {
        "depth"
    }

    fn prepare(&mut self, info: &StepInfo, _rng: &mut Rng) -> Result<bool> {
        let on = self.cfg.active(info.it);
        ensure!(
            !on || info.mono.contains_key(&info.view),
            "the depth loss is on (depth.weight {}) but train view {} has no monocular depth map (gsd train --mono-depth DIR)",
            self.cfg.weight,
            info.scene.views[info.view].name
        );
        Ok(on)
    }

    fn loss(
        &mut self,
        cx: &StepCtx,
        enc: &mut wgpu::CommandEncoder,
        grads: &mut ImageGrads,
    ) -> Result<()> {
        let out = self.out.for_view(cx, &mut self.size, DepthLossOutput::new);
        let mono = &cx.mono[&cx.view];
        self.loss.forward_backward_into(
            cx.gpu,
            enc,
            &cx.frame.depth,
            &cx.frame.img,
            &mono.map,
            mono.mask.as_ref(),
            &self.cfg.loss_config(),
            out,
        )?;
        grads.add_img(cx, enc, &out.grad_img);
        grads.add_depth(cx, enc, &out.grad_depth);
        Ok(())
    }

    fn record(&self, gpu: &Gpu, r: &mut LogRecord) {
        let (w, h) = self.size;
        if let Some(out) = self.out.get(w, h) {
            let d = read_depth_loss(gpu, out);
            r.loss += d.loss;
            r.depth_loss = Some(d.loss / self.cfg.weight);
        }
    }
}
