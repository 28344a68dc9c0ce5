//! Stable Video Diffusion as the GSD step's video prior: the pipeline's parts (CLIP image
//! encoder, temporal VAE, spatio-temporal UNet; networks in [`crate::nets`]), its
//! conditioning ([`condition`]), its schedule and VP view ([`schedule`]) and image-to-video
//! sampling ([`sample`]), and the [`VideoPrior`] implementation that a GSD step calls.
//!
//! In the step the UNet sees x_VP = c_in·x_EDM itself (concatenated with the conditioning
//! image's latents), timestep c_noise = ¼·ln σ with σ = √((1 − ᾱ)/ᾱ) of the discrete training
//! grid, and ε̂ = √(1 − ᾱ)·x_VP + √ᾱ·v̂ ([`schedule::vp_eps`]).

pub mod condition;
pub mod sample;
pub mod schedule;

use super::video::{VideoCondition, VideoPrior, VideoSettings};
use crate::nn::{Ctx, Tensor};
use anyhow::{ensure, Result};
use condition::{clip_embeds, SvdConditioning};
use sample::SvdPipeline;

/// What SVD's prediction is conditioned on, per train-image pair.
pub struct SvdCondition {
    /// CLIP image embedding of y^j as the UNet's `encoder_hidden_states` [B', 1, D] (B' = 2
    /// under CFG, the zero embedding first).
    pub image_embeddings: Tensor,
    /// VAE posterior mode of the noise-augmented y^j [1, C, h, w] (unscaled, as the pipeline
    /// feeds it), repeated over the frames at each step.
    pub image_latents: Tensor,
    /// [fps − 1, motion_bucket_id, noise_aug_strength] per row of B'.
    pub added_time_ids: Vec<f32>,
    pub conditioning: SvdConditioning,
}

/// The SVD pipeline as a video prior.
pub struct SvdPrior {
    pub pipe: SvdPipeline,
}

impl VideoPrior for SvdPrior {
    fn name(&self) -> &'static str {
        "svd"
    }

    fn frames(&self) -> usize {
        self.pipe.unet.config.num_frames
    }

    /// The VAE's pixels per latent times the UNet's downsampling (64 for SVD, 4 tiny).
    fn resolution_multiple(&self) -> usize {
        let down = 1 << (self.pipe.unet.config.block_out_channels.len() - 1);
        self.pipe.downscale() * down
    }

    fn alphas_cumprod(&self) -> &[f32] {
        &self.pipe.scheduler.alphas_cumprod
    }

    /// z₀ = scaling_factor · mean of the VAE posterior of the frames mapped to [−1, 1].
    fn encode(&self, ctx: &Ctx, s: &VideoSettings, frames: &Tensor) -> Result<Tensor> {
        let vae = &self.pipe.vae;
        let x = ctx.add_scalar(&ctx.scale(frames, 2.0)?, -1.0)?;
        let post = vae.encode_checkpointed(ctx, &x, s.encode_chunk)?;
        let z = ctx.scale(&post.mean, vae.config.scaling_factor as f32)?;
        let mut shape = vec![1];
        shape.extend_from_slice(z.shape());
        ctx.reshape(&z, &shape)
    }

    /// (x + 1)/2 of the temporal decoder's output, `decode_chunk` frames at a time as the
    /// pipeline decodes.
    fn decode(&self, ctx: &Ctx, s: &VideoSettings, z: &Tensor) -> Result<Tensor> {
        let vae = &self.pipe.vae;
        let sh = z.shape();
        ensure!(
            sh.len() == 5 && sh[0] == 1,
            "latents {sh:?}: expected [1, F, C, h, w]"
        );
        let z = ctx.reshape(z, &sh[1..])?;
        let z = ctx.scale(&z, (1.0 / vae.config.scaling_factor) as f32)?;
        let x = vae.decode_chunked_checkpointed(ctx, &z, s.decode_chunk)?;
        ctx.scale(&ctx.add_scalar(&x, 1.0)?, 0.5)
    }

    fn condition(
        &self,
        ctx: &Ctx,
        s: &VideoSettings,
        y_j: &Tensor,
        aug_noise: &Tensor,
    ) -> Result<VideoCondition> {
        let _ng = ctx.no_grad();
        let svd = &self.pipe;
        let conditioning = s.conditioning();
        let embeds = clip_embeds(ctx, &svd.clip, &svd.feature_extractor, y_j)?;
        // the pipeline's preprocess maps [0, 1] to [−1, 1] before the noise augmentation
        let x = ctx.add_scalar(&ctx.scale(y_j, 2.0)?, -1.0)?;
        let x = conditioning.noise_augment(ctx, &x, aug_noise)?;
        let image_latents = svd.vae.encode(ctx, &x)?.mean;
        Ok(VideoCondition::new(SvdCondition {
            image_embeddings: conditioning.encoder_hidden_states(ctx, &embeds)?,
            image_latents,
            added_time_ids: ctx.to_vec(&conditioning.added_time_ids(ctx, 1)?),
            conditioning,
        }))
    }

    fn for_trajectory(
        &self,
        _ctx: &Ctx,
        s: &VideoSettings,
        pair: &VideoCondition,
        _traj: Option<&super::video::Trajectory>,
    ) -> Result<VideoCondition> {
        let c: &SvdCondition = pair.get(self.name())?;
        ensure!(
            c.conditioning == s.conditioning(),
            "the condition was built with other SVD conditioning settings"
        );
        Ok(pair.clone())
    }

    /// The UNet's v-prediction turned into ε̂, with the pipeline's frame-wise CFG when the
    /// condition has it.
    fn predict_eps(
        &self,
        ctx: &Ctx,
        cond: &VideoCondition,
        x_vp: &Tensor,
        level: usize,
    ) -> Result<Tensor> {
        let cond: &SvdCondition = cond.get(self.name())?;
        let svd = &self.pipe;
        let ab = svd.scheduler.alphas_cumprod[level] as f64;
        let sigma = schedule::sigma_of_alpha_bar(ab);
        let c_noise = (0.25 * sigma.ln()) as f32;
        let f = x_vp.shape()[1];
        let k = &cond.conditioning;
        let x = if k.cfg() {
            ctx.concat(&[x_vp, x_vp], 0)?
        } else {
            x_vp.clone()
        };
        let image = k.frame_latents(ctx, &cond.image_latents, f)?;
        let input = ctx.concat(&[&x, &image], 2)?;
        let v = ctx.phase("unet", || {
            svd.unet.forward(
                ctx,
                &input,
                &[c_noise],
                &cond.image_embeddings,
                &cond.added_time_ids,
            )
        })?;
        let v = k.guide(ctx, &v)?;
        schedule::vp_eps(ctx, x_vp, &v, ab)
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}
