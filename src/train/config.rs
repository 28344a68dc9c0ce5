//! Training hyper-parameters: one serde struct with the 3DGS defaults, presets per dataset in
//! `configs/NAME.json`, single-value overrides from the command line.

pub use super::densify::DensifyConfig;
use super::section::{Section, Sections};
use crate::loss::depth::{DepthLossConfig, DepthSpace, MonoDepth};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::Path;

/// The presets in `configs/`: one per dataset (3DGS with an FSGS-like schedule), and
/// `DATASET_fewshot`: the same values plus every prior-free regulariser (DropGaussian, opacity
/// decay; the depth loss's weight exposed, 0 until `--mono-depth` gives maps), the default of
/// `gsd train --prior none`. `llff_fewshot` also drops 3DGS's opacity reset: on 3-view fern the
/// size pruning that follows the step-3000 reset deletes a third of the Gaussians (those wider
/// than 0.1·extent, which few-shot models use for the background) and the run never recovers
/// (test PSNR 20.5 → 5.5 dB at the reset, 16.8 at 10k; 20.9 at 5.5k without the reset).
/// `DATASET_gsd` (`--prior gsd`) is `DATASET_fewshot` (through `"base"`) plus the GSD prior.
/// `DATASET_gsd_paper` (`--config DATASET_gsd_paper`; no `--prior` picks it) is the paper's own
/// recipe: the plain dataset preset (3DGS, densification from 500 every 100) plus the same GSD
/// section (its trajectory L_depth included), without DropGaussian, opacity decay or the
/// train-view depth loss, so a table can set GSD's effect apart from our regularisers'.
pub const PRESETS: [(&str, &str); 16] = [
    ("llff", include_str!("../../configs/llff.json")),
    ("mip360", include_str!("../../configs/mip360.json")),
    ("dtu", include_str!("../../configs/dtu.json")),
    (
        "llff_fewshot",
        include_str!("../../configs/llff_fewshot.json"),
    ),
    (
        "mip360_fewshot",
        include_str!("../../configs/mip360_fewshot.json"),
    ),
    (
        "dtu_fewshot",
        include_str!("../../configs/dtu_fewshot.json"),
    ),
    ("blender", include_str!("../../configs/blender.json")),
    ("synthetic", include_str!("../../configs/synthetic.json")),
    ("llff_gsd", include_str!("../../configs/llff_gsd.json")),
    ("dtu_gsd", include_str!("../../configs/dtu_gsd.json")),
    ("mip360_gsd", include_str!("../../configs/mip360_gsd.json")),
    (
        "llff_gsd_paper",
        include_str!("../../configs/llff_gsd_paper.json"),
    ),
    (
        "dtu_gsd_paper",
        include_str!("../../configs/dtu_gsd_paper.json"),
    ),
    (
        "mip360_gsd_paper",
        include_str!("../../configs/mip360_gsd_paper.json"),
    ),
    (
        "synthetic_gsd",
        include_str!("../../configs/synthetic_gsd.json"),
    ),
    (
        "synthetic_oracle",
        include_str!("../../configs/synthetic_oracle.json"),
    ),
];

