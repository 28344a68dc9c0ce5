//! The seam between the training step and the regularisers that act on the parameters
//! themselves rather than through a loss (gsplat calls them strategies): DropGaussian on the
//! training renders, Binocular3DGS's opacity decay, 3DGS's densification and opacity reset.
//! The step calls every registered [`Strategy`] at fixed points, in registration order:
//! 1. [`Strategy::before_render`]: before the train view's render, in one encoder submitted
//!    before the render; [`Strategy::opacity_mult`] then gives the opacity multiplier that
//!    every training render of the step applies (at most one strategy may give one).
//! 2. [`Strategy::after_optimiser`]: recorded into the optimiser step's encoder.
//! 3. [`Strategy::after_step`]: once the step is measured (and the test views scored), before
//!    the step counts as done: densification changes the number of Gaussians here.
//!
//! [`Strategy::record`] adds its log fields at measured steps; [`Strategy::take_note`] gives
//! a line for the progress output. Adding one: a file with its `impl Strategy`, its config
//! section ([`super::section`]) and its [`StrategyDef`], and that def's line in [`STRATEGIES`].

use super::adam::Adam;
use super::config::TrainConfig;
use super::log::LogRecord;
use super::regularise::Regularisers;
use super::section::SectionDef;
use crate::gpu::Gpu;
use crate::render::raster::{GpuGrads, GpuSplats};
use anyhow::Result;
use wgpu::Buffer;

/// What a strategy may read at a hook.
pub struct HookCtx<'a> {
    pub gpu: &'a Gpu,
    /// The regulariser kernels.
    pub kernels: &'a Regularisers,
    /// The step being made (1-based).
    pub it: u32,
    /// 3DGS's camera extent of the train views.
    pub extent: f32,
}

/// The training state a strategy may change: parameters, Adam's state, the rasterizer's
/// densification statistics and the gradient buffers (sized for the parameters).
pub struct Params<'a> {
    pub splats: &'a mut GpuSplats,
    pub adam: &'a mut Adam,
    pub stats: &'a mut Buffer,
    pub grads: &'a mut GpuGrads,
}

/// One regulariser that acts on the parameters (module docs). Its settings come from the
/// config at construction; anything it keeps between steps must be a function of the step
/// (or live in [`Params`]), as checkpoints hold only the trainer's state.
pub trait Strategy {
    /// Its name, for listings and tests.
    fn name(&self) -> &'static str;

    /// Before the train view's render.
    fn before_render(
        &mut self,
        _cx: &HookCtx,
        _enc: &mut wgpu::CommandEncoder,
        _p: &mut Params,
    ) -> Result<()> {
        Ok(())
    }

    /// The opacity multiplier (`[≥ N]`) of this step's training renders, if it gives one.
    fn opacity_mult(&self) -> Option<&Buffer> {
        None
    }

    /// After the optimiser step, in its encoder.
    fn after_optimiser(&mut self, _cx: &HookCtx, _enc: &mut wgpu::CommandEncoder, _p: &mut Params) {
    }

    /// After the step is measured.
    fn after_step(&mut self, _cx: &HookCtx, _p: &mut Params) -> Result<()> {
        Ok(())
    }

    /// Its log fields (at measured steps).
    fn record(&self, _r: &mut LogRecord) {}

    /// A line for the progress output about what it did, once.
    fn take_note(&mut self) -> Option<String> {
        None
    }
}

/// Makes a strategy from the config when the config turns it on.
pub type MakeStrategy = fn(&TrainConfig) -> Option<Box<dyn Strategy>>;

/// A strategy's registration: how it is made, and the config section it owns, if any
/// ([`super::section`]; densification's settings are the trainer's own).
pub struct StrategyDef {
    pub make: MakeStrategy,
    pub section: Option<SectionDef>,
}

/// Every strategy, in the order the step calls them.
pub const STRATEGIES: &[StrategyDef] = &[
    super::drop_gaussian::STRATEGY,
    super::opacity_decay::STRATEGY,
    super::densify::STRATEGY,
];

/// The strategies `cfg` turns on, in [`STRATEGIES`] order.
pub fn strategies(cfg: &TrainConfig) -> Vec<Box<dyn Strategy>> {
    STRATEGIES.iter().filter_map(|d| (d.make)(cfg)).collect()
}
