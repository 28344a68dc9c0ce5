//! Building blocks shared by the transformer models: linear and layer-norm layers, the
//! Hugging Face ViT self-attention, patch embeddings with a resized position table, and the
//! pre-norm encoder block.

use super::pos::{bicubic_hwc, bilinear_hwc};
use super::weights::Vb;
use crate::nn::{Conv2d, Ctx, Tensor};
use anyhow::{bail, ensure, Result};

/// Activations named as in Hugging Face configs (`hidden_act`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// Exact erf GELU (`"gelu"`: torch.nn.functional.gelu).
    Gelu,
    /// tanh approximation (`"gelu_new"`, `"gelu_pytorch_tanh"`, `"gelu_fast"`).
    GeluTanh,
    QuickGelu,
    Relu,
    Silu,
}

impl Activation {
    pub fn from_hf(name: &str) -> Result<Activation> {
        Ok(match name {
            "gelu" => Activation::Gelu,
            "gelu_new" | "gelu_pytorch_tanh" | "gelu_fast" => Activation::GeluTanh,
            "quick_gelu" => Activation::QuickGelu,
            "relu" => Activation::Relu,
            "silu" | "swish" => Activation::Silu,
            _ => bail!("unsupported hidden_act {name:?}"),
        })
    }

    pub fn apply(self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Gelu => ctx.gelu(x),
            Activation::GeluTanh => ctx.gelu_tanh(x),
            Activation::QuickGelu => ctx.quick_gelu(x),
            Activation::Relu => ctx.relu(x),
            Activation::Silu => ctx.silu(x),
        }
    }
}

/// `x·wᵀ + b` with torch's (out, in) weight layout.
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    pub fn load(vb: &Vb, n_in: usize, n_out: usize, bias: bool) -> Result<Linear> {
        Ok(Linear {
            weight: vb.get("weight", &[n_out, n_in])?,
            bias: if bias {
                Some(vb.get("bias", &[n_out])?)
            } else {
                None
            },
        })
    }

    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        ctx.linear(x, &self.weight, self.bias.as_ref())
    }
}

pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f32,
}

impl LayerNorm {
    pub fn load(vb: &Vb, dim: usize, eps: f64) -> Result<LayerNorm> {
        Ok(LayerNorm {
            weight: vb.get("weight", &[dim])?,
            bias: vb.get("bias", &[dim])?,
            eps: eps as f32,
        })
    }

    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        ctx.layer_norm(x, Some(&self.weight), Some(&self.bias), self.eps)
    }
}

/// Multi-head self-attention as in HF ViT/DINOv2 (`attention.attention.{query,key,value}`,
/// `attention.output.dense`): heads are contiguous channel blocks.
pub struct SelfAttention {
    pub query: Linear,
    pub key: Linear,
    pub value: Linear,
    pub output: Linear,
    pub heads: usize,
}

impl SelfAttention {
    /// `vb` points at the layer's `attention`.
    pub fn load(vb: &Vb, dim: usize, heads: usize, qkv_bias: bool) -> Result<SelfAttention> {
        let a = vb.pp("attention");
        Ok(SelfAttention {
            query: Linear::load(&a.pp("query"), dim, dim, qkv_bias)?,
            key: Linear::load(&a.pp("key"), dim, dim, qkv_bias)?,
            value: Linear::load(&a.pp("value"), dim, dim, qkv_bias)?,
            output: Linear::load(&vb.pp("output").pp("dense"), dim, dim, true)?,
            heads,
        })
    }

    /// x [N, T, D] → [N, T, D].
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let (n, t, d) = (x.shape()[0], x.shape()[1], x.shape()[2]);
        let hd = d / self.heads;
        let split = |y: Tensor| -> Result<Tensor> {
            let y = ctx.reshape(&y, &[n, t, self.heads, hd])?;
            ctx.permute(&y, &[0, 2, 1, 3])
        };
        let scale = (hd as f32).powf(-0.5);
        let q = split(self.query.forward(ctx, x)?)?;
        let k = split(self.key.forward(ctx, x)?)?;
        let v = split(self.value.forward(ctx, x)?)?;
        // the fused kernel: no T×T score matrix, and no GEMM on token counts like 197 that
        // miss the aligned fast path; eager softmax only for head sizes it does not take
        let o = if hd.is_multiple_of(4) && hd <= 128 {
            ctx.sdpa(&q, &k, &v, scale)?
        } else {
            ctx.attention(&q, &k, &v, scale)?
        };
        let o = ctx.permute(&o, &[0, 2, 1, 3])?;
        let o = ctx.reshape(&o, &[n, t, d])?;
        self.output.forward(ctx, &o)
    }
}

/// How a position table is brought to another grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PosResize {
    /// ViT / DINOv2: bicubic, and only when the grid differs from the table's (or the input
    /// is not square).
    Bicubic,
    /// DPT: bilinear (align_corners=False), always applied (the identity at the native
    /// grid), so non-square inputs just work.
    Bilinear,
}

/// Conv patch embedding, CLS token and the position table (kept on the host: it is resized
/// there for other input sizes).
pub struct PatchEmbeddings {
    pub weight: Tensor,
    pub bias: Tensor,
    pub cls_token: Tensor,
    /// [1 + side², dim] row-major; row 0 is the CLS position.
    pub position: Vec<f32>,
    pub side: usize,
    pub patch: usize,
    pub dim: usize,
    pub channels: usize,
    pub resize: PosResize,
}