/// Every hyper-parameter of a run. Missing keys take the 3DGS defaults; unknown keys are errors
/// (a typo must not silently train with a default): [`Sections`] refuses every top-level key
/// that is neither a field nor a registered section (serde's `deny_unknown_fields` does not
/// combine with its `flatten`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// Label of the method in result tables.
    pub method: String,
    /// Dataset family (llff, mip360, dtu, blender, synthetic): groups rows of result tables.
    pub dataset: String,
    /// Schedule length in steps.
    pub iters: u32,
    pub seed: u64,
    /// Image downsampling factor; null = the format's few-shot default.
    pub resolution: Option<u32>,
    /// Render background (and the colour RGBA images are composited on).
    pub background: [f32; 3],
    /// A uniformly random render background each step (3DGS `--random_background`).
    pub random_background: bool,
    /// Largest SH degree; the active degree grows by one every `sh_increase_every` steps.
    pub sh_degree: u32,
    pub sh_increase_every: u32,
    /// Weight λ of (1 − SSIM) in (1 − λ)·L1 + λ·(1 − SSIM).
    pub ssim_lambda: f32,
    /// Multiplies the camera extent wherever 3DGS uses it (position lr, the clone/split size
    /// limit, world-size pruning, binocular shift), as gsplat's `global_scale`. For rigs whose
    /// cameras span far less than the scene depth (forward-facing), the camera extent
    /// understates the scene's size.
    pub extent_scale: f32,
    pub lr: LrConfig,
    pub densify: DensifyConfig,
    /// Initial points: "auto" (the scene's own points for the synthetic scene, else the
    /// train-view SfM points when cached, else random), "sfm-train", "sfm-all", "random".
    pub init: crate::scene::Init,
    /// Number of points for random initialisation.
    pub random_points: usize,
    /// Steps between JSONL log lines (loss, PSNR, Gaussian count).
    pub log_every: u32,
    /// Steps between progress lines on stderr.
    pub progress_every: u32,
    /// Steps between evaluations of the test views during training (0 = never): their mean
    /// PSNR/SSIM (as `gsd eval` defines them) go into the JSONL log and the progress output,
    /// measured before that step's densification (as 3DGS's training_report).
    pub test_every: u32,
    /// Steps between checkpoints (0 = only at the end); the end always gets one, and so does a
    /// run stopped by SIGTERM/SIGINT or `--stop-after`.
    pub checkpoint_every: u32,
    /// How many of the newest checkpoints before the end a run keeps (0 = all); older ones are
    /// deleted once a newer one is written. The final checkpoint (step `iters`) is always kept.
    pub checkpoint_keep: u32,
    /// Depth correlation loss against monocular depth maps (off by default).
    pub depth: DepthConfig,
    /// The regularisers' own sections ([`super::section`]): DropGaussian (`drop`),
    /// Binocular3DGS's opacity decay (`opacity_decay`) and binocular consistency loss
    /// (`binocular`), all off by default.
    #[serde(flatten)]
    pub sections: Sections,
    /// The GSD prior (off by default; the `*_gsd` presets turn it on).
    pub gsd: super::gsd::GsdConfig,
}

/// The depth correlation loss (paper Eq. 13-14; [`crate::loss::depth`]):
/// total loss = L_rgb + `weight`·(1 − PCC(rendered depth, monocular map)) over the valid pixels.
/// Needs one map per train view (`gsd train --mono-depth DIR`, see [`crate::prior::mono_depth`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthConfig {
    /// λ_depth (0 = off).
    pub weight: f32,
    /// First step (1-based) with the depth loss.
    pub from_step: u32,
    /// Rendered depth correlated: "normalised" (Σwz / alpha, pixels with alpha ≤ `alpha_min`
    /// left out) or "raw" (the alpha-weighted Σwz).
    pub space: DepthSpace,
    /// How the monocular map is read: "negated" (−m: DPT disparity as FSGS uses it; default),
    /// "as_given" (m is a depth, e.g. from `gsd render --path views`), "inverse" (1/m).
    pub mono: MonoDepth,
    /// Alpha threshold of the normalised space.
    pub alpha_min: f32,
    /// Where the maps came from (`--mono-depth DIR`, or `dpt[:MODEL]` for maps DPT estimates
    /// from the train images; recorded for provenance). A run always reads its own converted
    /// copy in RUN/mono_depth/STEM.npy, so resuming needs neither.
    pub maps: Option<String>,
    /// Network input size of the DPT source (MiDaS rule: the side that reaches it, both sides
    /// multiples of 32; FSGS and MiDaS use 384).
    pub dpt_size: u32,
}

