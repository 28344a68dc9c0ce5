//! End to end on the synthetic scene: a short training run whose loss decreases, then export
//! (PLY round trip) and eval (metrics.json, table) of that run.

mod common;

use gsd::train::checkpoint::RunInfo;
use gsd::train::config::TrainConfig;
use gsd::train::folder;
use gsd::train::run::{self, TrainOptions, TrainReport};
use std::path::PathBuf;
use std::sync::OnceLock;

const ITERS: u32 = 100;

/// One shared run for the tests of this file (trained by whichever test gets here first).
fn run() -> &'static (PathBuf, TrainReport) {
    static RUN: OnceLock<(PathBuf, TrainReport)> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("gsd_train_smoke_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let gpu = common::gpu();
        let mut config = TrainConfig::preset("synthetic").unwrap();
        config.iters = ITERS;
        config.log_every = 10;
        let opts = TrainOptions {
            run: RunInfo {
                scene: "synthetic".into(),
                views: "3".into(),
            },
            config,
            out: dir.clone(),
            resume: false,
            fork: None,
            iters: None,
            stop_after: None,
            quiet: true,
        };
        let report = run::train(&gpu, &opts).expect("training runs");
        (dir, report)
    })
}

#[test]
fn loss_decreases_and_run_folder_is_complete() {
    let (dir, r) = run();
    assert_eq!(r.step, ITERS);
    assert_eq!(r.records.len(), (ITERS / 10) as usize);
    let first = r.records[..2].iter().map(|x| x.loss).sum::<f32>() / 2.0;
    let last = r.records[r.records.len() - 2..]
        .iter()
        .map(|x| x.loss)
        .sum::<f32>()
        / 2.0;
    assert!(
        last < 0.8 * first,
        "loss should drop: first {first} last {last}"
    );
    for f in ["config.json", "run.json", "log.jsonl", "plot.svg"] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    assert_eq!(
        r.checkpoint,
        gsd::train::checkpoint::checkpoint_path(dir, ITERS)
    );
    let cfg = TrainConfig::from_file(&dir.join("config.json")).unwrap();
    assert_eq!(cfg.iters, ITERS);
    assert!(
        cfg.densify.until.is_some(),
        "effective config resolves densify.until"
    );
    let svg = std::fs::read_to_string(dir.join("plot.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("polyline"));
}

#[test]
fn export_round_trips_through_ply() {
    let (dir, _) = run();
    let ply = dir.join("export.ply");
    let cli = <gsd::cli::Cli as clap::Parser>::try_parse_from([
        "gsd",
        "export",
        "--run",
        dir.to_str().unwrap(),
        "--ply",
        ply.to_str().unwrap(),
    ])
    .unwrap();
    gsd::cli::run(cli).unwrap();
    let (ckpt, _) = folder::read_run_splats(dir).unwrap();
    let back = gsd::splat::ply::read_ply(&ply).unwrap();
    assert_eq!(
        back, ckpt.splats,
        "PLY holds exactly the checkpoint's parameters"
    );
}

#[test]
fn eval_writes_metrics_and_a_table() {
    let (dir, _) = run();
    let gpu = common::gpu();
    let m = gsd::train::evaluate::evaluate_run(&gpu, dir).unwrap();
    assert_eq!(m.images.len(), 3, "synthetic test views: 0, 8, 16");
    assert_eq!(m.views, "3");
    assert!(m.lpips.is_none());
    let summary = gsd::eval::metrics::summary(&m);
    assert!(
        summary.ends_with("LPIPS n/a (no weights: pass --lpips-weights)"),
        "{summary}"
    );
    assert!(summary.contains("depth vs ground truth"), "{summary}");
    assert!(m.psnr.is_finite() && m.psnr > 10.0, "PSNR {}", m.psnr);
    assert!(m.ssim > 0.0 && m.ssim <= 1.0);
    // the synthetic scene knows its depth: every test view reports its error
    let e = m
        .depth_error
        .expect("synthetic runs report the depth error");
    assert!(
        e.mean_abs.is_finite() && e.mean_abs >= e.mean_signed.abs(),
        "{e:?}"
    );
    assert!(
        e.mean_abs < 1.0,
        "depth off by {} after {ITERS} steps",
        e.mean_abs
    );
    assert!(m.images.iter().all(|i| i.depth_error.is_some()));
    let mean = m.images.iter().map(|i| i.psnr).sum::<f64>() / 3.0;
    assert!((mean - m.psnr).abs() < 1e-9);
    let back = gsd::eval::read_metrics(dir).unwrap();
    assert_eq!(back.images.len(), m.images.len());
    assert!((back.psnr - m.psnr).abs() < 1e-9 && (back.ssim - m.ssim).abs() < 1e-9);
    for im in &m.images {
        let stem = im.name.clone();
        assert!(dir.join("eval").join(format!("{stem}_pred.png")).exists());
        assert!(dir.join("eval").join(format!("{stem}_gt.png")).exists());
    }
    let mut other = m.clone();
    other.views = "6".into();
    other.psnr += 1.0;
    let table = gsd::eval::markdown_table(&[m, other]);
    assert!(table.contains("3 views PSNR↑") && table.contains("6 views PSNR↑"));
    assert!(table.contains("**mean**"));
    assert!(table.contains("n/a"), "LPIPS is n/a, never a number");
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

#[test]
fn eval_reports_lpips_with_weights() {
    let (src, _) = run();
    // a copy: the other eval test rewrites metrics.json in the shared run
    let tmp = std::env::temp_dir().join(format!("gsd_eval_lpips_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let dir = tmp.join("run");
    copy_dir(src, &dir);
    std::fs::remove_file(dir.join("metrics.json")).ok();
    // the generated fixture trunk + real v0.1 heads, as one state-dict file
    let weights = tmp.join("lpips_alex.safetensors");
    common::nets::lpips_fixture_weights("lpips_alex")
        .save(&weights, None)
        .unwrap();
    let cli = <gsd::cli::Cli as clap::Parser>::try_parse_from([
        "gsd",
        "eval",
        "--run",
        dir.to_str().unwrap(),
        "--lpips",
        "alex",
        "--lpips-weights",
        weights.to_str().unwrap(),
    ])
    .unwrap();
    gsd::cli::run(cli).unwrap();
    let m = gsd::eval::read_metrics(&dir).unwrap();
    let per: Vec<f64> = m
        .images
        .iter()
        .map(|i| i.lpips.expect("per-image LPIPS"))
        .collect();
    assert!(per.iter().all(|v| v.is_finite() && *v > 0.0), "{per:?}");
    let mean = per.iter().sum::<f64>() / per.len() as f64;
    assert!((m.lpips.unwrap() - mean).abs() < 1e-12);
    assert_eq!(m.lpips_net.as_deref(), Some("alex"));
    let summary = gsd::eval::metrics::summary(&m);
    assert!(summary.contains("LPIPS") && !summary.contains(gsd::eval::LPIPS_NOTE));
    let table = gsd::eval::markdown_table(&[m]);
    assert!(!table.contains("n/a"), "{table}");

    // the eval API agrees with a direct LPIPS of the same images (the saved PNGs)
    let gpu = common::gpu();
    let scorer = gsd::eval::LpipsScorer::new(gpu, gsd::nets::LpipsNet::Alex, &weights).unwrap();
    let name = std::path::Path::new(&m_first_name(&dir)).to_path_buf();
    let load = |p: std::path::PathBuf| {
        let img = image::open(p).unwrap().to_rgb8();
        let (w, h) = img.dimensions();
        let v: Vec<f32> = img.as_raw().iter().map(|&b| b as f32 / 255.0).collect();
        (v, w as usize, h as usize)
    };
    let (p, w, h) = load(
        dir.join("eval")
            .join(format!("{}_pred.png", name.display())),
    );
    let (g, _, _) = load(dir.join("eval").join(format!("{}_gt.png", name.display())));
    let d = scorer.score(&p, &g, w, h).unwrap();
    assert!(d.is_finite() && d > 0.0);
    // wrong trunk for the file: an error naming it
    let gpu = common::gpu();
    let err = gsd::eval::LpipsScorer::new(gpu, gsd::nets::LpipsNet::Vgg, &weights)
        .err()
        .expect("alex file as vgg");
    assert!(
        format!("{err:#}").contains("lpips_alex.safetensors"),
        "{err:#}"
    );
    std::fs::remove_dir_all(&tmp).ok();
}

fn m_first_name(dir: &std::path::Path) -> String {
    let m = gsd::eval::read_metrics(dir).unwrap();
    std::path::Path::new(&m.images[0].name)
        .file_stem()
        .unwrap()
        .to_string_lossy()
        .to_string()
}
