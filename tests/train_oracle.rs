//! The GSD loop end to end, judged by what it does to a scene: with the oracle prior (a video
//! model that has seen the synthetic scene's ground truth) a few-shot run beats the same run
//! without a prior on the test views, and the same run with the update reversed does worse,
//! so the test can fail. The split: the synthetic scene's 2 views at half size (128×96) from
//! random initial points (the `synthetic_oracle` preset's `init`; with the scene's own points
//! the geometry is given and a prior has little to add), 400 steps, GSD from step 50 on every
//! step with 3 trajectory frames (4 gain the same and cost a quarter more). docs/gsd_oracle.md
//! has the sweep behind the settings and the runs on every view. Measured on lavapipe: none
//! 20.56 dB, oracle 23.24 (+2.68), reversed 6.20; every view 24.30 (3.7 dB above none).

mod common;

use gsd::eval::metrics::{read_metrics, Metrics};
use std::path::{Path, PathBuf};
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_train_oracle_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Trains (the common flags plus `extra`) and evaluates; the mean PSNR of the test views and
/// of the train views.
fn train_and_eval(out: &Path, extra: &[&str]) -> (f64, f64) {
    let bin = env!("CARGO_BIN_EXE_gsd");
    let o = Command::new(bin)
        .args(["train", "--scene", "synthetic", "--views", VIEWS, "--quiet"])
        .args([
            "--iters",
            ITERS,
            "--set",
            "init=random",
            "--set",
            "resolution=2",
        ])
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let eval = |extra: &[&str]| {
        let o = Command::new(bin)
            .args(["eval", "--run"])
            .arg(out)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    eval(&["--train-views"]);
    let train: Metrics =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics_train.json")).unwrap())
            .unwrap();
    eval(&[]);
    (read_metrics(out).unwrap().psnr, train.psnr)
}

const VIEWS: &str = "2";
const ITERS: &str = "400";

#[test]
fn the_oracle_prior_improves_a_few_shot_scene_and_its_reverse_does_not() {
    let (none, oracle, reverse) = (tmp("none"), tmp("oracle"), tmp("reverse"));
    let (p_none, t_none) = train_and_eval(&none, &[]);
    let gsd = [
        "--config",
        "synthetic_oracle",
        "--prior",
        "gsd",
        "--set",
        "gsd.frames=3",
    ];
    let (p_oracle, t_oracle) = train_and_eval(&oracle, &gsd);
    let mut rev = gsd.to_vec();
    rev.extend(["--set", "gsd.update.reverse=true"]);
    let (p_reverse, _) = train_and_eval(&reverse, &rev);
    eprintln!(
        "test PSNR: none {p_none:.3}, oracle {p_oracle:.3}, reversed {p_reverse:.3}; \
         train views: none {t_none:.3}, oracle {t_oracle:.3}"
    );
    assert!(
        p_oracle >= p_none + 1.0,
        "the oracle prior gained {:.3} dB (at least 1 expected)",
        p_oracle - p_none
    );
    assert!(
        t_oracle >= t_none - 0.5,
        "the oracle prior cost the train views {:.3} dB",
        t_none - t_oracle
    );
    assert!(
        p_reverse < p_none - 3.0,
        "the reversed update did not hurt: {p_reverse:.3} vs {p_none:.3}"
    );
    // the log carries the magnitudes that calibrate λ_GSD
    let log = gsd::train::log::read_log(&oracle.join("log.jsonl")).unwrap();
    let g = log
        .iter()
        .filter_map(|r| r.gsd.as_ref())
        .next_back()
        .expect("GSD steps in the log");
    assert!(g.sds_norm > 0.0 && g.grad_means_gsd > 0.0 && g.grad_means_rest > 0.0);
    for d in [none, oracle, reverse] {
        std::fs::remove_dir_all(d).ok();
    }
}