impl Default for DepthConfig {
    fn default() -> Self {
        DepthConfig {
            weight: 0.0,
            from_step: 1,
            space: DepthSpace::Normalised,
            mono: MonoDepth::Negated,
            alpha_min: 0.5,
            maps: None,
            dpt_size: 384,
        }
    }
}

impl DepthConfig {
    /// Whether the depth loss acts at step `it`.
    pub fn active(&self, it: u32) -> bool {
        self.weight > 0.0 && it >= self.from_step
    }

    /// The loss kernel's settings (its weight is λ_depth).
    pub fn loss_config(&self) -> DepthLossConfig {
        DepthLossConfig {
            space: self.space,
            alpha_min: self.alpha_min,
            mono: self.mono,
            weight: self.weight,
        }
    }
}

/// Adam learning rates (3DGS `OptimizationParams`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LrConfig {
    /// Positions: exponential decay from `means_init` to `means_final` over the run, both
    /// multiplied by the scene extent.
    pub means_init: f32,
    pub means_final: f32,
    pub sh_dc: f32,
    pub sh_rest: f32,
    pub opacities: f32,
    pub log_scales: f32,
    pub quats: f32,
    // f64 as torch's Python floats: 1 − β from an f32 β would be off by 1e-8 relative.
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    pub adam_eps: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            method: "3DGS".into(),
            dataset: "llff".into(),
            iters: 10_000,
            seed: 0,
            resolution: None,
            background: [0.0; 3],
            random_background: false,
            sh_degree: 3,
            sh_increase_every: 1000,
            ssim_lambda: 0.2,
            extent_scale: 1.0,
            lr: LrConfig::default(),
            densify: DensifyConfig::default(),
            init: crate::scene::Init::Auto,
            random_points: 10_000,
            log_every: 10,
            progress_every: 100,
            test_every: 0,
            // a kill loses at most 1000 steps; a fern run keeps 3 checkpoints (see README)
            checkpoint_every: 1000,
            checkpoint_keep: 2,
            depth: DepthConfig::default(),
            sections: Sections::default(),
            gsd: Default::default(),
        }
    }
}

impl Default for LrConfig {
    fn default() -> Self {
        LrConfig {
            means_init: 1.6e-4,
            means_final: 1.6e-6,
            sh_dc: 2.5e-3,
            sh_rest: 2.5e-3 / 20.0,
            opacities: 0.05,
            log_scales: 5e-3,
            quats: 1e-3,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-15,
        }
    }
}

