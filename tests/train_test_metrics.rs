//! `test_every`: test-view PSNR/SSIM logged during training are those `gsd eval` reports for
//! the same step (`--step` for an earlier checkpoint; at a densification step, for the model
//! before that round), and measuring them leaves the run bit-identical. `--train-views`.

mod common;

use gsd::gpu::Gpu;
use gsd::train::checkpoint::{self, RunInfo};
use gsd::train::config::TrainConfig;
use gsd::train::folder;
use gsd::train::run::{self, TrainOptions};
use std::path::{Path, PathBuf};

const ITERS: u32 = 40;

fn at(step: Option<u32>, train_views: bool) -> gsd::train::evaluate::EvalTarget {
    gsd::train::evaluate::EvalTarget { step, train_views }
}

fn train(gpu: &Gpu, dir: &Path, test_every: u32) {
    train_with(gpu, dir, test_every, 5, 20);
}

/// 40 steps on 3 synthetic views, densifying every 10 steps after `densify_from` (until 20).
fn train_with(gpu: &Gpu, dir: &Path, test_every: u32, densify_from: u32, checkpoint_every: u32) {
    let mut config = TrainConfig::preset("synthetic").unwrap();
    config.iters = ITERS;
    config.log_every = 25;
    config.sh_increase_every = 10;
    config.densify.from = densify_from;
    config.densify.interval = 10;
    config.test_every = test_every;
    config.checkpoint_every = checkpoint_every;
    config.checkpoint_keep = 0; // the tests evaluate intermediate checkpoints
    let opts = TrainOptions {
        run: RunInfo {
            scene: "synthetic".into(),
            views: "3".into(),
        },
        config,
        out: dir.to_path_buf(),
        resume: false,
        fork: None,
        iters: Some(ITERS),
        stop_after: None,
        quiet: true,
    };
    run::train(gpu, &opts).unwrap();
}

