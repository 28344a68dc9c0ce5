//! `gsd train --prior gsd` end to end on the tiny backend: the GSD terms in the log and the
//! previews, a resumed GSD run bit-identical to a straight one, ablation switches that reach
//! the step, and the error (before any run folder exists) when the real networks are missing.

mod common;

use gsd::prior::backend::BackendKind;
use gsd::train::checkpoint::{self, RunInfo};
use gsd::train::config::TrainConfig;
use gsd::train::log::read_log;
use gsd::train::run::{self, TrainOptions};
use std::path::{Path, PathBuf};
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_train_gsd_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn gsd_bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gsd"))
}

/// README's CI command: 60 steps, GSD from step 20 (every 10 steps in the synthetic preset),
/// tiny backend.
#[test]
fn tiny_backend_trains_end_to_end_and_logs_the_gsd_terms() {
    let out = tmp("e2e");
    let o = gsd_bin()
        .args([
            "train",
            "--scene",
            "synthetic",
            "--views",
            "3",
            "--prior",
            "gsd",
        ])
        .args([
            "--backend",
            "tiny",
            "--iters",
            "60",
            "--set",
            "gsd.from_step=20",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains(" gsd t "),
        "progress line without GSD terms: {err}"
    );
    let log = read_log(&out.join("log.jsonl")).unwrap();
    let gsd_steps: Vec<u32> = log
        .iter()
        .filter(|r| r.gsd.is_some())
        .map(|r| r.step)
        .collect();
    assert_eq!(gsd_steps, vec![20, 30, 40, 50, 60]);
    for r in log.iter().filter(|r| r.step < 20) {
        assert!(r.gsd.is_none(), "GSD before its first step: {r:?}");
    }
    for r in log.iter().filter_map(|r| r.gsd.as_ref()) {
        assert_ne!(r.pair[0], r.pair[1]);
        assert!(r.t >= 50 && r.t <= 500 && r.t_prev + 50 == r.t, "{r:?}");
        assert!(r.diff_norm.is_finite() && r.diff_norm > 0.0, "{r:?}");
        assert!(r.semantic.is_some() && r.depth_guidance.is_some(), "{r:?}");
        assert!(r.depth_loss.is_some_and(|d| d.is_finite() && d >= 0.0));
        assert!(r.masked_share.is_some_and(|s| (0.0..=1.0).contains(&s)));
    }
    for step in [20, 40, 60] {
        let gif = out.join(format!("gsd_preview/step_{step:06}.gif"));
        let img = image::open(&gif).unwrap_or_else(|e| panic!("{}: {e}", gif.display()));
        // trajectory and decoded x̂₀ side by side at the prior size (long side 16, sides
        // multiples of the tiny backend's 4)
        let (w, h) = (img.width() / 2, img.height());
        assert_eq!(img.width(), 2 * w, "{}", gif.display());
        assert!(w.max(h) == 16 && w % 4 == 0 && h % 4 == 0, "{w}x{h}");
    }
    let cfg = TrainConfig::from_file(&out.join("config.json")).unwrap();
    assert!(cfg.gsd.enabled && cfg.gsd.backend == BackendKind::Tiny && cfg.gsd.from_step == 20);
}

fn config(set: &[&str]) -> TrainConfig {
    let mut c = TrainConfig::preset("synthetic_gsd").unwrap();
    c.iters = 30;
    c.log_every = 5;
    c.gsd.backend = BackendKind::Tiny;
    c.gsd.from_step = 10;
    c.gsd.every = 5;
    c.gsd.preview_every = 0;
    for s in set {
        c.set(s).unwrap();
    }
    c
}

fn train(dir: &Path, cfg: &TrainConfig, resume: bool, stop_after: Option<u32>) {
    let opts = TrainOptions {
        run: RunInfo {
            scene: "synthetic".into(),
            views: "3".into(),
        },
        config: cfg.clone(),
        out: dir.to_path_buf(),
        resume,
        fork: None,
        iters: Some(cfg.iters),
        stop_after,
        quiet: true,
    };
    run::train(&common::gpu(), &opts).unwrap();
}

#[test]
fn a_resumed_gsd_run_is_bit_identical_to_a_straight_one() {
    let cfg = config(&[]);
    let (a, b) = (tmp("straight"), tmp("resumed"));
    train(&a, &cfg, false, None);
    train(&b, &cfg, false, Some(17));
    train(&b, &cfg, true, None);
    let (pa, pb) = (
        checkpoint::checkpoint_path(&a, 30),
        checkpoint::checkpoint_path(&b, 30),
    );
    let (ca, cb) = (
        checkpoint::load(&pa).unwrap(),
        checkpoint::load(&pb).unwrap(),
    );
    assert_eq!(ca.splats, cb.splats);
    assert_eq!(
        (ca.adam.step, &ca.adam.m, &ca.adam.v),
        (cb.adam.step, &cb.adam.m, &cb.adam.v)
    );
    assert_eq!(ca.stats, cb.stats);
    // the same state is the same file, byte for byte (sorted checkpoint headers)
    assert_eq!(std::fs::read(&pa).unwrap(), std::fs::read(&pb).unwrap());
    // GSD moved the model: a run without it ends elsewhere
    let c = tmp("no_gsd");
    train(&c, &config(&["gsd.enabled=false"]), false, None);
    let cc = checkpoint::load(&checkpoint::checkpoint_path(&c, 30)).unwrap();
    assert_ne!(ca.splats.means, cc.splats.means);
    let la = read_log(&a.join("log.jsonl")).unwrap();
    let lb = read_log(&b.join("log.jsonl")).unwrap();
    let terms = |l: &[gsd::train::log::LogRecord]| -> Vec<_> {
        l.iter().filter_map(|r| r.gsd.clone()).collect()
    };
    assert_eq!(terms(&la), terms(&lb));
    assert_eq!(terms(&la).len(), 5);
}

/// The ablations of Tables 4–6 are one `--set` away and reach the step: no semantic term
/// (w/o second-camera guidance), pixel guidance, no warped-depth guidance, plain Eq. 6.
#[test]
fn ablation_switches_reach_the_gsd_step() {
    let run = |name: &str, set: &[&str]| {
        let mut set = set.to_vec();
        set.push("iters=10");
        let cfg = config(&set);
        let d = tmp(name);
        train(&d, &cfg, false, None);
        let log = read_log(&d.join("log.jsonl")).unwrap();
        log.iter()
            .find_map(|r| r.gsd.clone())
            .expect("a GSD step at step 10")
    };
    let full = run("full", &[]);
    assert!(full.semantic.is_some() && full.depth_guidance.is_some());
    let no_sem = run("no_semantic", &["gsd.update.semantic=off"]);
    assert!(no_sem.semantic.is_none() && no_sem.depth_guidance.is_some());
    let pixel = run("pixel", &["gsd.update.semantic=pixel"]);
    assert!(pixel.semantic.is_some() && pixel.semantic != full.semantic);
    let no_depth = run("no_depth", &["gsd.update.depth_guidance=false"]);
    assert!(no_depth.depth_guidance.is_none() && no_depth.semantic.is_some());
    let eq6 = run(
        "eq6",
        &["gsd.update.semantic=off", "gsd.update.depth_guidance=false"],
    );
    assert!(eq6.semantic.is_none() && eq6.depth_guidance.is_none());
    assert_eq!((eq6.energy_t, eq6.energy_prev), (0.0, None));
    // the same pair and level at the same step, whatever the switches
    for g in [&no_sem, &pixel, &no_depth, &eq6] {
        assert_eq!((g.pair, g.t), (full.pair, full.t));
    }
    let limited = run("limited", &["gsd.second_frame=4"]);
    assert_eq!((limited.pair, limited.t), (full.pair, full.t));
    assert_ne!(limited.diff_norm, full.diff_norm);
}

/// Without the real networks `--prior gsd` fails before training, naming the model and the
/// cache it looked in, and leaves no run folder.
#[test]
fn missing_networks_fail_before_the_run_folder_exists() {
    let hf = tmp("hf_home");
    std::fs::create_dir_all(hf.join("hub")).unwrap();
    let out = tmp("no_weights");
    let o = gsd_bin()
        .args([
            "train",
            "--scene",
            "synthetic",
            "--prior",
            "gsd",
            "--iters",
            "20",
            "--set",
            "gsd.from_step=10",
        ])
        .arg("--out")
        .arg(&out)
        .env("HF_HOME", &hf)
        .env_remove("HF_HUB_CACHE")
        .env_remove("HUGGINGFACE_HUB_CACHE")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("stabilityai/stable-video-diffusion-img2vid"),
        "{err}"
    );
    assert!(err.contains(&hf.join("hub").display().to_string()), "{err}");
    assert!(
        !out.exists(),
        "a run folder was left behind: {}",
        out.display()
    );
}
