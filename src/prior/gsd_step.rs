//! One Guidance Score Distillation step on tensors (RealisticDreamer §3.2–3.4): rendered
//! trajectory frames in, the gradient of λ_GSD·L_GSD on those frames out. The video model is
//! behind [`super::video::VideoPrior`] (SVD, or the oracle); nothing here names it.
//!
//! 1. The frames [F, 3, H, W] in [0, 1] go through the prior's encoder (with gradient): z₀, a
//!    [1, F, C, h, w] video latent.
//! 2. [`super::gsd::gsd_update`] inverts z₀ to t − τ and t (Eq. 4–5), predicts ε̂ at both,
//!    corrects the prediction with the guidance of Eq. 8–9 and returns the Eq. 7 gradient on
//!    z₀.
//! 3. The guidance energy Σ η_i·D_i is measured on the decoding of the clean estimate x̂₀:
//!    the semantic term (Eq. 10–11) is the L1 distance of DINO features (or pixels) of decoded
//!    frame s and of the second train image y^k; the depth term (Eq. 12–14) is
//!    Σ_i (1 − PCC) of DPT inverse depth of decoded frame i against the inverse of y^j's depth
//!    warped to camera i, inside the warp mask. With neither term it is plain video SDS-DDIM
//!    (Eq. 6).
//! 4. The gradient on z₀ goes back through the encoder to the frames (a VJP).
//!
//! What depends only on the train images (the prior's image conditioning, the semantic target
//! of y^k, y^j's DPT depth) is computed once per pair by [`condition`].

use super::backend::GsdNets;
use super::ddim::x0_estimate;
use super::gsd::{gsd_update, GsdSettings, Semantic};
use super::guidance::{depth_guidance_distance, l1_distance};
use super::video::{Trajectory, VideoCondition};
use crate::nets::dpt::midas_input_size;
use crate::nn::{AaFilter, Ctx, Tensor};
use anyhow::{bail, ensure, Result};
use serde::Serialize;
use std::cell::{Cell, RefCell};

/// What one train-image pair contributes to every step on it (cache it per pair).
pub struct GsdCondition {
    /// The video prior's conditioning on y^j.
    pub video: VideoCondition,
    /// DINO features [1, T, D] of y^k (Dino) or y^k itself [1, 3, H, W] (Pixel).
    pub semantic_target: Option<Tensor>,
    pub semantic: Semantic,
    /// DPT relative inverse depth of y^j [1, H, W] at the prior's resolution (depth guidance
    /// on): the map the trainer aligns to the Gaussians and warps to each trajectory camera
    /// (Eq. 12).
    pub depth_j: Option<Tensor>,
    /// The prior's resolution (H, W).
    pub size: (usize, usize),
}

fn check_picture(name: &str, t: &Tensor) -> Result<(usize, usize)> {
    let s = t.shape();
    ensure!(
        s.len() == 4 && s[0] == 1 && s[1] == 3,
        "{name} of shape {s:?}: expected [1, 3, H, W]"
    );
    Ok((s[2], s[3]))
}

/// The pair's conditioning: `y_j` (frame 1 of the trajectory) and `y_k` (frame s) at the
/// prior's resolution, [1, 3, H, W] in [0, 1]; `aug_noise` standard normal of y_j's shape.
pub fn condition(
    ctx: &Ctx,
    nets: &GsdNets,
    settings: &GsdSettings,
    y_j: &Tensor,
    y_k: &Tensor,
    aug_noise: &Tensor,
) -> Result<GsdCondition> {
    settings.validate()?;
    let size = check_picture("y_j", y_j)?;
    ensure!(
        check_picture("y_k", y_k)? == size,
        "y_k {:?} and y_j {:?} differ in size",
        y_k.shape(),
        y_j.shape()
    );
    ensure!(
        aug_noise.shape() == y_j.shape(),
        "augmentation noise {:?} does not match y_j {:?}",
        aug_noise.shape(),
        y_j.shape()
    );
    check_size(nets, size)?;
    let _ng = ctx.no_grad();
    let video = nets
        .video
        .condition(ctx, &nets.video_settings, y_j, aug_noise)?;
    let semantic_target = match settings.semantic {
        Semantic::Dino => Some(dino_features(ctx, nets, y_k)?),
        Semantic::Pixel => Some(y_k.detach()),
        Semantic::Off => None,
    };
    let depth_j = match settings.depth_guidance {
        true => Some(dpt_depth(ctx, nets, y_j, size.0, size.1)?),
        false => None,
    };
    Ok(GsdCondition {
        video,
        semantic_target,
        semantic: settings.semantic,
        depth_j,
        size,
    })
}