/// An empty temp folder for `tag` and two run folders `a`, `b` in it.
fn fresh(tag: &str, a: &str, b: &str) -> (PathBuf, PathBuf, PathBuf) {
    let base = std::env::temp_dir().join(format!("gsd_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let (a, b) = (base.join(a), base.join(b));
    (base, a, b)
}

#[test]
fn logged_test_metrics_match_eval_and_change_nothing() {
    let gpu = common::gpu();
    let (base, a, b) = fresh("test_every", "plain", "tested");
    train(&gpu, &a, 0);
    train(&gpu, &b, 20);
    let ca = checkpoint::load(&checkpoint::checkpoint_path(&a, ITERS)).unwrap();
    let cb = checkpoint::load(&checkpoint::checkpoint_path(&b, ITERS)).unwrap();
    assert_eq!(
        ca.splats, cb.splats,
        "measuring the test views changed the run"
    );
    assert_eq!(ca.rng_state, cb.rng_state);

    let log_a = gsd::train::log::read_log(&a.join("log.jsonl")).unwrap();
    assert!(log_a.iter().all(|r| r.test_psnr.is_none()));
    let log_b = gsd::train::log::read_log(&b.join("log.jsonl")).unwrap();
    let tested: Vec<u32> = log_b
        .iter()
        .filter(|r| r.test_psnr.is_some())
        .map(|r| r.step)
        .collect();
    // test steps are logged even off the log_every grid (25)
    assert_eq!(tested, vec![20, 40]);
    let last = log_b.iter().find(|r| r.step == ITERS).unwrap();
    let m = gsd::train::evaluate::evaluate_run(&gpu, &b).unwrap();
    assert_eq!(m.step, ITERS);
    assert!(
        (last.test_psnr.unwrap() - m.psnr).abs() < 1e-9,
        "{last:?} vs {}",
        m.psnr
    );
    assert!((last.test_ssim.unwrap() - m.ssim).abs() < 1e-9);
    assert!(m.psnr > 10.0 && m.psnr.is_finite());

    // `gsd eval --step 20` evaluates that checkpoint, beside the latest one's results
    let mid = log_b.iter().find(|r| r.step == 20).unwrap();
    let m20 =
        gsd::train::evaluate::evaluate_run_with(&gpu, &b, None, &at(Some(20), false)).unwrap();
    assert_eq!(m20.step, 20);
    assert!((mid.test_psnr.unwrap() - m20.psnr).abs() < 1e-9);
    assert!(b.join("metrics_000020.json").is_file() && b.join("eval_000020").is_dir());
    assert_eq!(gsd::eval::read_metrics(&b).unwrap().step, ITERS);
    let err =
        gsd::train::evaluate::evaluate_run_with(&gpu, &b, None, &at(Some(30), false)).unwrap_err();
    assert!(
        format!("{err:#}").contains("no checkpoint of step 30"),
        "{err:#}"
    );

    // `--train-views`: the split's train views, in their own files, beside the test results
    let run = RunInfo {
        scene: "synthetic".into(),
        views: "3".into(),
    };
    let scene = folder::load_scene(&gpu, &run, &TrainConfig::preset("synthetic").unwrap());
    let split = folder::split(&scene.unwrap(), &run).unwrap();
    let mt = gsd::train::evaluate::evaluate_run_with(&gpu, &b, None, &at(None, true)).unwrap();
    assert!(mt.train_views && !m.train_views);
    let seen: Vec<usize> = mt.images.iter().map(|im| im.view).collect();
    assert_eq!(seen, split.train);
    assert!(seen.iter().all(|v| !split.test.contains(v)));
    assert!(mt.psnr.is_finite() && mt.psnr > 10.0);
    assert!(b.join("metrics_train.json").is_file() && b.join("eval_train").is_dir());
    let stored = gsd::eval::read_metrics(&b).unwrap();
    assert!(!stored.train_views && stored.images.len() == split.test.len());
    assert!(
        (stored.psnr - m.psnr).abs() < 1e-12,
        "test results untouched"
    );
    let mt20 =
        gsd::train::evaluate::evaluate_run_with(&gpu, &b, None, &at(Some(20), true)).unwrap();
    assert_eq!((mt20.step, mt20.train_views), (20, true));
    assert!(b.join("metrics_train_000020.json").is_file());
    let _ = std::fs::remove_dir_all(&base);
}

/// At a densification step the logged test metrics are those of the model before the split
/// round (as 3DGS's training_report): equal to `gsd eval` of a run that skips that round.
#[test]
fn test_metrics_at_a_densification_step_precede_it() {
    let gpu = common::gpu();
    let (base, a, b) = fresh("test_densify", "densified", "skipped");
    train_with(&gpu, &a, 10, 5, 10); // densifies at step 10
    train_with(&gpu, &b, 0, 10, 10); // its first round would be at 20: none before 20
    let log = gsd::train::log::read_log(&a.join("log.jsonl")).unwrap();
    let at10 = log.iter().find(|r| r.step == 10).unwrap();
    let ca = checkpoint::load(&checkpoint::checkpoint_path(&a, 10)).unwrap();
    let cb = checkpoint::load(&checkpoint::checkpoint_path(&b, 10)).unwrap();
    assert_ne!(
        ca.splats.len(),
        cb.splats.len(),
        "step 10 densified run a only"
    );
    let target = gsd::train::evaluate::EvalTarget {
        step: Some(10),
        train_views: false,
    };
    let before = gsd::train::evaluate::evaluate_run_with(&gpu, &b, None, &target).unwrap();
    assert!(
        (at10.test_psnr.unwrap() - before.psnr).abs() < 1e-9,
        "{:?} vs {}",
        at10.test_psnr,
        before.psnr
    );
    assert!((at10.test_ssim.unwrap() - before.ssim).abs() < 1e-9);
    let _ = std::fs::remove_dir_all(&base);
}
