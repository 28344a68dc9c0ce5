//! Hugging Face `CLIPVisionModelWithProjection` (Stable Video Diffusion's `image_encoder`,
//! an OpenCLIP ViT-H/14): patch embedding without bias, class token and learned positions,
//! `pre_layrnorm` (the checkpoint's spelling), pre-norm encoder layers, `post_layernorm` on the
//! class token and `visual_projection` (no bias) → `image_embeds`. Plus SVD's preprocessing
//! for it (diffusers' `StableVideoDiffusionPipeline._encode_image`).

use super::hub::{read_config, ModelDir};
use super::layers::{Activation, Block, LayerNorm, Linear, SelfAttention};
use super::vit::check_dims;
use super::weights::{Loader, Vb, Weights};
use crate::nn::{Conv2d, Ctx, Tensor};
use anyhow::{ensure, Result};
use serde::Deserialize;
use std::path::Path;

/// `config.json` of a CLIP vision tower (transformers' `CLIPVisionConfig` names and defaults).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default)]
pub struct ClipVisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub projection_dim: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_channels: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub hidden_act: String,
    pub layer_norm_eps: f64,
}

impl Default for ClipVisionConfig {
    fn default() -> Self {
        ClipVisionConfig {
            hidden_size: 768,
            intermediate_size: 3072,
            projection_dim: 512,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            num_channels: 3,
            image_size: 224,
            patch_size: 32,
            hidden_act: "quick_gelu".into(),
            layer_norm_eps: 1e-5,
        }
    }
}

impl ClipVisionConfig {
    pub fn from_json(text: &str) -> Result<ClipVisionConfig> {
        let c: ClipVisionConfig = serde_json::from_str(text)?;
        check_dims(
            c.hidden_size,
            c.num_attention_heads,
            c.patch_size,
            c.image_size,
        )?;
        ensure!(
            c.image_size.is_multiple_of(c.patch_size),
            "image_size {} is not a multiple of patch_size {}",
            c.image_size,
            c.patch_size
        );
        ensure!(
            c.intermediate_size > 0 && c.projection_dim > 0 && c.num_channels > 0,
            "intermediate_size, projection_dim and num_channels must be positive"
        );
        Activation::from_hf(&c.hidden_act)?;
        Ok(c)
    }

    /// Tokens per image: the class token and one per patch.
    pub fn tokens(&self) -> usize {
        1 + (self.image_size / self.patch_size).pow(2)
    }
}

/// Outputs of [`ClipVisionModel::forward_all`].
pub struct ClipVisionOutput {
    /// Class token + patches + positions, the input of `pre_layrnorm`: [B, T, D].
    pub embeddings: Tensor,
    /// The encoder's output (no final norm on it, as transformers): [B, T, D].
    pub last_hidden_state: Tensor,
    /// visual_projection(post_layernorm(class token)): [B, projection_dim].
    pub image_embeds: Tensor,
}

pub struct ClipVisionModel {
    pub config: ClipVisionConfig,
    pub patch_embedding: Tensor,
    pub class_embedding: Tensor,
    /// [T, D].
    pub position_embedding: Tensor,
    pub pre_layrnorm: LayerNorm,
    pub layers: Vec<Block>,
    pub post_layernorm: LayerNorm,
    pub visual_projection: Linear,
}

impl ClipVisionModel {
    /// Builds from `weights` (`vision_model.*`, `visual_projection.weight`); fails listing
    /// every missing, unexpected or mis-shaped key.
    pub fn new(ctx: &Ctx, config: &ClipVisionConfig, weights: &Weights) -> Result<Self> {
        let loader = Loader::new(ctx, weights);
        let model = ClipVisionModel::load(&loader.root(), config)?;
        // position_ids is a buffer older transformers saved
        loader.finish(
            "CLIPVisionModelWithProjection",
            &["vision_model.embeddings.position_ids"],
        )?;
        Ok(model)
    }