fn check_size(nets: &GsdNets, (h, w): (usize, usize)) -> Result<()> {
    let m = nets.resolution_multiple();
    ensure!(
        h > 0 && w > 0 && h.is_multiple_of(m) && w.is_multiple_of(m),
        "prior resolution {h}×{w} (H×W): both sides must be positive multiples of {m} (the \
         video prior's resolution multiple)"
    );
    Ok(())
}

/// DINO `last_hidden_state` [N, T, D] of pictures [N, 3, H, W] in [0, 1], preprocessed as
/// `ViTImageProcessor` does (bilinear antialiased resize to size×size, ImageNet
/// normalisation); differentiable.
pub fn dino_features(ctx: &Ctx, nets: &GsdNets, img: &Tensor) -> Result<Tensor> {
    let s = nets.dino_size;
    let x = resize_to(ctx, img, s, s, AaFilter::Bilinear)?;
    let n = &nets.dino_norm;
    let f = |v: &[f64; 3]| -> Result<Tensor> {
        let v: Vec<f32> = v.iter().map(|&a| a as f32).collect();
        ctx.from_slice(&v, &[1, 3, 1, 1])
    };
    let x = ctx.div(&ctx.sub(&x, &f(&n.mean)?)?, &f(&n.std)?)?;
    nets.dino.forward(ctx, &x)
}

/// DPT relative inverse depth [N, oh, ow] of pictures [N, 3, H, W] in [0, 1]: the MiDaS
/// input size ([`midas_input_size`], bicubic), DPT's normalisation to [−1, 1], the output
/// resized bilinearly to (oh, ow); differentiable. With gradients recorded each picture runs
/// inside its own [`Ctx::checkpoint`], so the backward holds one picture's DPT activations
/// at a time instead of all N (the same values: DPT treats pictures independently).
pub fn dpt_depth(ctx: &Ctx, nets: &GsdNets, img: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    let (h, w) = (img.shape()[2], img.shape()[3]);
    let (iw, ih) = midas_input_size(w, h, nets.dpt_size);
    let x = resize_to(ctx, img, ih, iw, AaFilter::Bicubic)?;
    let x = ctx.add_scalar(&ctx.scale(&x, 2.0)?, -1.0)?;
    let n = x.shape()[0];
    let d = if ctx.grad_enabled.get() && x.requires_grad() && n > 1 {
        let parts = (0..n)
            .map(|i| {
                let dpt = nets.dpt.clone();
                let xi = ctx.narrow(&x, 0, i, 1)?;
                let mut out =
                    ctx.checkpoint(&[xi], move |ctx, xs| Ok(vec![dpt.forward(ctx, &xs[0])?]))?;
                Ok(out.remove(0))
            })
            .collect::<Result<Vec<_>>>()?;
        ctx.concat(&parts.iter().collect::<Vec<_>>(), 0)?
    } else {
        nets.dpt.forward(ctx, &x)?
    };
    let (n, dh, dw) = (d.shape()[0], d.shape()[1], d.shape()[2]);
    if (dh, dw) == (oh, ow) {
        return Ok(d);
    }
    let d = ctx.reshape(&d, &[n, 1, dh, dw])?;
    let d = ctx.resize_bilinear(&d, oh, ow, false)?;
    ctx.reshape(&d, &[n, oh, ow])
}

fn resize_to(ctx: &Ctx, x: &Tensor, oh: usize, ow: usize, f: AaFilter) -> Result<Tensor> {
    if (x.shape()[2], x.shape()[3]) == (oh, ow) {
        return Ok(x.clone());
    }
    ctx.resize_antialias(x, oh, ow, f)
}

