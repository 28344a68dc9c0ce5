//! Stable Video Diffusion's VAE: diffusers `AutoencoderKLTemporalDecoder`. A 2-D encoder
//! (`Encoder` with `DownEncoderBlock2D`s, `UNetMidBlock2D` with attention, `double_z`) and
//! `quant_conv` give the posterior (`DiagonalGaussianDistribution`); the `TemporalDecoder`
//! (`MidBlockTemporalDecoder`, `UpBlockTemporalDecoder`s of [`SpatioTemporalResBlock`]s, and
//! the Conv3d `time_conv_out`) decodes latents of F frames jointly. There is no
//! `post_quant_conv`. Keys as in `vae/diffusion_pytorch_model.safetensors`.
//!
//! Latents here are unscaled: the pipeline multiplies encoder means by
//! [`AutoencoderKLTemporalDecoderConfig::scaling_factor`] and divides by it before decoding.

use super::hub::{read_config, ModelDir};
use super::layers::Linear;
use super::svd_blocks::{
    Conv, Downsample2D, GroupNorm, ImageOnly, MergeStrategy, ResnetBlock2D, SpatioTemporalArgs,
    SpatioTemporalResBlock, Upsample2D,
};
use super::weights::{Loader, Vb, Weights};
use crate::nn::{Ctx, Tensor};
use anyhow::{ensure, Result};
use serde::Deserialize;
use std::path::Path;
use std::rc::Rc;

/// `vae/config.json` (diffusers field names and defaults).
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct AutoencoderKLTemporalDecoderConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub down_block_types: Vec<String>,
    pub block_out_channels: Vec<usize>,
    pub layers_per_block: usize,
    pub latent_channels: usize,
    pub sample_size: usize,
    pub scaling_factor: f64,
    pub force_upcast: bool,
}

impl Default for AutoencoderKLTemporalDecoderConfig {
    fn default() -> Self {
        AutoencoderKLTemporalDecoderConfig {
            in_channels: 3,
            out_channels: 3,
            down_block_types: vec!["DownEncoderBlock2D".into()],
            block_out_channels: vec![64],
            layers_per_block: 1,
            latent_channels: 4,
            sample_size: 32,
            scaling_factor: 0.18215,
            force_upcast: true,
        }
    }
}

/// GroupNorm groups of every VAE norm (diffusers hard-codes 32 for this model).
const GROUPS: usize = 32;

impl AutoencoderKLTemporalDecoderConfig {
    pub fn from_json(text: &str) -> Result<Self> {
        let c: Self = serde_json::from_str(text)?;
        c.validate()?;
        Ok(c)
    }

    fn validate(&self) -> Result<()> {
        let bc = &self.block_out_channels;
        ensure!(!bc.is_empty(), "block_out_channels is empty");
        ensure!(
            self.down_block_types.len() == bc.len(),
            "{} down_block_types for {} block_out_channels",
            self.down_block_types.len(),
            bc.len()
        );
        for t in &self.down_block_types {
            ensure!(
                t == "DownEncoderBlock2D",
                "down block type {t:?} is not supported (DownEncoderBlock2D only)"
            );
        }
        for &c in bc {
            ensure!(
                c > 0 && c.is_multiple_of(GROUPS),
                "block_out_channels {c} is not a multiple of the {GROUPS} GroupNorm groups"
            );
        }
        ensure!(
            self.layers_per_block > 0,
            "layers_per_block must be at least 1"
        );
        ensure!(
            self.in_channels > 0 && self.out_channels > 0 && self.latent_channels > 0,
            "channel counts must be positive"
        );
        ensure!(
            self.scaling_factor.is_finite() && self.scaling_factor > 0.0,
            "scaling_factor {} must be positive",
            self.scaling_factor
        );
        Ok(())
    }

    /// Pixels per latent along each axis (2^(levels − 1)).
    pub fn downscale(&self) -> usize {
        1 << (self.block_out_channels.len() - 1)
    }
}

/// diffusers `Attention` as the VAE's mid blocks build it: GroupNorm (32 groups, eps 1e-6)
/// in front, one head over all channels, biases, residual connection.
pub struct VaeAttention {
    pub group_norm: GroupNorm,
    pub to_q: Linear,
    pub to_k: Linear,
    pub to_v: Linear,
    pub to_out: Linear,
}

