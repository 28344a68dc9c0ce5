//! Stable Video Diffusion's denoiser: diffusers' `UNetSpatioTemporalConditionModel`
//! (unet_spatio_temporal_condition.py), with its spatio-temporal down/mid/up blocks
//! (unet_3d_blocks.py), `TransformerSpatioTemporalModel` (transformer_temporal.py) and the
//! `BasicTransformerBlock` / `TemporalBasicTransformerBlock` of attention.py. Keys as in
//! `unet/diffusion_pytorch_model.safetensors`. The ResNet-family blocks live in
//! [`svd_blocks`](super::svd_blocks), shared with the VAE.
//!
//! Layout: frames are folded into the batch (`[B·F, C, H, W]`) as diffusers does;
//! temporal layers regroup them per pixel. Where one activation would not fit one buffer
//! (SVD's native 576×1024 at 14 or 25 frames) the blocks run on frame tiles
//! ([`svd_tiles`](super::svd_tiles)); [`UNetSpatioTemporalConditionModel::forward`] picks
//! the tiles from [`crate::nn::CtxOptions::tile_bytes`].

use super::hub::{read_config, ModelDir};
use super::layers::{LayerNorm, Linear};
use super::svd_blocks::{
    blend, frames_alpha, AlphaBlender, Conv, Downsample2D, GroupNorm, ImageOnly, MergeStrategy,
    SpatioTemporalArgs, SpatioTemporalResBlock, Upsample2D,
};
use super::svd_tiles::{rows, tile_ranges, Tiles};
use super::weights::{Loader, Vb, Weights};
use crate::nn::{Ctx, Tensor};
use anyhow::{bail, ensure, Result};
use serde::Deserialize;
use std::path::Path;

/// One value for every block, or one per block (diffusers accepts both).
#[derive(Debug, Clone, Deserialize, PartialEq, Eq)]
#[serde(untagged)]
pub enum PerBlock {
    One(usize),
    Each(Vec<usize>),
}

impl PerBlock {
    /// The value for each of `n` blocks.
    pub fn expand(&self, what: &str, n: usize) -> Result<Vec<usize>> {
        match self {
            PerBlock::One(v) => Ok(vec![*v; n]),
            PerBlock::Each(v) if v.len() == n => Ok(v.clone()),
            PerBlock::Each(v) => bail!("{what}: {} values for {n} blocks", v.len()),
        }
    }
}

/// `unet/config.json` (diffusers field names and defaults; unknown fields such as
/// `_class_name` are ignored).
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct UNetSpatioTemporalConfig {
    pub sample_size: Option<serde_json::Value>,
    pub in_channels: usize,
    pub out_channels: usize,
    pub down_block_types: Vec<String>,
    pub up_block_types: Vec<String>,
    pub block_out_channels: Vec<usize>,
    pub addition_time_embed_dim: usize,
    pub projection_class_embeddings_input_dim: usize,
    pub layers_per_block: PerBlock,
    pub cross_attention_dim: PerBlock,
    pub transformer_layers_per_block: PerBlock,
    pub num_attention_heads: PerBlock,
    pub num_frames: usize,
}

/// The defaults of diffusers' `UNetSpatioTemporalConditionModel.__init__`.
impl Default for UNetSpatioTemporalConfig {
    fn default() -> Self {
        let names = |n: [&str; 4]| n.map(String::from).to_vec();
        UNetSpatioTemporalConfig {
            sample_size: None,
            in_channels: 8,
            out_channels: 4,
            down_block_types: names([CROSS_DOWN, CROSS_DOWN, CROSS_DOWN, DOWN]),
            up_block_types: names([UP, CROSS_UP, CROSS_UP, CROSS_UP]),
            block_out_channels: vec![320, 640, 1280, 1280],
            addition_time_embed_dim: 256,
            projection_class_embeddings_input_dim: 768,
            layers_per_block: PerBlock::One(2),
            cross_attention_dim: PerBlock::One(1024),
            transformer_layers_per_block: PerBlock::One(1),
            num_attention_heads: PerBlock::Each(vec![5, 10, 20, 20]),
            num_frames: 25,
        }
    }
}

const CROSS_DOWN: &str = "CrossAttnDownBlockSpatioTemporal";
const DOWN: &str = "DownBlockSpatioTemporal";
const CROSS_UP: &str = "CrossAttnUpBlockSpatioTemporal";
const UP: &str = "UpBlockSpatioTemporal";

/// GroupNorm groups of every norm in the model.
const GROUPS: usize = 32;

/// The per-block settings, expanded and checked.
#[derive(Debug, Clone)]
pub struct Levels {
    pub layers: Vec<usize>,
    pub cross_dim: Vec<usize>,
    pub transformer_layers: Vec<usize>,
    pub heads: Vec<usize>,
}

impl UNetSpatioTemporalConfig {
    pub fn from_json(text: &str) -> Result<UNetSpatioTemporalConfig> {
        let c: UNetSpatioTemporalConfig = serde_json::from_str(text)?;
        c.levels()?;
        Ok(c)
    }

    /// The published `unet/config.json` values (diffusers' defaults).
    pub fn published() -> UNetSpatioTemporalConfig {
        serde_json::from_str("{}").expect("defaults parse")
    }

