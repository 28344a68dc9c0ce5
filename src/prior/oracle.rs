//! The oracle video prior: a model that has seen the scene, so that the GSD machinery can be
//! judged by its effect. For each step it renders the same trajectory from a reference scene
//! (the synthetic scene's ground truth, a trained run, or an INRIA PLY), encodes it with the
//! same latent map as the render, z_ref, and predicts noise as the exact posterior-mean
//! denoiser of clean latents z₀ ~ N(z_ref, s²·I):
//!
//!   E[z₀ | x_t] = z_ref + √ᾱ_t·s²/(ᾱ_t·s² + 1 − ᾱ_t)·(x_t − √ᾱ_t·z_ref)
//!   ε̂(x_t)     = (x_t − √ᾱ_t·E[z₀ | x_t])/√(1 − ᾱ_t)
//!              = √(1 − ᾱ_t)/(ᾱ_t·s² + 1 − ᾱ_t)·(x_t − √ᾱ_t·z_ref).
//!
//! Not a point mass: with s = 0 the DDIM inversion keeps ε̂ constant along its path, so
//! ε̂_t − ε̂_{t−τ} = 0 and Eq. 6 moves nothing however wrong the render is. With s > 0 the
//! exact probability flow from x₀ = √ᾱ₀·z₀ keeps u = (x_t − √ᾱ_t·z_ref)/√(ᾱ_t·s² + 1 − ᾱ_t)
//! constant, so ε̂_t = u·√((1 − ᾱ_t)/(ᾱ_t·s² + 1 − ᾱ_t)) grows with t and the update points
//! from the render toward the reference ([`closed_form_eps`]). A perturbation of z_ref per step
//! (`noise`, in units of s) stands in for an imperfect prior.

use super::gsd_render::GsdRender;
use super::svd::schedule::{EulerDiscrete, SchedulerConfig};
use super::video::{Trajectory, VideoCondition, VideoPrior, VideoSettings};
use crate::gpu::Gpu;
use crate::nets::presets;
use crate::nets::svd_vae::AutoencoderKLTemporalDecoder;
use crate::nn::{Ctx, Tensor};
use crate::render::raster::{GpuSplats, Rasterizer};
use crate::rng::Rng;
use crate::splat::Splats;
use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;

/// How frames become latents for the oracle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OracleLatent {
    /// The tiny SVD VAE (the tiny backend's, same seed): the encoder and decoder path of SVD.
    Vae,
    /// A fixed linear map, z = 2x − 1 per pixel and channel (decoded by its inverse): no
    /// network, any size, cheap enough for real scenes on a CPU adapter.
    Pixels,
}

/// The `gsd.oracle` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OracleConfig {
    /// The reference scene: `synthetic` (or `synthetic:SEED`: the built-in scene's ground
    /// truth), a trained run folder (its newest intact checkpoint) or an INRIA PLY.
    pub reference: String,
    pub latent: OracleLatent,
    /// s, the spread of the clean-latent Gaussian; null = the reference latent's own standard
    /// deviation at each step.
    pub spread: Option<f64>,
    /// The standard deviation of a random perturbation of z_ref drawn once per step, in units
    /// of s: 0 = a perfect prior.
    pub noise: f64,
}

impl Default for OracleConfig {
    fn default() -> Self {
        OracleConfig {
            reference: String::new(),
            latent: OracleLatent::Pixels,
            spread: None,
            noise: 0.0,
        }
    }
}

impl OracleConfig {
    pub fn validate(&self) -> Result<()> {
        ensure!(
            !self.reference.is_empty(),
            "the oracle prior needs a reference scene (--oracle REF or gsd.oracle.reference: \
             `synthetic`, a run folder or a PLY)"
        );
        if let Some(s) = self.spread {
            ensure!(
                s.is_finite() && s >= 0.0,
                "gsd.oracle.spread {s} must be ≥ 0"
            );
        }
        ensure!(
            self.noise.is_finite() && self.noise >= 0.0,
            "gsd.oracle.noise {} must be ≥ 0",
            self.noise
        );
        Ok(())
    }
}

/// What the oracle's prediction is conditioned on: z_ref of one trajectory and s.
pub struct OracleCondition {
    pub z_ref: Tensor,
    pub spread: f64,
}

/// The oracle prior (module docs).
pub struct OraclePrior {
    cfg: OracleConfig,
    splats: GpuSplats,
    sh_degree: u32,
    rast: Rasterizer,
    render: GsdRender,
    vae: Option<AutoencoderKLTemporalDecoder>,
    alphas_cumprod: Vec<f32>,
    frames: usize,
    /// z_ref and s of the trajectories seen so far ([`OraclePrior::reference`]).
    refs: RefCell<RefCache>,
}