impl VaeAttention {
    pub fn load(vb: &Vb, c: usize) -> Result<VaeAttention> {
        Ok(VaeAttention {
            group_norm: GroupNorm::load(&vb.pp("group_norm"), c, GROUPS, 1e-6)?,
            to_q: Linear::load(&vb.pp("to_q"), c, c, true)?,
            to_k: Linear::load(&vb.pp("to_k"), c, c, true)?,
            to_v: Linear::load(&vb.pp("to_v"), c, c, true)?,
            to_out: Linear::load(&vb.pp("to_out.0"), c, c, true)?,
        })
    }

    /// x [N, C, H, W] → x + attention over the H·W positions of each sample.
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
        let t = self.group_norm.forward(ctx, x)?;
        let t = ctx.transpose(&ctx.reshape(&t, &[n, c, h * w])?, 1, 2)?;
        let q = self.to_q.forward(ctx, &t)?;
        let k = self.to_k.forward(ctx, &t)?;
        let v = self.to_v.forward(ctx, &t)?;
        let o = single_head_attention(ctx, &q, &k, &v, (c as f32).powf(-0.5))?;
        let o = self.to_out.forward(ctx, &o)?;
        let o = ctx.reshape(&ctx.transpose(&o, 1, 2)?, &[n, c, h, w])?;
        ctx.add(&o, x)
    }
}

/// Bytes of one score block of the unfused attention (well under the 128 MiB binding limit).
const SCORE_BYTES: usize = 32 << 20;

/// softmax(q·kᵀ·scale)·v for q, k, v [N, L, D]. The fused kernel takes head sizes up to 128;
/// the VAE's single head has D = 512 at full size, so larger heads run unfused over blocks
/// of query rows whose [rows, L] scores stay below [`SCORE_BYTES`].
fn single_head_attention(
    ctx: &Ctx,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f32,
) -> Result<Tensor> {
    let d = q.shape()[2];
    if d.is_multiple_of(4) && d <= crate::nn::ops::attention::MAX_HEAD {
        return ctx.sdpa(q, k, v, scale);
    }
    blocked_attention(ctx, q, k, v, scale, SCORE_BYTES)
}

/// Unfused attention of q, k, v [N, L, D] over blocks of query rows whose scores
/// [N, rows, Lk] (f32) take at most `score_bytes` (at least one row per block).
pub fn blocked_attention(
    ctx: &Ctx,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f32,
    score_bytes: usize,
) -> Result<Tensor> {
    ensure!(
        q.rank() == 3 && k.rank() == 3 && v.rank() == 3,
        "attention of {:?}, {:?}, {:?}",
        q.shape(),
        k.shape(),
        v.shape()
    );
    let (n, l, lk) = (q.shape()[0], q.shape()[1], k.shape()[1]);
    let rows = (score_bytes / (4 * n * lk).max(1)).clamp(1, l.max(1));
    if rows >= l {
        return ctx.attention(q, k, v, scale);
    }
    let parts = (0..l)
        .step_by(rows)
        .map(|r0| ctx.attention(&ctx.narrow(q, 1, r0, rows.min(l - r0))?, k, v, scale))
        .collect::<Result<Vec<_>>>()?;
    ctx.concat(&parts.iter().collect::<Vec<_>>(), 1)
}

/// diffusers `DownEncoderBlock2D`: ResNet blocks, then a stride-2 conv (padding 0).
pub struct DownEncoderBlock2D {
    pub resnets: Vec<ResnetBlock2D>,
    pub downsampler: Option<Downsample2D>,
}

/// diffusers `UNetMidBlock2D` without time embedding: resnet, (attention, resnet)×1.
pub struct UNetMidBlock2D {
    pub resnets: Vec<ResnetBlock2D>,
    pub attention: VaeAttention,
}

impl UNetMidBlock2D {
    fn load(vb: &Vb, c: usize) -> Result<Self> {
        Ok(UNetMidBlock2D {
            resnets: (0..2)
                .map(|i| ResnetBlock2D::load(&vb.pp("resnets").pp(i), c, c, None, GROUPS, 1e-6))
                .collect::<Result<_>>()?,
            attention: VaeAttention::load(&vb.pp("attentions.0"), c)?,
        })
    }

    fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let h = self.resnets[0].forward(ctx, x, None)?;
        let h = self.attention.forward(ctx, &h)?;
        self.resnets[1].forward(ctx, &h, None)
    }
}

/// diffusers `Encoder` with `double_z`: image → [N, 2·latent, H/s, W/s] moments.
pub struct Encoder {
    pub conv_in: Conv,
    pub down_blocks: Vec<DownEncoderBlock2D>,
    pub mid_block: UNetMidBlock2D,
    pub conv_norm_out: GroupNorm,
    pub conv_out: Conv,
}

impl Encoder {
    fn load(vb: &Vb, c: &AutoencoderKLTemporalDecoderConfig) -> Result<Encoder> {
        let bc = &c.block_out_channels;
        let mut down_blocks = Vec::with_capacity(bc.len());
        let mut prev = bc[0];
        for (i, &out) in bc.iter().enumerate() {
            let b = vb.pp("down_blocks").pp(i);
            let resnets = (0..c.layers_per_block)
                .map(|j| {
                    let cin = if j == 0 { prev } else { out };
                    ResnetBlock2D::load(&b.pp("resnets").pp(j), cin, out, None, GROUPS, 1e-6)
                })
                .collect::<Result<_>>()?;
            let downsampler = if i + 1 < bc.len() {
                Some(Downsample2D::load(&b.pp("downsamplers.0"), out, out, 0)?)
            } else {
                None
            };
            down_blocks.push(DownEncoderBlock2D {
                resnets,
                downsampler,
            });
            prev = out;
        }
        let last = *bc.last().expect("validated");
        Ok(Encoder {
            conv_in: Conv::load(&vb.pp("conv_in"), c.in_channels, bc[0], 3, 1, 1)?,
            down_blocks,
            mid_block: UNetMidBlock2D::load(&vb.pp("mid_block"), last)?,
            conv_norm_out: GroupNorm::load(&vb.pp("conv_norm_out"), last, GROUPS, 1e-6)?,
            conv_out: Conv::load(&vb.pp("conv_out"), last, 2 * c.latent_channels, 3, 1, 1)?,
        })
    }

    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let mut h = self.conv_in.forward(ctx, x)?;
        for b in &self.down_blocks {
            for r in &b.resnets {
                h = r.forward(ctx, &h, None)?;
            }
            if let Some(d) = &b.downsampler {
                h = d.forward(ctx, &h)?;
            }
        }
        let h = self.mid_block.forward(ctx, &h)?;
        let h = ctx.silu(&self.conv_norm_out.forward(ctx, &h)?)?;
        self.conv_out.forward(ctx, &h)
    }
}

/// The decoder's SpatioTemporalResBlock settings (diffusers `MidBlockTemporalDecoder`,
/// `UpBlockTemporalDecoder`): no time embedding, eps 1e-6 / temporal 1e-5, a learned
/// mix with the spatial and temporal roles switched.
fn decoder_resblock(vb: &Vb, cin: usize, cout: usize) -> Result<SpatioTemporalResBlock> {
    let a = SpatioTemporalArgs {
        temporal_eps: Some(1e-5),
        merge_strategy: MergeStrategy::Learned,
        switch_spatial_to_temporal_mix: true,
        ..SpatioTemporalArgs::new(cin, cout, None)
    };
    SpatioTemporalResBlock::load(vb, &a)
}

/// diffusers `MidBlockTemporalDecoder`: resnets[0], then (attention, resnets[1]). Like
/// diffusers (`zip(resnets[1:], attentions)` with one attention), resnets past the second
/// are loaded but not run, and with a single resnet the attention is not run.
pub struct MidBlockTemporalDecoder {
    pub resnets: Vec<SpatioTemporalResBlock>,
    pub attention: VaeAttention,
}

impl MidBlockTemporalDecoder {
    fn load(vb: &Vb, c: usize, layers: usize) -> Result<Self> {
        Ok(MidBlockTemporalDecoder {
            resnets: (0..layers)
                .map(|i| decoder_resblock(&vb.pp("resnets").pp(i), c, c))
                .collect::<Result<_>>()?,
            attention: VaeAttention::load(&vb.pp("attentions.0"), c)?,
        })
    }