    /// Per-block values; an error for configs this implementation does not take.
    pub fn levels(&self) -> Result<Levels> {
        let n = self.block_out_channels.len();
        ensure!(n > 0, "block_out_channels is empty");
        ensure!(
            self.down_block_types.len() == n && self.up_block_types.len() == n,
            "{} down and {} up block types for {n} block_out_channels",
            self.down_block_types.len(),
            self.up_block_types.len()
        );
        for t in &self.down_block_types {
            ensure!(
                t == CROSS_DOWN || t == DOWN,
                "down block type {t:?} (expected {CROSS_DOWN} or {DOWN})"
            );
        }
        for t in &self.up_block_types {
            ensure!(
                t == CROSS_UP || t == UP,
                "up block type {t:?} (expected {CROSS_UP} or {UP})"
            );
        }
        for &c in &self.block_out_channels {
            ensure!(
                c > 0 && c.is_multiple_of(GROUPS),
                "block_out_channels {c} is not a multiple of the {GROUPS} GroupNorm groups"
            );
        }
        let heads = self.num_attention_heads.expand("num_attention_heads", n)?;
        for (&c, &h) in self.block_out_channels.iter().zip(&heads) {
            ensure!(
                h > 0 && c.is_multiple_of(h),
                "{c} channels do not split into {h} attention heads"
            );
        }
        ensure!(
            self.in_channels > 0 && self.out_channels > 0,
            "in_channels and out_channels must be positive"
        );
        let t_dim = self.addition_time_embed_dim;
        ensure!(
            t_dim > 0 && self.projection_class_embeddings_input_dim.is_multiple_of(t_dim),
            "projection_class_embeddings_input_dim {} is not a multiple of addition_time_embed_dim {t_dim}",
            self.projection_class_embeddings_input_dim
        );
        Ok(Levels {
            layers: self.layers_per_block.expand("layers_per_block", n)?,
            cross_dim: self.cross_attention_dim.expand("cross_attention_dim", n)?,
            transformer_layers: self
                .transformer_layers_per_block
                .expand("transformer_layers_per_block", n)?,
            heads,
        })
    }

    /// Number of `added_time_ids` per sample (3 in SVD: fps − 1, motion bucket, noise aug).
    pub fn time_ids(&self) -> usize {
        self.projection_class_embeddings_input_dim / self.addition_time_embed_dim
    }

    /// Bytes of the widest per-frame activation at h×w latents (f32): an up block's input,
    /// the level's skip and the state from below concatenated, with the one-pixel border a
    /// 3×3 conv pads it by when it runs in row bands. Every layer's other buffers
    /// are at most that wide per frame (feed-forward projections and conv column matrices
    /// split themselves).
    pub fn frame_bytes(&self, h: usize, w: usize) -> u64 {
        let ch = &self.block_out_channels;
        let n = ch.len();
        let (mut hh, mut ww) = (h, w);
        let mut widest = 0u64;
        for i in 0..n {
            let below = ch[(i + 1).min(n - 1)].max(ch[i]);
            let skip = ch[i].max(ch[i.saturating_sub(1)]);
            widest = widest.max(((below + skip) * (hh + 2) * (ww + 2) * 4) as u64);
            (hh, ww) = (hh.div_ceil(2), ww.div_ceil(2));
        }
        widest
    }

    /// The UNet's frames per tile at h×w latents: as many as keep [`Self::frame_bytes`] under
    /// [`crate::nn::CtxOptions::tile_bytes`].
    pub fn frames_per_tile(&self, ctx: &Ctx, h: usize, w: usize) -> Result<usize> {
        let widest = self.frame_bytes(h, w);
        let fit = ctx.tile_bytes() / widest.max(1);
        ensure!(
            fit >= 1,
            "one frame of {h}×{w} latents needs {} MiB in the UNet's widest layer, above the \
             {} MiB one buffer may hold on this adapter",
            widest >> 20,
            ctx.tile_bytes() >> 20
        );
        Ok(fit as usize)
    }
}

/// diffusers' `get_timestep_embedding` with `flip_sin_to_cos=True`, `downscale_freq_shift=0`
/// (`Timesteps(dim, True, 0)`): row i = [cos(tᵢ·f), sin(tᵢ·f)] with f_j = 10000^(−j/half),
/// zero-padded to odd `dim`. The frequencies and products are rounded to f32 as torch does,
/// so that large timesteps (the motion bucket, ~127) give the same phases.
pub fn timestep_embedding(t: &[f32], dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let freqs: Vec<f32> = (0..half)
        .map(|j| {
            let e = (-(10000f64.ln()) as f32) * j as f32 / half as f32;
            e.exp()
        })
        .collect();
    let mut out = vec![0f32; t.len() * dim];
    for (i, &ti) in t.iter().enumerate() {
        let row = &mut out[i * dim..(i + 1) * dim];
        for (j, &f) in freqs.iter().enumerate() {
            let a = (ti * f) as f64;
            row[j] = a.cos() as f32;
            row[half + j] = a.sin() as f32;
        }
    }
    out
}

/// diffusers' `TimestepEmbedding`: linear_1 → SiLU → linear_2.
pub struct TimestepEmbedding {
    pub linear_1: Linear,
    pub linear_2: Linear,
}

impl TimestepEmbedding {
    pub fn load(vb: &Vb, n_in: usize, hidden: usize, n_out: usize) -> Result<Self> {
        Ok(TimestepEmbedding {
            linear_1: Linear::load(&vb.pp("linear_1"), n_in, hidden, true)?,
            linear_2: Linear::load(&vb.pp("linear_2"), hidden, n_out, true)?,
        })
    }

    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let h = ctx.silu(&self.linear_1.forward(ctx, x)?)?;
        self.linear_2.forward(ctx, &h)
    }
}

