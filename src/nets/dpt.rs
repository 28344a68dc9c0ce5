//! Hugging Face `DPTForDepthEstimation` (Ranftl et al. 2021): Intel/dpt-large (ViT-L/16)
//! and Intel/dpt-hybrid-midas (BiT-R50 stem + ViT-B/16), relative inverse depth.
//! Keys as on the Hub: `dpt.embeddings.*`, `dpt.encoder.layer.N.*` (ViT layout),
//! `neck.{reassemble_stage,convs,fusion_stage}.*`, `head.head.{0,2,4}.*`; the hybrid's BiT
//! under `dpt.embeddings.backbone.bit.*` (see [`super::bit`]).
//!
//! What transformers does and this matches (tests/fixtures/nn/README.md has the details):
//! the position table is always resized bilinearly (align_corners=False) to the input's
//! grid; the neck taps the raw outputs of the encoder layers in `backbone_out_indices`
//! (`dpt.layernorm` is never applied on the depth path); readout "project" concatenates
//! `[tokens, cls]` → Linear → act; fusion runs deepest first, resizing a residual of another
//! size bilinearly (align_corners=False), and every fusion layer and the head upsample ×2 with
//! align_corners=**True**. Unlike HF (which reshapes the tokens to a √n square), the token
//! grid is H/16 × W/16, so non-square inputs work; for square inputs the two agree.

use super::bit::{Bit, BitConfig};
use super::hub::{read_config, ModelDir};
use super::layers::{resize_position_table, Activation, Block, Linear, PatchEmbeddings, PosResize};
use super::vit::{check_dims, square_size};
use super::weights::{Loader, Vb, Weights};
use crate::nn::{Conv2d, Ctx, Tensor};
use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;

/// `config.json` of a DPT (Hugging Face field names; defaults as transformers' DPTConfig).
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct DPTConfig {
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
    pub is_hybrid: bool,
    pub qkv_bias: bool,
    pub backbone_out_indices: Vec<usize>,
    /// "ignore", "add" or "project".
    pub readout_type: String,
    pub reassemble_factors: Vec<f64>,
    pub neck_hidden_sizes: Vec<usize>,
    pub fusion_hidden_size: usize,
    pub head_in_index: isize,
    pub use_batch_norm_in_fusion_residual: bool,
    /// null: `not use_batch_norm_in_fusion_residual`.
    pub use_bias_in_fusion_residual: Option<bool>,
    pub add_projection: bool,
    /// Hybrid only: `[1, C, h, w]` of the BiT map the tokens are projected from (C is the
    /// projection's input width).
    pub backbone_featmap_shape: Option<Vec<usize>>,
    /// Hybrid only (transformers sets it to [] otherwise, whatever the file says).
    pub neck_ignore_stages: Vec<usize>,
    /// The hybrid's BiT config (null: transformers' default BiT-R50 for DPT-Hybrid).
    pub backbone_config: Option<serde_json::Value>,
    /// A timm / AutoBackbone name: not supported.
    pub backbone: Option<String>,
}

/// transformers' `DPTConfig.__init__` defaults.
impl Default for DPTConfig {
    fn default() -> Self {
        DPTConfig {
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            intermediate_size: 3072,
            hidden_act: "gelu".into(),
            layer_norm_eps: 1e-12,
            image_size: 384,
            patch_size: 16,
            num_channels: 3,
            is_hybrid: false,
            qkv_bias: true,
            backbone_out_indices: vec![2, 5, 8, 11],
            readout_type: "project".into(),
            reassemble_factors: vec![4.0, 2.0, 1.0, 0.5],
            neck_hidden_sizes: vec![96, 192, 384, 768],
            fusion_hidden_size: 256,
            head_in_index: -1,
            use_batch_norm_in_fusion_residual: false,
            use_bias_in_fusion_residual: None,
            add_projection: false,
            backbone_featmap_shape: Some(vec![1, 1024, 24, 24]),
            neck_ignore_stages: vec![0, 1],
            backbone_config: None,
            backbone: None,
        }
    }
}

/// The readout token's use in the neck (`readout_type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Readout {
    Ignore,
    Add,
    Project,
}

