//! `gsd train --fork CKPT`: a GSD run started from a prior-free run's checkpoint before the
//! prior's `from_step` (the prior acts from that step on) ends bit-identical to the same GSD run trained straight through, its
//! log holds the forked run's lines before the fork, and a fork that cannot be the same run
//! (another seed, a step past the schedule, `--resume`) is refused, leaving no folder.

mod common;

use gsd::train::checkpoint::load;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_train_fork_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The oracle GSD run of the synthetic scene at half size, the prior from step 21 of 30.
const GSD: [&str; 14] = [
    "--config",
    "synthetic_oracle",
    "--set",
    "resolution=2",
    "--set",
    "gsd.frames=3",
    "--set",
    "gsd.from_step=21",
    "--iters",
    "30",
    "--views",
    "2",
    "--scene",
    "synthetic",
];

fn gsd(args: &[&str], out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gsd"))
        .arg("train")
        .args(args)
        .args(["--quiet", "--out"])
        .arg(out)
        .output()
        .unwrap()
}

fn ok(o: Output) {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The same config with the prior off, stopped before the prior would start: its checkpoint.
fn prior_free_to_step_20(out: &Path) -> PathBuf {
    let off = [
        &GSD[..],
        &["--set", "gsd.enabled=false", "--stop-after", "20"],
    ]
    .concat();
    ok(gsd(&off, out));
    out.join("ckpt_000020.safetensors")
}

#[test]
fn a_gsd_run_forked_before_from_step_equals_the_straight_run() {
    let (straight, none, forked) = (tmp("straight"), tmp("none"), tmp("forked"));
    ok(gsd(&[&GSD[..], &["--prior", "gsd"]].concat(), &straight));
    let ckpt = prior_free_to_step_20(&none);
    let fork = [
        &GSD[..],
        &["--prior", "gsd", "--fork", ckpt.to_str().unwrap()],
    ]
    .concat();
    ok(gsd(&fork, &forked));
    let (a, b) = (
        load(&straight.join("ckpt_000030.safetensors")).unwrap(),
        load(&forked.join("ckpt_000030.safetensors")).unwrap(),
    );
    assert!(a.splats == b.splats, "the forked run's Gaussians differ");
    assert!(a.adam == b.adam && a.stats == b.stats);
    assert_eq!((a.rng_state, &a.view_queue), (b.rng_state, &b.view_queue));
    assert_eq!(a.config, b.config);
    // the log: the prior-free run's lines to step 20, then the fork's own
    let log = gsd::train::log::read_log(&forked.join("log.jsonl")).unwrap();
    let straight_log = gsd::train::log::read_log(&straight.join("log.jsonl")).unwrap();
    let steps = |l: &[gsd::train::log::LogRecord]| l.iter().map(|r| r.step).collect::<Vec<_>>();
    assert_eq!(steps(&log), steps(&straight_log));
    assert!(log.iter().all(|r| (r.step > 20) == r.gsd.is_some()));
    for d in [straight, none, forked] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn a_fork_that_cannot_be_the_same_run_is_refused_and_leaves_nothing() {
    let none = tmp("src");
    let ckpt = prior_free_to_step_20(&none);
    let ckpt = ckpt.to_str().unwrap();
    // the same schedule cut to the checkpoint's step
    let mut short = GSD.to_vec();
    assert_eq!(short[8], "--iters");
    short[9] = "20";
    for (base, extra, says) in [
        (GSD.to_vec(), vec!["--seed", "5"], "seed"),
        (
            short,
            vec!["--set", "gsd.enabled=false"],
            "not before the end",
        ),
        (GSD.to_vec(), vec!["--resume"], "--resume"),
    ] {
        let out = tmp("refused");
        let args = [&base[..], &["--fork", ckpt], &extra[..]].concat();
        let o = gsd(&args, &out);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(says), "{extra:?}: {e}");
        assert!(!out.exists(), "{extra:?} left {}", out.display());
    }
    std::fs::remove_dir_all(none).ok();
}