/// `f` applied to row blocks of `x` (split along axis 0) so that no block's widest
/// intermediate (`bytes_per_row` each row) exceeds `budget`; one call when it fits.
fn by_rows(
    ctx: &Ctx,
    x: &Tensor,
    bytes_per_row: u64,
    budget: u64,
    f: impl Fn(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    let rows = x.shape()[0];
    let fit = (budget / bytes_per_row.max(1)).max(1) as usize;
    if fit >= rows {
        return f(x);
    }
    let mut parts = Vec::with_capacity(rows.div_ceil(fit));
    for r0 in (0..rows).step_by(fit) {
        parts.push(f(&ctx.narrow(x, 0, r0, fit.min(rows - r0))?)?);
    }
    ctx.concat(&parts.iter().collect::<Vec<_>>(), 0)
}

/// diffusers' `Attention` as SVD configures it: to_q/to_k/to_v without bias, to_out.0 with
/// one, heads of `dim_head` channels, scale dim_head^−½, softmax over the keys (the fused
/// `sdpa`: memory linear in the sequence lengths, no score matrix). Every buffer here
/// (projections, the head-major copies [G, heads, L, dim_head], the output) has the size
/// of the input or the context, so it fits the binding limit whenever they do: at SVD's
/// 576×1024 the spatial layers see 9216 tokens per frame and the temporal ones 25 frames per
/// pixel without any larger buffer; the UNet's frame tiles and pixel bands keep the inputs
/// themselves under the limit.
pub struct Attention {
    pub to_q: Linear,
    pub to_k: Linear,
    pub to_v: Linear,
    pub to_out: Linear,
    pub heads: usize,
}

impl Attention {
    pub fn load(vb: &Vb, query_dim: usize, context_dim: usize, heads: usize) -> Result<Self> {
        // inner = heads · dim_head = query_dim in every SVD block
        Ok(Attention {
            to_q: Linear::load(&vb.pp("to_q"), query_dim, query_dim, false)?,
            to_k: Linear::load(&vb.pp("to_k"), context_dim, query_dim, false)?,
            to_v: Linear::load(&vb.pp("to_v"), context_dim, query_dim, false)?,
            to_out: Linear::load(&vb.pp("to_out.0"), query_dim, query_dim, true)?,
            heads,
        })
    }

    /// x [G, Lq, D] attends to context [G, Lk, Dc] (x itself when `None`) → [G, Lq, D].
    pub fn forward(&self, ctx: &Ctx, x: &Tensor, context: Option<&Tensor>) -> Result<Tensor> {
        let (g, lq, d) = (x.shape()[0], x.shape()[1], x.shape()[2]);
        let hd = d / self.heads;
        let c = context.unwrap_or(x);
        let split = |y: Tensor, len: usize| -> Result<Tensor> {
            let y = ctx.reshape(&y, &[g, len, self.heads, hd])?;
            ctx.permute(&y, &[0, 2, 1, 3])
        };
        let lk = c.shape()[1];
        let q = split(self.to_q.forward(ctx, x)?, lq)?;
        let k = split(self.to_k.forward(ctx, c)?, lk)?;
        let v = split(self.to_v.forward(ctx, c)?, lk)?;
        let scale = (hd as f32).powf(-0.5);
        let o = if hd.is_multiple_of(4) && hd <= crate::nn::ops::attention::MAX_HEAD {
            ctx.sdpa(&q, &k, &v, scale)?
        } else {
            ctx.attention(&q, &k, &v, scale)?
        };
        let o = ctx.reshape(&ctx.permute(&o, &[0, 2, 1, 3])?, &[g, lq, d])?;
        self.to_out.forward(ctx, &o)
    }
}

/// diffusers' `FeedForward` with `activation_fn="geglu"`: net.0.proj to 2·inner, the first
/// half times GELU(second half), net.2 back to `dim_out`. Rows run in blocks when the
/// [rows, 2·inner] projection would exceed the binding limit (SVD at 576×1024: 9216 tokens
/// per frame × 2560 channels).
pub struct GegluFeedForward {
    pub proj: Linear,
    pub out: Linear,
    pub inner: usize,
}

impl GegluFeedForward {
    pub fn load(vb: &Vb, dim: usize, dim_out: usize) -> Result<Self> {
        let inner = 4 * dim;
        Ok(GegluFeedForward {
            proj: Linear::load(&vb.pp("net.0.proj"), dim, 2 * inner, true)?,
            out: Linear::load(&vb.pp("net.2"), inner, dim_out, true)?,
            inner,
        })
    }

    /// x [..., dim] → [..., dim_out].
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        self.forward_within(ctx, x, ctx.tile_bytes())
    }

    /// [`GegluFeedForward::forward`] with the projection in row blocks of at most `budget`
    /// bytes (public for tests of the blocking).
    pub fn forward_within(&self, ctx: &Ctx, x: &Tensor, budget: u64) -> Result<Tensor> {
        let d = x.shape()[x.rank() - 1];
        let rows = x.numel() / d.max(1);
        let flat = ctx.reshape(x, &[rows, d])?;
        let y = by_rows(ctx, &flat, (2 * self.inner * 4) as u64, budget, |xb| {
            let h = self.proj.forward(ctx, xb)?;
            let a = ctx.narrow(&h, 1, 0, self.inner)?;
            let gate = ctx.narrow(&h, 1, self.inner, self.inner)?;
            self.out.forward(ctx, &ctx.mul(&a, &ctx.gelu(&gate)?)?)
        })?;
        let mut shape = x.shape().to_vec();
        *shape.last_mut().expect("rank ≥ 1") = y.shape()[1];
        ctx.reshape(&y, &shape)
    }
}