/// How a reassemble layer brings a stage to its resolution (`reassemble_factors`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Resize {
    /// ConvTranspose2d, kernel = stride = factor.
    Up(usize),
    Identity,
    /// Conv2d 3×3, stride int(1/factor), padding 1.
    Down(usize),
}

impl DPTConfig {
    pub fn from_json(text: &str) -> Result<DPTConfig> {
        let v: serde_json::Value = serde_json::from_str(text)?;
        let hybrid = v
            .get("is_hybrid")
            .and_then(|h| h.as_bool())
            .unwrap_or(false);
        let has_backbone = v.get("backbone_config").is_some_and(|b| !b.is_null());
        if !hybrid && has_backbone {
            let kind = v["backbone_config"]
                .get("model_type")
                .and_then(|m| m.as_str())
                .unwrap_or("?");
            bail!(
                "DPT with a {kind:?} backbone_config (AutoBackbone, e.g. DINOv2-based depth \
                 models) is not supported: only the ViT DPT (dpt-large) and the BiT hybrid"
            );
        }
        let mut c: DPTConfig = serde_json::from_value(v)?;
        if !c.is_hybrid {
            c.neck_ignore_stages.clear();
        }
        c.validate()?;
        Ok(c)
    }

    pub fn readout(&self) -> Result<Readout> {
        Ok(match self.readout_type.as_str() {
            "ignore" => Readout::Ignore,
            "add" => Readout::Add,
            "project" => Readout::Project,
            r => bail!("readout_type {r:?} must be one of ignore, add, project"),
        })
    }

    fn resize(&self, i: usize) -> Result<Resize> {
        let f = self.reassemble_factors[i];
        Ok(if f > 1.0 {
            ensure!(
                f.fract() == 0.0,
                "reassemble_factors[{i}] = {f}: an upsampling factor must be an integer"
            );
            Resize::Up(f as usize)
        } else if f == 1.0 {
            Resize::Identity
        } else {
            ensure!(f > 0.0, "reassemble_factors[{i}] = {f} must be positive");
            Resize::Down((1.0 / f) as usize)
        })
    }

    /// The BiT config of a hybrid (transformers' default when `backbone_config` is null).
    pub fn bit_config(&self) -> Result<BitConfig> {
        let v = match &self.backbone_config {
            Some(v) if !v.is_null() => v.clone(),
            _ => serde_json::json!({
                "global_padding": "same",
                "layer_type": "bottleneck",
                "depths": [3, 4, 9],
                "out_features": ["stage1", "stage2", "stage3"],
                "embedding_dynamic_padding": true,
            }),
        };
        if let Some(m) = v.get("model_type").and_then(|m| m.as_str()) {
            ensure!(
                m == "bit",
                "hybrid DPT backbone_config of model_type {m:?}: only \"bit\" is supported"
            );
        }
        let c: BitConfig = serde_json::from_value(v).context("backbone_config")?;
        c.validate().context("backbone_config")?;
        Ok(c)
    }

    /// Encoder layers (0-based) whose outputs feed the neck, in order. As transformers, by
    /// membership (`idx in backbone_out_indices`): ascending; for the hybrid only entries
    /// \[2:\] count (neck inputs 0, 1 are BiT maps).
    pub fn taps(&self) -> Vec<usize> {
        let list: &[usize] = if self.is_hybrid {
            self.backbone_out_indices.get(2..).unwrap_or(&[])
        } else {
            &self.backbone_out_indices
        };
        (0..self.num_hidden_layers)
            .filter(|i| list.contains(i))
            .collect()
    }

