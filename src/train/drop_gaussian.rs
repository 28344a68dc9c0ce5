//! DropGaussian (Park et al., CVPR 2025) as a [`Strategy`]: before each training render it
//! draws the step's opacity multiplier ([`super::regularise`] has the kernel), which the train
//! view's render and the objectives' own training renders apply.

use super::config::{DropConfig, TrainConfig};
use super::log::LogRecord;
use super::regularise::DropDraw;
use super::strategy::{HookCtx, Params, Strategy};
use anyhow::Result;
use wgpu::Buffer;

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
    (cfg.drop.rate > 0.0).then(|| {
        Box::new(DropGaussian {
            cfg: cfg.drop.clone(),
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

    fn record(&self, r: &mut LogRecord) {
        r.drop_rate = (self.rate > 0.0).then_some(self.rate);
    }
}