/// [B·F, L, D] → [B, F·L, D]: queries of all frames of a sample against that sample's
/// context. Attention rows are independent, so this equals diffusers' per-frame repeat of
/// the context without materialising it.
fn per_sample(ctx: &Ctx, x: &Tensor, batch: usize) -> Result<Tensor> {
    let (bf, l, d) = (x.shape()[0], x.shape()[1], x.shape()[2]);
    ctx.reshape(x, &[batch, bf / batch * l, d])
}

/// diffusers' `BasicTransformerBlock` (layer norms, self-attention, cross-attention to the
/// image embedding, GEGLU feed-forward), per frame.
pub struct BasicTransformerBlock {
    pub norm1: LayerNorm,
    pub attn1: Attention,
    pub norm2: LayerNorm,
    pub attn2: Attention,
    pub norm3: LayerNorm,
    pub ff: GegluFeedForward,
}

const LN_EPS: f64 = 1e-5;

impl BasicTransformerBlock {
    pub fn load(vb: &Vb, dim: usize, heads: usize, cross_dim: usize) -> Result<Self> {
        Ok(BasicTransformerBlock {
            norm1: LayerNorm::load(&vb.pp("norm1"), dim, LN_EPS)?,
            attn1: Attention::load(&vb.pp("attn1"), dim, dim, heads)?,
            norm2: LayerNorm::load(&vb.pp("norm2"), dim, LN_EPS)?,
            attn2: Attention::load(&vb.pp("attn2"), dim, cross_dim, heads)?,
            norm3: LayerNorm::load(&vb.pp("norm3"), dim, LN_EPS)?,
            ff: GegluFeedForward::load(&vb.pp("ff"), dim, dim)?,
        })
    }

    /// x [B·F, HW, D], context [B, L, Dc] → [B·F, HW, D].
    pub fn forward(&self, ctx: &Ctx, x: &Tensor, context: &Tensor) -> Result<Tensor> {
        let batch = context.shape()[0];
        let a = self
            .attn1
            .forward(ctx, &self.norm1.forward(ctx, x)?, None)?;
        let x = ctx.add(x, &a)?;
        let n = per_sample(ctx, &self.norm2.forward(ctx, &x)?, batch)?;
        let a = self.attn2.forward(ctx, &n, Some(context))?;
        let x = ctx.add(&x, &ctx.reshape(&a, x.shape())?)?;
        let f = self.ff.forward(ctx, &self.norm3.forward(ctx, &x)?)?;
        ctx.add(&x, &f)
    }
}

/// diffusers' `TemporalBasicTransformerBlock`: the same block over the frames of each pixel,
/// with an input feed-forward (`ff_in`, residual since time_mix_inner_dim = dim).
pub struct TemporalBasicTransformerBlock {
    pub norm_in: LayerNorm,
    pub ff_in: GegluFeedForward,
    pub block: BasicTransformerBlock,
}

impl TemporalBasicTransformerBlock {
    pub fn load(vb: &Vb, dim: usize, heads: usize, cross_dim: usize) -> Result<Self> {
        Ok(TemporalBasicTransformerBlock {
            norm_in: LayerNorm::load(&vb.pp("norm_in"), dim, LN_EPS)?,
            ff_in: GegluFeedForward::load(&vb.pp("ff_in"), dim, dim)?,
            block: BasicTransformerBlock::load(vb, dim, heads, cross_dim)?,
        })
    }

    /// x [B·F, HW, D], context [B, L, Dc] → [B·F, HW, D].
    pub fn forward(
        &self,
        ctx: &Ctx,
        x: &Tensor,
        frames: usize,
        context: &Tensor,
    ) -> Result<Tensor> {
        let (bf, hw, d) = (x.shape()[0], x.shape()[1], x.shape()[2]);
        let b = bf / frames;
        let t = ctx.reshape(x, &[b, frames, hw, d])?;
        let t = ctx.reshape(&ctx.permute(&t, &[0, 2, 1, 3])?, &[b * hw, frames, d])?;
        let h = self.ff_in.forward(ctx, &self.norm_in.forward(ctx, &t)?)?;
        let h = ctx.add(&h, &t)?;
        // the spatial block's three sub-layers, over frames; its cross-attention rows
        // ([B, HW·F, D]) again share their sample's context
        let h = self.block.forward(ctx, &h, context)?;
        let h = ctx.reshape(&h, &[b, hw, frames, d])?;
        ctx.reshape(&ctx.permute(&h, &[0, 2, 1, 3])?, &[bf, hw, d])
    }
}

/// diffusers' `TransformerSpatioTemporalModel`: GroupNorm, proj_in, then per layer a spatial
/// block, a temporal block on the frames (plus the frame-index embedding `time_pos_embed`)
/// and their learned mix; proj_out and the residual.
pub struct TransformerSpatioTemporal {
    pub norm_weight: Tensor,
    pub norm_bias: Tensor,
    pub proj_in: Linear,
    pub blocks: Vec<BasicTransformerBlock>,
    pub temporal_blocks: Vec<TemporalBasicTransformerBlock>,
    pub time_pos_embed: TimestepEmbedding,
    pub time_mixer: AlphaBlender,
    pub proj_out: Linear,
    pub channels: usize,
}

