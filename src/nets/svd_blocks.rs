//! Blocks shared by Stable Video Diffusion's VAE (AutoencoderKLTemporalDecoder) and UNet
//! (UNetSpatioTemporalConditionModel), as diffusers defines them in `models/resnet.py`,
//! `downsampling.py` and `upsampling.py`: [`ResnetBlock2D`], [`TemporalResnetBlock`],
//! [`SpatioTemporalResBlock`], [`AlphaBlender`], [`Downsample2D`], [`Upsample2D`].
//! Weights are read by their checkpoint key names under the [`Vb`] prefix handed in.
//!
//! Video tensors arrive as diffusers passes them between blocks: frames stacked on the batch
//! axis, `[B·F, C, H, W]` (frame-major within a batch entry). The temporal parts work on
//! `[B, C, F, H·W]`: diffusers' 5-D `[B, C, F, H, W]` with the spatial axes merged, so that
//! the Conv3d with kernel (3, 1, 1) is a conv2d with kernel (3, 1) and GroupNorm keeps its
//! statistics over (channels of a group, F, H, W).

use super::layers::Linear;
use super::svd_tiles::{group_stats, rows, Tiles};
use super::weights::Vb;
use crate::nn::{Conv2d, Ctx, Tensor};
use anyhow::{bail, ensure, Result};

/// `torch.nn.GroupNorm` with affine weight and bias.
pub struct GroupNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub groups: usize,
    pub eps: f32,
}

impl GroupNorm {
    pub fn load(vb: &Vb, channels: usize, groups: usize, eps: f64) -> Result<GroupNorm> {
        ensure!(
            groups > 0 && channels.is_multiple_of(groups),
            "{}: {channels} channels do not split into {groups} GroupNorm groups",
            vb.key("weight")
        );
        Ok(GroupNorm {
            weight: vb.get("weight", &[channels])?,
            bias: vb.get("bias", &[channels])?,
            groups,
            eps: eps as f32,
        })
    }

    /// x [N, C, ...]: statistics per sample and group over every trailing axis.
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        ctx.group_norm(
            x,
            self.groups,
            Some(&self.weight),
            Some(&self.bias),
            self.eps,
        )
    }

    /// The norm of one sample x [1, C, ...] with statistics computed elsewhere (mean and
    /// √(var + eps) per group, [G] each: [`group_stats`](super::svd_tiles::group_stats) over
    /// all of the sample's frame tiles when x is one band of them).
    pub fn forward_with_stats(
        &self,
        ctx: &Ctx,
        x: &Tensor,
        mean: &Tensor,
        std: &Tensor,
    ) -> Result<Tensor> {
        let (c, g) = (x.shape()[1], self.groups);
        ensure!(
            x.shape()[0] == 1,
            "GroupNorm with given statistics on {:?}",
            x.shape()
        );
        let grouped = ctx.reshape(x, &[g, x.numel() / g])?;
        let n = ctx.sub(&grouped, &ctx.reshape(mean, &[g, 1])?)?;
        let n = ctx.div(&n, &ctx.reshape(std, &[g, 1])?)?;
        let mut affine = vec![1, c];
        affine.resize(x.rank(), 1);
        let n = ctx.mul(
            &ctx.reshape(&n, x.shape())?,
            &ctx.reshape(&self.weight, &affine)?,
        )?;
        ctx.add(&n, &ctx.reshape(&self.bias, &affine)?)
    }
}

/// `torch.nn.Conv2d` with a bias (weight [out, in, kh, kw]).
pub struct Conv {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub params: Conv2d,
}