/// The reference latents of past trajectories, by the cameras and settings that made them.
/// A trajectory between two train views is fixed by the pair, so a few-shot run sees at most
/// N(N − 1) of them and would otherwise render and encode the same reference every step.
#[derive(Default)]
struct RefCache {
    entries: Vec<(String, Tensor, f64)>,
    bytes: u64,
}

/// Device memory the cache may hold; later trajectories are rendered each time.
const REF_CACHE_BYTES: u64 = 256 << 20;

/// The tiny SVD's clip length (its UNet config's num_frames), the oracle's default n.
const TINY_FRAMES: usize = 4;

impl OraclePrior {
    /// The oracle of `cfg` on `gpu`, rendering `splats` (the Gaussians `cfg.reference`
    /// names, read by the caller: a run folder's format belongs to training); `vae` is the
    /// tiny backend's VAE for [`OracleLatent::Vae`].
    pub fn new(
        gpu: &Gpu,
        cfg: &OracleConfig,
        splats: &Splats,
        vae: Option<AutoencoderKLTemporalDecoder>,
    ) -> Result<OraclePrior> {
        cfg.validate()?;
        ensure!(
            cfg.latent == OracleLatent::Pixels || vae.is_some(),
            "the oracle's VAE latent needs the tiny VAE"
        );
        splats
            .validate()
            .with_context(|| format!("the oracle's reference {}", cfg.reference))?;
        let sh_degree = (splats.coeffs_per_channel() as f64).sqrt() as u32 - 1;
        let sched = EulerDiscrete::new(&SchedulerConfig::from_json(presets::SVD_SCHEDULER)?)?;
        Ok(OraclePrior {
            cfg: cfg.clone(),
            splats: GpuSplats::upload(gpu, splats)?,
            sh_degree,
            rast: Rasterizer::new(gpu),
            render: GsdRender::new(gpu),
            vae: vae.filter(|_| cfg.latent == OracleLatent::Vae),
            alphas_cumprod: sched.alphas_cumprod.clone(),
            frames: TINY_FRAMES,
            refs: RefCell::default(),
        })
    }

    /// z_ref of the trajectory and its spread s, from the cache when it was seen before (the
    /// same cameras and settings render the same reference, bit for bit).
    fn reference(&self, ctx: &Ctx, s: &VideoSettings, traj: &Trajectory) -> Result<(Tensor, f64)> {
        let key = format!("{:?}|{:?}|{:?}", traj.cams, traj.settings, s.encode_chunk);
        if let Some((_, z, sp)) = self.refs.borrow().entries.iter().find(|e| e.0 == key) {
            return Ok((z.clone(), *sp));
        }
        let _ng = ctx.no_grad();
        let frames = self.reference_frames(ctx, traj)?;
        let z_ref = self.encode(ctx, s, &frames)?;
        let spread = match self.cfg.spread {
            Some(v) => v,
            None => latent_std(ctx, &z_ref)?,
        };
        let mut cache = self.refs.borrow_mut();
        let bytes = 4 * z_ref.numel() as u64;
        if cache.bytes + bytes <= REF_CACHE_BYTES {
            cache.bytes += bytes;
            cache.entries.push((key, z_ref.clone(), spread));
        }
        Ok((z_ref, spread))
    }

    /// The reference's render of the trajectory as [F, 3, H, W] in [0, 1].
    fn reference_frames(&self, ctx: &Ctx, traj: &Trajectory) -> Result<Tensor> {
        let settings = crate::render::RenderSettings {
            sh_degree: self.sh_degree,
            ..*traj.settings
        };
        let r = self
            .render
            .render(&ctx.gpu, &self.rast, &self.splats, traj.cams, &settings)
            .context("rendering the oracle's reference")?;
        self.render.frames_tensor(ctx, &r)
    }
}