    /// A model folder (an SVD pipeline's `image_encoder/`) or a cached Hub model; fp32
    /// weights preferred, f16 files kept f16 on the device.
    pub fn from_pretrained(ctx: &Ctx, name: &str) -> Result<Self> {
        let dir = ModelDir::resolve(name)?;
        ClipVisionModel::from_dir(ctx, &dir, false)
    }

    /// From a resolved folder, fp16 weights first when `prefer_f16`.
    pub fn from_dir(ctx: &Ctx, dir: &ModelDir, prefer_f16: bool) -> Result<Self> {
        let config = read_config(&dir.config_path(), ClipVisionConfig::from_json)?;
        ClipVisionModel::new(ctx, &config, &dir.weights_with(prefer_f16)?)
    }

    fn load(vb: &Vb, c: &ClipVisionConfig) -> Result<ClipVisionModel> {
        let d = c.hidden_size;
        let v = vb.pp("vision_model");
        let e = v.pp("embeddings");
        let act = Activation::from_hf(&c.hidden_act)?;
        let layers = (0..c.num_hidden_layers)
            .map(|i| {
                let l = v.pp("encoder.layers").pp(i);
                let a = l.pp("self_attn");
                Ok(Block {
                    norm1: LayerNorm::load(&l.pp("layer_norm1"), d, c.layer_norm_eps)?,
                    attention: SelfAttention {
                        query: Linear::load(&a.pp("q_proj"), d, d, true)?,
                        key: Linear::load(&a.pp("k_proj"), d, d, true)?,
                        value: Linear::load(&a.pp("v_proj"), d, d, true)?,
                        output: Linear::load(&a.pp("out_proj"), d, d, true)?,
                        heads: c.num_attention_heads,
                    },
                    scale1: None,
                    norm2: LayerNorm::load(&l.pp("layer_norm2"), d, c.layer_norm_eps)?,
                    fc1: Linear::load(&l.pp("mlp.fc1"), d, c.intermediate_size, true)?,
                    fc2: Linear::load(&l.pp("mlp.fc2"), c.intermediate_size, d, true)?,
                    scale2: None,
                    act,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(ClipVisionModel {
            config: c.clone(),
            patch_embedding: e.get(
                "patch_embedding.weight",
                &[d, c.num_channels, c.patch_size, c.patch_size],
            )?,
            class_embedding: e.get("class_embedding", &[d])?,
            position_embedding: e.get("position_embedding.weight", &[c.tokens(), d])?,
            pre_layrnorm: LayerNorm::load(&v.pp("pre_layrnorm"), d, c.layer_norm_eps)?,
            layers,
            post_layernorm: LayerNorm::load(&v.pp("post_layernorm"), d, c.layer_norm_eps)?,
            visual_projection: Linear::load(
                &vb.pp("visual_projection"),
                d,
                c.projection_dim,
                false,
            )?,
        })
    }

    /// pixel_values [B, C, S, S] (S = image_size, CLIP-normalised) → image_embeds
    /// [B, projection_dim].
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_all(ctx, x)?.image_embeds)
    }

    pub fn forward_all(&self, ctx: &Ctx, x: &Tensor) -> Result<ClipVisionOutput> {
        let c = &self.config;
        let s = c.image_size;
        ensure!(
            x.rank() == 4 && x.shape()[1..] == [c.num_channels, s, s],
            "CLIP vision input of shape {:?}: expected [B, {}, {s}, {s}] (the position table is \
             for {s}×{s} images)",
            x.shape(),
            c.num_channels
        );
        let (b, d, t) = (x.shape()[0], c.hidden_size, c.tokens());
        let conv = Conv2d {
            stride: (c.patch_size, c.patch_size),
            ..Default::default()
        };
        let p = ctx.conv2d(x, &self.patch_embedding, None, conv)?;
        let p = ctx.transpose(&ctx.reshape(&p, &[b, d, t - 1])?, 1, 2)?;
        let cls = ctx.expand(&ctx.reshape(&self.class_embedding, &[1, 1, d])?, &[b, 1, d])?;
        let tokens = ctx.concat(&[&cls, &p], 1)?;
        let pos = ctx.reshape(&self.position_embedding, &[1, t, d])?;
        let embeddings = ctx.add(&tokens, &pos)?;
        let mut h = self.pre_layrnorm.forward(ctx, &embeddings)?;
        for l in &self.layers {
            h = l.forward(ctx, &h)?;
        }
        let pooled = ctx.reshape(&ctx.narrow(&h, 1, 0, 1)?, &[b, d])?;
        let pooled = self.post_layernorm.forward(ctx, &pooled)?;
        let image_embeds = self.visual_projection.forward(ctx, &pooled)?;
        Ok(ClipVisionOutput {
            embeddings,
            last_hidden_state: h,
            image_embeds,
        })
    }
}

/// The normalisation values of `feature_extractor/preprocessor_config.json`
/// (transformers' `CLIPImageProcessor`); the resize and crop fields are not used by SVD,
/// whose pipeline resizes itself ([`svd_clip_pixels`]).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default)]
pub struct ClipImageProcessorConfig {
    pub image_mean: Vec<f64>,
    pub image_std: Vec<f64>,
}

/// transformers' `OPENAI_CLIP_MEAN` / `OPENAI_CLIP_STD`, `CLIPImageProcessor`'s defaults.
impl Default for ClipImageProcessorConfig {
    fn default() -> Self {
        ClipImageProcessorConfig {
            image_mean: vec![0.48145466, 0.4578275, 0.40821073],
            image_std: vec![0.26862954, 0.26130258, 0.27577711],
        }
    }
}

impl ClipImageProcessorConfig {
    pub fn from_json(text: &str) -> Result<ClipImageProcessorConfig> {
        let c: ClipImageProcessorConfig = serde_json::from_str(text)?;
        ensure!(
            c.image_mean.len() == 3 && c.image_std.len() == 3,
            "image_mean and image_std need 3 values (got {} and {})",
            c.image_mean.len(),
            c.image_std.len()
        );
        ensure!(
            c.image_std.iter().all(|s| s.is_finite() && *s > 0.0),
            "image_std {:?} must be positive",
            c.image_std
        );
        Ok(c)
    }

    pub fn from_file(path: &Path) -> Result<ClipImageProcessorConfig> {
        read_config(path, ClipImageProcessorConfig::from_json)
    }
}

/// SVD's CLIP input from pictures `image` [B, 3, H, W] in [0, 1], as
/// `StableVideoDiffusionPipeline._encode_image` computes it for a PIL image: to [−1, 1],
/// `_resize_with_antialiasing` to size×size ([`Ctx::resize_svd`]; the pipeline uses 224),
/// back to [0, 1], then (x − mean)/std. Differentiable.
pub fn svd_clip_pixels(
    ctx: &Ctx,
    image: &Tensor,
    size: usize,
    norm: &ClipImageProcessorConfig,
) -> Result<Tensor> {
    ensure!(
        image.rank() == 4 && image.shape()[1] == 3,
        "image of shape {:?}: expected [B, 3, H, W]",
        image.shape()
    );
    let x = ctx.add_scalar(&ctx.scale(image, 2.0)?, -1.0)?;
    let x = ctx.resize_svd(&x, size, size)?;
    let x = ctx.scale(&ctx.add_scalar(&x, 1.0)?, 0.5)?;
    clip_normalize(ctx, &x, norm)
}

/// (x − mean)/std per channel of pictures [B, 3, H, W] in [0, 1]: all the pipeline does to an
/// image it is given as a tensor (it resizes only PIL/numpy images). Differentiable.
pub fn clip_normalize(ctx: &Ctx, x: &Tensor, norm: &ClipImageProcessorConfig) -> Result<Tensor> {
    ensure!(
        x.rank() == 4 && x.shape()[1] == 3,
        "image of shape {:?}: expected [B, 3, H, W]",
        x.shape()
    );
    let f = |v: &[f64]| -> Result<Tensor> {
        let v: Vec<f32> = v.iter().map(|&a| a as f32).collect();
        ctx.from_slice(&v, &[1, 3, 1, 1])
    };
    ctx.div(&ctx.sub(x, &f(&norm.image_mean)?)?, &f(&norm.image_std)?)
}