    fn validate(&self) -> Result<()> {
        check_dims(
            self.hidden_size,
            self.num_attention_heads,
            self.patch_size,
            self.image_size,
        )?;
        Activation::from_hf(&self.hidden_act)?;
        ensure!(
            self.backbone.is_none(),
            "DPT with backbone {:?} (timm / AutoBackbone) is not supported",
            self.backbone
        );
        let readout = self.readout()?;
        let n = self.neck_hidden_sizes.len();
        ensure!(n > 0, "neck_hidden_sizes is empty");
        ensure!(
            self.reassemble_factors.len() == n,
            "reassemble_factors {:?} and neck_hidden_sizes {:?} must have the same length",
            self.reassemble_factors,
            self.neck_hidden_sizes
        );
        for i in 0..n {
            self.resize(i)?;
        }
        ensure!(
            !self.use_batch_norm_in_fusion_residual,
            "use_batch_norm_in_fusion_residual: batch norm in the fusion residual units is \
             not supported (no released DPT depth checkpoint uses it)"
        );
        if self.add_projection {
            ensure!(
                self.fusion_hidden_size == 256,
                "add_projection: transformers' head projection is a fixed 256→256 conv, but \
                 fusion_hidden_size is {}",
                self.fusion_hidden_size
            );
        }
        ensure!(
            self.fusion_hidden_size >= 2,
            "fusion_hidden_size {} too small",
            self.fusion_hidden_size
        );
        let hi = self.head_in_index;
        ensure!(
            hi < n as isize && hi >= -(n as isize),
            "head_in_index {hi} outside the {n} fusion outputs"
        );
        let taps = self.taps();
        if self.is_hybrid {
            ensure!(
                readout == Readout::Project,
                "readout_type {:?}: DPT-Hybrid only supports \"project\" (as transformers)",
                self.readout_type
            );
            ensure!(
                self.neck_ignore_stages == [0, 1],
                "neck_ignore_stages {:?}: DPT-Hybrid feeds the BiT stage-1/2 maps to neck \
                 inputs 0 and 1, so it must be [0, 1]",
                self.neck_ignore_stages
            );
            ensure!(
                n == 2 + taps.len(),
                "{n} neck_hidden_sizes, but 2 BiT maps + {} encoder layers from \
                 backbone_out_indices[2:] = {:?} (below num_hidden_layers {})",
                taps.len(),
                self.backbone_out_indices.get(2..).unwrap_or(&[]),
                self.num_hidden_layers
            );
            let bit = self.bit_config()?;
            let st = bit.out_stages()?;
            ensure!(
                st.len() == 3,
                "the hybrid's BiT must return 3 stages (out_features), not {}",
                st.len()
            );
            let ch: Vec<usize> = st.iter().map(|&s| bit.stage_channels(s)).collect();
            ensure!(
                self.neck_hidden_sizes[..2] == ch[..2],
                "neck_hidden_sizes[0..2] = {:?} must equal the BiT stage widths {:?}",
                &self.neck_hidden_sizes[..2],
                &ch[..2]
            );
            let fm = self.backbone_featmap_shape.as_deref().unwrap_or(&[]);
            ensure!(
                fm.len() == 4 && fm[1] == ch[2],
                "backbone_featmap_shape {fm:?}: entry 1 must be the BiT's last width {}",
                ch[2]
            );
        } else {
            ensure!(
                taps.len() == n
                    && self
                        .backbone_out_indices
                        .iter()
                        .all(|&i| i < self.num_hidden_layers),
                "backbone_out_indices {:?} must name {n} distinct layers below \
                 num_hidden_layers {} (one per neck_hidden_sizes entry)",
                self.backbone_out_indices,
                self.num_hidden_layers
            );
        }
        Ok(())
    }
}

/// The hybrid's embeddings: BiT → 1×1 projection → tokens, CLS, position table.
struct HybridEmbeddings {
    bit: Bit,
    proj_w: Tensor,
    proj_b: Tensor,
    cls_token: Tensor,
    position: Vec<f32>,
    side: usize,
    dim: usize,
    patch: usize,
}