impl Conv {
    /// A square `k`×`k` conv with the given stride and padding.
    pub fn load(
        vb: &Vb,
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Result<Conv> {
        Ok(Conv {
            weight: vb.get("weight", &[c_out, c_in, k, k])?,
            bias: Some(vb.get("bias", &[c_out])?),
            params: Conv2d {
                stride: (stride, stride),
                padding: (pad, pad),
                ..Default::default()
            },
        })
    }

    /// The Conv3d with kernel (3, 1, 1) and padding (1, 0, 0) of diffusers' temporal
    /// blocks (weight [out, in, 3, 1, 1]), as a (3, 1) conv over `[B, C, F, H·W]`.
    pub fn load_temporal(vb: &Vb, c_in: usize, c_out: usize) -> Result<Conv> {
        let w = vb.get("weight", &[c_out, c_in, 3, 1, 1])?;
        Ok(Conv {
            weight: reshape_weight(vb.ctx(), &w, &[c_out, c_in, 3, 1])?,
            bias: Some(vb.get("bias", &[c_out])?),
            params: Conv2d {
                padding: (1, 0),
                ..Default::default()
            },
        })
    }

    /// A Conv3d with kernel 1 (weight [out, in, 1, 1, 1]) as a 1×1 conv.
    pub fn load_pointwise3d(vb: &Vb, c_in: usize, c_out: usize) -> Result<Conv> {
        let w = vb.get("weight", &[c_out, c_in, 1, 1, 1])?;
        Ok(Conv {
            weight: reshape_weight(vb.ctx(), &w, &[c_out, c_in, 1, 1])?,
            bias: Some(vb.get("bias", &[c_out])?),
            params: Conv2d::default(),
        })
    }

    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        ctx.conv2d(x, &self.weight, self.bias.as_ref(), self.params)
    }
}

/// A loaded weight under another shape of the same size; the 1-element placeholders of
/// [`Weights::shapes_only`](super::weights::Weights::shapes_only) stay as they are.
fn reshape_weight(ctx: &Ctx, w: &Tensor, shape: &[usize]) -> Result<Tensor> {
    if w.numel() != shape.iter().product::<usize>() {
        return Ok(w.clone());
    }
    ctx.reshape(w, shape)
}

/// `time_emb_proj(silu(temb))`: temb [N, T] → [N, C].
fn time_projection(ctx: &Ctx, proj: &Linear, temb: &Tensor) -> Result<Tensor> {
    proj.forward(ctx, &ctx.silu(temb)?)
}

/// diffusers `ResnetBlock2D` as SVD uses it (pre-norm, SiLU, `time_embedding_norm`
/// "default", output_scale_factor 1): `shortcut(x) + conv2(silu(norm2(conv1(silu(norm1(x)))
/// + proj(silu(temb)))))`, with a 1×1 `conv_shortcut` when the channel count changes.
pub struct ResnetBlock2D {
    pub norm1: GroupNorm,
    pub conv1: Conv,
    pub time_emb_proj: Option<Linear>,
    pub norm2: GroupNorm,
    pub conv2: Conv,
    pub conv_shortcut: Option<Conv>,
}

impl ResnetBlock2D {
    /// `temb_channels` None: no `time_emb_proj` (the VAE's blocks).
    pub fn load(
        vb: &Vb,
        c_in: usize,
        c_out: usize,
        temb_channels: Option<usize>,
        groups: usize,
        eps: f64,
    ) -> Result<ResnetBlock2D> {
        Ok(ResnetBlock2D {
            norm1: GroupNorm::load(&vb.pp("norm1"), c_in, groups, eps)?,
            conv1: Conv::load(&vb.pp("conv1"), c_in, c_out, 3, 1, 1)?,
            time_emb_proj: temb_channels
                .map(|t| Linear::load(&vb.pp("time_emb_proj"), t, c_out, true))
                .transpose()?,
            norm2: GroupNorm::load(&vb.pp("norm2"), c_out, groups, eps)?,
            conv2: Conv::load(&vb.pp("conv2"), c_out, c_out, 3, 1, 1)?,
            conv_shortcut: if c_in != c_out {
                Some(Conv::load(&vb.pp("conv_shortcut"), c_in, c_out, 1, 1, 0)?)
            } else {
                None
            },
        })
    }