impl VideoPrior for OraclePrior {
    fn name(&self) -> &'static str {
        "oracle"
    }

    fn frames(&self) -> usize {
        self.frames
    }

    fn resolution_multiple(&self) -> usize {
        // the tiny VAE's 2 pixels per latent times the tiny UNet's 2 (the tiny backend's)
        4
    }

    fn alphas_cumprod(&self) -> &[f32] {
        &self.alphas_cumprod
    }

    fn encode(&self, ctx: &Ctx, s: &VideoSettings, frames: &Tensor) -> Result<Tensor> {
        let x = ctx.add_scalar(&ctx.scale(frames, 2.0)?, -1.0)?;
        let z = match &self.vae {
            None => x,
            Some(vae) => {
                let post = vae.encode_checkpointed(ctx, &x, s.encode_chunk)?;
                ctx.scale(&post.mean, vae.config.scaling_factor as f32)?
            }
        };
        let mut shape = vec![1];
        shape.extend_from_slice(z.shape());
        ctx.reshape(&z, &shape)
    }

    fn decode(&self, ctx: &Ctx, s: &VideoSettings, z: &Tensor) -> Result<Tensor> {
        let sh = z.shape();
        ensure!(
            sh.len() == 5 && sh[0] == 1,
            "latents {sh:?}: expected [1, F, C, h, w]"
        );
        let z = ctx.reshape(z, &sh[1..])?;
        let x = match &self.vae {
            None => z,
            Some(vae) => {
                let z = ctx.scale(&z, (1.0 / vae.config.scaling_factor) as f32)?;
                vae.decode_chunked_checkpointed(ctx, &z, s.decode_chunk)?
            }
        };
        ctx.scale(&ctx.add_scalar(&x, 1.0)?, 0.5)
    }

    /// The oracle sees the cameras, not y^j: nothing per pair.
    fn condition(
        &self,
        _ctx: &Ctx,
        _s: &VideoSettings,
        _y_j: &Tensor,
        _aug_noise: &Tensor,
    ) -> Result<VideoCondition> {
        Ok(VideoCondition::new(()))
    }

    /// z_ref of this trajectory (perturbed by `noise`·s), and s.
    fn for_trajectory(
        &self,
        ctx: &Ctx,
        s: &VideoSettings,
        _pair: &VideoCondition,
        traj: Option<&Trajectory>,
    ) -> Result<VideoCondition> {
        let Some(traj) = traj else {
            bail!("the oracle prior needs the step's trajectory cameras");
        };
        let (z_ref, spread) = self.reference(ctx, s, traj)?;
        let z_ref = if self.cfg.noise > 0.0 {
            let mut rng = Rng::new(traj.seed ^ 0x6f72_6163_6c65);
            let n: Vec<f32> = (0..z_ref.numel()).map(|_| rng.normal()).collect();
            let n = ctx.from_slice(&n, z_ref.shape())?;
            ctx.add(&z_ref, &ctx.scale(&n, (self.cfg.noise * spread) as f32)?)?
        } else {
            z_ref
        };
        Ok(VideoCondition::new(OracleCondition { z_ref, spread }))
    }

    fn predict_eps(
        &self,
        ctx: &Ctx,
        cond: &VideoCondition,
        x: &Tensor,
        level: usize,
    ) -> Result<Tensor> {
        let c: &OracleCondition = cond.get(self.name())?;
        ensure!(
            x.shape() == c.z_ref.shape(),
            "oracle: a latent {:?} for a reference latent {:?}",
            x.shape(),
            c.z_ref.shape()
        );
        posterior_eps(
            ctx,
            x,
            &c.z_ref,
            c.spread,
            self.alphas_cumprod[level] as f64,
        )
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

/// ε̂ of the exact denoiser of N(z_ref, s²·I) at x_t (module docs).
pub fn posterior_eps(
    ctx: &Ctx,
    x: &Tensor,
    z_ref: &Tensor,
    spread: f64,
    alpha_bar: f64,
) -> Result<Tensor> {
    let var = alpha_bar * spread * spread + 1.0 - alpha_bar;
    let k = (1.0 - alpha_bar).sqrt() / var;
    let centred = ctx.sub(x, &ctx.scale(z_ref, alpha_bar.sqrt() as f32)?)?;
    ctx.scale(&centred, k as f32)
}

/// The exact probability-flow ε̂ at level ᾱ_t of a latent that was z₀ at level 0 (x₀ =
/// √ᾱ₀·z₀), for the Gaussian of [`posterior_eps`]: what a fine DDIM inversion converges to.
pub fn closed_form_eps(z0: f64, z_ref: f64, spread: f64, alpha_bar_0: f64, alpha_bar: f64) -> f64 {
    let v = |a: f64| a * spread * spread + 1.0 - a;
    let u = alpha_bar_0.sqrt() * (z0 - z_ref) / v(alpha_bar_0).sqrt();
    u * ((1.0 - alpha_bar) / v(alpha_bar)).sqrt()
}

/// The population standard deviation of all elements of `z`, reduced on the device (one
/// scalar read back, not the latent).
fn latent_std(ctx: &Ctx, z: &Tensor) -> Result<f64> {
    let _ng = ctx.no_grad();
    let centred = ctx.sub(z, &ctx.mean_all(z)?)?;
    let var = ctx.scalar(&ctx.mean_all(&ctx.square(&centred)?)?)?;
    Ok((var.max(0.0) as f64).sqrt())
}
