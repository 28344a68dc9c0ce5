//! DINO's encoder: Hugging Face `ViTModel` (without the pooler), e.g. facebook/dino-vits16.
//! Keys as on the Hub (`embeddings.*`, `encoder.layer.N.*`, `layernorm.*`); an optional
//! `vit.` prefix is stripped.

use super::hub::{read_config, ModelDir};
use super::layers::{Activation, Block, LayerNorm, PatchEmbeddings, ViTOutput};
use super::weights::{Loader, Vb, Weights};
use crate::nn::{Ctx, Tensor};
use anyhow::{ensure, Result};
use serde::Deserialize;

/// `config.json` of a ViT (Hugging Face field names; defaults as transformers' ViTConfig).
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct ViTConfig {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    pub hidden_act: String,
    pub layer_norm_eps: f64,
    #[serde(deserialize_with = "square_size")]
    pub image_size: usize,
    #[serde(deserialize_with = "square_size")]
    pub patch_size: usize,
    pub num_channels: usize,
    pub qkv_bias: bool,
}

impl Default for ViTConfig {
    fn default() -> Self {
        ViTConfig {
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            intermediate_size: 3072,
            hidden_act: "gelu".into(),
            layer_norm_eps: 1e-12,
            image_size: 224,
            patch_size: 16,
            num_channels: 3,
            qkv_bias: true,
        }
    }
}

/// An int or a square `[n, n]` pair (transformers accepts both for image/patch sizes).
pub(crate) fn square_size<'de, D: serde::Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Size {
        One(usize),
        Pair([usize; 2]),
    }
    match Size::deserialize(d)? {
        Size::One(n) => Ok(n),
        Size::Pair([a, b]) if a == b => Ok(a),
        Size::Pair(p) => Err(serde::de::Error::custom(format!(
            "non-square size {p:?} is not supported"
        ))),
    }
}

impl ViTConfig {
    pub fn from_json(text: &str) -> Result<ViTConfig> {
        let c: ViTConfig = serde_json::from_str(text)?;
        c.validate()?;
        Ok(c)
    }

    fn validate(&self) -> Result<()> {
        check_dims(
            self.hidden_size,
            self.num_attention_heads,
            self.patch_size,
            self.image_size,
        )?;
        Activation::from_hf(&self.hidden_act)?;
        Ok(())
    }
}

pub(crate) fn check_dims(hidden: usize, heads: usize, patch: usize, image: usize) -> Result<()> {
    ensure!(
        heads > 0 && hidden > 0 && hidden.is_multiple_of(heads),
        "hidden_size {hidden} is not a multiple of num_attention_heads {heads}"
    );
    ensure!(
        patch > 0 && image >= patch,
        "patch_size {patch} does not fit image_size {image}"
    );
    Ok(())
}

pub struct ViTModel {
    pub config: ViTConfig,
    pub embeddings: PatchEmbeddings,
    pub layers: Vec<Block>,
    pub layernorm: LayerNorm,
}

impl ViTModel {
    /// Builds from `weights`; fails listing every missing, unexpected or mis-shaped key.
    pub fn new(ctx: &Ctx, config: &ViTConfig, weights: &Weights) -> Result<ViTModel> {
        let mut weights = weights.clone();
        weights.strip_prefix("vit.");
        let loader = Loader::new(ctx, &weights);
        let model = ViTModel::load(&loader.root(), config)?;
        loader.finish("ViTModel", &["pooler.", "classifier."])?;
        Ok(model)
    }

    /// A `save_pretrained` folder or a cached Hub model ("ORG/NAME"); see [`ModelDir`].
    pub fn from_pretrained(ctx: &Ctx, name: &str) -> Result<ViTModel> {
        let dir = ModelDir::resolve(name)?;
        let config: ViTConfig = read_config(&dir.config_path(), ViTConfig::from_json)?;
        ViTModel::new(ctx, &config, &dir.weights()?)
    }

    fn load(vb: &Vb, c: &ViTConfig) -> Result<ViTModel> {
        let d = c.hidden_size;
        let side = c.image_size / c.patch_size;
        let embeddings =
            PatchEmbeddings::load(&vb.pp("embeddings"), c.num_channels, d, c.patch_size, side)?;
        vb.skip("embeddings.mask_token");
        let act = Activation::from_hf(&c.hidden_act)?;
        let layers = Block::load_vit_layers(
            &vb.pp("encoder.layer"),
            c.num_hidden_layers,
            d,
            c.num_attention_heads,
            c.intermediate_size,
            c.layer_norm_eps,
            c.qkv_bias,
            act,
        )?;
        Ok(ViTModel {
            config: c.clone(),
            embeddings,
            layers,
            layernorm: LayerNorm::load(&vb.pp("layernorm"), d, c.layer_norm_eps)?,
        })
    }

    /// pixel_values [N, C, H, W] (normalised as the model expects) → `last_hidden_state`
    /// [N, 1 + (H/p)(W/p), D]. Other sizes than the native one use the resized position
    /// table (transformers' `interpolate_pos_encoding=True`).
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_all(ctx, x)?.last_hidden_state)
    }

    pub fn forward_all(&self, ctx: &Ctx, x: &Tensor) -> Result<ViTOutput> {
        encode(ctx, &self.embeddings, &self.layers, &self.layernorm, x)
    }
}

pub(crate) fn encode(
    ctx: &Ctx,
    embeddings: &PatchEmbeddings,
    layers: &[Block],
    norm: &LayerNorm,
    x: &Tensor,
) -> Result<ViTOutput> {
    let e = embeddings.forward(ctx, x)?;
    let mut h = e.clone();
    let mut hidden_states = Vec::with_capacity(layers.len());
    for l in layers {
        h = l.forward(ctx, &h)?;
        hidden_states.push(h.clone());
    }
    Ok(ViTOutput {
        embeddings: e,
        last_hidden_state: norm.forward(ctx, &h)?,
        hidden_states,
    })
}
