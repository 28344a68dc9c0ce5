//! A run stopped and resumed is bit-identical to a straight run (parameters, Adam moments,
//! densification statistics, RNG state), densification and an opacity reset included.

mod common;

use gsd::gpu::Gpu;
use gsd::train::checkpoint::{self, RunInfo};
use gsd::train::config::TrainConfig;
use gsd::train::run::{self, TrainOptions};
use std::path::Path;

const ITERS: u32 = 40;
const STOP: u32 = 20;

fn config() -> TrainConfig {
    let mut c = TrainConfig::preset("synthetic").unwrap();
    c.iters = ITERS;
    c.log_every = 15;
    c.random_background = true;
    c.sh_increase_every = 10;
    c.densify.from = 5;
    c.densify.interval = 10;
    c.densify.until = Some(35);
    c.densify.opacity_reset_interval = 30;
    c
}

fn train(gpu: &Gpu, dir: &Path, resume: bool, stop_after: Option<u32>) {
    let opts = TrainOptions {
        run: RunInfo {
            scene: "synthetic".into(),
            views: "3".into(),
        },
        config: config(),
        out: dir.to_path_buf(),
        resume,
        fork: None,
        iters: Some(ITERS),
        stop_after,
        quiet: true,
    };
    run::train(gpu, &opts).unwrap();
}

#[test]
fn stop_and_resume_is_bit_identical() {
    let gpu = common::gpu();
    let base = std::env::temp_dir().join(format!("gsd_resume_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let (a, b) = (base.join("straight"), base.join("resumed"));
    train(&gpu, &a, false, None);
    train(&gpu, &b, false, Some(STOP));
    assert!(checkpoint::checkpoint_path(&b, STOP).exists());
    assert!(!checkpoint::checkpoint_path(&b, ITERS).exists());
    train(&gpu, &b, true, None);
    let ca = checkpoint::load(&checkpoint::checkpoint_path(&a, ITERS)).unwrap();
    let cb = checkpoint::load(&checkpoint::checkpoint_path(&b, ITERS)).unwrap();
    assert_eq!(ca.step, ITERS);
    assert_eq!(cb.step, ITERS);
    let initial = gsd::scene::synthetic::noisy_points(&gsd::scene::synthetic::ground_truth(0), 0);
    assert_ne!(
        ca.splats.len(),
        initial.positions.len(),
        "densification should have changed the Gaussian count"
    );
    assert_eq!(ca.splats, cb.splats, "parameters differ");
    assert_eq!(ca.adam.step, cb.adam.step);
    assert_eq!(ca.adam.m, cb.adam.m, "Adam first moments differ");
    assert_eq!(ca.adam.v, cb.adam.v, "Adam second moments differ");
    assert_eq!(ca.stats, cb.stats, "densification statistics differ");
    assert_eq!(ca.rng_state, cb.rng_state);
    assert_eq!(ca.view_queue, cb.view_queue);
    // The resumed log continues where the stopped one ended.
    let log = gsd::train::log::read_log(&b.join("log.jsonl")).unwrap();
    let steps: Vec<u32> = log.iter().map(|r| r.step).collect();
    assert_eq!(steps, vec![15, 20, 30, 40]);
    let _ = std::fs::remove_dir_all(&base);
}