impl HybridEmbeddings {
    /// x → (tokens [N, 1 + h·w, D], the BiT stage maps feeding neck inputs 0 and 1).
    fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<(Tensor, Vec<Tensor>)> {
        let (n, h, w) = (x.shape()[0], x.shape()[2], x.shape()[3]);
        let p = self.patch;
        // the BiT's "SAME" padding rounds its stage-3 size up, the table's grid is H//16
        // (transformers refuses any size but image_size here, so anything that agrees works)
        ensure!(
            h % p == 0 && w % p == 0,
            "DPT-Hybrid input {h}×{w}: height and width must be multiples of {p}"
        );
        let mut maps = self.bit.forward(ctx, x)?;
        let last = maps.pop().expect("three BiT maps");
        let y = ctx.conv2d(&last, &self.proj_w, Some(&self.proj_b), Conv2d::default())?;
        let (gh, gw) = (y.shape()[2], y.shape()[3]);
        ensure!(
            (gh, gw) == (h / p, w / p),
            "BiT map {gh}×{gw} for a {h}×{w} input (expected {}×{})",
            h / p,
            w / p
        );
        let y = ctx.reshape(&y, &[n, self.dim, gh * gw])?;
        let y = ctx.transpose(&y, 1, 2)?;
        let cls = ctx.expand(&self.cls_token, &[n, 1, self.dim])?;
        let y = ctx.concat(&[&cls, &y], 1)?;
        let table = resize_position_table(
            &self.position,
            self.side,
            self.dim,
            gh,
            gw,
            PosResize::Bilinear,
        );
        let pos = ctx.from_slice(&table, &[1, 1 + gh * gw, self.dim])?;
        Ok((ctx.add(&y, &pos)?, maps))
    }
}

enum Embeddings {
    Vit(PatchEmbeddings),
    Hybrid(Box<HybridEmbeddings>),
}

/// `DPTReassembleLayer` with its readout projection.
struct Reassemble {
    readout: Option<(Linear, Activation)>,
    proj_w: Tensor,
    proj_b: Tensor,
    resize: Resize,
    resize_w: Option<Tensor>,
    resize_b: Option<Tensor>,
}

impl Reassemble {
    /// tokens [N, 1 + gh·gw, D] → NCHW at the stage's resolution.
    fn forward(
        &self,
        ctx: &Ctx,
        x: &Tensor,
        gh: usize,
        gw: usize,
        readout: Readout,
    ) -> Result<Tensor> {
        let (n, t, d) = (x.shape()[0], x.shape()[1] - 1, x.shape()[2]);
        ensure!(t == gh * gw, "{t} tokens for a {gh}×{gw} grid");
        let cls = ctx.narrow(x, 1, 0, 1)?;
        let tokens = ctx.narrow(x, 1, 1, t)?;
        let y = match (readout, &self.readout) {
            (Readout::Project, Some((lin, act))) => {
                let c = ctx.expand(&cls, &[n, t, d])?;
                act.apply(ctx, &lin.forward(ctx, &ctx.concat(&[&tokens, &c], 2)?)?)?
            }
            (Readout::Add, _) => ctx.add(&tokens, &cls)?,
            _ => tokens,
        };
        let y = ctx.reshape(&ctx.transpose(&y, 1, 2)?, &[n, d, gh, gw])?;
        let y = ctx.conv2d(&y, &self.proj_w, Some(&self.proj_b), Conv2d::default())?;
        let (w, b) = (self.resize_w.as_ref(), self.resize_b.as_ref());
        match self.resize {
            Resize::Identity => Ok(y),
            Resize::Up(f) => {
                let p = Conv2d {
                    stride: (f, f),
                    ..Default::default()
                };
                ctx.conv_transpose2d(&y, w.expect("loaded"), b, p, (0, 0))
            }
            Resize::Down(s) => {
                let p = Conv2d {
                    stride: (s, s),
                    padding: (1, 1),
                    ..Default::default()
                };
                ctx.conv2d(&y, w.expect("loaded"), b, p)
            }
        }
    }
}

fn conv3x3(ctx: &Ctx, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let p = Conv2d {
        padding: (1, 1),
        ..Default::default()
    };
    ctx.conv2d(x, w, b, p)
}

/// `DPTPreActResidualLayer` without batch norm: `x + conv2(relu(conv1(relu(x))))`.
struct Rcu {
    w1: Tensor,
    b1: Option<Tensor>,
    w2: Tensor,
    b2: Option<Tensor>,
}