impl TransformerSpatioTemporal {
    pub fn load(
        vb: &Vb,
        channels: usize,
        heads: usize,
        layers: usize,
        cross_dim: usize,
    ) -> Result<Self> {
        let c = channels;
        let blocks = (0..layers)
            .map(|i| {
                BasicTransformerBlock::load(&vb.pp("transformer_blocks").pp(i), c, heads, cross_dim)
            })
            .collect::<Result<_>>()?;
        let temporal_blocks = (0..layers)
            .map(|i| {
                let v = vb.pp("temporal_transformer_blocks").pp(i);
                TemporalBasicTransformerBlock::load(&v, c, heads, cross_dim)
            })
            .collect::<Result<_>>()?;
        Ok(TransformerSpatioTemporal {
            norm_weight: vb.get("norm.weight", &[c])?,
            norm_bias: vb.get("norm.bias", &[c])?,
            proj_in: Linear::load(&vb.pp("proj_in"), c, c, true)?,
            blocks,
            temporal_blocks,
            time_pos_embed: TimestepEmbedding::load(&vb.pp("time_pos_embed"), c, 4 * c, c)?,
            time_mixer: AlphaBlender::load(
                &vb.pp("time_mixer"),
                MergeStrategy::LearnedWithImages,
                false,
            )?,
            proj_out: Linear::load(&vb.pp("proj_out"), c, c, true)?,
            channels: c,
        })
    }

    /// x [B·F, C, H, W], context [B, L, Dc] (the image embedding, shared by a sample's
    /// frames) → [B·F, C, H, W]. Frames marked as still images keep the spatial branch.
    pub fn forward(
        &self,
        ctx: &Ctx,
        x: &Tensor,
        image_only: &ImageOnly,
        context: &Tensor,
    ) -> Result<Tensor> {
        let (b, frames) = (image_only.batch, image_only.frames);
        ensure!(
            x.rank() == 4 && x.shape()[0] == b * frames && context.shape()[0] == b,
            "TransformerSpatioTemporalModel input {:?}, context {:?} for {b}×{frames} frames",
            x.shape(),
            context.shape()
        );
        self.forward_tiles(ctx, &Tiles::whole(x, frames), image_only, context)?
            .join(ctx)
    }

    /// [`TransformerSpatioTemporal::forward`] on frame tiles of [B·F, C, H, W].
    pub fn forward_tiles(
        &self,
        ctx: &Ctx,
        x: &Tiles,
        image_only: &ImageOnly,
        context: &Tensor,
    ) -> Result<Tiles> {
        let p0 = x.parts[0].shape();
        let (c, h, w) = (p0[1], p0[2], p0[3]);
        let frames = image_only.frames;
        let mut hs = x.map(|p, _, n| {
            let g = GROUPS;
            let n_ = ctx.group_norm(p, g, Some(&self.norm_weight), Some(&self.norm_bias), 1e-6)?;
            let n_ = ctx.reshape(&ctx.permute(&n_, &[0, 2, 3, 1])?, &[n, h * w, c])?;
            self.proj_in.forward(ctx, &n_)
        })?;
        // frame i's position: Timesteps(C, True, 0) of i, the same for every sample
        let idx: Vec<f32> = (0..frames).map(|i| i as f32).collect();
        let t = ctx.from_slice(&timestep_embedding(&idx, c), &[frames, c])?;
        let emb = self.time_pos_embed.forward(ctx, &t)?;
        let alpha = self.time_mixer.alpha(ctx, Some(image_only))?;
        let whole = x.whole_samples();
        // the image embedding of a tile's samples
        let context_of = |s0: usize, n: usize| rows(ctx, context, s0 / frames, n.div_ceil(frames));
        for (block, temporal) in self.blocks.iter().zip(&self.temporal_blocks) {
            hs = hs.map(|p, s0, n| block.forward(ctx, p, &context_of(s0, n)?))?;
            let with_pos = hs.map(|p, s0, n| {
                if whole {
                    let e = ctx.reshape(&emb, &[1, frames, 1, c])?;
                    let y = ctx.add(&ctx.reshape(p, &[n / frames, frames, h * w, c])?, &e)?;
                    return ctx.reshape(&y, &[n, h * w, c]);
                }
                let e = rows(ctx, &emb, s0 % frames, n)?;
                ctx.add(p, &ctx.reshape(&e, &[n, 1, c])?)
            })?;
            let mixed = if whole {
                with_pos.map(|p, s0, n| temporal.forward(ctx, p, frames, &context_of(s0, n)?))?
            } else {
                // every frame of a pixel band of one sample at a time
                Tiles::by_bands(ctx, &[&with_pos], 1, ctx.tile_bytes(), |g, s| {
                    temporal.forward(ctx, &g[0], frames, &rows(ctx, context, s, 1)?)
                })?
            };
            hs = hs.zip(&mixed, |sp, tm, s0, n| {
                blend(ctx, sp, tm, &frames_alpha(ctx, &alpha, s0, n, &[n, 1, 1])?)
            })?;
        }
        hs.zip(x, |p, input, _, n| {
            let y = self.proj_out.forward(ctx, p)?;
            let y = ctx.permute(&ctx.reshape(&y, &[n, h, w, c])?, &[0, 3, 1, 2])?;
            ctx.add(&y, input)
        })
    }
}

