//! Hugging Face `Dinov2Model` (e.g. facebook/dinov2-small): a ViT with patch 14, layer scale
//! on both residual branches and a position table resized for any input other than the
//! native square one (no flag needed, unlike ViT).

use super::hub::{read_config, ModelDir};
use super::layers::{
    Activation, Block, LayerNorm, Linear, PatchEmbeddings, SelfAttention, ViTOutput,
};
use super::vit::{check_dims, encode};
use super::weights::{Loader, Vb, Weights};
use crate::nn::{Ctx, Tensor};
use anyhow::{ensure, Result};
use serde::Deserialize;

/// `config.json` of a DINOv2 (Hugging Face field names and defaults).
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct Dinov2Config {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub mlp_ratio: f64,
    pub hidden_act: String,
    pub layer_norm_eps: f64,
    #[serde(deserialize_with = "super::vit::square_size")]
    pub image_size: usize,
    #[serde(deserialize_with = "super::vit::square_size")]
    pub patch_size: usize,
    pub num_channels: usize,
    pub qkv_bias: bool,
    pub use_swiglu_ffn: bool,
}

/// transformers' `Dinov2Config.__init__` defaults.
impl Default for Dinov2Config {
    fn default() -> Self {
        Dinov2Config {
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            mlp_ratio: 4.0,
            hidden_act: "gelu".into(),
            layer_norm_eps: 1e-6,
            image_size: 224,
            patch_size: 14,
            num_channels: 3,
            qkv_bias: true,
            use_swiglu_ffn: false,
        }
    }
}

impl Dinov2Config {
    pub fn from_json(text: &str) -> Result<Dinov2Config> {
        let c: Dinov2Config = serde_json::from_str(text)?;
        check_dims(
            c.hidden_size,
            c.num_attention_heads,
            c.patch_size,
            c.image_size,
        )?;
        Activation::from_hf(&c.hidden_act)?;
        ensure!(
            !c.use_swiglu_ffn,
            "use_swiglu_ffn (DINOv2 giant) is not supported"
        );
        ensure!(
            c.mlp_ratio > 0.0,
            "mlp_ratio {} must be positive",
            c.mlp_ratio
        );
        Ok(c)
    }

    /// MLP width: `int(hidden_size · mlp_ratio)` as transformers computes it.
    pub fn intermediate_size(&self) -> usize {
        (self.hidden_size as f64 * self.mlp_ratio) as usize
    }
}

pub struct Dinov2Model {
    pub config: Dinov2Config,
    pub embeddings: PatchEmbeddings,
    pub layers: Vec<Block>,
    pub layernorm: LayerNorm,
}

impl Dinov2Model {
    /// Builds from `weights`; fails listing every missing, unexpected or mis-shaped key.
    /// `embeddings.mask_token` is accepted and unused (only masked pretraining reads it).
    pub fn new(ctx: &Ctx, config: &Dinov2Config, weights: &Weights) -> Result<Dinov2Model> {
        let loader = Loader::new(ctx, weights);
        let model = Dinov2Model::load(&loader.root(), config)?;
        loader.finish("Dinov2Model", &["pooler.", "classifier."])?;
        Ok(model)
    }

    /// A `save_pretrained` folder or a cached Hub model ("ORG/NAME"); see [`ModelDir`].
    pub fn from_pretrained(ctx: &Ctx, name: &str) -> Result<Dinov2Model> {
        let dir = ModelDir::resolve(name)?;
        let config = read_config(&dir.config_path(), Dinov2Config::from_json)?;
        Dinov2Model::new(ctx, &config, &dir.weights()?)
    }

    fn load(vb: &Vb, c: &Dinov2Config) -> Result<Dinov2Model> {
        let d = c.hidden_size;
        let side = c.image_size / c.patch_size;
        let embeddings =
            PatchEmbeddings::load(&vb.pp("embeddings"), c.num_channels, d, c.patch_size, side)?;
        vb.skip("embeddings.mask_token");
        let act = Activation::from_hf(&c.hidden_act)?;
        let mid = c.intermediate_size();
        let layers = (0..c.num_hidden_layers)
            .map(|i| {
                let l = vb.pp("encoder.layer").pp(i);
                let eps = c.layer_norm_eps;
                Ok(Block {
                    norm1: LayerNorm::load(&l.pp("norm1"), d, eps)?,
                    attention: SelfAttention::load(
                        &l.pp("attention"),
                        d,
                        c.num_attention_heads,
                        c.qkv_bias,
                    )?,
                    scale1: Some(l.get("layer_scale1.lambda1", &[d])?),
                    norm2: LayerNorm::load(&l.pp("norm2"), d, eps)?,
                    fc1: Linear::load(&l.pp("mlp.fc1"), d, mid, true)?,
                    fc2: Linear::load(&l.pp("mlp.fc2"), mid, d, true)?,
                    scale2: Some(l.get("layer_scale2.lambda1", &[d])?),
                    act,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Dinov2Model {
            config: c.clone(),
            embeddings,
            layers,
            layernorm: LayerNorm::load(&vb.pp("layernorm"), d, c.layer_norm_eps)?,
        })
    }

    /// pixel_values [N, C, H, W] → `last_hidden_state` [N, 1 + (H/14)(W/14), D];
    /// `pooler_output` is its row 0.
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_all(ctx, x)?.last_hidden_state)
    }

    pub fn forward_all(&self, ctx: &Ctx, x: &Tensor) -> Result<ViTOutput> {
        encode(ctx, &self.embeddings, &self.layers, &self.layernorm, x)
    }
}
