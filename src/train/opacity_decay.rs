//! Binocular3DGS's opacity decay as a [`Strategy`]: after the optimiser step of every step
//! inside 3DGS's densification window (from < step < until), opacity ← factor·opacity
//! ([`super::regularise`] has the kernel); Adam's moments are kept.

use super::config::{Check, Range, TrainConfig};
use super::section::{Section, SectionDef};
use super::strategy::{HookCtx, Params, Strategy, StrategyDef};
use serde::{Deserialize, Serialize};

/// Its registration: the `opacity_decay` section and [`make`].
pub const STRATEGY: StrategyDef = StrategyDef {
    make,
    section: Some(SectionDef::of::<OpacityDecayConfig>()),
};

/// Opacity decay (Binocular3DGS, Han et al. 2024): after the optimiser step of every step
/// from < step < until of the densify config, opacity ← `factor`·opacity (in [0, 1], i.e.
/// logit ← logit(sigmoid(logit)·factor)); Adam's moments are kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpacityDecayConfig {
    /// In (0, 1]; 1 = off (Binocular3DGS uses 0.995).
    pub factor: f32,
}

impl Default for OpacityDecayConfig {
    fn default() -> Self {
        OpacityDecayConfig { factor: 1.0 }
    }
}

impl Section for OpacityDecayConfig {
    const KEY: &'static str = "opacity_decay";

    fn checks(&self, _iters: u32) -> Vec<Check> {
        vec![Check::new(
            "opacity_decay.factor",
            self.factor,
            Range::OpenClosed(0.0, 1.0),
        )]
    }
}

pub struct OpacityDecay {
    factor: f32,
    /// The densification window, exclusive at both ends.
    from: u32,
    until: u32,
}

/// On when the config's factor decays at all.
pub fn make(cfg: &TrainConfig) -> Option<Box<dyn Strategy>> {
    let factor = cfg.section::<OpacityDecayConfig>().factor;
    (factor < 1.0).then(|| {
        Box::new(OpacityDecay {
            factor,
            from: cfg.densify.from,
            until: cfg.densify_until(),
        }) as Box<dyn Strategy>
    })
}

impl Strategy for OpacityDecay {
    fn name(&self) -> &'static str {
        "opacity_decay"
    }

    fn after_optimiser(&mut self, cx: &HookCtx, enc: &mut wgpu::CommandEncoder, p: &mut Params) {
        // it acts while 3DGS may densify, as Binocular3DGS's schedule does
        if cx.it > self.from && cx.it < self.until {
            let s = &p.splats;
            cx.kernels
                .opacity_decay(cx.gpu, enc, &s.opacities, s.n, self.factor);
        }
    }
}