impl Rcu {
    fn load(vb: &Vb, f: usize, bias: bool) -> Result<Rcu> {
        let b = |name: &str| -> Result<Option<Tensor>> {
            bias.then(|| vb.pp(name).get("bias", &[f])).transpose()
        };
        Ok(Rcu {
            w1: vb.pp("convolution1").get("weight", &[f, f, 3, 3])?,
            b1: b("convolution1")?,
            w2: vb.pp("convolution2").get("weight", &[f, f, 3, 3])?,
            b2: b("convolution2")?,
        })
    }

    fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let h = conv3x3(ctx, &ctx.relu(x)?, &self.w1, self.b1.as_ref())?;
        let h = conv3x3(ctx, &ctx.relu(&h)?, &self.w2, self.b2.as_ref())?;
        ctx.add(x, &h)
    }
}

/// `DPTFeatureFusionLayer`.
struct Fusion {
    /// None for the first (deepest) layer: its `residual_layer1` exists but is never run.
    rcu1: Option<Rcu>,
    rcu2: Rcu,
    proj_w: Tensor,
    proj_b: Tensor,
}

impl Fusion {
    fn forward(&self, ctx: &Ctx, h: Option<&Tensor>, feature: &Tensor) -> Result<Tensor> {
        let h = match (h, &self.rcu1) {
            (None, _) => feature.clone(),
            (Some(h), Some(rcu1)) => {
                let (hh, hw) = (h.shape()[2], h.shape()[3]);
                // odd token grids: the reassembled map is smaller than the upsampled
                // running map (HF: interpolate(..., align_corners=False) to its size)
                let r = if feature.shape() != h.shape() {
                    ctx.resize_bilinear(feature, hh, hw, false)?
                } else {
                    feature.clone()
                };
                ctx.add(h, &rcu1.forward(ctx, &r)?)?
            }
            (Some(_), None) => unreachable!("only the first fusion layer lacks residual_layer1"),
        };
        let h = self.rcu2.forward(ctx, &h)?;
        let (hh, hw) = (h.shape()[2], h.shape()[3]);
        let h = ctx.resize_bilinear(&h, 2 * hh, 2 * hw, true)?;
        ctx.conv2d(&h, &self.proj_w, Some(&self.proj_b), Conv2d::default())
    }
}

/// `DPTDepthEstimationHead`.
struct Head {
    projection: Option<(Tensor, Tensor)>,
    w0: Tensor,
    b0: Tensor,
    w2: Tensor,
    b2: Tensor,
    w4: Tensor,
    b4: Tensor,
}

/// Everything the depth path computes, for parity tests and feature use.
pub struct DptOutput {
    /// Tokens + CLS + positions, before the first encoder layer.
    pub embeddings: Tensor,
    /// What the neck receives: encoder layer outputs [N, 1 + n, D] (hybrid: the BiT
    /// stage-1/2 maps, NCHW, first).
    pub neck_inputs: Vec<Tensor>,
    /// After readout and reassemble, NCHW.
    pub reassembled: Vec<Tensor>,
    /// Fusion-stage outputs, deepest first.
    pub fused: Vec<Tensor>,
    /// [N, H', W'] (H' = 32·⌈(H/16)/2⌉: H for an even token grid, H + 16 for an odd one).
    pub predicted_depth: Tensor,
}

pub struct DptForDepthEstimation {
    pub config: DPTConfig,
    embeddings: Embeddings,
    layers: Vec<Block>,
    taps: Vec<usize>,
    readout: Readout,
    /// None for the hybrid's stages 0, 1 (`neck_ignore_stages`).
    reassemble: Vec<Option<Reassemble>>,
    neck_convs: Vec<Tensor>,
    fusion: Vec<Fusion>,
    head: Head,
}

impl DptForDepthEstimation {
    /// Builds from `weights`; fails listing every missing, unexpected or mis-shaped key.
    pub fn new(ctx: &Ctx, config: &DPTConfig, weights: &Weights) -> Result<Self> {
        let loader = Loader::new(ctx, weights);
        let model = Self::load(&loader.root(), config)?;
        loader.finish("DPTForDepthEstimation", &["dpt.pooler.", "auxiliary_head."])?;
        Ok(model)
    }