    /// x [N, C, H, W], temb [N, T] (required when the block has `time_emb_proj`; ignored
    /// otherwise, as diffusers does).
    pub fn forward(&self, ctx: &Ctx, x: &Tensor, temb: Option<&Tensor>) -> Result<Tensor> {
        let h = ctx.silu(&self.norm1.forward(ctx, x)?)?;
        let mut h = self.conv1.forward(ctx, &h)?;
        if let Some(proj) = &self.time_emb_proj {
            let Some(temb) = temb else {
                bail!("ResnetBlock2D with time_emb_proj needs a time embedding");
            };
            let t = time_projection(ctx, proj, temb)?;
            let (n, c) = (t.shape()[0], t.shape()[1]);
            h = ctx.add(&h, &ctx.reshape(&t, &[n, c, 1, 1])?)?;
        }
        let h = ctx.silu(&self.norm2.forward(ctx, &h)?)?;
        let h = self.conv2.forward(ctx, &h)?;
        let skip = match &self.conv_shortcut {
            Some(c) => c.forward(ctx, x)?,
            None => x.clone(),
        };
        ctx.add(&skip, &h)
    }
}

/// diffusers `TemporalResnetBlock`: the ResNet block with Conv3d (3, 1, 1) convolutions,
/// mixing neighbouring frames only; GroupNorm with 32 groups.
pub struct TemporalResnetBlock {
    pub norm1: GroupNorm,
    pub conv1: Conv,
    pub time_emb_proj: Option<Linear>,
    pub norm2: GroupNorm,
    pub conv2: Conv,
    pub conv_shortcut: Option<Conv>,
}

impl TemporalResnetBlock {
    pub fn load(
        vb: &Vb,
        c_in: usize,
        c_out: usize,
        temb_channels: Option<usize>,
        eps: f64,
    ) -> Result<TemporalResnetBlock> {
        Ok(TemporalResnetBlock {
            norm1: GroupNorm::load(&vb.pp("norm1"), c_in, 32, eps)?,
            conv1: Conv::load_temporal(&vb.pp("conv1"), c_in, c_out)?,
            time_emb_proj: temb_channels
                .map(|t| Linear::load(&vb.pp("time_emb_proj"), t, c_out, true))
                .transpose()?,
            norm2: GroupNorm::load(&vb.pp("norm2"), c_out, 32, eps)?,
            conv2: Conv::load_temporal(&vb.pp("conv2"), c_out, c_out)?,
            conv_shortcut: if c_in != c_out {
                Some(Conv::load_pointwise3d(
                    &vb.pp("conv_shortcut"),
                    c_in,
                    c_out,
                )?)
            } else {
                None
            },
        })
    }

    /// x [B, C, F, H·W]; temb [B·F, T] (frame-major per batch entry), used only when the
    /// block has `time_emb_proj`.
    pub fn forward(&self, ctx: &Ctx, x: &Tensor, temb: Option<&Tensor>) -> Result<Tensor> {
        ensure!(x.rank() == 4, "TemporalResnetBlock input {:?}", x.shape());
        let h = self.first_half(ctx, &self.norm1.forward(ctx, x)?, temb)?;
        self.second_half(ctx, x, &self.norm2.forward(ctx, &h)?)
    }

    /// `conv1(silu(n1)) + proj(silu(temb))` from n1 = norm1(x) [B, C, F, P].
    pub fn first_half(&self, ctx: &Ctx, n1: &Tensor, temb: Option<&Tensor>) -> Result<Tensor> {
        let (b, f) = (n1.shape()[0], n1.shape()[2]);
        let mut h = self.conv1.forward(ctx, &ctx.silu(n1)?)?;
        if let Some(proj) = &self.time_emb_proj {
            let Some(temb) = temb else {
                bail!("TemporalResnetBlock with time_emb_proj needs a time embedding");
            };
            ensure!(
                temb.rank() == 2 && temb.shape()[0] == b * f,
                "time embedding {:?} for {b}×{f} frames",
                temb.shape()
            );
            let t = time_projection(ctx, proj, temb)?;
            let c = t.shape()[1];
            let t = ctx.permute(&ctx.reshape(&t, &[b, f, c])?, &[0, 2, 1])?;
            h = ctx.add(&h, &ctx.reshape(&t, &[b, c, f, 1])?)?;
        }
        Ok(h)
    }

