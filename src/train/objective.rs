//! The seam between the training step and its losses. Every objective (photometric, depth
//! correlation, binocular consistency, the GSD prior) owns its config section, its buffers
//! and its log fields, and acts in four phases that the step runs over all objectives in a
//! fixed order:
//! 1. [`Objective::prepare`]: is it on at this step? It draws from the trainer's random
//!    stream only when it is (so turning one on never shifts another's draws).
//! 2. [`Objective::render`]: renders of its own, after the train view's.
//! 3. [`Objective::loss`]: losses of the train view's render, recorded into one encoder; their
//!    image gradients go into [`ImageGrads`] (the train view's `v_img`/`v_depth`).
//! 4. [`Objective::backward`]: gradients through its own renders, added into the shared
//!    parameter gradients after the train view's backward.
//!
//! [`Objective::record`] then reads back what the log shows (only at measured steps).
//!
//! The photometric loss is the trainer's own (it owns the train view's `v_img`); every other
//! objective is made by one line of [`OBJECTIVES`]: adding one is its file (its `impl
//! Objective`, its config section ([`super::section`]), its [`ObjectiveDef`], and the log
//! fields its `record` sets with [`LogRecord::set`]) and that line.

use super::config::TrainConfig;
use super::log::LogRecord;
use super::regularise::Regularisers;
use super::section::SectionDef;
use crate::gpu::Gpu;
pub use crate::prior::mono_depth::MonoMap;
use crate::render::raster::{Frame, GpuGrads, GpuSplats, Rasterizer};
use crate::render::{Camera, RenderSettings};
use crate::rng::Rng;
use crate::scene::{Scene, Split};
use anyhow::Result;
use std::collections::HashMap;
use wgpu::Buffer;

/// What an objective may read about a step before anything is rendered.
pub struct StepInfo<'a> {
    /// The step being made (1-based).
    pub it: u32,
    pub view: usize,
    pub extent: f32,
    pub seed: u64,
    pub mono: &'a HashMap<usize, MonoMap>,
    pub scene: &'a Scene,
}

/// What an objective may read and use during a step, once the train view is rendered.
pub struct StepCtx<'a> {
    pub gpu: &'a Gpu,
    pub rast: &'a Rasterizer,
    pub reg: &'a Regularisers,
    pub splats: &'a GpuSplats,
    pub scene: &'a Scene,
    pub split: &'a Split,
    pub it: u32,
    /// The step's record is read back ([`Objective::record`] follows): what only the log
    /// needs may be skipped on other steps.
    pub measured: bool,
    pub seed: u64,
    pub extent: f32,
    /// The train view, its camera and its target image (`[H*W*4]` RGBA).
    pub view: usize,
    pub cam: &'a Camera,
    pub target: &'a Buffer,
    pub settings: &'a RenderSettings,
    /// DropGaussian's opacity multiplier of this step, when it drops.
    pub opacity_mult: Option<&'a Buffer>,
    /// The train view's render.
    pub frame: &'a Frame,
    pub mono: &'a HashMap<usize, MonoMap>,
    /// All train views' target images, by view index.
    pub targets: &'a HashMap<usize, Buffer>,
}

/// The train view's image gradients that objectives add into: `v_img` `[H*W*4]` (the
/// photometric loss writes it first) and `v_depth` `[H*W]`, which the first objective with a
/// depth gradient claims (its own buffer) and later ones add into.
pub struct ImageGrads {
    pub v_img: Buffer,
    pub v_depth: Option<Buffer>,
    /// Pixels of the train view.
    pub px: u32,
}

impl ImageGrads {
    /// `v_img += g` (`[H*W*4]`).
    pub fn add_img(&self, cx: &StepCtx, enc: &mut wgpu::CommandEncoder, g: &Buffer) {
        cx.reg.add_assign(cx.gpu, enc, &self.v_img, g, 4 * self.px);
    }

    /// `v_depth += g` (`[H*W]`), or `v_depth = g` for the first.
    pub fn add_depth(&mut self, cx: &StepCtx, enc: &mut wgpu::CommandEncoder, g: &Buffer) {
        match &self.v_depth {
            Some(d) => cx.reg.add_assign(cx.gpu, enc, d, g, self.px),
            None => self.v_depth = Some(g.clone()),
        }
    }
}

