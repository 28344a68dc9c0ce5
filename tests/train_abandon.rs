//! A GSD step is given up at a network phase boundary when asked (SIGTERM): the state stays
//! that of the last finished step, the checkpoint of it is written at once, and the resumed
//! run, which does the step again, is bit-identical to one never stopped.

mod common;

use gsd::nn::abandon::{abandon_when, abandoned};
use gsd::prior::backend::BackendKind;
use gsd::train::checkpoint::{self, Checkpoint, RunInfo};
use gsd::train::config::TrainConfig;
use gsd::train::folder;
use gsd::train::trainer::Trainer;
use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::rc::Rc;

const ITERS: u32 = 4;
/// The first GSD step.
const GSD_FROM: u32 = 3;

/// The tiny backend from step 3, every step; `long_side` sizes (and slows) the GSD step.
fn settings(long_side: u32) -> Vec<String> {
    [
        format!("gsd.from_step={GSD_FROM}"),
        "gsd.every=1".into(),
        "gsd.preview_every=0".into(),
        format!("gsd.long_side={long_side}"),
        "log_every=1".into(),
        "progress_every=1".into(),
        "checkpoint_every=1000".into(),
    ]
    .to_vec()
}

fn config(long_side: u32) -> TrainConfig {
    let mut c = TrainConfig::preset("synthetic_gsd").unwrap();
    c.gsd.backend = BackendKind::Tiny;
    for s in settings(long_side) {
        c.set(&s).unwrap();
    }
    c.iters = ITERS;
    c
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_train_abandon_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn run_info() -> RunInfo {
    RunInfo {
        scene: "synthetic".into(),
        views: "3".into(),
    }
}

/// Everything a checkpoint holds that later steps depend on.
fn assert_same_state(a: &Checkpoint, b: &Checkpoint, what: &str) {
    assert_eq!(a.step, b.step, "{what}: step");
    assert!(a.splats == b.splats, "{what}: parameters differ");
    assert_eq!(
        (a.adam.step, &a.adam.m, &a.adam.v),
        (b.adam.step, &b.adam.m, &b.adam.v),
        "{what}: Adam"
    );
    assert_eq!(a.stats, b.stats, "{what}: densification statistics");
    assert_eq!(a.rng_state, b.rng_state, "{what}: RNG");
    assert_eq!(a.view_queue, b.view_queue, "{what}: view queue");
}

/// In one process: a step given up at its k-th phase boundary leaves the trainer as it was,
/// and the same trainer then trains on exactly as one never interrupted.
#[test]
fn an_abandoned_step_leaves_the_state_untouched() {
    let gpu = common::gpu();
    let cfg = config(16);
    let info = run_info();
    let trainer = || {
        let scene = folder::load_scene(&gpu, &info, &cfg).unwrap();
        let split = folder::split(&scene, &info).unwrap();
        Trainer::new(&gpu, scene, split, cfg.clone()).unwrap()
    };
    let mut straight = trainer();
    for _ in 0..ITERS {
        straight.step(true).unwrap();
    }
    let want = straight.checkpoint(&info);
    let mut t = trainer();
    for _ in 1..GSD_FROM {
        t.step(false).unwrap();
    }
    // at the first boundary, deep inside the step, and once more in the next step
    for k in [0usize, 6, 2] {
        let before = t.checkpoint(&info);
        let seen = Rc::new(Cell::new(0usize));
        let scope = {
            let seen = seen.clone();
            abandon_when(move || {
                seen.set(seen.get() + 1);
                (seen.get() > k).then_some("test")
            })
        };
        let e = t.step(true).unwrap_err();
        drop(scope);
        let a = abandoned(&e).unwrap_or_else(|| panic!("not abandoned: {e:#}"));
        assert_eq!(a.reason, "test");
        assert_eq!(
            seen.get(),
            k + 1,
            "checked at each boundary until it answered"
        );
        assert_same_state(&before, &t.checkpoint(&info), &format!("abandoned at {k}"));
        if k == 6 {
            t.step(true).unwrap();
        }
    }
    while t.step < ITERS {
        t.step(true).unwrap();
    }
    assert_same_state(&want, &t.checkpoint(&info), "after the abandoned steps");
}

fn gsd_train(out: &Path, long_side: u32, extra: &[&str]) -> std::process::Command {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_gsd"));
    cmd.args([
        "train",
        "--scene",
        "synthetic",
        "--views",
        "3",
        "--prior",
        "gsd",
    ]);
    cmd.args(["--backend", "tiny", "--iters", &ITERS.to_string(), "--out"]);
    cmd.arg(out);
    for s in settings(long_side) {
        cmd.args(["--set", &s]);
    }
    cmd.args(extra);
    cmd
}

/// A GSD step made slow on purpose (a large prior image): SIGTERM while it runs gives it up
/// at the next phase boundary, the checkpoint of the step before follows within a second,
/// `gsd train` exits 75, and `--resume` ends bit-identical to a straight run.
#[cfg(unix)]
#[test]
fn sigterm_during_a_gsd_step_checkpoints_the_step_before_and_resumes_bit_identically() {
    use std::io::BufRead;
    use std::time::{Duration, Instant};
    const LONG_SIDE: u32 = 48;
    let straight = tmp("straight");
    let done = gsd_train(&straight, LONG_SIDE, &["--quiet"])
        .output()
        .unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let log = gsd::train::log::read_log(&straight.join("log.jsonl")).unwrap();
    let at = |step: u32| log.iter().find(|r| r.step == step).unwrap().elapsed_s;
    let gsd_step = at(GSD_FROM) - at(GSD_FROM - 1);
    assert!(
        gsd_step > 3.0,
        "the GSD step is too quick to stop in: {gsd_step:.2} s"
    );

    let out = tmp("stopped");
    let mut child = gsd_train(&out, LONG_SIDE, &[])
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(child.stderr.take().unwrap()).lines();
    let mut text = String::new();
    let before = format!("step {}/", GSD_FROM - 1);
    let mut signalled = None;
    for line in lines.by_ref() {
        let line = line.unwrap();
        text += &line;
        text.push('\n');
        if line.starts_with(&before) {
            // the GSD step has begun; well inside it
            std::thread::sleep(Duration::from_millis(500));
            let pid = child.id().to_string();
            let killed = std::process::Command::new("kill")
                .args(["-TERM", &pid])
                .status();
            assert!(killed.unwrap().success(), "kill -TERM {pid}");
            signalled = Some(Instant::now());
            break;
        }
    }
    for line in lines {
        text += &line.unwrap();
        text.push('\n');
    }
    let status = child.wait().unwrap();
    let took = signalled
        .expect("no progress line before the GSD step")
        .elapsed();
    assert_eq!(status.code(), Some(75), "{text}");
    let stop = format!("stopped by SIGTERM after step {}, ", GSD_FROM - 1);
    assert!(text.contains(&stop), "{text}");
    let note = text
        .lines()
        .find(|l| l.starts_with(&format!("SIGTERM: step {GSD_FROM} abandoned at the ")))
        .unwrap_or_else(|| panic!("the step was not abandoned: {text}"));
    let secs: f64 = note
        .rsplit(" written ")
        .next()
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{note}"));
    assert!(
        secs < 1.0,
        "checkpoint {secs} s after the phase boundary: {note}"
    );
    assert!(
        took.as_secs_f64() < gsd_step,
        "stopped {took:?} after the signal; a whole GSD step takes {gsd_step:.2} s: {text}"
    );
    // nothing of the abandoned step: its checkpoint is the last finished step's, its log ends there
    let ckpts = checkpoint::latest(&out).unwrap().unwrap();
    assert_eq!(ckpts, checkpoint::checkpoint_path(&out, GSD_FROM - 1));
    let stopped_log = gsd::train::log::read_log(&out.join("log.jsonl")).unwrap();
    assert_eq!(stopped_log.last().map(|r| r.step), Some(GSD_FROM - 1));

    let resumed = gsd_train(&out, LONG_SIDE, &["--resume", "--quiet"])
        .output()
        .unwrap();
    assert!(
        resumed.status.success(),
        "{}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    let (pa, pb) = (
        checkpoint::checkpoint_path(&straight, ITERS),
        checkpoint::checkpoint_path(&out, ITERS),
    );
    let (a, b) = (
        checkpoint::load(&pa).unwrap(),
        checkpoint::load(&pb).unwrap(),
    );
    assert_same_state(&a, &b, "resumed against straight");
    assert_eq!(std::fs::read(&pa).unwrap(), std::fs::read(&pb).unwrap());
}
