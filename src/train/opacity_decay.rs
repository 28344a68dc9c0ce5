//! Binocular3DGS's opacity decay as a [`Strategy`]: after the optimiser step of every step
//! inside 3DGS's densification window (from < step < until), opacity ← factor·opacity
//! ([`super::regularise`] has the kernel); Adam's moments are kept.

use super::config::TrainConfig;
use super::strategy::{HookCtx, Params, Strategy};

pub struct OpacityDecay {
    factor: f32,
    /// The densification window, exclusive at both ends.
    from: u32,
    until: u32,
}

/// On when the config's factor decays at all.
pub fn make(cfg: &TrainConfig) -> Option<Box<dyn Strategy>> {
    (cfg.opacity_decay.factor < 1.0).then(|| {
        Box::new(OpacityDecay {
            factor: cfg.opacity_decay.factor,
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