/// What objectives are made from.
pub struct Setup<'a> {
    pub gpu: &'a Gpu,
    pub scene: &'a Scene,
    pub split: &'a Split,
    pub cfg: &'a TrainConfig,
}

/// Makes an objective from the config (`None`: the config leaves it out of the run).
pub type MakeObjective = fn(&Setup) -> Result<Option<Box<dyn Objective>>>;

/// An objective's registration: how it is made, and the config section it owns, if any
/// ([`super::section`]).
pub struct ObjectiveDef {
    pub make: MakeObjective,
    pub section: Option<SectionDef>,
}

/// The objectives after the photometric loss, in the order they act: depth correlation,
/// binocular consistency, gsplat's parameter regularisers, then (when on) the GSD prior,
/// whose networks load here.
pub const OBJECTIVES: &[ObjectiveDef] = &[
    super::objectives::DEPTH,
    super::binocular::OBJECTIVE,
    super::param_reg::OBJECTIVE,
    super::gsd::OBJECTIVE,
];

/// The objectives of a run, in [`OBJECTIVES`] order.
pub fn objectives(s: &Setup) -> Result<Vec<Box<dyn Objective>>> {
    let mut v = Vec::new();
    for def in OBJECTIVES {
        v.extend((def.make)(s)?);
    }
    Ok(v)
}

/// One training objective (module docs).
pub trait Objective {
    /// Its name, for listings and tests.
    fn name(&self) -> &'static str;

    /// Whether it acts at this step (decided once per step, before rendering).
    fn prepare(&mut self, info: &StepInfo, rng: &mut Rng) -> Result<bool>;

    /// Its own renders (only called when on).
    fn render(&mut self, _cx: &StepCtx) -> Result<()> {
        Ok(())
    }

    /// Its losses of the train view's render (only called when on).
    fn loss(
        &mut self,
        _cx: &StepCtx,
        _enc: &mut wgpu::CommandEncoder,
        _grads: &mut ImageGrads,
    ) -> Result<()> {
        Ok(())
    }

    /// Gradients through its own renders into `grads` (only called when on).
    fn backward(&mut self, _cx: &StepCtx, _grads: &GpuGrads) -> Result<()> {
        Ok(())
    }

    /// Its log fields and its share of `r.loss` (only called when on, at measured steps).
    fn record(&self, gpu: &Gpu, r: &mut LogRecord);

    /// The run folder, for objectives that write files there (previews).
    fn set_run_dir(&mut self, _dir: &std::path::Path) {}

    /// Starts timing its own phases (benches; [`Trainer::enable_profiling`]).
    ///
    /// [`Trainer::enable_profiling`]: super::trainer::Trainer::enable_profiling
    fn start_profile(&mut self) {}

    /// Its phases' milliseconds since [`Objective::start_profile`] (they run inside the
    /// trainer's render and backward phases).
    fn take_profile(&mut self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
}

/// Per-image-size outputs of an objective, made at first use.
pub struct BySize<T>(HashMap<(u32, u32), T>);

impl<T> Default for BySize<T> {
    fn default() -> Self {
        BySize(HashMap::new())
    }
}

impl<T> BySize<T> {
    pub fn get_or_make(&mut self, w: u32, h: u32, make: impl FnOnce() -> T) -> &T {
        self.0.entry((w, h)).or_insert_with(make)
    }

    /// The output for the train view's size (made by `make(gpu, w, h)` at first use); `size`
    /// remembers that size for the objective's `record`.
    pub fn for_view(
        &mut self,
        cx: &StepCtx,
        size: &mut (u32, u32),
        make: impl FnOnce(&Gpu, u32, u32) -> T,
    ) -> &T {
        let (w, h) = (cx.cam.width, cx.cam.height);
        *size = (w, h);
        self.0.entry((w, h)).or_insert_with(|| make(cx.gpu, w, h))
    }

    pub fn get(&self, w: u32, h: u32) -> Option<&T> {
        self.0.get(&(w, h))
    }
}