impl TrainConfig {
    /// Reads a config file. Errors name the file and, for a bad value, the field.
    pub fn from_file(path: &Path) -> Result<TrainConfig> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        Self::from_json(&text).with_context(|| format!("config {}", path.display()))
    }

    pub fn from_json(text: &str) -> Result<TrainConfig> {
        let mut value: Value = serde_json::from_str(text).context("not valid JSON")?;
        moved_keys(&mut value);
        from_value(with_base(value, 0)?)
    }

    /// A config file path, or the name of a built-in preset (`configs/NAME.json`, compiled in
    /// so the binary works from any folder).
    pub fn preset(name_or_path: &str) -> Result<TrainConfig> {
        let p = Path::new(name_or_path);
        if p.is_file() {
            return Self::from_file(p);
        }
        match PRESETS.iter().find(|(n, _)| *n == name_or_path) {
            Some((n, text)) => {
                Self::from_json(text).with_context(|| format!("built-in config configs/{n}.json"))
            }
            None => bail!(
                "config {name_or_path:?}: no such file, and not a preset ({})",
                PRESETS.iter().map(|p| p.0).collect::<Vec<_>>().join(", ")
            ),
        }
    }

    /// Applies `key=value` (dotted key, JSON value; bare words are strings), e.g.
    /// `lr.opacities=0.02`, `densify.until=null`, `method=FSGS-like`.
    pub fn set(&mut self, assignment: &str) -> Result<()> {
        let (key, raw) = assignment
            .split_once('=')
            .with_context(|| format!("--set {assignment:?}: expected KEY=VALUE"))?;
        let new: Value =
            serde_json::from_str(raw).unwrap_or_else(|_| Value::String(raw.to_string()));
        let mut value = serde_json::to_value(&*self).expect("config serialises");
        let mut slot = &mut value;
        for part in key.split('.') {
            slot = slot
                .as_object_mut()
                .and_then(|o| o.get_mut(part))
                .with_context(|| match moved_to(key) {
                    Some(now) => format!("--set {assignment:?}: {key:?} is now {now:?}"),
                    None => format!("--set {assignment:?}: no config field {key:?}"),
                })?;
        }
        *slot = new;
        *self = from_value(value).with_context(|| format!("--set {assignment:?}"))?;
        Ok(())
    }

    /// A regulariser's own section ([`super::section`]).
    pub fn section<T: Section>(&self) -> &T {
        self.sections.get()
    }

    /// A regulariser's own section, to change.
    pub fn section_mut<T: Section>(&mut self) -> &mut T {
        self.sections.get_mut()
    }

    /// The step densification stops at.
    pub fn densify_until(&self) -> u32 {
        self.densify.until.unwrap_or(self.iters / 2)
    }

    /// Checks every numeric setting against its range (and `init`'s spelling) before anything
    /// runs; the error lists each value out of range with its key, value and range.
    pub fn validate(&self) -> Result<()> {
        let mut bad: Vec<String> = self
            .ranges()
            .into_iter()
            .filter(|c| !c.range.contains(c.value))
            .map(|c| {
                format!(
                    "{} = {} is out of range: must be {}",
                    c.key, c.shown, c.range
                )
            })
            .collect();
        let l = &self.lr;
        // the position lr decays log-linearly: ln 0 would make it NaN at the end of the run
        if (l.means_init == 0.0) != (l.means_final == 0.0) {
            bad.push(format!(
                "lr.means_init = {} and lr.means_final = {}: must be both > 0 or both 0",
                l.means_init, l.means_final
            ));
        }
        if bad.is_empty() {
            self.gsd.validate()
        } else {
            bail!("{}", bad.join("; "))
        }
    }

    /// Every numeric setting with its valid range (optional ones when set). Step settings
    /// that name a step of the schedule must lie within `iters`; intervals longer than the
    /// schedule are allowed (they never fire).
    fn ranges(&self) -> Vec<Check> {
        use Range::*;
        let iters = self.iters as f64;
        let (d, l) = (&self.densify, &self.lr);
        let mut c = vec![
            Check::new("iters", self.iters, Above(0.0)),
            Check::new("sh_degree", self.sh_degree, Closed(0.0, 3.0)),
            Check::new("sh_increase_every", self.sh_increase_every, Above(0.0)),
            Check::new("ssim_lambda", self.ssim_lambda, Closed(0.0, 1.0)),
            Check::new("extent_scale", self.extent_scale, Above(0.0)),
            Check::new("lr.means_init", l.means_init, AtLeast(0.0)),
            Check::new("lr.means_final", l.means_final, AtLeast(0.0)),
            Check::new("lr.sh_dc", l.sh_dc, AtLeast(0.0)),
            Check::new("lr.sh_rest", l.sh_rest, AtLeast(0.0)),
            Check::new("lr.opacities", l.opacities, AtLeast(0.0)),
            Check::new("lr.log_scales", l.log_scales, AtLeast(0.0)),
            Check::new("lr.quats", l.quats, AtLeast(0.0)),
            Check::new("lr.adam_beta1", l.adam_beta1, ClosedOpen(0.0, 1.0)),
            Check::new("lr.adam_beta2", l.adam_beta2, ClosedOpen(0.0, 1.0)),
            // 0 would make m/(√v + ε) = 0/0 for Gaussians without gradient
            Check::new("lr.adam_eps", l.adam_eps, Above(0.0)),
            Check::new("densify.interval", d.interval, Above(0.0)),
            Check::new("densify.grad_threshold", d.grad_threshold, AtLeast(0.0)),
            Check::new("densify.percent_dense", d.percent_dense, Closed(0.0, 1.0)),
            Check::new("densify.min_opacity", d.min_opacity, ClosedOpen(0.0, 1.0)),
            Check::new("densify.split_samples", d.split_samples, AtLeast(1.0)),
            Check::new(
                "densify.split_scale_divisor",
                d.split_scale_divisor,
                Above(0.0),
            ),
            // the reset writes logit(value): finite only inside (0, 1)
            Check::new(
                "densify.opacity_reset_value",
                d.opacity_reset_value,
                Open(0.0, 1.0),
            ),
            Check::new("random_points", self.random_points as f64, AtLeast(1.0)),
            Check::new("depth.weight", self.depth.weight, AtLeast(0.0)),
            Check::new("depth.from_step", self.depth.from_step, Closed(0.0, iters)),
            Check::new(
                "depth.alpha_min",
                self.depth.alpha_min,
                ClosedOpen(0.0, 1.0),
            ),
            Check::new("depth.dpt_size", self.depth.dpt_size, Closed(32.0, 4096.0)),
        ];
        c.extend(self.gsd_ranges());
        c.extend(self.sections.checks(self.iters));
        for (i, &b) in self.background.iter().enumerate() {
            c.push(Check::new(BACKGROUND_KEYS[i], b, Closed(0.0, 1.0)));
        }
        if let Some(r) = self.resolution {
            c.push(Check::new("resolution", r, AtLeast(1.0)));
        }
        if let Some(u) = d.until {
            c.push(Check::new("densify.until", u, Closed(0.0, iters)));
        }
        if let Some(m) = d.max_screen_size {
            c.push(Check::new("densify.max_screen_size", m, Above(0.0)));
        }
        c
    }
}

