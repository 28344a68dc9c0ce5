//! Hugging Face `BitBackbone` (Big Transfer ResNet-v2 family) as DPT-Hybrid uses it
//! (Intel/dpt-hybrid-midas: `layer_type: "bottleneck"`, `global_padding: "SAME"`,
//! `embedding_dynamic_padding: true`, stages [3, 4, 9]). Keys under the backbone's `bit.`:
//! `embedder.{convolution,norm}`, `encoder.stages.S.layers.L.{conv1,conv2,conv3,norm1,norm2,
//! norm3,downsample.conv,downsample.norm}`.
//!
//! Quirks matched (transformers `modeling_bit.py`):
//! - every conv is weight-standardised per output channel over (in·kh·kw), biased variance,
//!   eps 1e-8 (all BiT convs pass `eps=1e-8`), no bias;
//! - "SAME" is TensorFlow's: static (k−1)/2 for stride 1, dynamic for stride 2
//!   (`total = max((⌈x/s⌉−1)·s + k − x, 0)`, the odd pixel on the bottom/right);
//! - the stem max pool pads with **0** (`DynamicPad2d(value=0)`), not −∞;
//! - without "SAME" the stem pads the conv output by 1 *before* its GroupNorm.

use super::layers::Activation;
use super::weights::Vb;
use crate::nn::{Conv2d, Ctx, Tensor};
use anyhow::{bail, ensure, Result};
use serde::Deserialize;

/// `backbone_config` of a hybrid DPT (HF `BitConfig` field names and defaults).
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct BitConfig {
    pub layer_type: String,
    /// None, "SAME" or "VALID" (case-insensitive).
    pub global_padding: Option<String>,
    pub embedding_dynamic_padding: bool,
    pub embedding_size: usize,
    pub hidden_sizes: Vec<usize>,
    pub depths: Vec<usize>,
    pub num_groups: usize,
    pub hidden_act: String,
    pub num_channels: usize,
    pub width_factor: usize,
    pub output_stride: usize,
    /// Stage names ("stem", "stage1", …) whose maps are returned.
    pub out_features: Option<Vec<String>>,
    /// The same as indices into ["stem", "stage1", …] (used when out_features is absent).
    pub out_indices: Option<Vec<usize>>,
}

/// transformers' `BitConfig.__init__` defaults.
impl Default for BitConfig {
    fn default() -> Self {
        BitConfig {
            layer_type: "preactivation".into(),
            global_padding: None,
            embedding_dynamic_padding: false,
            embedding_size: 64,
            hidden_sizes: vec![256, 512, 1024, 2048],
            depths: vec![3, 4, 6, 3],
            num_groups: 32,
            hidden_act: "relu".into(),
            num_channels: 3,
            width_factor: 1,
            output_stride: 32,
            out_features: None,
            out_indices: None,
        }
    }
}

/// BiT's GroupNorm eps (`BitGroupNormActivation` default).
const GN_EPS: f32 = 1e-5;
/// BiT's weight-standardisation eps (every conv of the model passes 1e-8).
const WS_EPS: f64 = 1e-8;

/// timm's `make_div`: the nearest multiple of 8 (≥ 8), bumped if that loses over 10 %.
pub fn make_div(value: f64) -> usize {
    let d = 8usize;
    let mut v = d.max((value + d as f64 / 2.0) as usize / d * d);
    if (v as f64) < 0.9 * value {
        v += d;
    }
    v
}

/// How a conv or pool pads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pad {
    Static(usize),
    /// TF "SAME", computed from the input size at run time.
    Same,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Global {
    /// `global_padding: null`: PyTorch-style symmetric `((s−1) + (k−1)) // 2`.
    Symmetric,
    Same,
    Valid,
}

impl Global {
    fn pad(self, k: usize, stride: usize) -> Pad {
        match self {
            Global::Same if stride == 1 && (k - 1).is_multiple_of(2) => Pad::Static((k - 1) / 2),
            Global::Same => Pad::Same,
            Global::Valid => Pad::Static(0),
            Global::Symmetric => Pad::Static((stride - 1 + k - 1) / 2),
        }
    }
}

