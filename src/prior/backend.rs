//! The networks of the GSD prior (RealisticDreamer §3): Stable Video Diffusion (CLIP image
//! encoder, temporal VAE, spatio-temporal UNet, scheduler), DINO for the semantic guidance
//! (Eq. 10–11) and DPT for the warped-depth guidance (Eq. 12–14), with the preprocessing
//! constants each needs.
//!
//! Three backends build them through the same constructors: `Real` reads the published
//! checkpoints (pipeline or model folders, or Hub ids in the Hugging Face cache; nothing is
//! downloaded), `Tiny` builds seeded random-weight networks from the tiny configs of
//! [`crate::nets::presets`] in memory, so that the whole prior runs in CI without files, and
//! `Oracle` puts the oracle video prior ([`super::oracle`]) in SVD's place beside the tiny
//! DINO and DPT.
//! [`write_tiny`] saves the tiny networks in the real folder layout, so the file path can be
//! checked against the in-memory one.

use super::oracle::{OracleConfig, OracleLatent, OraclePrior};
use super::svd::sample::{SvdPipeline, COMPONENTS};
use super::svd::schedule::{EulerDiscrete, SchedulerConfig};
use super::svd::SvdPrior;
use super::video::{VideoPrior, VideoSettings};
use crate::nets::clip_vision::{ClipImageProcessorConfig, ClipVisionConfig, ClipVisionModel};
use crate::nets::dpt::{DPTConfig, DptForDepthEstimation};
use crate::nets::hub::{hf_hub_cache, read_config, ModelDir, PipelineDir};
use crate::nets::presets;
use crate::nets::svd_unet::{UNetSpatioTemporalConditionModel, UNetSpatioTemporalConfig};
use crate::nets::svd_vae::{AutoencoderKLTemporalDecoder, AutoencoderKLTemporalDecoderConfig};
use crate::nets::vit::{ViTConfig, ViTModel};
use crate::nets::weights::{KeyShape, Weights};
use crate::nn::Ctx;
use crate::splat::Splats;
use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;
use std::path::Path;
use std::rc::Rc;

/// The SVD pipeline the paper distils (`--svd`).
pub const SVD_DEFAULT: &str = "stabilityai/stable-video-diffusion-img2vid";
/// The DINO of the semantic guidance (`--dino`; Eq. 10–11 use DINO ViT features).
pub const DINO_DEFAULT: &str = "facebook/dino-vits16";
/// The DPT of the warped-depth guidance (`--dpt`), the one `--mono-depth dpt` uses.
pub const DPT_DEFAULT: &str = super::mono_depth::DPT_DEFAULT;

/// Where the networks come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Backend {
    /// Seeded tiny random-weight networks, in memory.
    Tiny { seed: u64 },
    /// The oracle video prior of a reference scene (`reference`, the Gaussians
    /// `oracle.reference` names), with the tiny DINO and DPT of `seed`.
    Oracle {
        seed: u64,
        oracle: OracleConfig,
        reference: std::sync::Arc<Splats>,
    },
    /// Each string a folder or a Hub id ("ORG/NAME") in the Hugging Face cache.
    Real {
        svd: String,
        dino: String,
        dpt: String,
    },
}

/// Which networks the GSD prior uses (`gsd.backend`, `--backend`): real (the checkpoints of
/// `gsd.svd`/`dino`/`dpt`), tiny (seeded tiny random networks in memory, for tests and CI; no
/// files) or oracle (a video prior that has seen the scene, `gsd.oracle`; the tiny DINO and
/// DPT).
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    #[default]
    Real,
    Tiny,
    Oracle,
}

/// Per-channel normalisation of pictures in [0, 1]: (x − mean)/std.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageNorm {
    pub mean: [f64; 3],
    pub std: [f64; 3],
}

impl ImageNorm {
    /// ImageNet's (DINO's `ViTImageProcessor` for facebook/dino-vit*).
    pub const IMAGENET: ImageNorm = ImageNorm {
        mean: [0.485, 0.456, 0.406],
        std: [0.229, 0.224, 0.225],
    };
}

/// The prior's networks and their preprocessing.
pub struct GsdNets {
    /// The video model the step distils.
    pub video: Box<dyn VideoPrior>,
    /// How it runs (`gsd.video`; the trainer sets it from the config after loading).
    pub video_settings: VideoSettings,
    pub dino: ViTModel,
    /// Shared with the closures of the per-frame checkpoints ([`super::gsd_step::dpt_depth`]).
    pub dpt: Rc<DptForDepthEstimation>,
    /// DINO's input normalisation (its preprocessor_config.json, ImageNet by default).
    pub dino_norm: ImageNorm,
    /// DINO's input side (its processor resizes to size×size; the config's image_size).
    pub dino_size: usize,
    /// DPT's input size target, as the MiDaS transform (`midas_input_size`): the config's
    /// image_size (384 for the published DPTs).
    pub dpt_size: usize,
}