    /// `shortcut(x) + conv2(silu(n2))` from n2 = norm2 of the first half's output.
    pub fn second_half(&self, ctx: &Ctx, x: &Tensor, n2: &Tensor) -> Result<Tensor> {
        let h = self.conv2.forward(ctx, &ctx.silu(n2)?)?;
        let skip = match &self.conv_shortcut {
            Some(c) => c.forward(ctx, x)?,
            None => x.clone(),
        };
        ctx.add(&skip, &h)
    }
}

/// diffusers' `image_only_indicator` [B, F]: entries marked true are still images, which
/// the "learned_with_images" blend keeps purely spatial (α = 1).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageOnly {
    pub batch: usize,
    pub frames: usize,
    /// Row-major [batch, frames].
    pub mask: Vec<bool>,
}

impl ImageOnly {
    /// All entries are video frames (what the SVD pipeline and the VAE decoder pass: zeros).
    pub fn videos(batch: usize, frames: usize) -> ImageOnly {
        ImageOnly {
            batch,
            frames,
            mask: vec![false; batch * frames],
        }
    }

    /// From the float tensor diffusers takes: nonzero means "image" (its `.bool()`).
    pub fn from_values(batch: usize, frames: usize, values: &[f32]) -> Result<ImageOnly> {
        ensure!(
            values.len() == batch * frames,
            "image_only_indicator of {} values for {batch}×{frames}",
            values.len()
        );
        Ok(ImageOnly {
            batch,
            frames,
            mask: values.iter().map(|&v| v != 0.0).collect(),
        })
    }
}

/// How [`AlphaBlender`] turns `mix_factor` into α.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MergeStrategy {
    /// α = mix_factor (a buffer in the checkpoint).
    Fixed,
    /// α = sigmoid(mix_factor).
    Learned,
    /// α = 1 where `image_only_indicator` is set, else sigmoid(mix_factor).
    LearnedWithImages,
}

impl MergeStrategy {
    pub fn from_name(name: &str) -> Result<MergeStrategy> {
        Ok(match name {
            "fixed" => MergeStrategy::Fixed,
            "learned" => MergeStrategy::Learned,
            "learned_with_images" => MergeStrategy::LearnedWithImages,
            _ => bail!("unknown merge_strategy {name:?} (fixed, learned, learned_with_images)"),
        })
    }
}

/// diffusers `AlphaBlender`: `α·x_spatial + (1 − α)·x_temporal`, with α and 1 − α swapped
/// when `switch_spatial_to_temporal_mix` (the temporal VAE decoder).
pub struct AlphaBlender {
    /// `mix_factor` [1].
    pub mix_factor: Tensor,
    pub strategy: MergeStrategy,
    pub switch_spatial_to_temporal_mix: bool,
}

impl AlphaBlender {
    /// `vb` points at the blender (e.g. `time_mixer`).
    pub fn load(vb: &Vb, strategy: MergeStrategy, switch: bool) -> Result<AlphaBlender> {
        Ok(AlphaBlender {
            mix_factor: vb.get("mix_factor", &[1])?,
            strategy,
            switch_spatial_to_temporal_mix: switch,
        })
    }

    /// The weight of the spatial branch, after the switch: shape [1], or [B, F] for
    /// "learned_with_images" (which needs `image_only`).
    pub fn alpha(&self, ctx: &Ctx, image_only: Option<&ImageOnly>) -> Result<Tensor> {
        let a = match self.strategy {
            MergeStrategy::Fixed => self.mix_factor.clone(),
            MergeStrategy::Learned => ctx.sigmoid(&self.mix_factor)?,
            MergeStrategy::LearnedWithImages => {
                let Some(io) = image_only else {
                    bail!("the learned_with_images merge strategy needs image_only_indicator");
                };
                let s = ctx.sigmoid(&self.mix_factor)?;
                // torch.where(mask, 1, σ) = m + (1 − m)·σ for a 0/1 mask, gradient included
                let m: Vec<f32> = io.mask.iter().map(|&b| b as u8 as f32).collect();
                let keep: Vec<f32> = m.iter().map(|v| 1.0 - v).collect();
                let shape = [io.batch, io.frames];
                let a = ctx.mul(&ctx.from_slice(&keep, &shape)?, &s)?;
                ctx.add(&a, &ctx.from_slice(&m, &shape)?)?
            }
        };
        if self.switch_spatial_to_temporal_mix {
            ctx.add_scalar(&ctx.neg(&a)?, 1.0)
        } else {
            Ok(a)
        }
    }