impl BitConfig {
    pub fn from_json(text: &str) -> Result<BitConfig> {
        let c: BitConfig = serde_json::from_str(text)?;
        c.validate()?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.layer_type == "bottleneck",
            "BiT layer_type {:?} is not supported (only \"bottleneck\", as DPT-Hybrid uses)",
            self.layer_type
        );
        self.global()?;
        Activation::from_hf(&self.hidden_act)?;
        ensure!(
            // transformers zips the two lists: extra hidden_sizes (DPT-Hybrid's default 4 for
            // 3 stages) are unused
            !self.depths.is_empty() && self.depths.len() <= self.hidden_sizes.len(),
            "BiT depths {:?} need as many hidden_sizes, got {:?}",
            self.depths,
            self.hidden_sizes
        );
        ensure!(
            self.depths.iter().all(|&d| d > 0) && self.width_factor > 0,
            "BiT depths {:?} and width_factor {} must be positive",
            self.depths,
            self.width_factor
        );
        // transformers dilates the stages past output_stride instead of striding them
        let mut stride = 4;
        for s in 0..self.depths.len() {
            if stride >= self.output_stride {
                bail!(
                    "BiT output_stride {} (dilated stages) is not supported",
                    self.output_stride
                );
            }
            if s > 0 {
                stride *= 2;
            }
        }
        let g = self.num_groups;
        let mut chans = vec![self.embedding_size];
        for (s, _) in self.depths.iter().enumerate() {
            let out = self.stage_channels(s);
            chans.extend([out, make_div(out as f64 * 0.25)]);
        }
        for c in chans {
            ensure!(
                g > 0 && c % g == 0,
                "BiT num_groups {g} does not divide a GroupNorm of {c} channels"
            );
        }
        self.out_stages()?;
        Ok(())
    }

    fn global(&self) -> Result<Global> {
        Ok(
            match self.global_padding.as_deref().map(str::to_ascii_uppercase) {
                None => Global::Symmetric,
                Some(p) if p == "SAME" => Global::Same,
                Some(p) if p == "VALID" => Global::Valid,
                Some(p) => bail!("BiT global_padding {p:?} is not supported (SAME, VALID or null)"),
            },
        )
    }

    /// Output width of stage `s` (0-based).
    pub fn stage_channels(&self, s: usize) -> usize {
        make_div((self.hidden_sizes[s] * self.width_factor) as f64)
    }

    /// 0-based stages whose outputs are returned (HF's aligned out_features/out_indices;
    /// neither given: the last stage).
    pub fn out_stages(&self) -> Result<Vec<usize>> {
        let n = self.depths.len();
        let idx: Vec<usize> = match (&self.out_features, &self.out_indices) {
            (Some(f), _) => f
                .iter()
                .map(|name| {
                    name.strip_prefix("stage")
                        .and_then(|k| k.parse::<usize>().ok())
                        .filter(|&k| (1..=n).contains(&k))
                        .ok_or_else(|| {
                            anyhow::anyhow!(
                                "BiT out_features entry {name:?} is not one of stage1..stage{n}"
                            )
                        })
                })
                .collect::<Result<_>>()?,
            (None, Some(i)) => {
                for &k in i {
                    ensure!(
                        (1..=n).contains(&k),
                        "BiT out_indices entry {k} is not a stage (1..={n}; 0, the stem, is not supported)"
                    );
                }
                i.clone()
            }
            (None, None) => vec![n],
        };
        ensure!(
            idx.windows(2).all(|w| w[0] < w[1]),
            "BiT out stages {idx:?} must be increasing"
        );
        Ok(idx.iter().map(|k| k - 1).collect())
    }
}

/// Pads x [N, C, H, W] with zeros the TF "SAME" way for window `k`, stride `s`.
fn same_pad(ctx: &Ctx, x: &Tensor, k: usize, s: usize) -> Result<Tensor> {
    let total = |n: usize| ((n.div_ceil(s) - 1) * s + k).saturating_sub(n);
    let (th, tw) = (total(x.shape()[2]), total(x.shape()[3]));
    if th == 0 && tw == 0 {
        return Ok(x.clone());
    }
    ctx.pad(
        x,
        &[(0, 0), (0, 0), (th / 2, th - th / 2), (tw / 2, tw - tw / 2)],
    )
}

/// `(w − mean) / sqrt(var + eps)` per output channel (rows of `k` values), biased variance,
/// in f64. The weights are constants at inference, so this is done once at load time rather
/// than per forward (transformers recomputes it with `batch_norm` on every call; the values
/// agree to f32 rounding).
pub fn standardize(w: &[f32], k: usize, eps: f64) -> Vec<f32> {
    w.chunks_exact(k)
        .flat_map(|row| {
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / k as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / k as f64;
            let r = 1.0 / (var + eps).sqrt();
            row.iter().map(move |&v| ((v as f64 - mean) * r) as f32)
        })
        .collect()
}