/// The clean video latent z₀ [1, F, C, h, w] of frames [F, 3, H, W] in [0, 1] (the prior's
/// encoder); recorded when `frames` is tracked.
pub fn encode_latents(ctx: &Ctx, nets: &GsdNets, frames: &Tensor) -> Result<Tensor> {
    nets.video.encode(ctx, &nets.video_settings, frames)
}

/// Frames [F, 3, H, W] in [0, 1] (unclamped) of a video latent [1, F, C, h, w] (the prior's
/// decoder).
pub fn decode_latents(ctx: &Ctx, nets: &GsdNets, z: &Tensor) -> Result<Tensor> {
    nets.video.decode(ctx, &nets.video_settings, z)
}

/// How often each network ran.
#[derive(Debug, Default)]
pub struct Calls {
    pub unet: Cell<usize>,
    pub dino: Cell<usize>,
    pub dpt: Cell<usize>,
}

fn bump(c: &Cell<usize>) {
    c.set(c.get() + 1);
}

/// ε̂ at x [1, F, C, h, w] and grid level `level` from the video prior, conditioned on
/// `cond`; differentiable in x.
pub fn predict_eps(
    ctx: &Ctx,
    nets: &GsdNets,
    cond: &VideoCondition,
    x: &Tensor,
    level: usize,
    calls: &Calls,
) -> Result<Tensor> {
    bump(&calls.unet);
    nets.video.predict_eps(ctx, cond, x, level)
}

/// The warped depth of y^j at each frame [F, h, w] (metric, 0 = none) and its 0/1 mask.
pub type Warped<'a> = (&'a Tensor, &'a Tensor);

/// The guidance energy of one clean estimate and its parts.
pub struct EnergyParts {
    /// η_sem·D_sem + η_depth·D_depth, a scalar tensor (recorded when x̂₀ is tracked).
    pub total: Tensor,
    /// D_sem (Eq. 10–11), when on.
    pub semantic: Option<f32>,
    /// D_depth = Σ_i (1 − PCC_i) of inverse depths (Eq. 13–14), when on.
    pub depth: Option<f32>,
    /// The decoded frames [F, 3, H, W], detached.
    pub frames: Tensor,
}

/// The guidance energy (module docs, step 3) of a clean estimate x̂₀ [1, F, C, h, w];
/// `frame` is s (0-based). Errors when no term is on.
#[allow(clippy::too_many_arguments)]
pub fn guidance_energy(
    ctx: &Ctx,
    nets: &GsdNets,
    settings: &GsdSettings,
    cond: &GsdCondition,
    frame: usize,
    warped: Option<Warped>,
    x0: &Tensor,
    calls: &Calls,
) -> Result<EnergyParts> {
    ensure!(
        settings.guided(),
        "no guidance term is on (the step is Eq. 6)"
    );
    let images = ctx.phase("vae_decode", || decode_latents(ctx, nets, x0))?;
    let mut total: Option<Tensor> = None;
    let mut add = |t: Tensor, eta: f64| -> Result<()> {
        let t = ctx.scale(&t, eta as f32)?;
        total = Some(match total.take() {
            Some(a) => ctx.add(&a, &t)?,
            None => t,
        });
        Ok(())
    };
    let mut semantic = None;
    if settings.semantic != Semantic::Off {
        let Some(target) = &cond.semantic_target else {
            bail!("the condition has no semantic target: it was built with semantic off");
        };
        let img = ctx.narrow(&images, 0, frame, 1)?;
        let feats = match settings.semantic {
            Semantic::Dino => {
                bump(&calls.dino);
                ctx.phase("dino", || dino_features(ctx, nets, &img))?
            }
            _ => img,
        };
        let d = l1_distance(ctx, &feats, target)?;
        semantic = Some(ctx.scalar(&d)?);
        add(d, settings.eta_semantic)?;
    }
    let mut depth = None;
    if settings.depth_guidance {
        let Some((target, mask)) = warped else {
            bail!("depth guidance is on but no warped depth was given");
        };
        let (oh, ow) = (target.shape()[1], target.shape()[2]);
        bump(&calls.dpt);
        let d = ctx.phase("dpt", || dpt_depth(ctx, nets, &images, oh, ow))?;
        let d = depth_guidance_distance(ctx, &d, target, mask)?;
        depth = Some(ctx.scalar(&d)?);
        add(d, settings.eta_depth)?;
    }
    Ok(EnergyParts {
        total: total.expect("a term is on"),
        semantic,
        depth,
        frames: images.detach(),
    })
}

