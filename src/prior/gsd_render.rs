//! The render half of the GSD prior (the trajectory in, the way back out, and Eq. 15's L_depth): the
//! trajectory frames rendered at the prior's resolution, their warped-depth targets
//! (Eq. 12–14), the depth loss of the rasterizer's own trajectory depth, and the way back from
//! the prior's image gradient into the Gaussians. Everything stays on the device; the only
//! host work per step is building cameras.
//!
//! One step, as the trainer drives it:
//! 1. [`trajectory_cameras`]: v_j at frame 1, v_k at frame s, at [`prior_size`].
//! 2. [`GsdRender::render`], then [`GsdRender::frames_tensor`] for the VAE encoder.
//! 3. [`GsdRender::warped_targets`]: y^j's monocular map ([`MonoMap`], resized once per view
//!    to the prior size) aligned to the Gaussians' depth at v_j (frame 1 of the trajectory is
//!    v_j at the prior size, so no extra render is needed) and warped into every frame.
//! 4. [`GsdRender::depth_loss`] (Eq. 13–14 per frame, the mean over frames times λ_depth).
//! 5. [`GsdRender::backward`]: the prior's `[F,3,H,W]` gradient plus the depth-loss gradients
//!    through the rasterizer backward of every frame, *added* to the caller's gradients (call
//!    it after the photometric backward, which overwrites them).
//!
//! Trajectory frames keep out of 3DGS's densification statistics: they are virtual views,
//! and 3DGS's threshold is a mean view-space gradient over train-view renders (Σ‖∂L/∂μ₂ᴰ‖ /
//! times visible); counting virtual frames would change both the sum and the count at every
//! GSD step. Their backward writes its statistics into a scratch buffer that is never read.

use super::trajectory::trajectory;
use super::warp::{Alignment, DepthWarp, WarpedDepth};
use crate::gpu::layout::host_struct;
use crate::gpu::{dispatch, Gpu};
use crate::loss::depth::{
    read_depth_loss, DepthLoss, DepthLossConfig, DepthLossOutput, DepthSpace, MonoDepth,
};
use crate::nn::{Ctx, Tensor};
use crate::prior::mono_depth::MonoMap;
use crate::render::grads::ScratchGrads;
use crate::render::raster::{Frame, GpuGrads, GpuSplats, Rasterizer};
use crate::render::{Camera, RenderSettings};
use anyhow::{ensure, Context, Result};
use std::sync::Mutex;
use wgpu::Buffer;

const WGSL: &str = include_str!("../../shaders/prior/gsd_render.wgsl");
const SHADER: &str = "prior/gsd_render";
const WG: u64 = 256;

/// The WGSL source of these kernels, for validation.
pub fn shader_source() -> (&'static str, String) {
    (SHADER, WGSL.to_string())
}

/// The prior's image size for a `width`×`height` scene: scaled so the long side is
/// `long_side`, then each side rounded to the nearest multiple of 64 (at least 64), since the
/// SVD VAE downsamples by 8 and the UNet by another 8. A `long_side` that is not a multiple of
/// 64 ends up rounded the same way. LLFF at 504×378 with 512 gives 512×384.
pub fn prior_size(width: u32, height: u32, long_side: u32) -> (u32, u32) {
    prior_size_in(width, height, long_side, 64)
}

/// [`prior_size`] for networks whose sides must be multiples of `multiple` (the tiny
/// backend's is 4).
pub fn prior_size_in(width: u32, height: u32, long_side: u32, multiple: u32) -> (u32, u32) {
    let m = multiple.max(1) as f64;
    let scale = long_side as f64 / width.max(height).max(1) as f64;
    let round = |x: u32| (((x as f64 * scale) / m).round() as u32).max(1) * multiple.max(1);
    (round(width), round(height))
}

/// `cam` rendered at `w`×`h`: focal lengths and principal point scaled by the size ratio of
/// each axis (a pixel centre x + ½ maps to (x + ½)·w/W), pose unchanged.
pub fn prior_camera(cam: &Camera, w: u32, h: u32) -> Camera {
    let sx = w as f64 / cam.width as f64;
    let sy = h as f64 / cam.height as f64;
    Camera {
        width: w,
        height: h,
        fx: (cam.fx as f64 * sx) as f32,
        fy: (cam.fy as f64 * sy) as f32,
        cx: (cam.cx as f64 * sx) as f32,
        cy: (cam.cy as f64 * sy) as f32,
        world_to_camera: cam.world_to_camera,
    }
}