    fn forward(&self, ctx: &Ctx, x: &Tensor, io: &ImageOnly) -> Result<Tensor> {
        let mut h = self.resnets[0].forward(ctx, x, None, io)?;
        if let Some(r) = self.resnets.get(1) {
            h = self.attention.forward(ctx, &h)?;
            h = r.forward(ctx, &h, None, io)?;
        }
        Ok(h)
    }
}

/// diffusers `UpBlockTemporalDecoder`: SpatioTemporalResBlocks, then nearest ×2 + conv.
pub struct UpBlockTemporalDecoder {
    pub resnets: Vec<SpatioTemporalResBlock>,
    pub upsampler: Option<Upsample2D>,
}

/// diffusers `TemporalDecoder`: latents of F frames → images, frames mixed by the temporal
/// ResNets and the final Conv3d `time_conv_out` (kernel (3, 1, 1)).
pub struct TemporalDecoder {
    pub conv_in: Conv,
    pub mid_block: MidBlockTemporalDecoder,
    pub up_blocks: Vec<UpBlockTemporalDecoder>,
    pub conv_norm_out: GroupNorm,
    pub conv_out: Conv,
    pub time_conv_out: Conv,
}

impl TemporalDecoder {
    fn load(vb: &Vb, c: &AutoencoderKLTemporalDecoderConfig) -> Result<TemporalDecoder> {
        let bc = &c.block_out_channels;
        let last = *bc.last().expect("validated");
        let mut up_blocks = Vec::with_capacity(bc.len());
        let mut prev = last;
        for (i, &out) in bc.iter().rev().enumerate() {
            let b = vb.pp("up_blocks").pp(i);
            let resnets = (0..c.layers_per_block + 1)
                .map(|j| {
                    let cin = if j == 0 { prev } else { out };
                    decoder_resblock(&b.pp("resnets").pp(j), cin, out)
                })
                .collect::<Result<_>>()?;
            let upsampler = if i + 1 < bc.len() {
                Some(Upsample2D::load(&b.pp("upsamplers.0"), out, out)?)
            } else {
                None
            };
            up_blocks.push(UpBlockTemporalDecoder { resnets, upsampler });
            prev = out;
        }
        let oc = c.out_channels;
        Ok(TemporalDecoder {
            conv_in: Conv::load(&vb.pp("conv_in"), c.latent_channels, last, 3, 1, 1)?,
            mid_block: MidBlockTemporalDecoder::load(
                &vb.pp("mid_block"),
                last,
                c.layers_per_block,
            )?,
            up_blocks,
            conv_norm_out: GroupNorm::load(&vb.pp("conv_norm_out"), bc[0], GROUPS, 1e-6)?,
            conv_out: Conv::load(&vb.pp("conv_out"), bc[0], oc, 3, 1, 1)?,
            time_conv_out: Conv::load_temporal(&vb.pp("time_conv_out"), oc, oc)?,
        })
    }

    /// z [B·F, latent, h, w] with F = `num_frames` → [B·F, out, h·s, w·s].
    pub fn forward(&self, ctx: &Ctx, z: &Tensor, num_frames: usize) -> Result<Tensor> {
        let mut h = z.clone();
        for stage in self.stages() {
            h = self.stage(ctx, stage, &h, num_frames)?;
        }
        Ok(h)
    }

    /// [`Self::forward`] with each stage (conv_in + mid block, every up-block ResNet and
    /// upsampler, the output convs) inside its own [`Ctx::checkpoint`]: the graph keeps only
    /// the stage inputs and the backward rebuilds one stage's activations at a time. Same
    /// values and gradients.
    pub fn forward_checkpointed(
        self: &Rc<Self>,
        ctx: &Ctx,
        z: &Tensor,
        num_frames: usize,
    ) -> Result<Tensor> {
        let mut h = z.clone();
        for stage in self.stages() {
            let me = self.clone();
            h = ctx
                .checkpoint(&[h], move |ctx, xs| {
                    Ok(vec![me.stage(ctx, stage, &xs[0], num_frames)?])
                })?
                .remove(0);
        }
        Ok(h)
    }