/// `WeightStandardizedConv2d` (no bias).
pub struct WsConv {
    pub weight: Tensor,
    k: usize,
    stride: usize,
    pad: Pad,
}

impl WsConv {
    fn load(
        vb: &Vb,
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        g: Global,
    ) -> Result<Self> {
        let fan = c_in * k * k;
        Ok(WsConv {
            weight: vb.get_with("weight", &[c_out, c_in, k, k], |w| {
                standardize(w, fan, WS_EPS)
            })?,
            k,
            stride,
            pad: g.pad(k, stride),
        })
    }

    fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let (x, p) = match self.pad {
            Pad::Static(p) => (x.clone(), p),
            Pad::Same => (same_pad(ctx, x, self.k, self.stride)?, 0),
        };
        let conv = Conv2d {
            stride: (self.stride, self.stride),
            padding: (p, p),
            ..Default::default()
        };
        ctx.conv2d(&x, &self.weight, None, conv)
    }
}

/// `BitGroupNormActivation`: GroupNorm (eps 1e-5, affine), then the activation or none.
pub struct GroupNormAct {
    pub weight: Tensor,
    pub bias: Tensor,
    groups: usize,
    act: Option<Activation>,
}

impl GroupNormAct {
    fn load(vb: &Vb, c: usize, groups: usize, act: Option<Activation>) -> Result<Self> {
        Ok(GroupNormAct {
            weight: vb.get("weight", &[c])?,
            bias: vb.get("bias", &[c])?,
            groups,
            act,
        })
    }

    fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let y = ctx.group_norm(x, self.groups, Some(&self.weight), Some(&self.bias), GN_EPS)?;
        match self.act {
            Some(a) => a.apply(ctx, &y),
            None => Ok(y),
        }
    }
}

/// `BitBottleneckLayer` (ResNet v1.5: the stride sits on the 3×3 conv).
pub struct Bottleneck {
    downsample: Option<(WsConv, GroupNormAct)>,
    conv1: WsConv,
    norm1: GroupNormAct,
    conv2: WsConv,
    norm2: GroupNormAct,
    conv3: WsConv,
    norm3: GroupNormAct,
    act: Activation,
}

impl Bottleneck {
    fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Tensor> {
        let shortcut = match &self.downsample {
            Some((conv, norm)) => norm.forward(ctx, &conv.forward(ctx, x)?)?,
            None => x.clone(),
        };
        let h = self.norm1.forward(ctx, &self.conv1.forward(ctx, x)?)?;
        let h = self.norm2.forward(ctx, &self.conv2.forward(ctx, &h)?)?;
        let h = self.norm3.forward(ctx, &self.conv3.forward(ctx, &h)?)?;
        self.act.apply(ctx, &ctx.add(&h, &shortcut)?)
    }
}

pub struct Bit {
    pub config: BitConfig,
    stem: WsConv,
    /// `global_padding` other than SAME: the stem conv output is padded by 1 before its norm.
    stem_pad: bool,
    stem_norm: GroupNormAct,
    /// `embedding_dynamic_padding`: the max pool pads TF-"SAME" with zeros.
    pool_same: bool,
    stages: Vec<Vec<Bottleneck>>,
    out_stages: Vec<usize>,
}