impl TrainConfig {
    /// The `gsd` section's numeric settings (the level grid has SVD's 1000 steps).
    fn gsd_ranges(&self) -> Vec<Check> {
        use Range::*;
        let (g, u, v) = (&self.gsd, &self.gsd.update, &self.gsd.video);
        let f = |x: usize| x as f64;
        let mut c = vec![
            // a step of the schedule only when GSD is on (presets without it keep 3000)
            Check::new(
                "gsd.from_step",
                g.from_step,
                match g.enabled {
                    true => Closed(0.0, self.iters as f64),
                    false => AtLeast(0.0),
                },
            ),
            Check::new("gsd.every", g.every, Above(0.0)),
            Check::new("gsd.long_side", g.long_side, Closed(4.0, 4096.0)),
            Check::new("gsd.depth_weight", g.depth_weight, AtLeast(0.0)),
            Check::new("gsd.alpha_min", g.alpha_min, ClosedOpen(0.0, 1.0)),
            Check::new("gsd.update.weight", u.weight, AtLeast(0.0)),
            Check::new("gsd.oracle.noise", g.oracle.noise, AtLeast(0.0)),
            Check::new("gsd.update.tau", f(u.tau), Above(0.0)),
            Check::new(
                "gsd.update.inversion_steps",
                f(u.inversion_steps),
                Above(0.0),
            ),
            Check::new("gsd.update.t_min", f(u.t_min), Closed(0.0, 999.0)),
            Check::new("gsd.update.t_max", f(u.t_max), Closed(0.0, 999.0)),
            Check::new("gsd.update.rho", u.rho, AtLeast(0.0)),
            Check::new("gsd.update.eta_semantic", u.eta_semantic, AtLeast(0.0)),
            Check::new("gsd.update.eta_depth", u.eta_depth, AtLeast(0.0)),
            Check::new(
                "gsd.video.min_guidance_scale",
                v.min_guidance_scale,
                AtLeast(0.0),
            ),
            Check::new(
                "gsd.video.max_guidance_scale",
                v.max_guidance_scale,
                AtLeast(0.0),
            ),
            Check::new("gsd.video.fps", v.fps, Above(0.0)),
            Check::new(
                "gsd.video.noise_aug_strength",
                v.noise_aug_strength,
                AtLeast(0.0),
            ),
            Check::new("gsd.video.encode_chunk", f(v.encode_chunk), Above(0.0)),
            Check::new("gsd.video.decode_chunk", f(v.decode_chunk), Above(0.0)),
        ];
        if let Some(n) = g.frames {
            c.push(Check::new("gsd.frames", f(n), AtLeast(2.0)));
        }
        if let Some(s) = g.second_frame {
            c.push(Check::new("gsd.second_frame", f(s), AtLeast(2.0)));
        }
        c
    }
}