    /// A `save_pretrained` folder or a cached Hub model (e.g. "Intel/dpt-hybrid-midas").
    pub fn from_pretrained(ctx: &Ctx, name: &str) -> Result<Self> {
        let dir = ModelDir::resolve(name)?;
        let config = read_config(&dir.config_path(), DPTConfig::from_json)?;
        Self::new(ctx, &config, &dir.weights()?)
    }

    fn load(vb: &Vb, c: &DPTConfig) -> Result<Self> {
        let d = c.hidden_size;
        let side = c.image_size / c.patch_size;
        let act = Activation::from_hf(&c.hidden_act)?;
        let e = vb.pp("dpt.embeddings");
        let embeddings = if c.is_hybrid {
            let bit = Bit::load(&e.pp("backbone.bit"), &c.bit_config()?)?;
            let fd = *bit.channels().last().expect("three maps");
            let rows = 1 + side * side;
            let position = match e.host("position_embeddings", &[1, rows, d]) {
                Some(t) => t.data.clone(),
                None => vec![0.0; rows * d],
            };
            Embeddings::Hybrid(Box::new(HybridEmbeddings {
                bit,
                proj_w: e.pp("projection").get("weight", &[d, fd, 1, 1])?,
                proj_b: e.pp("projection").get("bias", &[d])?,
                cls_token: e.get("cls_token", &[1, 1, d])?,
                position,
                side,
                dim: d,
                patch: c.patch_size,
            }))
        } else {
            let mut pe = PatchEmbeddings::load(&e, c.num_channels, d, c.patch_size, side)?;
            pe.resize = PosResize::Bilinear;
            Embeddings::Vit(pe)
        };
        let taps = c.taps();
        // layers past the last tap cannot change the depth: loaded (they are in every
        // checkpoint) but never run
        let layers = Block::load_vit_layers(
            &vb.pp("dpt.encoder.layer"),
            c.num_hidden_layers,
            d,
            c.num_attention_heads,
            c.intermediate_size,
            c.layer_norm_eps,
            c.qkv_bias,
            act,
        )?;
        vb.skip("dpt.layernorm.weight");
        vb.skip("dpt.layernorm.bias");
        let readout = c.readout()?;
        let n = c.neck_hidden_sizes.len();
        let rs = vb.pp("neck.reassemble_stage");
        let mut reassemble = vec![];
        for i in 0..n {
            if c.neck_ignore_stages.contains(&i) {
                reassemble.push(None);
                continue;
            }
            let ch = c.neck_hidden_sizes[i];
            let l = rs.pp("layers").pp(i);
            let resize = c.resize(i)?;
            let (resize_w, resize_b) = match resize {
                Resize::Identity => (None, None),
                Resize::Up(f) => (
                    Some(l.pp("resize").get("weight", &[ch, ch, f, f])?),
                    Some(l.pp("resize").get("bias", &[ch])?),
                ),
                Resize::Down(_) => (
                    Some(l.pp("resize").get("weight", &[ch, ch, 3, 3])?),
                    Some(l.pp("resize").get("bias", &[ch])?),
                ),
            };
            let ro = match readout {
                Readout::Project => Some((
                    Linear::load(&rs.pp("readout_projects").pp(i).pp(0), 2 * d, d, true)?,
                    act,
                )),
                _ => None,
            };
            reassemble.push(Some(Reassemble {
                readout: ro,
                proj_w: l.pp("projection").get("weight", &[ch, d, 1, 1])?,
                proj_b: l.pp("projection").get("bias", &[ch])?,
                resize,
                resize_w,
                resize_b,
            }));
        }
        let f = c.fusion_hidden_size;
        let neck_convs = (0..n)
            .map(|i| {
                vb.pp("neck.convs")
                    .pp(i)
                    .get("weight", &[f, c.neck_hidden_sizes[i], 3, 3])
            })
            .collect::<Result<_>>()?;
        let bias = c
            .use_bias_in_fusion_residual
            .unwrap_or(!c.use_batch_norm_in_fusion_residual);
        let fusion = (0..n)
            .map(|i| {
                let l = vb.pp("neck.fusion_stage.layers").pp(i);
                let rcu1 = if i == 0 {
                    let r = l.pp("residual_layer1");
                    for conv in ["convolution1", "convolution2"] {
                        r.pp(conv).skip("weight");
                        r.pp(conv).skip("bias");
                    }
                    None
                } else {
                    Some(Rcu::load(&l.pp("residual_layer1"), f, bias)?)
                };
                Ok(Fusion {
                    rcu1,
                    rcu2: Rcu::load(&l.pp("residual_layer2"), f, bias)?,
                    proj_w: l.pp("projection").get("weight", &[f, f, 1, 1])?,
                    proj_b: l.pp("projection").get("bias", &[f])?,
                })
            })
            .collect::<Result<_>>()?;
        let h = vb.pp("head");
        let projection = if c.add_projection {
            let p = h.pp("projection");
            Some((p.get("weight", &[256, 256, 3, 3])?, p.get("bias", &[256])?))
        } else {
            None
        };
        let hh = h.pp("head");
        let head = Head {
            projection,
            w0: hh.pp(0).get("weight", &[f / 2, f, 3, 3])?,
            b0: hh.pp(0).get("bias", &[f / 2])?,
            w2: hh.pp(2).get("weight", &[32, f / 2, 3, 3])?,
            b2: hh.pp(2).get("bias", &[32])?,
            w4: hh.pp(4).get("weight", &[1, 32, 1, 1])?,
            b4: hh.pp(4).get("bias", &[1])?,
        };
        Ok(DptForDepthEstimation {
            config: c.clone(),
            embeddings,
            layers,
            taps,
            readout,
            reassemble,
            neck_convs,
            fusion,
            head,
        })
    }