/// A down block: `CrossAttnDownBlockSpatioTemporal` (resnet then transformer per layer) or
/// `DownBlockSpatioTemporal` (resnets only), then an optional stride-2 conv.
pub struct DownBlock {
    pub resnets: Vec<SpatioTemporalResBlock>,
    pub attentions: Vec<TransformerSpatioTemporal>,
    pub downsampler: Option<Downsample2D>,
}

/// Everything a block needs besides its input: the per-frame time embedding [B·F, T], the
/// image embedding [B, L, Dc] and the frame layout.
pub struct Cond<'a> {
    pub temb: &'a Tensor,
    pub context: &'a Tensor,
    pub image_only: &'a ImageOnly,
}

fn res_args(c_in: usize, c_out: usize, temb: usize, eps: f64) -> SpatioTemporalArgs {
    SpatioTemporalArgs {
        eps,
        ..SpatioTemporalArgs::new(c_in, c_out, Some(temb))
    }
}

impl DownBlock {
    /// Level `i` of the config; `c_in` its input channels.
    fn load(
        vb: &Vb,
        c: &UNetSpatioTemporalConfig,
        lv: &Levels,
        i: usize,
        c_in: usize,
    ) -> Result<Self> {
        let c_out = c.block_out_channels[i];
        let temb = 4 * c.block_out_channels[0];
        let cross = c.down_block_types[i] == CROSS_DOWN;
        // diffusers: 1e-6 in the cross-attention block, 1e-5 in the plain one
        let eps = if cross { 1e-6 } else { 1e-5 };
        let mut resnets = vec![];
        let mut attentions = vec![];
        for l in 0..lv.layers[i] {
            let ci = if l == 0 { c_in } else { c_out };
            resnets.push(SpatioTemporalResBlock::load(
                &vb.pp("resnets").pp(l),
                &res_args(ci, c_out, temb, eps),
            )?);
            if cross {
                attentions.push(TransformerSpatioTemporal::load(
                    &vb.pp("attentions").pp(l),
                    c_out,
                    lv.heads[i],
                    lv.transformer_layers[i],
                    lv.cross_dim[i],
                )?);
            }
        }
        let last = i + 1 == c.block_out_channels.len();
        let downsampler = if last {
            None
        } else {
            Some(Downsample2D::load(
                &vb.pp("downsamplers.0"),
                c_out,
                c_out,
                1,
            )?)
        };
        Ok(DownBlock {
            resnets,
            attentions,
            downsampler,
        })
    }

    /// Returns the output and appends every skip state to `skips`.
    fn forward(&self, ctx: &Ctx, x: &Tiles, k: &Cond, skips: &mut Vec<Tiles>) -> Result<Tiles> {
        let mut h = x.clone();
        for (l, r) in self.resnets.iter().enumerate() {
            h = r.forward_tiles(ctx, &h, Some(k.temb), k.image_only)?;
            if let Some(a) = self.attentions.get(l) {
                h = a.forward_tiles(ctx, &h, k.image_only, k.context)?;
            }
            skips.push(h.clone());
        }
        if let Some(d) = &self.downsampler {
            h = h.map(|p, _, _| d.forward(ctx, p))?;
            skips.push(h.clone());
        }
        Ok(h)
    }
}

/// `UNetMidBlockSpatioTemporal`: resnet, then (transformer, resnet) per layer.
pub struct MidBlock {
    pub resnets: Vec<SpatioTemporalResBlock>,
    pub attentions: Vec<TransformerSpatioTemporal>,
}

impl MidBlock {
    fn load(vb: &Vb, c: &UNetSpatioTemporalConfig, lv: &Levels) -> Result<Self> {
        let n = c.block_out_channels.len() - 1;
        let ch = c.block_out_channels[n];
        let temb = 4 * c.block_out_channels[0];
        let args = res_args(ch, ch, temb, 1e-5);
        Ok(MidBlock {
            resnets: (0..2)
                .map(|l| SpatioTemporalResBlock::load(&vb.pp("resnets").pp(l), &args))
                .collect::<Result<_>>()?,
            attentions: vec![TransformerSpatioTemporal::load(
                &vb.pp("attentions.0"),
                ch,
                lv.heads[n],
                lv.transformer_layers[n],
                lv.cross_dim[n],
            )?],
        })
    }

    fn forward(&self, ctx: &Ctx, x: &Tiles, k: &Cond) -> Result<Tiles> {
        let mut h = self.resnets[0].forward_tiles(ctx, x, Some(k.temb), k.image_only)?;
        for (a, r) in self.attentions.iter().zip(&self.resnets[1..]) {
            h = a.forward_tiles(ctx, &h, k.image_only, k.context)?;
            h = r.forward_tiles(ctx, &h, Some(k.temb), k.image_only)?;
        }
        Ok(h)
    }
}

/// An up block: `CrossAttnUpBlockSpatioTemporal` or `UpBlockSpatioTemporal`, each layer
/// taking one skip state (concatenated on channels), then an optional ×2 upsampler.
pub struct UpBlock {
    pub resnets: Vec<SpatioTemporalResBlock>,
    pub attentions: Vec<TransformerSpatioTemporal>,
    pub upsampler: Option<Upsample2D>,
}