/// The `frames` cameras of the trajectory from `vj` (index 0) through `vk` (index `s` − 1)
/// at the prior size `(w, h)` ([`trajectory`] on the two [`prior_camera`]s).
pub fn trajectory_cameras(
    vj: &Camera,
    vk: &Camera,
    frames: usize,
    s: usize,
    (w, h): (u32, u32),
) -> Result<Vec<Camera>> {
    ensure!(
        s > 1 && s <= frames,
        "GSD trajectory: v_k's frame s = {s} must be in 2..={frames} (the number of frames)"
    );
    Ok(trajectory(
        &prior_camera(vj, w, h),
        &prior_camera(vk, w, h),
        frames,
        s,
    ))
}

/// The rendered trajectory: one rasterizer frame (RGBA, Σwz and what its backward needs) per
/// camera, all of one size.
pub struct TrajectoryRender {
    pub cams: Vec<Camera>,
    pub frames: Vec<Frame>,
    pub width: u32,
    pub height: u32,
}

/// The warped-depth targets of one trajectory (paper Eq. 12).
pub struct WarpedTargets {
    /// Per frame: `[H*W]` depth along that camera's z (0 where invalid) and mask (1 / 0).
    pub warps: Vec<WarpedDepth>,
    /// `[F,H,W]` copies of the warped depths and masks, for the warped-depth guidance term.
    pub depth: Tensor,
    pub mask: Tensor,
    /// Scalar tensor: the share of valid (warped-onto) pixels over all frames.
    pub share: Tensor,
    /// `[H*W]` y^j's map aligned to metric depth at v_j (0 = no depth), the warp's source.
    pub aligned: Buffer,
    /// `[4]` f32: scale, shift, pixels fitted, ok (1 / 0); see [`read_alignment`].
    pub fit: Buffer,
}

/// The alignment the device fitted, or None where it found no fit (fewer than two usable
/// pixels or a constant map; then every target is empty). Blocking; for logs and tests.
pub fn read_alignment(gpu: &Gpu, t: &WarpedTargets, inverse: bool) -> Option<(Alignment, u32)> {
    let f: Vec<f32> = gpu.read(&t.fit, 4);
    (f[3] > 0.5).then_some((
        Alignment {
            scale: f[0] as f64,
            shift: f[1] as f64,
            inverse,
        },
        f[2] as u32,
    ))
}

/// Settings of the warped targets and of L_depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryDepthConfig {
    /// Pixels whose rendered alpha is at most this have no rendered depth: they take no part
    /// in the alignment or the correlation (the depth loss's default, 0.5).
    pub alpha_min: f32,
    /// λ_depth of Eq. 15.
    pub weight: f32,
}

impl Default for TrajectoryDepthConfig {
    fn default() -> Self {
        TrajectoryDepthConfig {
            alpha_min: 0.5,
            weight: 1.0,
        }
    }
}

/// Eq. 15's L_depth of one trajectory: one [`DepthLossOutput`] per frame (each weighted
/// λ_depth / F, so the total is λ_depth times the mean of the frames' 1 − PCC).
pub struct TrajectoryDepthLoss {
    pub frames: Vec<DepthLossOutput>,
}

impl TrajectoryDepthLoss {
    /// λ_depth · mean over frames of (1 − PCC) (blocking; for logs and tests).
    pub fn read(&self, gpu: &Gpu) -> f32 {
        self.frames
            .iter()
            .map(|o| read_depth_loss(gpu, o).loss)
            .sum()
    }
}

/// The kernels and helpers of the render half (rasterizer-independent).
pub struct GsdRender {
    warp: DepthWarp,
    depth_loss: DepthLoss,
    align_fit: wgpu::ComputePipeline,
    align_apply: wgpu::ComputePipeline,
    scratch: Mutex<Option<ScratchGrads>>,
}

host_struct! {
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct Params {
        dims: [u32; 4],
    }
}

impl GsdRender {
    pub fn new(gpu: &Gpu) -> GsdRender {
        let p = |entry| gpu.pipeline(SHADER, WGSL, entry);
        GsdRender {
            warp: DepthWarp::new(gpu),
            depth_loss: DepthLoss::new(gpu),
            align_fit: p("align_fit"),
            align_apply: p("align_apply"),
            scratch: Mutex::new(None),
        }
    }

