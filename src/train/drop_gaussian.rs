//! DropGaussian (Park et al., CVPR 2025) as a [`Strategy`]: before each training render it
//! draws the step's opacity multiplier ([`super::regularise`] has the kernel), which the train
//! view's render and the objectives' own training renders apply.

use super::config::{Check, Range, TrainConfig};
use super::log::LogRecord;
use super::regularise::DropDraw;
use super::section::{Section, SectionDef};
use super::strategy::{HookCtx, Params, Strategy, StrategyDef};
use anyhow::Result;
use serde::{Deserialize, Serialize};
use wgpu::Buffer;

/// Its registration: the `drop` section and [`make`].
pub const STRATEGY: StrategyDef = StrategyDef {
    make,
    section: Some(SectionDef::of::<DropConfig>()),
};

/// DropGaussian (Park et al., CVPR 2025): each training render drops every Gaussian with
/// probability p and scales the kept ones' opacity by 1/(1 − p); evaluation and `gsd render`
/// never drop. The mask is a hash of (seed, step, Gaussian index), so runs are reproducible.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DropConfig {
    /// Largest p, in [0, 1) (0 = off; the paper uses 0.1).
    pub rate: f32,
    /// "constant" (p = rate from step 1) or "linear" (p = rate·min(step / ramp_until, 1)).
    pub schedule: DropSchedule,
    /// Step at which the linear schedule reaches `rate`; null = the run's `iters`.
    pub ramp_until: Option<u32>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DropSchedule {
    Constant,
    Linear,
}

impl Default for DropConfig {
    fn default() -> Self {
        DropConfig {
            rate: 0.0,
            schedule: DropSchedule::Constant,
            ramp_until: None,
        }
    }
}

impl DropConfig {
    /// The drop probability at step `it` (1-based) of an `iters`-step run.
    pub fn rate_at(&self, it: u32, iters: u32) -> f32 {
        match self.schedule {
            DropSchedule::Constant => self.rate,
            DropSchedule::Linear => {
                let until = self.ramp_until.unwrap_or(iters).max(1);
                self.rate * (it.min(until) as f32 / until as f32)
            }
        }
    }
}

impl Section for DropConfig {
    const KEY: &'static str = "drop";

    fn checks(&self, iters: u32) -> Vec<Check> {
        let mut c = vec![Check::new(
            "drop.rate",
            self.rate,
            Range::ClosedOpen(0.0, 1.0),
        )];
        if let Some(r) = self.ramp_until {
            c.push(Check::new(
                "drop.ramp_until",
                r,
                Range::Closed(1.0, iters as f64),
            ));
        }
        c
    }

    fn resolve(&mut self, iters: u32) {
        self.ramp_until = Some(self.ramp_until.unwrap_or(iters));
    }
}

pub struct DropGaussian {
    cfg: DropConfig,
    iters: u32,
    seed: u64,
    /// The drop probability of the step in flight (0 = no drop).
    rate: f32,
    /// The multiplier, `[≥ N]`, redrawn every step that drops.
    mult: Option<Buffer>,
}

/// On when the config drops at all.
pub fn make(cfg: &TrainConfig) -> Option<Box<dyn Strategy>> {
    let drop = cfg.section::<DropConfig>();
    (drop.rate > 0.0).then(|| {
        Box::new(DropGaussian {
            cfg: drop.clone(),
            iters: cfg.iters,
            seed: cfg.seed,
            rate: 0.0,
            mult: None,
        }) as Box<dyn Strategy>
    })
}

impl Strategy for DropGaussian {
    fn name(&self) -> &'static str {
        "drop_gaussian"
    }

    fn before_render(
        &mut self,
        cx: &HookCtx,
        enc: &mut wgpu::CommandEncoder,
        p: &mut Params,
    ) -> Result<()> {
        self.rate = self.cfg.rate_at(cx.it, self.iters);
        if self.rate <= 0.0 {
            return Ok(());
        }
        let n = p.splats.n;
        // densification may have grown the set since the last draw
        if self.mult.as_ref().is_none_or(|b| b.size() < 4 * n as u64) {
            self.mult = Some(cx.gpu.buffer("drop_mult", 4 * n as u64));
        }
        let mult = self.mult.as_ref().expect("allocated above");
        let draw = DropDraw {
            seed: self.seed,
            step: cx.it,
            p: self.rate,
        };
        cx.kernels.drop_mask(cx.gpu, enc, mult, n, &draw);
        Ok(())
    }

    fn opacity_mult(&self) -> Option<&Buffer> {
        self.mult.as_ref().filter(|_| self.rate > 0.0)
    }

    /// `drop_rate`: the step's drop probability p, when it drops.
    fn record(&self, r: &mut LogRecord) {
        if self.rate > 0.0 {
            r.set("drop_rate", self.rate);
        }
    }
}