impl UpBlock {
    /// Up block `i` (0 = deepest); `prev` the channels coming from below.
    fn load(
        vb: &Vb,
        c: &UNetSpatioTemporalConfig,
        lv: &Levels,
        i: usize,
        prev: usize,
    ) -> Result<Self> {
        let n = c.block_out_channels.len();
        let rev = |v: &[usize], j: usize| v[n - 1 - j];
        let c_out = rev(&c.block_out_channels, i);
        let c_in = rev(&c.block_out_channels, (i + 1).min(n - 1));
        let temb = 4 * c.block_out_channels[0];
        let cross = c.up_block_types[i] == CROSS_UP;
        let layers = rev(&lv.layers, i) + 1;
        let mut resnets = vec![];
        let mut attentions = vec![];
        for l in 0..layers {
            let skip = if l + 1 == layers { c_in } else { c_out };
            let res_in = if l == 0 { prev } else { c_out };
            // diffusers' get_up_block does not pass resnet_eps: the blocks' default 1e-6
            resnets.push(SpatioTemporalResBlock::load(
                &vb.pp("resnets").pp(l),
                &res_args(res_in + skip, c_out, temb, 1e-6),
            )?);
            if cross {
                attentions.push(TransformerSpatioTemporal::load(
                    &vb.pp("attentions").pp(l),
                    c_out,
                    rev(&lv.heads, i),
                    rev(&lv.transformer_layers, i),
                    rev(&lv.cross_dim, i),
                )?);
            }
        }
        let upsampler = if i + 1 < n {
            Some(Upsample2D::load(&vb.pp("upsamplers.0"), c_out, c_out)?)
        } else {
            None
        };
        Ok(UpBlock {
            resnets,
            attentions,
            upsampler,
        })
    }

    /// Consumes one skip state per layer from the end of `skips`; `size` forces the
    /// upsampler's output size (inputs not divisible by the total downsampling).
    fn forward(
        &self,
        ctx: &Ctx,
        x: &Tiles,
        k: &Cond,
        skips: &mut Vec<Tiles>,
        size: Option<(usize, usize)>,
    ) -> Result<Tiles> {
        let mut h = x.clone();
        for (l, r) in self.resnets.iter().enumerate() {
            let s = skips.pop().expect("one skip state per up layer");
            h = h.zip(&s, |a, b, _, _| ctx.concat(&[a, b], 1))?;
            h = r.forward_tiles(ctx, &h, Some(k.temb), k.image_only)?;
            if let Some(a) = self.attentions.get(l) {
                h = a.forward_tiles(ctx, &h, k.image_only, k.context)?;
            }
        }
        if let Some(u) = &self.upsampler {
            h = h.map(|p, _, _| u.forward(ctx, p, size))?;
        }
        Ok(h)
    }
}

/// diffusers' `UNetSpatioTemporalConditionModel`.
pub struct UNetSpatioTemporalConditionModel {
    pub config: UNetSpatioTemporalConfig,
    pub conv_in: Conv,
    pub time_embedding: TimestepEmbedding,
    pub add_embedding: TimestepEmbedding,
    pub down_blocks: Vec<DownBlock>,
    pub mid_block: MidBlock,
    pub up_blocks: Vec<UpBlock>,
    pub conv_norm_out: GroupNorm,
    pub conv_out: Conv,
}

impl UNetSpatioTemporalConditionModel {
    /// Builds from `weights`; fails listing every missing, unexpected or mis-shaped key.
    pub fn new(ctx: &Ctx, config: &UNetSpatioTemporalConfig, weights: &Weights) -> Result<Self> {
        let loader = Loader::new(ctx, weights);
        let model = Self::load(&loader.root(), config)?;
        loader.finish("UNetSpatioTemporalConditionModel", &[])?;
        Ok(model)
    }

    /// A diffusers `unet/` folder: config.json + weights as [`ModelDir::weights`] finds them
    /// (fp32 preferred, fp16 variants and sharded indexes too; f16 files stay f16 on the
    /// device).
    pub fn from_dir(ctx: &Ctx, dir: &Path) -> Result<Self> {
        let dir = ModelDir {
            dir: dir.to_path_buf(),
        };
        let config = read_config(&dir.config_path(), UNetSpatioTemporalConfig::from_json)?;
        Self::new(ctx, &config, &dir.weights()?)
    }

    fn load(vb: &Vb, c: &UNetSpatioTemporalConfig) -> Result<Self> {
        let lv = c.levels()?;
        let c0 = c.block_out_channels[0];
        let temb = 4 * c0;
        let n = c.block_out_channels.len();
        let mut down_blocks = vec![];
        let mut ch = c0;
        for i in 0..n {
            down_blocks.push(DownBlock::load(&vb.pp("down_blocks").pp(i), c, &lv, i, ch)?);
            ch = c.block_out_channels[i];
        }
        let mut up_blocks = vec![];
        let mut prev = c.block_out_channels[n - 1];
        for i in 0..n {
            up_blocks.push(UpBlock::load(&vb.pp("up_blocks").pp(i), c, &lv, i, prev)?);
            prev = c.block_out_channels[n - 1 - i];
        }
        Ok(UNetSpatioTemporalConditionModel {
            config: c.clone(),
            conv_in: Conv::load(&vb.pp("conv_in"), c.in_channels, c0, 3, 1, 1)?,
            time_embedding: TimestepEmbedding::load(&vb.pp("time_embedding"), c0, temb, temb)?,
            add_embedding: TimestepEmbedding::load(
                &vb.pp("add_embedding"),
                c.projection_class_embeddings_input_dim,
                temb,
                temb,
            )?,
            down_blocks,
            mid_block: MidBlock::load(&vb.pp("mid_block"), c, &lv)?,
            up_blocks,
            conv_norm_out: GroupNorm::load(&vb.pp("conv_norm_out"), c0, GROUPS, 1e-5)?,
            conv_out: Conv::load(&vb.pp("conv_out"), c0, c.out_channels, 3, 1, 1)?,
        })
    }