    fn stages(&self) -> Vec<Stage> {
        let mut v = vec![Stage::In];
        for (b, block) in self.up_blocks.iter().enumerate() {
            v.extend((0..block.resnets.len()).map(|r| Stage::Resnet(b, r)));
            if block.upsampler.is_some() {
                v.push(Stage::Upsample(b));
            }
        }
        v.push(Stage::Out);
        v
    }

    fn stage(&self, ctx: &Ctx, stage: Stage, h: &Tensor, num_frames: usize) -> Result<Tensor> {
        let io = ImageOnly::videos(h.shape()[0] / num_frames, num_frames);
        match stage {
            Stage::In => self
                .mid_block
                .forward(ctx, &self.conv_in.forward(ctx, h)?, &io),
            Stage::Resnet(b, r) => self.up_blocks[b].resnets[r].forward(ctx, h, None, &io),
            Stage::Upsample(b) => {
                let u = self.up_blocks[b].upsampler.as_ref().expect("listed");
                u.forward(ctx, h, None)
            }
            Stage::Out => {
                let h = ctx.silu(&self.conv_norm_out.forward(ctx, h)?)?;
                let h = self.conv_out.forward(ctx, &h)?;
                let (hh, ww) = (h.shape()[2], h.shape()[3]);
                let t = super::svd_blocks::to_channels_frames(ctx, &h, io.batch, num_frames)?;
                let t = self.time_conv_out.forward(ctx, &t)?;
                super::svd_blocks::from_channels_frames(ctx, &t, hh, ww)
            }
        }
    }
}

/// A piece of [`TemporalDecoder::forward`].
#[derive(Debug, Clone, Copy)]
enum Stage {
    In,
    Resnet(usize, usize),
    Upsample(usize),
    Out,
}

/// diffusers `DiagonalGaussianDistribution` of the encoder's moments.
pub struct Posterior {
    /// [N, latent, h, w], unscaled.
    pub mean: Tensor,
    /// Clamped to [−30, 20] as diffusers does.
    pub logvar: Tensor,
}

impl Posterior {
    /// Splits moments [N, 2·latent, h, w] into mean and clamped logvar.
    pub fn from_moments(ctx: &Ctx, moments: &Tensor) -> Result<Posterior> {
        let c = moments.shape()[1] / 2;
        let mean = ctx.narrow(moments, 1, 0, c)?;
        let raw = ctx.narrow(moments, 1, c, c)?;
        // clamp(x, lo, hi) = x − relu(x − hi) + relu(lo − x): exact inside the range,
        // zero gradient outside, like torch.clamp
        let over = ctx.relu(&ctx.add_scalar(&raw, -20.0)?)?;
        let under = ctx.relu(&ctx.add_scalar(&ctx.neg(&raw)?, -30.0)?)?;
        let logvar = ctx.add(&ctx.sub(&raw, &over)?, &under)?;
        Ok(Posterior { mean, logvar })
    }

    /// exp(logvar / 2).
    pub fn std(&self, ctx: &Ctx) -> Result<Tensor> {
        ctx.exp(&ctx.scale(&self.logvar, 0.5)?)
    }

    /// mean + std·noise, for noise of the mean's shape.
    pub fn sample_with(&self, ctx: &Ctx, noise: &Tensor) -> Result<Tensor> {
        ensure!(
            noise.shape() == self.mean.shape(),
            "noise {:?} for a posterior of {:?}",
            noise.shape(),
            self.mean.shape()
        );
        ctx.add(&self.mean, &ctx.mul(&self.std(ctx)?, noise)?)
    }

    /// [`Posterior::sample_with`] standard normal noise drawn from `seed` ([`crate::rng::Rng`],
    /// row-major); not torch's generator, so samples differ from diffusers' for one seed.
    pub fn sample(&self, ctx: &Ctx, seed: u64) -> Result<Tensor> {
        let noise = normal_noise(seed, self.mean.numel());
        let noise = ctx.from_slice(&noise, self.mean.shape())?;
        self.sample_with(ctx, &noise)
    }
}