const BACKGROUND_KEYS: [&str; 3] = ["background[0]", "background[1]", "background[2]"];

/// The valid values of a numeric setting (all finite).
#[derive(Debug, Clone, Copy)]
pub enum Range {
    AtLeast(f64),
    Above(f64),
    Closed(f64, f64),
    ClosedOpen(f64, f64),
    OpenClosed(f64, f64),
    Open(f64, f64),
}

impl Range {
    fn contains(self, x: f64) -> bool {
        use Range::*;
        x.is_finite()
            && match self {
                AtLeast(lo) => x >= lo,
                Above(lo) => x > lo,
                Closed(lo, hi) => lo <= x && x <= hi,
                ClosedOpen(lo, hi) => lo <= x && x < hi,
                OpenClosed(lo, hi) => lo < x && x <= hi,
                Open(lo, hi) => lo < x && x < hi,
            }
    }
}

impl std::fmt::Display for Range {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use Range::*;
        match *self {
            AtLeast(lo) => write!(f, "≥ {lo}"),
            Above(lo) => write!(f, "> {lo}"),
            Closed(lo, hi) => write!(f, "in [{lo}, {hi}]"),
            ClosedOpen(lo, hi) => write!(f, "in [{lo}, {hi})"),
            OpenClosed(lo, hi) => write!(f, "in ({lo}, {hi}]"),
            Open(lo, hi) => write!(f, "in ({lo}, {hi})"),
        }
    }
}

/// One setting's value against its range; `shown` is the value as its own type prints it.
pub struct Check {
    key: &'static str,
    value: f64,
    shown: String,
    range: Range,
}

impl Check {
    pub fn new<T: Into<f64> + std::fmt::Display + Copy>(
        key: &'static str,
        v: T,
        range: Range,
    ) -> Check {
        Check {
            key,
            value: v.into(),
            shown: v.to_string(),
            range,
        }
    }
}

/// Settings that moved between sections, so that configs and run folders written before
/// still load: SVD's conditioning and chunk sizes were `gsd.update.*` and are `gsd.video.*`
/// (the update's settings name no network).
const MOVED: [(&str, &str, &[&str]); 1] = [(
    "update",
    "video",
    &[
        "min_guidance_scale",
        "max_guidance_scale",
        "fps",
        "motion_bucket_id",
        "noise_aug_strength",
        "encode_chunk",
        "decode_chunk",
    ],
)];

/// Moves the [`MOVED`] keys of `value`'s `gsd` section to their new section (a value
/// already there wins).
fn moved_keys(value: &mut Value) {
    let Some(Value::Object(gsd)) = value.get_mut("gsd") else {
        return;
    };
    for (from, to, keys) in MOVED {
        let Some(Value::Object(old)) = gsd.get_mut(from) else {
            continue;
        };
        let moved: Vec<(String, Value)> = keys
            .iter()
            .filter_map(|k| old.remove(*k).map(|v| (k.to_string(), v)))
            .collect();
        if moved.is_empty() {
            continue;
        }
        let new = gsd
            .entry(to)
            .or_insert_with(|| Value::Object(Default::default()));
        if let Value::Object(new) = new {
            for (k, v) in moved {
                new.entry(k).or_insert(v);
            }
        }
    }
}

