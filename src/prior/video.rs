//! The seam between a GSD step and the video model it distils: a latent encoder and decoder,
//! the noise prediction ε̂(x_t, t | condition) in the VP/DDIM view of Eq. 4–5, the training
//! grid's ᾱ, the clip length and the resolution multiple, and what the prediction is
//! conditioned on. [`super::gsd_step`] is written against this trait alone.
//!
//! Two implementations: Stable Video Diffusion ([`super::svd`], conditioned on the first train
//! image y^j; the tiny backend is SVD with tiny configs) and the oracle
//! ([`super::oracle`]), an exact denoiser of a Gaussian around a reference scene's own render
//! of the same trajectory, whose right answer is known.

use super::svd::condition::SvdConditioning;
use crate::nn::{Ctx, Tensor};
use crate::render::{Camera, RenderSettings};
use anyhow::{ensure, Context, Result};
use serde::{Deserialize, Serialize};
use std::any::Any;
use std::rc::Rc;

/// How the video model runs (the `gsd.video` config section): its sampling conditioning
/// and how many frames its encoder and decoder take at once. SVD reads all of it, the
/// oracle's tiny VAE the chunk sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VideoSettings {
    /// Classifier-free guidance across frames, as the SVD pipeline (min at frame 1 to max at
    /// the last); both 1 (off): GSD's update already conditions on y^j, and CFG doubles the
    /// UNet batch.
    pub min_guidance_scale: f64,
    pub max_guidance_scale: f64,
    /// SVD's micro-conditioning, the pipeline's defaults: fps 7, motion bucket 127, noise
    /// augmentation 0.02.
    pub fps: u32,
    pub motion_bucket_id: u32,
    pub noise_aug_strength: f64,
    /// Frames per VAE encoder pass (activation checkpointing per chunk; values do not depend
    /// on it: the encoder is per frame): 1, so the encoder's backward holds one frame's
    /// activations (~5 GiB at 512×384, `cargo bench --bench gsd`'s plan).
    pub encode_chunk: usize,
    /// Frames decoded jointly by the temporal decoder in the guidance and the previews (the
    /// pipeline's `decode_chunk_size`; changes values when below the frame count): 2. Its
    /// backward needs ~4.2 GiB per frame of a chunk at 512×384 (the plan), so the joint
    /// decode of 14 frames (59 GiB) cannot fit a 24 GB GPU; 2 leaves the step at ~16 GiB.
    pub decode_chunk: usize,
}

impl Default for VideoSettings {
    fn default() -> Self {
        let c = SvdConditioning::default();
        VideoSettings {
            min_guidance_scale: 1.0,
            max_guidance_scale: 1.0,
            fps: c.fps,
            motion_bucket_id: c.motion_bucket_id,
            noise_aug_strength: c.noise_aug_strength,
            encode_chunk: 1,
            decode_chunk: 2,
        }
    }
}

impl VideoSettings {
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.encode_chunk >= 1 && self.decode_chunk >= 1,
            "gsd.video.encode_chunk and decode_chunk must be at least 1"
        );
        self.conditioning().validate().context("gsd.video")
    }

    /// The SVD conditioning these settings ask for.
    pub fn conditioning(&self) -> SvdConditioning {
        SvdConditioning {
            fps: self.fps,
            motion_bucket_id: self.motion_bucket_id,
            noise_aug_strength: self.noise_aug_strength,
            min_guidance_scale: self.min_guidance_scale,
            max_guidance_scale: self.max_guidance_scale,
        }
    }
}

/// What one prediction is conditioned on: the model's own data, opaque to the step.
#[derive(Clone)]
pub struct VideoCondition(pub Rc<dyn Any>);

impl VideoCondition {
    pub fn new<T: Any>(v: T) -> VideoCondition {
        VideoCondition(Rc::new(v))
    }

    /// The model's data, or an error naming the model that was handed a foreign condition.
    pub fn get<T: Any>(&self, model: &str) -> Result<&T> {
        self.0
            .downcast_ref::<T>()
            .ok_or_else(|| anyhow::anyhow!("{model}: a condition built by another video prior"))
    }
}

/// The trajectory a step renders, for priors that condition on the cameras (the oracle).
#[derive(Clone, Copy)]
pub struct Trajectory<'a> {
    /// The frames' cameras at the prior's size, v_j first.
    pub cams: &'a [Camera],
    /// The render settings of the step (background, SH degree).
    pub settings: &'a RenderSettings,
    /// A seed for this step's draws (the oracle's perturbation).
    pub seed: u64,
}

/// A video diffusion model as the GSD step sees it (module docs).
pub trait VideoPrior {
    /// The model's name in errors and logs.
    fn name(&self) -> &'static str;

    /// Frames per clip the model was trained on (the default trajectory length n).
    fn frames(&self) -> usize;

    /// What both sides of the prior's resolution must be a multiple of.
    fn resolution_multiple(&self) -> usize;

    /// ᾱ₀ … ᾱ_{T−1} of the discrete training grid.
    fn alphas_cumprod(&self) -> &[f32];

    /// The clean latent z₀ [1, F, C, h, w] of frames [F, 3, H, W] in [0, 1]; recorded when
    /// `frames` is tracked (the step back-propagates Eq. 7's gradient through it).
    fn encode(&self, ctx: &Ctx, s: &VideoSettings, frames: &Tensor) -> Result<Tensor>;

    /// Frames [F, 3, H, W] in [0, 1] (unclamped) of a latent [1, F, C, h, w]; differentiable.
    fn decode(&self, ctx: &Ctx, s: &VideoSettings, z: &Tensor) -> Result<Tensor>;

    /// What depends on the pair's first image y^j [1, 3, H, W] in [0, 1] alone (cached per
    /// pair by the caller); `aug_noise` is standard normal of y^j's shape.
    fn condition(
        &self,
        ctx: &Ctx,
        s: &VideoSettings,
        y_j: &Tensor,
        aug_noise: &Tensor,
    ) -> Result<VideoCondition>;

    /// The condition of one step's trajectory: the pair's condition for models that see
    /// only y^j (the default), a new one for models that see the cameras.
    fn for_trajectory(
        &self,
        _ctx: &Ctx,
        _s: &VideoSettings,
        pair: &VideoCondition,
        _traj: Option<&Trajectory>,
    ) -> Result<VideoCondition> {
        Ok(pair.clone())
    }

    /// ε̂ at x [1, F, C, h, w] and grid level `level`; differentiable in x.
    fn predict_eps(
        &self,
        ctx: &Ctx,
        cond: &VideoCondition,
        x: &Tensor,
        level: usize,
    ) -> Result<Tensor>;

    /// The concrete model, for callers that need its parts (tests, benches).
    fn as_any(&self) -> &dyn Any;
}
