//! The built binary end to end: `gsd render --run R --path views` writes maps that
//! `gsd train --mono-depth DIR` takes; the run keeps its own copy, so `--resume` needs no DIR;
//! bad input and `--prior gsd` fail with clear messages.

mod common;

use gsd::scene::npy::read_npy;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn gsd(args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_gsd"))
        .args(args)
        .output()
        .expect("running gsd");
    eprintln!(
        "gsd {}: {}\n{}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn ok(args: &[&str]) -> Output {
    let out = gsd(args);
    assert!(out.status.success(), "gsd {} failed", args.join(" "));
    out
}

fn stderr_of_failure(args: &[&str]) -> String {
    let out = gsd(args);
    assert!(!out.status.success(), "gsd {} should fail", args.join(" "));
    String::from_utf8_lossy(&out.stderr).to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn rendered_views_round_trip_as_mono_depth_and_resume_without_them() {
    let base = std::env::temp_dir().join(format!("gsd_cli_mono_depth_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let (dense, views, run) = (base.join("dense"), base.join("views"), base.join("run"));
    let train = ["train", "--scene", "synthetic", "--quiet"];
    ok(&[&train[..], &["--iters", "6", "--out", s(&dense)]].concat());
    ok(&[
        "render",
        "--run",
        s(&dense),
        "--path",
        "views",
        "--out",
        s(&views),
    ]);
    // every camera of the scene, train and test: 24 synthetic views
    for i in 0..24 {
        let a = read_npy(&views.join(format!("synthetic_{i:02}.npy"))).unwrap();
        assert_eq!(a.shape, [192, 256]);
        assert!(a.data.iter().all(|v| v.is_finite() && *v >= 0.0));
        assert!(a.data.iter().any(|&v| v > 2.0), "view {i}: no depth");
        assert!(views.join(format!("synthetic_{i:02}.png")).is_file());
    }

    let mono = [
        "--mono-depth",
        s(&views),
        "--set",
        "depth.mono=as_given",
        "--set",
        "log_every=1",
    ];
    let first = [
        &train[..],
        &["--iters", "8", "--stop-after", "4", "--out", s(&run)],
        &mono,
    ]
    .concat();
    ok(&first);
    let cached: Vec<PathBuf> = std::fs::read_dir(run.join("mono_depth"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(cached.len(), 3, "one map per train view: {cached:?}");
    let cfg = gsd::train::config::TrainConfig::from_file(&run.join("config.json")).unwrap();
    assert_eq!(cfg.depth.weight, gsd::cli::MONO_DEPTH_WEIGHT);
    let recorded = PathBuf::from(cfg.depth.maps.as_deref().unwrap());
    assert_eq!(recorded, std::fs::canonicalize(&views).unwrap());

    std::fs::remove_dir_all(&views).unwrap();
    ok(&[&train[..], &["--out", s(&run), "--resume"]].concat());
    let log = gsd::train::log::read_log(&run.join("log.jsonl")).unwrap();
    assert_eq!(log.len(), 8);
    assert!(log.iter().all(|r| r.depth_loss.is_some()), "{log:?}");

    // a folder without the train views' maps
    let empty = base.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = stderr_of_failure(
        &[
            &train[..],
            &[
                "--iters",
                "2",
                "--out",
                s(&base.join("x")),
                "--mono-depth",
                s(&empty),
            ],
        ]
        .concat(),
    );
    assert!(
        e.contains(s(&empty)) && e.contains("synthetic_") && e.contains(".npy"),
        "{e}"
    );
    // --prior gsd without its networks fails naming the missing one
    let e =
        stderr_of_failure(&[&train[..], &["--prior", "gsd", "--svd", "/nonexistent/svd"]].concat());
    assert!(e.contains("/nonexistent/svd"), "{e}");
    let _ = std::fs::remove_dir_all(&base);
}

/// `--mono-depth dpt:MODEL` estimates the train views' maps with DPT (the tiny fixture model
/// here) into RUN/mono_depth at the train resolution, and trains with the depth loss on.
#[test]
fn dpt_estimates_the_maps_of_a_run() {
    let base = std::env::temp_dir().join(format!("gsd_cli_mono_dpt_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let run = base.join("run");
    let model = common::fixture("nn/dpt_hybrid");
    let spec = format!("dpt:{}", s(&model));
    ok(&[
        "train",
        "--scene",
        "synthetic",
        "--views",
        "3",
        "--quiet",
        "--iters",
        "4",
        "--mono-depth",
        &spec,
        "--set",
        "depth.dpt_size=64",
        "--out",
        s(&run),
    ]);
    let maps: Vec<PathBuf> = std::fs::read_dir(run.join("mono_depth"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(maps.len(), 3, "{maps:?}");
    for m in &maps {
        let a = read_npy(m).unwrap();
        assert_eq!(a.shape, [192, 256], "{}", m.display());
        assert!(a.data.iter().all(|v| v.is_finite()));
        let (lo, hi) = a
            .data
            .iter()
            .fold((f64::MAX, f64::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        assert!(hi > lo, "{}: a constant map", m.display());
    }
    let cfg = std::fs::read_to_string(run.join("config.json")).unwrap();
    assert!(cfg.contains(&spec), "config.json records the source");
    assert!(cfg.contains("\"weight\": 0.05"), "the depth loss is on");
    // a missing model is a clear error naming it
    let err = stderr_of_failure(&[
        "train",
        "--scene",
        "synthetic",
        "--quiet",
        "--iters",
        "2",
        "--mono-depth",
        "dpt:/nonexistent/dpt-model",
        "--out",
        s(&base.join("bad")),
    ]);
    assert!(err.contains("/nonexistent/dpt-model"), "{err}");
    let _ = std::fs::remove_dir_all(&base);
}