/// `n` standard normal values from `seed`.
pub fn normal_noise(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = crate::rng::Rng::new(seed);
    (0..n).map(|_| rng.normal()).collect()
}

/// diffusers `AutoencoderKLTemporalDecoder`.
pub struct AutoencoderKLTemporalDecoder {
    pub config: AutoencoderKLTemporalDecoderConfig,
    // shared with the closures of the checkpointed variants
    pub encoder: Rc<Encoder>,
    pub quant_conv: Rc<Conv>,
    pub decoder: Rc<TemporalDecoder>,
}

impl AutoencoderKLTemporalDecoder {
    /// Bytes of the decoder's widest per-frame activation (f32) for h×w latents: an up
    /// block's input or its upsampled output (at SVD's 576×1024, 256 channels at full
    /// resolution: 604 MB). A chunk of n frames holds n of them in one buffer.
    pub fn decode_frame_bytes(&self, h: usize, w: usize) -> u64 {
        let bc = &self.config.block_out_channels;
        let (mut hh, mut ww) = (h as u64, w as u64);
        let mut prev = *bc.last().expect("a block") as u64;
        let mut widest = prev * hh * ww;
        for (i, &out) in bc.iter().rev().enumerate() {
            let out = out as u64;
            widest = widest.max(prev.max(out) * hh * ww);
            if i + 1 < bc.len() {
                (hh, ww) = (2 * hh, 2 * ww);
                widest = widest.max(out * hh * ww);
            }
            prev = out;
        }
        4 * widest
    }

    /// Builds from `weights`; fails listing every missing, unexpected or mis-shaped key.
    pub fn new(
        ctx: &Ctx,
        config: &AutoencoderKLTemporalDecoderConfig,
        weights: &Weights,
    ) -> Result<Self> {
        config.validate()?;
        let loader = Loader::new(ctx, weights);
        let vb = loader.root();
        let l2 = 2 * config.latent_channels;
        let model = AutoencoderKLTemporalDecoder {
            config: config.clone(),
            encoder: Rc::new(Encoder::load(&vb.pp("encoder"), config)?),
            quant_conv: Rc::new(Conv::load(&vb.pp("quant_conv"), l2, l2, 1, 1, 0)?),
            decoder: Rc::new(TemporalDecoder::load(&vb.pp("decoder"), config)?),
        };
        loader.finish("AutoencoderKLTemporalDecoder", &[])?;
        Ok(model)
    }

    /// A diffusers `vae/` folder: `config.json` + weights as [`ModelDir::weights`] finds them
    /// (fp32 preferred, fp16 variants and sharded indexes too; f16 files stay f16 on the
    /// device).
    pub fn from_folder(ctx: &Ctx, dir: &Path) -> Result<Self> {
        let dir = ModelDir {
            dir: dir.to_path_buf(),
        };
        let config = read_config(
            &dir.config_path(),
            AutoencoderKLTemporalDecoderConfig::from_json,
        )?;
        AutoencoderKLTemporalDecoder::new(ctx, &config, &dir.weights()?)
    }

    /// Pixels per latent along each axis.
    pub fn downscale(&self) -> usize {
        self.config.downscale()
    }

    /// images [N, 3, H, W] in [−1, 1] (H, W multiples of [`Self::downscale`]) → posterior of
    /// unscaled latents [N, latent, H/s, W/s].
    pub fn encode(&self, ctx: &Ctx, x: &Tensor) -> Result<Posterior> {
        self.check_images(x)?;
        let h = self.encoder.forward(ctx, x)?;
        let moments = self.quant_conv.forward(ctx, &h)?;
        Posterior::from_moments(ctx, &moments)
    }