    /// Blends two tensors of one shape. `frame_shape` is how a per-frame α ([B, F]) must be
    /// shaped to broadcast against them: `[B, 1, F, 1]` for `[B, C, F, H·W]`, `[B·F, 1, 1]`
    /// for `[B·F, tokens, C]` (diffusers' ndims 5 and 3); a scalar α broadcasts as is.
    pub fn forward(
        &self,
        ctx: &Ctx,
        x_spatial: &Tensor,
        x_temporal: &Tensor,
        image_only: Option<&ImageOnly>,
        frame_shape: &[usize],
    ) -> Result<Tensor> {
        let a = self.alpha(ctx, image_only)?;
        let a = frames_alpha(ctx, &a, 0, a.numel(), frame_shape)?;
        blend(ctx, x_spatial, x_temporal, &a)
    }
}

/// Frames [first, first + n) of α (shape [1], or [B, F] read as B·F frames) under the shape
/// `frame_shape` that broadcasts it against their tensors; a scalar α stays as it is.
pub fn frames_alpha(
    ctx: &Ctx,
    a: &Tensor,
    first: usize,
    n: usize,
    frame_shape: &[usize],
) -> Result<Tensor> {
    if a.numel() == 1 {
        return Ok(a.clone());
    }
    ensure!(
        frame_shape.iter().product::<usize>() == n && first + n <= a.numel(),
        "α of {:?} cannot take frames {first}..{} as {frame_shape:?}",
        a.shape(),
        first + n
    );
    let flat = ctx.reshape(a, &[a.numel()])?;
    let part = match (first, n == a.numel()) {
        (0, true) => flat,
        _ => ctx.narrow(&flat, 0, first, n)?,
    };
    ctx.reshape(&part, frame_shape)
}

/// α·s + (1 − α)·t, computed as t + α·(s − t).
pub fn blend(ctx: &Ctx, s: &Tensor, t: &Tensor, a: &Tensor) -> Result<Tensor> {
    let d = ctx.sub(s, t)?;
    ctx.add(t, &ctx.mul(a, &d)?)
}

/// diffusers `SpatioTemporalResBlock`: a [`ResnetBlock2D`] per frame, a
/// [`TemporalResnetBlock`] across frames, blended by `time_mixer`.
pub struct SpatioTemporalResBlock {
    pub spatial_res_block: ResnetBlock2D,
    pub temporal_res_block: TemporalResnetBlock,
    pub time_mixer: AlphaBlender,
}

/// Construction arguments of [`SpatioTemporalResBlock`] (diffusers' names).
#[derive(Debug, Clone)]
pub struct SpatioTemporalArgs {
    pub in_channels: usize,
    pub out_channels: usize,
    pub temb_channels: Option<usize>,
    pub eps: f64,
    /// `temporal_eps` (diffusers: None means `eps`).
    pub temporal_eps: Option<f64>,
    pub merge_strategy: MergeStrategy,
    pub switch_spatial_to_temporal_mix: bool,
}

impl SpatioTemporalArgs {
    /// diffusers' defaults: eps 1e-6, "learned_with_images", no switch.
    pub fn new(in_channels: usize, out_channels: usize, temb_channels: Option<usize>) -> Self {
        SpatioTemporalArgs {
            in_channels,
            out_channels,
            temb_channels,
            eps: 1e-6,
            temporal_eps: None,
            merge_strategy: MergeStrategy::LearnedWithImages,
            switch_spatial_to_temporal_mix: false,
        }
    }
}

