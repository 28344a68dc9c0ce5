//! The prior-free objectives of the training step ([`super::objective`]): 3DGS's photometric
//! loss, the depth correlation loss against monocular maps (paper Eq. 13–14) and
//! Binocular3DGS's binocular consistency loss (a second render, from the train camera shifted
//! along its x axis).

use super::config::{BinocularConfig, DepthConfig};
use super::log::LogRecord;
use super::objective::{BySize, ImageGrads, Objective, Setup, StepCtx, StepInfo};
use crate::gpu::Gpu;
use crate::loss::binocular::{
    read_binocular_loss, shifted_camera, BinocularLoss, BinocularOutput, BinocularParams,
};
use crate::loss::depth::{read_depth_loss, DepthLoss, DepthLossOutput};
use crate::loss::{read_loss, LossOutput, LossValue, PhotometricLoss};
use crate::render::grads::ScratchGrads;
use crate::render::raster::{Frame, GpuGrads};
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
        self.size = (w, h);
        let out = self.out.get_or_make(w, h, || LossOutput::new(cx.gpu, w, h));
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
        let (w, h) = (cx.cam.width, cx.cam.height);
        self.size = (w, h);
        let out = self
            .out
            .get_or_make(w, h, || DepthLossOutput::new(cx.gpu, w, h));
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
pub fn make_binocular(s: &Setup) -> Result<Option<Box<dyn Objective>>> {
    Ok(Some(Box::new(Binocular::new(s.gpu, &s.cfg.binocular))))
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
        let (w, h) = (cx.cam.width, cx.cam.height);
        self.size = (w, h);
        let out = self
            .out
            .get_or_make(w, h, || BinocularOutput::new(cx.gpu, w, h));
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

    fn record(&self, gpu: &Gpu, r: &mut LogRecord) {
        let (w, h) = self.size;
        if let Some(out) = self.out.get(w, h) {
            let l = read_binocular_loss(gpu, out) as f32;
            r.loss += l;
            r.binocular_loss = Some(l / self.cfg.weight);
        }
    }
}