    /// [`Self::encode`] for training: `chunk` images at a time inside [`Ctx::checkpoint`], so
    /// the backward keeps only the images and rebuilds one chunk's activations at a time.
    /// The encoder treats images independently: values equal those of one call.
    pub fn encode_checkpointed(&self, ctx: &Ctx, x: &Tensor, chunk: usize) -> Result<Posterior> {
        self.check_images(x)?;
        ensure!(chunk > 0, "encode chunk size must be at least 1");
        let n = x.shape()[0];
        let parts = (0..n)
            .step_by(chunk)
            .map(|i| {
                let xc = ctx.narrow(x, 0, i, chunk.min(n - i))?;
                let (enc, qc) = (self.encoder.clone(), self.quant_conv.clone());
                let mut out = ctx.checkpoint(&[xc], move |ctx, xs| {
                    let h = enc.forward(ctx, &xs[0])?;
                    Ok(vec![qc.forward(ctx, &h)?])
                })?;
                Ok(out.remove(0))
            })
            .collect::<Result<Vec<_>>>()?;
        let moments = ctx.concat(&parts.iter().collect::<Vec<_>>(), 0)?;
        Posterior::from_moments(ctx, &moments)
    }

    fn check_images(&self, x: &Tensor) -> Result<()> {
        let s = self.downscale();
        ensure!(
            x.rank() == 4 && x.shape()[1] == self.config.in_channels,
            "VAE input {:?}: expected [N, {}, H, W]",
            x.shape(),
            self.config.in_channels
        );
        ensure!(
            x.shape()[0] > 0
                && x.shape()[2] > 0
                && x.shape()[2].is_multiple_of(s)
                && x.shape()[3].is_multiple_of(s),
            "VAE input {:?}: height and width must be positive multiples of {s}",
            x.shape()
        );
        Ok(())
    }

    fn check_latents(&self, z: &Tensor, num_frames: usize) -> Result<()> {
        ensure!(
            z.rank() == 4 && z.shape()[1] == self.config.latent_channels && z.shape()[0] > 0,
            "latents {:?}: expected [frames, {}, h, w]",
            z.shape(),
            self.config.latent_channels
        );
        ensure!(
            num_frames > 0 && z.shape()[0].is_multiple_of(num_frames),
            "{} latent frames are not a whole number of {num_frames}-frame videos",
            z.shape()[0]
        );
        Ok(())
    }

    /// Unscaled latents [B·F, latent, h, w] of B videos of `num_frames` frames → images
    /// [B·F, out, h·s, w·s] (diffusers `decode(z, num_frames)`).
    pub fn decode(&self, ctx: &Ctx, z: &Tensor, num_frames: usize) -> Result<Tensor> {
        self.check_latents(z, num_frames)?;
        self.decoder.forward(ctx, z, num_frames)
    }

    /// What the SVD pipeline's `decode_latents` does with `decode_chunk_size`: consecutive
    /// groups of `chunk` latent frames (the last one shorter) decoded separately, each as one
    /// video of its own length, so frames in different chunks do not see each other.
    pub fn decode_chunked(&self, ctx: &Ctx, z: &Tensor, chunk: usize) -> Result<Tensor> {
        self.chunks(ctx, z, chunk, |z, len| self.decode(ctx, z, len))
    }

    /// [`Self::decode_chunked`] for training: each chunk runs stage by stage inside
    /// [`Ctx::checkpoint`]s ([`TemporalDecoder::forward_checkpointed`]), so the backward
    /// keeps the stage inputs and rebuilds one stage's activations at a time. Same values
    /// and gradients.
    pub fn decode_chunked_checkpointed(
        &self,
        ctx: &Ctx,
        z: &Tensor,
        chunk: usize,
    ) -> Result<Tensor> {
        self.chunks(ctx, z, chunk, |z, len| {
            self.decoder.forward_checkpointed(ctx, z, len)
        })
    }

    /// `f(latents of a chunk, its length)` over consecutive chunks, concatenated.
    fn chunks(
        &self,
        ctx: &Ctx,
        z: &Tensor,
        chunk: usize,
        f: impl Fn(&Tensor, usize) -> Result<Tensor>,
    ) -> Result<Tensor> {
        ensure!(chunk > 0, "decode chunk size must be at least 1");
        self.check_latents(z, 1)?;
        let n = z.shape()[0];
        if n <= chunk {
            return f(z, n);
        }
        let parts = (0..n)
            .step_by(chunk)
            .map(|i| {
                let len = chunk.min(n - i);
                f(&ctx.narrow(z, 0, i, len)?, len)
            })
            .collect::<Result<Vec<_>>>()?;
        ctx.concat(&parts.iter().collect::<Vec<_>>(), 0)
    }
}