impl Bit {
    /// `vb` points at the backbone's `bit` (e.g. `dpt.embeddings.backbone.bit`).
    pub fn load(vb: &Vb, c: &BitConfig) -> Result<Bit> {
        c.validate()?;
        let g = c.global()?;
        let act = Activation::from_hf(&c.hidden_act)?;
        let groups = c.num_groups;
        let e = vb.pp("embedder");
        let stem = WsConv::load(
            &e.pp("convolution"),
            c.num_channels,
            c.embedding_size,
            7,
            2,
            g,
        )?;
        let stem_norm = GroupNormAct::load(&e.pp("norm"), c.embedding_size, groups, Some(act))?;
        let out_stages = c.out_stages()?;
        let mut stages = vec![];
        let mut prev = c.embedding_size;
        for s in 0..c.depths.len() {
            let out = c.stage_channels(s);
            let mid = make_div(out as f64 * 0.25);
            let sv = vb.pp("encoder.stages").pp(s);
            let mut layers = vec![];
            for l in 0..c.depths[s] {
                let lv = sv.pp("layers").pp(l);
                let stride = if s > 0 && l == 0 { 2 } else { 1 };
                let c_in = if l == 0 { prev } else { out };
                // HF builds a downsample shortcut for every stage's first layer, even with
                // stride 1 and equal widths
                let downsample = if l == 0 {
                    let d = lv.pp("downsample");
                    Some((
                        WsConv::load(&d.pp("conv"), c_in, out, 1, stride, g)?,
                        GroupNormAct::load(&d.pp("norm"), out, groups, None)?,
                    ))
                } else {
                    None
                };
                layers.push(Bottleneck {
                    downsample,
                    conv1: WsConv::load(&lv.pp("conv1"), c_in, mid, 1, 1, g)?,
                    norm1: GroupNormAct::load(&lv.pp("norm1"), mid, groups, Some(act))?,
                    conv2: WsConv::load(&lv.pp("conv2"), mid, mid, 3, stride, g)?,
                    norm2: GroupNormAct::load(&lv.pp("norm2"), mid, groups, Some(act))?,
                    conv3: WsConv::load(&lv.pp("conv3"), mid, out, 1, 1, g)?,
                    norm3: GroupNormAct::load(&lv.pp("norm3"), out, groups, None)?,
                    act,
                });
            }
            prev = out;
            stages.push(layers);
        }
        Ok(Bit {
            config: c.clone(),
            stem,
            stem_pad: g != Global::Same,
            stem_norm,
            pool_same: c.embedding_dynamic_padding,
            stages,
            out_stages,
        })
    }

    /// Channels of the returned maps.
    pub fn channels(&self) -> Vec<usize> {
        self.out_stages
            .iter()
            .map(|&s| self.config.stage_channels(s))
            .collect()
    }

    /// x [N, C, H, W] → the maps of the `out_features` stages, NCHW.
    pub fn forward(&self, ctx: &Ctx, x: &Tensor) -> Result<Vec<Tensor>> {
        ensure!(
            x.rank() == 4 && x.shape()[1] == self.config.num_channels,
            "BiT input of shape {:?}: expected [N, {}, H, W]",
            x.shape(),
            self.config.num_channels
        );
        let mut h = self.stem.forward(ctx, x)?;
        if self.stem_pad {
            h = ctx.pad(&h, &[(0, 0), (0, 0), (1, 1), (1, 1)])?;
        }
        h = self.stem_norm.forward(ctx, &h)?;
        if self.pool_same {
            h = same_pad(ctx, &h, 3, 2)?;
        }
        h = ctx.max_pool2d(&h, (3, 3), (2, 2), (0, 0))?;
        let mut out = vec![];
        let last = *self.out_stages.last().expect("validated non-empty");
        // stages past the last returned one cannot change the outputs: not run
        for (s, layers) in self.stages.iter().enumerate().take(last + 1) {
            for l in layers {
                h = l.forward(ctx, &h)?;
            }
            if self.out_stages.contains(&s) {
                out.push(h.clone());
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_div_matches_timm() {
        assert_eq!(make_div(64.0), 64);
        assert_eq!(make_div(8.0), 8);
        assert_eq!(make_div(3.0), 8);
        assert_eq!(make_div(256.0 * 0.25), 64);
        assert_eq!(make_div(1024.0 * 0.25), 256);
        assert_eq!(make_div(12.0), 16);
    }

    #[test]
    fn standardized_rows_have_zero_mean_unit_variance() {
        let w: Vec<f32> = (0..12).map(|i| (i * i) as f32 * 0.1 - 1.0).collect();
        let s = standardize(&w, 6, 1e-8);
        for row in s.chunks(6) {
            let m: f64 = row.iter().map(|&v| v as f64).sum::<f64>() / 6.0;
            let v: f64 = row.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / 6.0;
            assert!(m.abs() < 1e-6 && (v - 1.0).abs() < 1e-5, "{m} {v}");
        }
    }

    #[test]
    fn same_padding_split() {
        let g = Global::Same;
        assert_eq!(g.pad(3, 1), Pad::Static(1));
        assert_eq!(g.pad(1, 2), Pad::Same);
        assert_eq!(g.pad(7, 2), Pad::Same);
        assert_eq!(Global::Symmetric.pad(7, 2), Pad::Static(3));
    }
}