/// The inputs of one step.
pub struct StepInputs<'a> {
    /// The rendered trajectory [F, 3, H, W] in [0, 1] at the prior's resolution (its own
    /// graph, if any, is not used: the gradient is returned).
    pub frames: &'a Tensor,
    pub cond: &'a GsdCondition,
    /// The frame index of v_k (0-based; F − 1 is the "limited trajectory" ablation).
    pub s: usize,
    /// Warped depth of y^j [F, h, w] and its 0/1 mask, for the depth term.
    pub warped: Option<Warped<'a>>,
    /// The level t on the training grid ([`GsdSettings::sample_t`]).
    pub t: usize,
    /// Standard-normal noise [1, F, C, h, w] the inversion starts from (ISM style), or none.
    pub start_noise: Option<&'a Tensor>,
    /// The trajectory's cameras, for priors that condition on them (the oracle).
    pub trajectory: Option<Trajectory<'a>>,
    /// Also return the decoded x̂₀ at t (one more decode when no guidance runs).
    pub preview: bool,
}

/// What one step reports (log.jsonl).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GsdTerms {
    pub t: usize,
    pub t_prev: usize,
    /// ‖F_t − F_{t−τ}‖₂.
    pub diff_norm: f32,
    /// ‖ω(ε̂_t − ε̂_{t−τ})‖₂ and ‖the guidance part of ω(F_t − F_{t−τ})‖₂.
    pub sds_norm: f32,
    pub guidance_norm: f32,
    /// Σ η_i·D_i at x_t (0 without guidance) and at x_{t−τ} (literal form only).
    pub energy_t: f32,
    pub energy_prev: Option<f32>,
    /// D_sem and D_depth at x_t, when on.
    pub semantic: Option<f32>,
    pub depth: Option<f32>,
    pub unet_calls: usize,
    pub dino_calls: usize,
    pub dpt_calls: usize,
}

pub struct StepOutput {
    /// ∂(λ_GSD·L_GSD)/∂frames [F, 3, H, W]: the encoder's VJP of `grad_z0`.
    pub grad_frames: Tensor,
    /// λ_GSD·ω(t)·(F_t − F_{t−τ}) [1, F, C, h, w] (Eq. 7).
    pub grad_z0: Tensor,
    pub terms: GsdTerms,
    /// Decoded x̂₀ at t [F, 3, H, W] in [0, 1] (unclamped), when `preview` was asked.
    pub x0_frames: Option<Tensor>,
}

fn check_inputs(nets: &GsdNets, s: &GsdSettings, inp: &StepInputs) -> Result<usize> {
    let fs = inp.frames.shape();
    let (h, w) = inp.cond.size;
    ensure!(
        fs.len() == 4 && fs[0] >= 1 && fs[1..] == [3, h, w],
        "frames of shape {fs:?}: expected [F, 3, {h}, {w}] (the condition's size)"
    );
    let f = fs[0];
    ensure!(
        inp.s < f,
        "frame s = {} (0-based) outside the {f} frames",
        inp.s
    );
    let grid = nets.video.alphas_cumprod().len();
    ensure!(
        inp.t < grid && inp.t >= s.tau,
        "level t = {} outside [τ = {}, {}]",
        inp.t,
        s.tau,
        grid - 1
    );
    ensure!(
        inp.cond.semantic == s.semantic,
        "the condition was built for semantic {:?}, the settings ask for {:?}",
        inp.cond.semantic,
        s.semantic
    );
    if let Some((d, m)) = inp.warped {
        ensure!(
            d.rank() == 3 && d.shape()[0] == f && m.shape() == d.shape(),
            "warped depth {:?} and mask {:?}: expected [{f}, h, w] each",
            d.shape(),
            m.shape()
        );
    } else {
        ensure!(
            !s.depth_guidance,
            "depth guidance is on but no warped depth was given (gsd.depth_guidance = false \
             turns it off)"
        );
    }
    Ok(f)
}