// Per-network seeds of the tiny backend, so that the networks do not share weights.
const SEED_UNET: u64 = 0x756e_6574;
const SEED_VAE: u64 = 0x0076_6165;
const SEED_CLIP: u64 = 0x636c_6970;
const SEED_DINO: u64 = 0x6469_6e6f;
const SEED_DPT: u64 = 0x0064_7074;

/// The tiny networks' configs, parsed from the embedded JSON.
struct TinyConfigs {
    unet: UNetSpatioTemporalConfig,
    vae: AutoencoderKLTemporalDecoderConfig,
    clip: ClipVisionConfig,
    dino: ViTConfig,
    dpt: DPTConfig,
}

fn tiny_configs() -> Result<TinyConfigs> {
    Ok(TinyConfigs {
        unet: UNetSpatioTemporalConfig::from_json(presets::TINY_SVD_UNET).context("tiny UNet")?,
        vae: AutoencoderKLTemporalDecoderConfig::from_json(presets::TINY_SVD_VAE)
            .context("tiny VAE")?,
        clip: ClipVisionConfig::from_json(presets::TINY_CLIP).context("tiny CLIP")?,
        dino: ViTConfig::from_json(presets::TINY_DINO).context("tiny DINO")?,
        dpt: DPTConfig::from_json(presets::TINY_DPT).context("tiny DPT")?,
    })
}

/// The random weights of each tiny network.
struct TinyWeights {
    unet: Weights,
    vae: Weights,
    clip: Weights,
    dino: Weights,
    dpt: Weights,
}

impl TinyWeights {
    fn random(seed: u64) -> TinyWeights {
        TinyWeights {
            unet: Weights::random(seed ^ SEED_UNET),
            vae: Weights::random(seed ^ SEED_VAE),
            clip: Weights::random(seed ^ SEED_CLIP),
            dino: Weights::random(seed ^ SEED_DINO),
            dpt: Weights::random(seed ^ SEED_DPT),
        }
    }
}

fn default_feature_extractor() -> Result<ClipImageProcessorConfig> {
    ClipImageProcessorConfig::from_json("{}")
}

impl GsdNets {
    /// Seeded tiny random-weight networks (module docs); no files.
    pub fn tiny(ctx: &Ctx, seed: u64) -> Result<GsdNets> {
        GsdNets::build_tiny(ctx, &tiny_configs()?, &TinyWeights::random(seed))
    }

    /// The oracle prior of `oracle` rendering `reference`, with the tiny DINO, DPT (and VAE,
    /// for the VAE latent) of `seed`.
    pub fn oracle(
        ctx: &Ctx,
        seed: u64,
        oracle: &OracleConfig,
        reference: &Splats,
    ) -> Result<GsdNets> {
        let c = tiny_configs()?;
        let w = TinyWeights::random(seed);
        let vae = match oracle.latent {
            OracleLatent::Vae => Some(AutoencoderKLTemporalDecoder::new(ctx, &c.vae, &w.vae)?),
            OracleLatent::Pixels => None,
        };
        let video = OraclePrior::new(&ctx.gpu, oracle, reference, vae)?;
        GsdNets::with_guidance(ctx, Box::new(video), &c, &w)
    }

    /// The SVD pipeline, when the video prior is SVD.
    pub fn svd(&self) -> Option<&SvdPipeline> {
        self.video
            .as_any()
            .downcast_ref::<SvdPrior>()
            .map(|p| &p.pipe)
    }

    fn with_guidance(
        ctx: &Ctx,
        video: Box<dyn VideoPrior>,
        c: &TinyConfigs,
        w: &TinyWeights,
    ) -> Result<GsdNets> {
        Ok(GsdNets {
            video,
            video_settings: VideoSettings::default(),
            dino: ViTModel::new(ctx, &c.dino, &w.dino)?,
            dino_size: c.dino.image_size,
            dpt: Rc::new(DptForDepthEstimation::new(ctx, &c.dpt, &w.dpt)?),
            dpt_size: c.dpt.image_size,
            dino_norm: ImageNorm::IMAGENET,
        })
    }