    /// Renders every camera of `cams` (a trajectory at the prior size, all one size).
    pub fn render(
        &self,
        gpu: &Gpu,
        rast: &Rasterizer,
        splats: &GpuSplats,
        cams: &[Camera],
        settings: &RenderSettings,
    ) -> Result<TrajectoryRender> {
        let first = cams.first().context("GSD render: an empty trajectory")?;
        let (width, height) = (first.width, first.height);
        ensure!(
            cams.iter().all(|c| (c.width, c.height) == (width, height)),
            "GSD render: the trajectory's cameras differ in size"
        );
        let frames = cams
            .iter()
            .enumerate()
            .map(|(i, c)| {
                rast.forward(gpu, splats, c, settings)
                    .with_context(|| format!("rendering trajectory frame {}", i + 1))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(TrajectoryRender {
            cams: cams.to_vec(),
            frames,
            width,
            height,
        })
    }

    /// The frames as one `[F,3,H,W]` tensor (RGB over the background, in [0, 1]) on `ctx`'s
    /// device, which must be the rasterizer's. Untracked: call `with_grad` to take the prior's
    /// gradient with respect to it.
    pub fn frames_tensor(&self, ctx: &Ctx, r: &TrajectoryRender) -> Result<Tensor> {
        let (h, w) = (r.height as usize, r.width as usize);
        let _ng = ctx.no_grad();
        let regions: Vec<_> = r.frames.iter().map(|f| (&f.img, 0)).collect();
        let rgba = ctx.tensor_from_buffers(&regions, &[h, w, 4])?;
        ctx.rgb_from_rgba(&rgba)
    }

    /// The warped-depth targets of every frame of `r` (paper Eq. 12–14): `mono` (y^j at the
    /// prior size) aligned by least squares to the Gaussians' normalised depth of frame 1
    /// (v_j; pixels with alpha ≤ `cfg.alpha_min` have none), then forward-warped from frame
    /// 1's camera into each frame's ([`DepthWarp::warp`]; frame 1 is warped into itself).
    pub fn warped_targets(
        &self,
        gpu: &Gpu,
        ctx: &Ctx,
        r: &TrajectoryRender,
        mono: &MonoMap,
        cfg: &TrajectoryDepthConfig,
    ) -> Result<WarpedTargets> {
        ensure!(
            (mono.width, mono.height) == (r.width, r.height),
            "warped depth targets: a {}x{} monocular map for {}x{} frames",
            mono.width,
            mono.height,
            r.width,
            r.height
        );
        let (w, h) = (r.width, r.height);
        let px = w as u64 * h as u64;
        let src = &r.frames[0];
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        let depth =
            self.warp
                .normalised_depth(gpu, &mut enc, &src.depth, &src.img, w, h, cfg.alpha_min)?;
        let (fit, aligned) = self.align(gpu, &mut enc, mono, &depth, px)?;
        let warps = r
            .cams
            .iter()
            .map(|c| self.warp.warp(gpu, &mut enc, &aligned, &r.cams[0], c))
            .collect::<Result<Vec<_>>>()?;
        let nf = warps.len();
        let depth_t = ctx.zeros(&[nf, h as usize, w as usize])?;
        let mask = ctx.zeros(&[nf, h as usize, w as usize])?;
        // (the clears go first)
        ctx.flush();
        for (i, x) in warps.iter().enumerate() {
            let at = 4 * px * i as u64;
            enc.copy_buffer_to_buffer(&x.depth, 0, depth_t.buffer(), at, 4 * px);
            enc.copy_buffer_to_buffer(&x.mask, 0, mask.buffer(), at, 4 * px);
        }
        gpu.queue.submit(Some(enc.finish()));
        let share = ctx.scale(&ctx.sum_all(&mask)?, 1.0 / mask.numel() as f32)?;
        Ok(WarpedTargets {
            warps,
            depth: depth_t,
            mask,
            share,
            aligned,
            fit,
        })
    }

    /// Records the fit of `mono` to `depth` and the aligned map.
    fn align(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        mono: &MonoMap,
        depth: &Buffer,
        px: u64,
    ) -> Result<(Buffer, Buffer)> {
        ensure!(
            px <= u32::MAX as u64,
            "warped depth targets: image too large"
        );
        gpu.check_binding("the aligned depth", 4 * px)?;
        let params = gpu.params(
            "align_params",
            &Params {
                dims: [px as u32, mono.inverse as u32, 0, 0],
            },
        );
        let fit = gpu.buffer("align_fit", 16);
        let aligned = gpu.buffer("aligned_depth", 4 * px);
        let inputs = [
            (0, params.as_entire_binding()),
            (1, mono.map.as_entire_binding()),
            (3, fit.as_entire_binding()),
        ];
        let mut fit_bind = inputs.to_vec();
        fit_bind.push((2, depth.as_entire_binding()));
        dispatch(gpu, enc, &self.align_fit, &fit_bind, 1);
        let mut apply_bind = inputs.to_vec();
        apply_bind.push((4, aligned.as_entire_binding()));
        dispatch(
            gpu,
            enc,
            &self.align_apply,
            &apply_bind,
            px.div_ceil(WG) as u32,
        );
        Ok((fit, aligned))
    }

    /// Eq. 15's L_depth: per frame, Eq. 13–14's 1 − PCC of the rasterizer's normalised depth
    /// against the frame's warped target inside the warp mask (and where alpha >
    /// `cfg.alpha_min`), weighted λ_depth / F; forward and gradient with respect to the
    /// frame's outputs, recorded and submitted. The targets are constants (not
    /// differentiated), as the paper's warped depth is.
    pub fn depth_loss(
        &self,
        gpu: &Gpu,
        r: &TrajectoryRender,
        targets: &WarpedTargets,
        cfg: &TrajectoryDepthConfig,
    ) -> Result<TrajectoryDepthLoss> {
        ensure!(
            targets.warps.len() == r.frames.len(),
            "trajectory depth loss: {} targets for {} frames",
            targets.warps.len(),
            r.frames.len()
        );
        let loss_cfg = DepthLossConfig {
            space: DepthSpace::Normalised,
            alpha_min: cfg.alpha_min,
            mono: MonoDepth::AsGiven,
            weight: cfg.weight / r.frames.len() as f32,
        };
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        let mut frames = Vec::with_capacity(r.frames.len());
        for (f, t) in r.frames.iter().zip(&targets.warps) {
            let out = DepthLossOutput::new(gpu, r.width, r.height);
            self.depth_loss.forward_backward_into(
                gpu,
                &mut enc,
                &f.depth,
                &f.img,
                &t.depth,
                Some(&t.mask),
                &loss_cfg,
                &out,
            )?;
            frames.push(out);
        }
        gpu.queue.submit(Some(enc.finish()));
        Ok(TrajectoryDepthLoss { frames })
    }

    /// The way back (Eq. 7's last step and Eq. 15's L_depth): for every frame, ∂L/∂img =
    /// the frame's slice of `grad_frames` (`[F,3,H,W]`, the gradient with respect to
    /// [`Self::frames_tensor`]) in the RGB channels plus the depth loss's alpha gradient,
    /// ∂L/∂depth from the depth loss, through the rasterizer backward; the per-frame
    /// Gaussian gradients are **added** to `into` (all but `proj2d`, which stays the caller's,
    /// as with the trainer's shifted binocular render). Densification statistics go to a
    /// scratch buffer (see the module docs).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        gpu: &Gpu,
        ctx: &Ctx,
        rast: &Rasterizer,
        splats: &GpuSplats,
        r: &TrajectoryRender,
        grad_frames: Option<&Tensor>,
        depth: Option<&TrajectoryDepthLoss>,
        into: &GpuGrads,
    ) -> Result<()> {
        let nf = r.frames.len();
        let (h, w) = (r.height as usize, r.width as usize);
        if let Some(g) = grad_frames {
            ensure!(
                g.shape() == [nf, 3, h, w],
                "GSD backward: a frames gradient of shape {:?} for {nf} frames of {w}x{h}",
                g.shape()
            );
        }
        if let Some(d) = depth {
            ensure!(
                d.frames.len() == nf,
                "GSD backward: depth-loss gradients of {} frames for {nf}",
                d.frames.len()
            );
        }
        // the gradient may still be recorded on ctx's encoder; f16 is read as f32
        let grad_frames = grad_frames.map(|g| ctx.f32_of(g)).transpose()?;
        ctx.flush();
        let mut slot = self.scratch.lock().expect("scratch lock");
        let scratch = ScratchGrads::for_splats(&mut slot, gpu, splats);
        let px = (h * w) as u64;
        for (i, frame) in r.frames.iter().enumerate() {
            let v_img = gpu.buffer("gsd_v_img", 16 * px);
            let mut enc = gpu.device.create_command_encoder(&Default::default());
            let zero_depth;
            let v_depth = match depth {
                Some(d) => {
                    enc.copy_buffer_to_buffer(&d.frames[i].grad_img, 0, &v_img, 0, 16 * px);
                    &d.frames[i].grad_depth
                }
                None => {
                    zero_depth = gpu.buffer("gsd_zero_v_depth", 4 * px);
                    &zero_depth
                }
            };
            gpu.queue.submit(Some(enc.finish()));
            if let Some(g) = &grad_frames {
                // v_img[RGB] += frame i of the [F,3,H,W] gradient, before its backward
                let rgba = ctx.rgba_from_rgb(&ctx.narrow(g, 0, i, 1)?)?;
                ctx.add_into_buffer(&rgba, &v_img, 0)?;
            }
            scratch.backward_into(gpu, rast, splats, frame, &v_img, v_depth, into);
        }
        Ok(())
    }
}