/// One GSD step (module docs).
pub fn gsd_step(
    ctx: &Ctx,
    nets: &GsdNets,
    settings: &GsdSettings,
    inp: &StepInputs,
) -> Result<StepOutput> {
    settings.validate()?;
    check_inputs(nets, settings, inp)?;
    let _rec = ctx.enable_grad();
    let frames = inp.frames.detach().with_grad();
    let z0 = ctx.phase("vae_encode", || encode_latents(ctx, nets, &frames))?;
    if let Some(n) = inp.start_noise {
        ensure!(
            n.shape() == z0.shape(),
            "start noise {:?} does not match the latents {:?}",
            n.shape(),
            z0.shape()
        );
    }
    let calls = Calls::default();
    let video = nets.video.for_trajectory(
        ctx,
        &nets.video_settings,
        &inp.cond.video,
        inp.trajectory.as_ref(),
    )?;
    let cond = inp.cond;
    let t = inp.t;
    // ε̂ at level t, kept for the preview
    let at_t: RefCell<Option<(Tensor, Tensor)>> = RefCell::new(None);
    let mut predict = |x: &Tensor, level: usize| -> Result<Tensor> {
        let eps = predict_eps(ctx, nets, &video, x, level, &calls)?;
        if level == t {
            *at_t.borrow_mut() = Some((x.detach(), eps.detach()));
        }
        Ok(eps)
    };
    // the parts of each energy evaluated, totals detached
    let parts: RefCell<Vec<EnergyParts>> = RefCell::new(Vec::new());
    let mut energy = |x0: &Tensor| -> Result<Tensor> {
        let e = guidance_energy(ctx, nets, settings, cond, inp.s, inp.warped, x0, &calls)?;
        let total = e.total.clone();
        parts.borrow_mut().push(EnergyParts {
            total: total.detach(),
            ..e
        });
        Ok(total)
    };
    let update = gsd_update(
        ctx,
        settings,
        &z0,
        nets.video.alphas_cumprod(),
        t,
        inp.start_noise,
        &mut predict,
        if settings.guided() {
            Some(&mut energy as &mut super::gsd::Energy)
        } else {
            None
        },
    )?;
    let grads = ctx.phase("vae_encode_backward", || {
        ctx.backward_with(&[(&z0, &update.grad_z0)])
    })?;
    let grad_frames = match grads.get(&frames) {
        Some(g) => g.clone(),
        None => ctx.zeros(frames.shape())?,
    };
    let parts = parts.into_inner();
    // the first energy is the one at x_t (gsd_update guides x_t first)
    let first = parts.into_iter().next();
    let x0_frames = match (inp.preview, &first) {
        (false, _) => None,
        (true, Some(p)) => Some(p.frames.clone()),
        (true, None) => {
            let _ng = ctx.no_grad();
            let Some((x, eps)) = at_t.borrow_mut().take() else {
                bail!("internal: no prediction at level t");
            };
            let ab = nets.video.alphas_cumprod()[t] as f64;
            let x0 = x0_estimate(ctx, &x, &eps, ab)?;
            Some(decode_latents(ctx, nets, &x0)?)
        }
    };
    let (semantic, depth) = first.map_or((None, None), |p| (p.semantic, p.depth));
    Ok(StepOutput {
        grad_frames,
        grad_z0: update.grad_z0,
        terms: GsdTerms {
            t: update.t,
            t_prev: update.t_prev,
            diff_norm: update.diff_norm,
            sds_norm: update.sds_norm,
            guidance_norm: update.guidance_norm,
            energy_t: update.energy_t,
            energy_prev: update.energy_prev,
            semantic,
            depth,
            unet_calls: calls.unet.get(),
            dino_calls: calls.dino.get(),
            dpt_calls: calls.dpt.get(),
        },
        x0_frames,
    })
}