    fn build_tiny(ctx: &Ctx, c: &TinyConfigs, w: &TinyWeights) -> Result<GsdNets> {
        let svd = SvdPipeline {
            clip: ClipVisionModel::new(ctx, &c.clip, &w.clip)?,
            feature_extractor: default_feature_extractor()?,
            vae: AutoencoderKLTemporalDecoder::new(ctx, &c.vae, &w.vae)?,
            unet: UNetSpatioTemporalConditionModel::new(ctx, &c.unet, &w.unet)?,
            scheduler: EulerDiscrete::new(&SchedulerConfig::from_json(presets::SVD_SCHEDULER)?)?,
        };
        GsdNets::with_guidance(ctx, Box::new(SvdPrior { pipe: svd }), c, w)
    }

    /// Pre-flight check of `b` without reading any weights: every folder and file the load
    /// needs is there. Errors name the model (svd, dino, dpt), the id or path, and where it
    /// was looked for.
    pub fn check(b: &Backend) -> Result<()> {
        GsdNets::check_in(b, hf_hub_cache().as_deref())
    }

    /// [`GsdNets::check`] with the Hugging Face cache folder given.
    pub fn check_in(b: &Backend, cache: Option<&Path>) -> Result<()> {
        let (svd, dino, dpt) = match b {
            Backend::Real { svd, dino, dpt } => (svd, dino, dpt),
            Backend::Oracle { oracle, .. } => return oracle.validate(),
            Backend::Tiny { .. } => return Ok(()),
        };
        check_pipeline(svd, cache).with_context(|| format!("the svd model {svd:?}"))?;
        check_model(dino, cache).with_context(|| format!("the dino model {dino:?}"))?;
        check_model(dpt, cache).with_context(|| format!("the dpt model {dpt:?}"))?;
        Ok(())
    }

    pub fn load(ctx: &Ctx, b: &Backend) -> Result<GsdNets> {
        GsdNets::load_in(ctx, b, hf_hub_cache().as_deref())
    }

    /// [`GsdNets::load`] with the Hugging Face cache folder given.
    pub fn load_in(ctx: &Ctx, b: &Backend, cache: Option<&Path>) -> Result<GsdNets> {
        let (svd, dino, dpt) = match b {
            Backend::Tiny { seed } => return GsdNets::tiny(ctx, *seed),
            Backend::Oracle {
                seed,
                oracle,
                reference,
            } => return GsdNets::oracle(ctx, *seed, oracle, reference),
            Backend::Real { svd, dino, dpt } => (svd, dino, dpt),
        };
        GsdNets::check_in(b, cache)?;
        let pipe = PipelineDir::resolve_in(svd, cache)
            .and_then(|p| SvdPipeline::from_dir(ctx, &p))
            .with_context(|| format!("loading the svd model {svd:?}"))?;
        let (dino_net, dino_norm) = load_dino(ctx, dino, cache)
            .with_context(|| format!("loading the dino model {dino:?}"))?;
        let dpt_net =
            load_dpt(ctx, dpt, cache).with_context(|| format!("loading the dpt model {dpt:?}"))?;
        Ok(GsdNets {
            video: Box::new(SvdPrior { pipe }),
            video_settings: VideoSettings::default(),
            dino_size: dino_net.config.image_size,
            dino: dino_net,
            dino_norm,
            dpt_size: dpt_net.config.image_size,
            dpt: Rc::new(dpt_net),
        })
    }

    /// Frames the video model was trained on (SVD: its UNet config's num_frames).
    pub fn frames(&self) -> usize {
        self.video.frames()
    }

    /// What both sides of the prior's resolution must be a multiple of (64 for SVD, 4 for
    /// the tiny backend and the oracle).
    pub fn resolution_multiple(&self) -> usize {
        self.video.resolution_multiple()
    }
}

/// An SVD pipeline folder: model_index.json, every component folder sampling reads, a
/// config and a weights file in each network's folder.
fn check_pipeline(name: &str, cache: Option<&Path>) -> Result<()> {
    let p = PipelineDir::resolve_in(name, cache)?;
    for c in COMPONENTS {
        p.component(c)?;
    }
    p.component_file("feature_extractor", "preprocessor_config.json")?;
    p.component_file("scheduler", "scheduler_config.json")?;
    for c in ["image_encoder", "vae", "unet"] {
        let dir = p.component(c)?;
        p.component_file(c, "config.json")?;
        dir.weights_file(false)?;
    }
    Ok(())
}

fn check_model(name: &str, cache: Option<&Path>) -> Result<()> {
    let dir = ModelDir::resolve_in(name, cache)?;
    dir.weights_file(false)?;
    Ok(())
}

/// The normalisation fields of a ViTImageProcessor's preprocessor_config.json.
#[derive(Deserialize)]
struct ProcessorNorm {
    image_mean: Option<[f64; 3]>,
    image_std: Option<[f64; 3]>,
}