impl SpatioTemporalResBlock {
    pub fn load(vb: &Vb, a: &SpatioTemporalArgs) -> Result<SpatioTemporalResBlock> {
        let (ci, co) = (a.in_channels, a.out_channels);
        Ok(SpatioTemporalResBlock {
            spatial_res_block: ResnetBlock2D::load(
                &vb.pp("spatial_res_block"),
                ci,
                co,
                a.temb_channels,
                32,
                a.eps,
            )?,
            temporal_res_block: TemporalResnetBlock::load(
                &vb.pp("temporal_res_block"),
                co,
                co,
                a.temb_channels,
                a.temporal_eps.unwrap_or(a.eps),
            )?,
            time_mixer: AlphaBlender::load(
                &vb.pp("time_mixer"),
                a.merge_strategy,
                a.switch_spatial_to_temporal_mix,
            )?,
        })
    }

    /// x [B·F, C, H, W] with F = `image_only.frames`; temb [B·F, T] or None.
    pub fn forward(
        &self,
        ctx: &Ctx,
        x: &Tensor,
        temb: Option<&Tensor>,
        image_only: &ImageOnly,
    ) -> Result<Tensor> {
        let (b, f) = (image_only.batch, image_only.frames);
        ensure!(
            x.rank() == 4 && x.shape()[0] == b * f,
            "SpatioTemporalResBlock input {:?} for {b}×{f} frames",
            x.shape()
        );
        self.forward_tiles(ctx, &Tiles::whole(x, f), temb, image_only)?
            .join(ctx)
    }

    /// [`SpatioTemporalResBlock::forward`] on frame tiles of [B·F, C, H, W]; temb covers all
    /// B·F frames.
    pub fn forward_tiles(
        &self,
        ctx: &Ctx,
        x: &Tiles,
        temb: Option<&Tensor>,
        image_only: &ImageOnly,
    ) -> Result<Tiles> {
        let f = image_only.frames;
        let temb_of = |s0, n| temb.map(|t| rows(ctx, t, s0, n)).transpose();
        let h = x.map(|p, s0, n| {
            self.spatial_res_block
                .forward(ctx, p, temb_of(s0, n)?.as_ref())
        })?;
        let a = self.time_mixer.alpha(ctx, Some(image_only))?;
        if !h.whole_samples() {
            return self.temporal_by_bands(ctx, &h, temb, &a);
        }
        h.map(|p, s0, n| {
            let (b, hh, ww) = (n / f, p.shape()[2], p.shape()[3]);
            let spatial = to_channels_frames(ctx, p, b, f)?;
            let t = temb_of(s0, n)?;
            let temporal = self.temporal_res_block.forward(ctx, &spatial, t.as_ref())?;
            let a = frames_alpha(ctx, &a, s0, n, &[b, 1, f, 1])?;
            from_channels_frames(ctx, &blend(ctx, &spatial, &temporal, &a)?, hh, ww)
        })
    }

    /// The temporal block and the blend where samples are split over tiles: on pixel bands
    /// of all of a sample's frames, with each GroupNorm's statistics taken over the whole
    /// sample first.
    fn temporal_by_bands(
        &self,
        ctx: &Ctx,
        h: &Tiles,
        temb: Option<&Tensor>,
        a: &Tensor,
    ) -> Result<Tiles> {
        let r = &self.temporal_res_block;
        let f = h.frames;
        let (hh, ww) = (h.parts[0].shape()[2], h.parts[0].shape()[3]);
        let flat = h.map(|p, _, n| ctx.reshape(p, &[n, p.shape()[1], hh * ww]))?;
        // a band [F, C, P] as the temporal layout [1, C, F, P] and back
        let to_cf = |g: &Tensor| {
            let (c, p) = (g.shape()[1], g.shape()[2]);
            ctx.reshape(&ctx.permute(g, &[1, 0, 2])?, &[1, c, f, p])
        };
        let from_cf = |y: &Tensor| {
            let (c, p) = (y.shape()[1], y.shape()[3]);
            ctx.permute(&ctx.reshape(y, &[c, f, p])?, &[1, 0, 2])
        };
        let stats = |t: &Tiles, norm: &GroupNorm| -> Result<Vec<(Tensor, Tensor)>> {
            (0..t.samples())
                .map(|s| {
                    let parts: Vec<&Tensor> = t.of_sample(s).iter().map(|&i| &t.parts[i]).collect();
                    group_stats(ctx, &parts, norm.groups, norm.eps)
                })
                .collect()
        };
        // convs see [1, C, F, P]: the (3, 1) conv's column matrix is 3× the band
        let band = ctx.tile_bytes() / 4;
        let s1 = stats(&flat, &r.norm1)?;
        let first = Tiles::by_bands(ctx, &[&flat], 2, band, |g, s| {
            let n1 = r
                .norm1
                .forward_with_stats(ctx, &to_cf(&g[0])?, &s1[s].0, &s1[s].1)?;
            let t = temb.map(|t| rows(ctx, t, s * f, f)).transpose()?;
            from_cf(&r.first_half(ctx, &n1, t.as_ref())?)
        })?;
        let s2 = stats(&first, &r.norm2)?;
        let out = Tiles::by_bands(ctx, &[&flat, &first], 2, band, |g, s| {
            let x = to_cf(&g[0])?;
            let n2 = r
                .norm2
                .forward_with_stats(ctx, &to_cf(&g[1])?, &s2[s].0, &s2[s].1)?;
            let temporal = r.second_half(ctx, &x, &n2)?;
            let a = frames_alpha(ctx, a, s * f, f, &[1, 1, f, 1])?;
            from_cf(&blend(ctx, &x, &temporal, &a)?)
        })?;
        out.map(|p, _, n| ctx.reshape(p, &[n, p.shape()[1], hh, ww]))
    }
}