impl PatchEmbeddings {
    /// `vb` points at `embeddings`; `side` is the table's grid (image_size / patch_size).
    pub fn load(vb: &Vb, channels: usize, dim: usize, patch: usize, side: usize) -> Result<Self> {
        let pe = vb.pp("patch_embeddings").pp("projection");
        let rows = 1 + side * side;
        let position = match vb.host("position_embeddings", &[1, rows, dim]) {
            Some(t) => t.data.clone(),
            None => vec![0.0; rows * dim],
        };
        Ok(PatchEmbeddings {
            weight: pe.get("weight", &[dim, channels, patch, patch])?,
            bias: pe.get("bias", &[dim])?,
            cls_token: vb.get("cls_token", &[1, 1, dim])?,
            position,
            side,
            patch,
            dim,
            channels,
            resize: PosResize::Bicubic,
        })
    }

    /// The table added for an input of `h`×`w` pixels: the stored one for a square input of
    /// the table's grid, else its patch part resized (bicubic) to (h/p, w/p), CLS row kept
    /// (transformers 5.x ViT with `interpolate_pos_encoding=True`, and DINOv2).
    /// With [`PosResize::Bilinear`] the table is always resized bilinearly (DPT).
    pub fn position_table(&self, h: usize, w: usize) -> Vec<f32> {
        let (gh, gw) = (h / self.patch, w / self.patch);
        resize_position_table(&self.position, self.side, self.dim, gh, gw, self.resize)
    }

    /// x [N, C, H, W] → tokens [N, 1 + (H/p)(W/p), D].
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        ensure!(
            x.rank() == 4 && x.shape()[1] == self.channels,
            "input of shape {:?}: expected [N, {}, H, W]",
            x.shape(),
            self.channels
        );
        let (n, h, w) = (x.shape()[0], x.shape()[2], x.shape()[3]);
        ensure!(
            h >= self.patch && w >= self.patch,
            "input {h}×{w} smaller than the {}-pixel patch",
            self.patch
        );
        let conv = Conv2d {
            stride: (self.patch, self.patch),
            ..Default::default()
        };
        let y = ctx.conv2d(x, &self.weight, Some(&self.bias), conv)?;
        let tokens = y.shape()[2] * y.shape()[3];
        let y = ctx.reshape(&y, &[n, self.dim, tokens])?;
        let y = ctx.transpose(&y, 1, 2)?;
        let cls = ctx.expand(&self.cls_token, &[n, 1, self.dim])?;
        let y = ctx.concat(&[&cls, &y], 1)?;
        let pos = ctx.from_slice(&self.position_table(h, w), &[1, 1 + tokens, self.dim])?;
        ctx.add(&y, &pos)
    }
}

/// A `[1 + side², dim]` table (CLS row first) for a `gh`×`gw` grid, CLS row kept.
pub fn resize_position_table(
    table: &[f32],
    side: usize,
    dim: usize,
    gh: usize,
    gw: usize,
    mode: PosResize,
) -> Vec<f32> {
    let d = dim;
    let grid = match mode {
        PosResize::Bicubic if gh == side && gw == side => return table.to_vec(),
        PosResize::Bicubic => bicubic_hwc(&table[d..], side, side, d, gh, gw),
        PosResize::Bilinear => bilinear_hwc(&table[d..], side, side, d, gh, gw),
    };
    let mut out = table[..d].to_vec();
    out.extend(grid);
    out
}

/// Pre-norm transformer block: `x += s1·attn(LN1 x); x += s2·mlp(LN2 x)` (s = DINOv2's
/// layer scale, absent in ViT).
pub struct Block {
    pub norm1: LayerNorm,
    pub attention: SelfAttention,
    pub scale1: Option<Tensor>,
    pub norm2: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
    pub scale2: Option<Tensor>,
    pub act: Activation,
}

impl Block {
    /// The HF ViT layer layout (`layernorm_before`, `attention.attention.{query,key,value}`,
    /// `attention.output.dense`, `layernorm_after`, `intermediate.dense`, `output.dense`),
    /// shared by ViTModel and DPT; `vb` points at `encoder.layer`.
    #[allow(clippy::too_many_arguments)]
    pub fn load_vit_layers(
        vb: &Vb,
        count: usize,
        dim: usize,
        heads: usize,
        intermediate: usize,
        eps: f64,
        qkv_bias: bool,
        act: Activation,
    ) -> Result<Vec<Block>> {
        (0..count)
            .map(|i| {
                let l = vb.pp(i);
                Ok(Block {
                    norm1: LayerNorm::load(&l.pp("layernorm_before"), dim, eps)?,
                    attention: SelfAttention::load(&l.pp("attention"), dim, heads, qkv_bias)?,
                    scale1: None,
                    norm2: LayerNorm::load(&l.pp("layernorm_after"), dim, eps)?,
                    fc1: Linear::load(&l.pp("intermediate.dense"), dim, intermediate, true)?,
                    fc2: Linear::load(&l.pp("output.dense"), intermediate, dim, true)?,
                    scale2: None,
                    act,
                })
            })
            .collect()
    }

    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let scaled = |y: Tensor, s: &Option<Tensor>| match s {
            Some(s) => ctx.mul(&y, s),
            None => Ok(y),
        };
        let a = self.attention.forward(ctx, &self.norm1.forward(ctx, x)?)?;
        let x = ctx.add(x, &scaled(a, &self.scale1)?)?;
        let h = self
            .act
            .apply(ctx, &self.fc1.forward(ctx, &self.norm2.forward(ctx, &x)?)?)?;
        let m = self.fc2.forward(ctx, &h)?;
        ctx.add(&x, &scaled(m, &self.scale2)?)
    }
}

/// Outputs of the ViT-style encoders.
pub struct ViTOutput {
    /// Patch tokens + CLS + positions, before the first layer.
    pub embeddings: Tensor,
    /// The output of every layer (before the final layer norm).
    pub hidden_states: Vec<Tensor>,
    /// After the final layer norm: [N, 1 + tokens, D].
    pub last_hidden_state: Tensor,
}
