//! The trainer's two registries: the strategies (regularisers acting on the parameters) and
//! the objectives each config turns on, in order, and a strategy added from outside acting at
//! its hooks.

mod common;

use common::gpu;
use gsd::gpu::Gpu;
use gsd::train::checkpoint::RunInfo;
use gsd::train::config::TrainConfig;
use gsd::train::folder;
use gsd::train::strategy::{self, HookCtx, Params, Strategy};
use gsd::train::trainer::Trainer;
use wgpu::Buffer;

fn names(cfg: &TrainConfig) -> Vec<&'static str> {
    strategy::strategies(cfg).iter().map(|s| s.name()).collect()
}

#[test]
fn presets_list_their_strategies_in_order() {
    for p in ["llff_fewshot", "mip360_fewshot", "dtu_fewshot", "llff_gsd"] {
        let cfg = TrainConfig::preset(p).unwrap();
        assert_eq!(
            names(&cfg),
            ["drop_gaussian", "opacity_decay", "densify"],
            "{p}"
        );
    }
    for p in ["llff", "synthetic", "llff_gsd_paper"] {
        assert_eq!(names(&TrainConfig::preset(p).unwrap()), ["densify"], "{p}");
    }
    let mut cfg = TrainConfig::preset("llff_fewshot").unwrap();
    cfg.set("densify.enabled=false").unwrap();
    assert_eq!(names(&cfg), ["drop_gaussian", "opacity_decay"]);
}

fn trainer<'g>(gpu: &'g Gpu, cfg: TrainConfig) -> Trainer<'g> {
    let run = RunInfo {
        scene: "synthetic".into(),
        views: "3".into(),
    };
    let scene = folder::load_scene(gpu, &run, &cfg).unwrap();
    let split = folder::split(&scene, &run).unwrap();
    Trainer::new(gpu, scene, split, cfg).unwrap()
}

fn synthetic(iters: u32) -> TrainConfig {
    let mut c = TrainConfig::preset("synthetic").unwrap();
    c.iters = iters;
    c
}

#[test]
fn objectives_follow_the_config() {
    let gpu = gpu();
    let t = trainer(&gpu, synthetic(10));
    assert_eq!(t.objective_names(), ["depth", "binocular"]);
    assert_eq!(t.strategy_names(), ["densify"]);
}

/// Sets every opacity logit to 0 after the optimiser step, and hides every Gaussian from the
/// training renders with an all-zero opacity multiplier when `hide`.
struct Probe {
    hide: Option<Buffer>,
    steps: u32,
}

impl Strategy for Probe {
    fn name(&self) -> &'static str {
        "probe"
    }

    fn before_render(
        &mut self,
        cx: &HookCtx,
        _enc: &mut wgpu::CommandEncoder,
        p: &mut Params,
    ) -> anyhow::Result<()> {
        if let Some(b) = &self.hide {
            assert!(b.size() >= 4 * p.splats.n as u64);
        }
        self.steps = cx.it;
        Ok(())
    }

    fn opacity_mult(&self) -> Option<&Buffer> {
        self.hide.as_ref()
    }

    fn after_optimiser(&mut self, _cx: &HookCtx, enc: &mut wgpu::CommandEncoder, p: &mut Params) {
        if self.hide.is_none() {
            enc.clear_buffer(&p.splats.opacities, 0, None);
        }
    }

    fn take_note(&mut self) -> Option<String> {
        Some(format!("probe at step {}", self.steps))
    }
}

#[test]
fn an_added_strategy_acts_at_its_hooks() {
    let gpu = gpu();
    let mut t = trainer(&gpu, synthetic(10));
    t.add_strategy(Box::new(Probe {
        hide: None,
        steps: 0,
    }));
    assert_eq!(t.strategy_names(), ["densify", "probe"]);
    t.step(false).unwrap();
    let s = t.splats.download(&gpu);
    assert!(s.opacities.iter().all(|&o| o == 0.0));
    assert_eq!(t.take_notes(), ["probe at step 1"]);

    // hidden from the render, no Gaussian gets a gradient: Adam leaves them as they were
    let mut t = trainer(&gpu, synthetic(10));
    let before = t.splats.download(&gpu);
    let zeros = gpu.buffer("zero_mult", 4 * t.gaussians() as u64);
    t.add_strategy(Box::new(Probe {
        hide: Some(zeros),
        steps: 0,
    }));
    t.step(false).unwrap();
    assert_eq!(t.splats.download(&gpu), before);
    let mut plain = trainer(&gpu, synthetic(10));
    plain.step(false).unwrap();
    assert_ne!(plain.splats.download(&gpu), before);
}