/// [B·F, C, H, W] → [B, C, F, H·W].
pub fn to_channels_frames(ctx: &Ctx, x: &Tensor, b: usize, f: usize) -> Result<Tensor> {
    let (c, h, w) = (x.shape()[1], x.shape()[2], x.shape()[3]);
    let y = ctx.reshape(x, &[b, f, c, h * w])?;
    ctx.permute(&y, &[0, 2, 1, 3])
}

/// [B, C, F, H·W] → [B·F, C, H, W].
pub fn from_channels_frames(ctx: &Ctx, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, c, f) = (x.shape()[0], x.shape()[1], x.shape()[2]);
    let y = ctx.permute(x, &[0, 2, 1, 3])?;
    ctx.reshape(&y, &[b * f, c, h, w])
}

/// diffusers `Downsample2D` with `use_conv` (key `conv`): a 3×3 stride-2 conv with
/// `padding`; padding 0 first pads one zero row and column at the bottom and right
/// (the VAE encoder's `downsample_padding=0`).
pub struct Downsample2D {
    pub conv: Conv,
    pub padding: usize,
}

impl Downsample2D {
    /// `vb` points at the downsampler (e.g. `downsamplers.0`).
    pub fn load(vb: &Vb, c_in: usize, c_out: usize, padding: usize) -> Result<Downsample2D> {
        Ok(Downsample2D {
            conv: Conv::load(&vb.pp("conv"), c_in, c_out, 3, 2, padding)?,
            padding,
        })
    }

    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        if self.padding == 0 {
            let xp = ctx.pad(x, &[(0, 0), (0, 0), (0, 1), (0, 1)])?;
            return self.conv.forward(ctx, &xp);
        }
        self.conv.forward(ctx, x)
    }
}

/// diffusers `Upsample2D` with `use_conv` (key `conv`): nearest ×2 (or to `output_size`,
/// torch's `mode="nearest"`), then a 3×3 conv with padding 1.
pub struct Upsample2D {
    pub conv: Conv,
}

impl Upsample2D {
    /// `vb` points at the upsampler (e.g. `upsamplers.0`).
    pub fn load(vb: &Vb, c_in: usize, c_out: usize) -> Result<Upsample2D> {
        Ok(Upsample2D {
            conv: Conv::load(&vb.pp("conv"), c_in, c_out, 3, 1, 1)?,
        })
    }

    pub fn forward(
        &self,
        ctx: &Ctx,
        x: &Tensor,
        output_size: Option<(usize, usize)>,
    ) -> Result<Tensor> {
        let up = match output_size {
            Some((h, w)) => ctx.resize_nearest(x, h, w)?,
            None => ctx.upsample_nearest(x, 2, 2)?,
        };
        self.conv.forward(ctx, &up)
    }
}