/// Where a [`MOVED`] key (`gsd.FROM.KEY`) is now.
fn moved_to(key: &str) -> Option<String> {
    let rest = key.strip_prefix("gsd.")?;
    let (from, k) = rest.split_once('.')?;
    MOVED
        .iter()
        .find(|(f, _, keys)| *f == from && keys.contains(&k))
        .map(|(_, to, _)| format!("gsd.{to}.{k}"))
}

/// Deserialises a config value; on failure finds the field that breaks it.
fn from_value(value: Value) -> Result<TrainConfig> {
    match serde_json::from_value::<TrainConfig>(value.clone()) {
        Ok(c) => Ok(c),
        Err(e) => {
            let base = serde_json::to_value(TrainConfig::default()).expect("config serialises");
            match bad_field(&value, &base, "") {
                Some(field) => bail!("field {field:?}: {e}"),
                None => bail!("{e}"),
            }
        }
    }
}

/// The dotted path of the first user field that fails on its own when put into `base`
/// (serde_json's errors name the field only for unknown keys).
fn bad_field(user: &Value, base: &Value, prefix: &str) -> Option<String> {
    let Value::Object(fields) = user else {
        return None;
    };
    for (k, v) in fields {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        let mut trial = base.clone();
        set_path(&mut trial, &path, v.clone());
        if serde_json::from_value::<TrainConfig>(trial).is_err() {
            let inner = base_at(base, &path);
            if let (Value::Object(_), Some(Value::Object(_))) = (v, inner) {
                if let Some(deeper) = bad_field(v, base, &path) {
                    return Some(deeper);
                }
            }
            return Some(path);
        }
    }
    None
}

fn base_at<'a>(base: &'a Value, path: &str) -> Option<&'a Value> {
    path.split('.').try_fold(base, |v, p| v.get(p))
}

fn set_path(root: &mut Value, path: &str, new: Value) {
    let parts: Vec<&str> = path.split('.').collect();
    let mut slot = root;
    for p in &parts[..parts.len() - 1] {
        match slot.get_mut(*p) {
            Some(s) => slot = s,
            None => return,
        }
    }
    if let Value::Object(o) = slot {
        o.insert(parts[parts.len() - 1].to_string(), new);
    }
}

/// A config object with `"base": "PRESET"` is that preset with the object's values merged
/// over it (section by section), so `llff_gsd` is `llff_fewshot` plus its `gsd` section.
fn with_base(value: Value, depth: usize) -> Result<Value> {
    let Value::Object(mut obj) = value else {
        return Ok(value);
    };
    let Some(base) = obj.remove("base") else {
        return Ok(Value::Object(obj));
    };
    let name = base
        .as_str()
        .context("\"base\" must name a built-in preset")?;
    anyhow::ensure!(depth < 4, "config \"base\" chain too deep at {name:?}");
    let Some((_, text)) = PRESETS.iter().find(|(n, _)| *n == name) else {
        bail!(
            "\"base\": {name:?} is not a preset ({})",
            PRESETS.iter().map(|p| p.0).collect::<Vec<_>>().join(", ")
        );
    };
    let base: Value = serde_json::from_str(text).context("not valid JSON")?;
    Ok(merge(with_base(base, depth + 1)?, Value::Object(obj)))
}

/// `over` merged into `base`: objects key by key, anything else replaced.
fn merge(base: Value, over: Value) -> Value {
    match (base, over) {
        (Value::Object(mut b), Value::Object(o)) => {
            for (k, v) in o {
                let merged = match b.remove(&k) {
                    Some(bv) => merge(bv, v),
                    None => v,
                };
                b.insert(k, merged);
            }
            Value::Object(b)
        }
        (_, o) => o,
    }
}