    /// pixel_values [N, 3, H, W] in [-1, 1] (DPT's processor: mean = std = 0.5) → relative
    /// inverse depth [N, H', W'] (see [`DptOutput::predicted_depth`]).
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_all(ctx, x)?.predicted_depth)
    }

    pub fn forward_all(&self, ctx: &Ctx, x: &Tensor) -> Result<DptOutput> {
        let c = &self.config;
        ensure!(
            x.rank() == 4 && x.shape()[1] == c.num_channels,
            "DPT input of shape {:?}: expected [N, {}, H, W]",
            x.shape(),
            c.num_channels
        );
        let (h, w) = (x.shape()[2], x.shape()[3]);
        let p = c.patch_size;
        ensure!(
            h >= p && w >= p,
            "DPT input {h}×{w} smaller than the {p}-pixel patch"
        );
        let (gh, gw) = (h / p, w / p);
        let (embeddings, mut neck_inputs) = match &self.embeddings {
            Embeddings::Vit(pe) => (pe.forward(ctx, x)?, vec![]),
            Embeddings::Hybrid(he) => he.forward(ctx, x)?,
        };
        let last = *self.taps.last().expect("validated");
        let mut hs = embeddings.clone();
        for (i, l) in self.layers.iter().enumerate().take(last + 1) {
            hs = l.forward(ctx, &hs)?;
            if self.taps.contains(&i) {
                neck_inputs.push(hs.clone());
            }
        }
        let reassembled = neck_inputs
            .iter()
            .zip(&self.reassemble)
            .map(|(t, r)| match r {
                Some(r) => r.forward(ctx, t, gh, gw, self.readout),
                None => Ok(t.clone()),
            })
            .collect::<Result<Vec<_>>>()?;
        let features = reassembled
            .iter()
            .zip(&self.neck_convs)
            .map(|(r, wt)| conv3x3(ctx, r, wt, None))
            .collect::<Result<Vec<_>>>()?;
        let mut fused: Vec<Tensor> = vec![];
        for (feat, layer) in features.iter().rev().zip(&self.fusion) {
            let y = layer.forward(ctx, fused.last(), feat)?;
            fused.push(y);
        }
        let n = fused.len() as isize;
        let hi = c.head_in_index;
        let mut y = fused[(if hi < 0 { n + hi } else { hi }) as usize].clone();
        let hd = &self.head;
        if let Some((pw, pb)) = &hd.projection {
            y = ctx.relu(&conv3x3(ctx, &y, pw, Some(pb))?)?;
        }
        let y = conv3x3(ctx, &y, &hd.w0, Some(&hd.b0))?;
        let (yh, yw) = (y.shape()[2], y.shape()[3]);
        let y = ctx.resize_bilinear(&y, 2 * yh, 2 * yw, true)?;
        let y = ctx.relu(&conv3x3(ctx, &y, &hd.w2, Some(&hd.b2))?)?;
        let y = ctx.conv2d(&y, &hd.w4, Some(&hd.b4), Conv2d::default())?;
        let y = ctx.relu(&y)?;
        let s = y.shape().to_vec();
        let predicted_depth = ctx.reshape(&y, &[s[0], s[2], s[3]])?;
        Ok(DptOutput {
            embeddings,
            neck_inputs,
            reassembled,
            fused,
            predicted_depth,
        })
    }
}