fn load_dino(ctx: &Ctx, name: &str, cache: Option<&Path>) -> Result<(ViTModel, ImageNorm)> {
    let dir = ModelDir::resolve_in(name, cache)?;
    let config = read_config(&dir.config_path(), ViTConfig::from_json)?;
    let model = ViTModel::new(ctx, &config, &dir.weights()?)?;
    let mut norm = ImageNorm::IMAGENET;
    let pp = dir.dir.join("preprocessor_config.json");
    if pp.is_file() {
        let p: ProcessorNorm = read_config(&pp, |t| Ok(serde_json::from_str(t)?))?;
        if let Some(m) = p.image_mean {
            norm.mean = m;
        }
        if let Some(s) = p.image_std {
            ensure!(
                s.iter().all(|v| v.is_finite() && *v > 0.0),
                "{}: image_std {s:?} must be positive",
                pp.display()
            );
            norm.std = s;
        }
    }
    Ok((model, norm))
}

fn load_dpt(ctx: &Ctx, name: &str, cache: Option<&Path>) -> Result<DptForDepthEstimation> {
    let dir = ModelDir::resolve_in(name, cache)?;
    let config = read_config(&dir.config_path(), DPTConfig::from_json)?;
    DptForDepthEstimation::new(ctx, &config, &dir.weights()?)
}

/// Writes the tiny networks of `seed` under `dir` in the layout the real backend reads
/// (`dir/svd` a diffusers pipeline folder, `dir/dino` and `dir/dpt` model folders) and
/// returns the [`Backend::Real`] naming them. Loading it gives the same networks as
/// [`GsdNets::tiny`]`(seed)`.
pub fn write_tiny(ctx: &Ctx, seed: u64, dir: &Path) -> Result<Backend> {
    let c = tiny_configs()?;
    // build once from random weights to learn which keys (and shapes) each network asks for
    let w = TinyWeights::random(seed);
    GsdNets::build_tiny(ctx, &c, &w)?;
    let svd = dir.join("svd");
    write_file(
        &svd.join("model_index.json"),
        r#"{"_class_name": "StableVideoDiffusionPipeline",
  "feature_extractor": ["transformers", "CLIPImageProcessor"],
  "image_encoder": ["transformers", "CLIPVisionModelWithProjection"],
  "scheduler": ["diffusers", "EulerDiscreteScheduler"],
  "unet": ["diffusers", "UNetSpatioTemporalConditionModel"],
  "vae": ["diffusers", "AutoencoderKLTemporalDecoder"]}"#,
    )?;
    write_file(
        &svd.join("feature_extractor/preprocessor_config.json"),
        "{}",
    )?;
    write_file(
        &svd.join("scheduler/scheduler_config.json"),
        presets::SVD_SCHEDULER,
    )?;
    let diffusers = "diffusion_pytorch_model.safetensors";
    let parts: [(&Path, &str, &str, &Weights, u64); 5] = [
        (
            &svd,
            "image_encoder",
            "model.safetensors",
            &w.clip,
            SEED_CLIP,
        ),
        (&svd, "vae", diffusers, &w.vae, SEED_VAE),
        (&svd, "unet", diffusers, &w.unet, SEED_UNET),
        (dir, "dino", "model.safetensors", &w.dino, SEED_DINO),
        (dir, "dpt", "model.safetensors", &w.dpt, SEED_DPT),
    ];
    let configs = [
        presets::TINY_CLIP,
        presets::TINY_SVD_VAE,
        presets::TINY_SVD_UNET,
        presets::TINY_DINO,
        presets::TINY_DPT,
    ];
    for ((base, name, file, weights, salt), config) in parts.into_iter().zip(configs) {
        let folder = base.join(name);
        write_file(&folder.join("config.json"), config)?;
        let keys = distinct(weights.requested());
        let stored = Weights::random_values(seed ^ salt, &keys)?;
        let path = folder.join(file);
        let tmp = path.with_extension("safetensors.tmp");
        stored.save(&tmp, None)?;
        std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))?;
    }
    let s = |p: &Path| -> Result<String> {
        match p.to_str() {
            Some(s) => Ok(s.to_string()),
            None => bail!("{}: not a UTF-8 path", p.display()),
        }
    };
    Ok(Backend::Real {
        svd: s(&svd)?,
        dino: s(&dir.join("dino"))?,
        dpt: s(&dir.join("dpt"))?,
    })
}

/// The requested keys, each once.
fn distinct(keys: Vec<KeyShape>) -> Vec<KeyShape> {
    let mut seen = std::collections::BTreeMap::new();
    for (k, s) in keys {
        seen.entry(k).or_insert(s);
    }
    seen.into_iter().collect()
}

/// `text` into `path` (folders created) through a temporary file and a rename.
fn write_file(path: &Path, text: &str) -> Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}