    /// `time_embedding(Timesteps(t)) + add_embedding(Timesteps(added_time_ids))`: [B, 4·C0].
    pub fn embedding(&self, ctx: &Ctx, timestep: &[f32], added_time_ids: &[f32]) -> Result<Tensor> {
        let c = &self.config;
        let b = added_time_ids.len() / c.time_ids();
        let c0 = c.block_out_channels[0];
        let ts: Vec<f32> = if timestep.len() == 1 {
            vec![timestep[0]; b]
        } else {
            timestep.to_vec()
        };
        let t = ctx.from_slice(&timestep_embedding(&ts, c0), &[b, c0])?;
        let emb = self.time_embedding.forward(ctx, &t)?;
        let d = c.addition_time_embed_dim;
        let a = timestep_embedding(added_time_ids, d);
        let a = ctx.from_slice(&a, &[b, c.projection_class_embeddings_input_dim])?;
        ctx.add(&emb, &self.add_embedding.forward(ctx, &a)?)
    }

    fn check_inputs(
        &self,
        sample: &Tensor,
        timestep: &[f32],
        context: &Tensor,
        added_time_ids: &[f32],
    ) -> Result<()> {
        let c = &self.config;
        let s = sample.shape();
        ensure!(
            s.len() == 5 && s[2] == c.in_channels && s[0] > 0 && s[1] > 0,
            "sample of shape {s:?}: expected [B, F, {}, h, w]",
            c.in_channels
        );
        let b = s[0];
        ensure!(
            timestep.len() == b || timestep.len() == 1,
            "{} timesteps for batch {b}",
            timestep.len()
        );
        ensure!(
            added_time_ids.len() == b * c.time_ids(),
            "{} added_time_ids for batch {b}: expected [B, {}]",
            added_time_ids.len(),
            c.time_ids()
        );
        let dims = c.levels()?.cross_dim;
        let cs = context.shape();
        ensure!(
            cs.len() == 3 && cs[0] == b && cs[1] > 0 && dims.iter().all(|&d| d == cs[2]),
            "encoder_hidden_states of shape {cs:?}: expected [{b}, L, {}]",
            dims[0]
        );
        let down = 1 << (c.block_out_channels.len() - 1);
        ensure!(
            s[3] >= down && s[4] >= down,
            "latent {}×{} smaller than the UNet's downsampling ({down})",
            s[3],
            s[4]
        );
        Ok(())
    }

    /// sample [B, F, in_channels, h, w], timestep (c_noise) per sample or one for all,
    /// encoder_hidden_states [B, L, D], added_time_ids [B·3] ([fps − 1, motion bucket, noise
    /// aug] per sample) → [B, F, out_channels, h, w]. Differentiable in `sample` and
    /// `encoder_hidden_states`.
    pub fn forward(
        &self,
        ctx: &Ctx,
        sample: &Tensor,
        timestep: &[f32],
        encoder_hidden_states: &Tensor,
        added_time_ids: &[f32],
    ) -> Result<Tensor> {
        self.check_inputs(sample, timestep, encoder_hidden_states, added_time_ids)?;
        let s = sample.shape().to_vec();
        let (b, f, h, w) = (s[0], s[1], s[3], s[4]);
        let emb = self.embedding(ctx, timestep, added_time_ids)?;
        let t = emb.shape()[1];
        // repeat_interleave over frames: [B, T] → [B·F, T]
        let emb = ctx.expand(&ctx.reshape(&emb, &[b, 1, t])?, &[b, f, t])?;
        let temb = ctx.reshape(&emb, &[b * f, t])?;
        let image_only = ImageOnly::videos(b, f);
        let k = Cond {
            temb: &temb,
            context: encoder_hidden_states,
            image_only: &image_only,
        };
        let x = ctx.reshape(sample, &[b * f, s[2], h, w])?;
        let ranges = tile_ranges(b, f, self.config.frames_per_tile(ctx, h, w)?);
        let x = Tiles::split(ctx, &x, f, &ranges)?;
        let mut x = x.map(|p, _, _| self.conv_in.forward(ctx, p))?;
        let mut skips = vec![x.clone()];
        for d in &self.down_blocks {
            x = d.forward(ctx, &x, &k, &mut skips)?;
        }
        x = self.mid_block.forward(ctx, &x, &k)?;
        let factor = 1 << (self.up_blocks.len() - 1);
        let forced = h % factor != 0 || w % factor != 0;
        for u in &self.up_blocks {
            let keep = skips.len() - u.resnets.len();
            // the size of the next level's skips, as diffusers' upsample_size
            let size = match keep.checked_sub(1).map(|i| skips[i].parts[0].shape()) {
                Some(t) if forced => Some((t[2], t[3])),
                _ => None,
            };
            x = u.forward(ctx, &x, &k, &mut skips, size)?;
        }
        let y = x.map(|p, _, _| {
            let p = ctx.silu(&self.conv_norm_out.forward(ctx, p)?)?;
            self.conv_out.forward(ctx, &p)
        })?;
        ctx.reshape(&y.join(ctx)?, &[b, f, self.config.out_channels, h, w])
    }
}