/// The network input size for a `w`×`h` image, as the MiDaS / FSGS DPT transform
/// (`Resize(size, size, keep_aspect_ratio=True, ensure_multiple_of=32,
/// resize_method="minimal")`): one scale for both axes, the one closer to 1 of the two that
/// would reach `size` (for images larger than `size` on both sides: the shorter side →
/// `size`), each side then rounded to a multiple of 32 (numpy's half-to-even, at least 32).
pub fn midas_input_size(w: usize, h: usize, size: usize) -> (usize, usize) {
    let (sw, sh) = (size as f64 / w as f64, size as f64 / h as f64);
    let s = if (1.0 - sw).abs() < (1.0 - sh).abs() {
        sw
    } else {
        sh
    };
    let fit = |v: f64| (((v / 32.0).round_ties_even() as usize) * 32).max(32);
    (fit(w as f64 * s), fit(h as f64 * s))
}

/// Relative inverse depth of an RGB image (`rgb` [h·w·3] interleaved, in [0, 1]) at the
/// image's own size: resized to [`midas_input_size`] with bicubic (torch / cv2 INTER_CUBIC
/// kernel, A = −0.75, no antialiasing, as MiDaS' cv2 resize), normalised to
/// (x − 0.5)/0.5, run, and the prediction resized back bilinearly (align_corners=False;
/// MiDaS uses bicubic there, the difference is sub-pixel smoothing). Row-major [h·w].
pub fn estimate_depth(
    ctx: &Ctx,
    model: &DptForDepthEstimation,
    rgb: &[f32],
    w: usize,
    h: usize,
    size: usize,
) -> Result<Vec<f32>> {
    ensure!(
        rgb.len() == w * h * 3 && w > 0 && h > 0,
        "{} values for a {w}×{h} RGB image",
        rgb.len()
    );
    let (iw, ih) = midas_input_size(w, h, size);
    let resized = super::pos::bicubic_hwc(rgb, h, w, 3, ih, iw);
    let mut chw = vec![0f32; 3 * ih * iw];
    for (p, px) in resized.chunks_exact(3).enumerate() {
        for (c, &v) in px.iter().enumerate() {
            chw[c * ih * iw + p] = (v - 0.5) / 0.5;
        }
    }
    let _ng = ctx.no_grad();
    let x = ctx.from_slice(&chw, &[1, 3, ih, iw])?;
    let y = model.forward(ctx, &x)?;
    let (oh, ow) = (y.shape()[1], y.shape()[2]);
    let pred = ctx.to_vec(&y);
    ctx.trim_pool();
    Ok(super::pos::bilinear_hwc(&pred, oh, ow, 1, h, w))
}

#[cfg(test)]
mod tests {
    use super::midas_input_size;

    #[test]
    fn midas_minimal_resize_rule() {
        // a 4:3 photo: the shorter side goes to 384
        assert_eq!(midas_input_size(4032, 3024, 384), (512, 384));
        assert_eq!(midas_input_size(1008, 756, 384), (512, 384));
        // smaller than 384: the scale closer to 1 (the longer side → 384)
        assert_eq!(midas_input_size(200, 150, 384), (384, 288));
        assert_eq!(midas_input_size(384, 384, 384), (384, 384));
        // rounding to multiples of 32, never below 32
        assert_eq!(midas_input_size(1000, 10, 384), (384, 32));
        assert_eq!(midas_input_size(256, 192, 64), (96, 64));
    }
}
