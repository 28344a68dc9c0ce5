//! Camera paths (spiral, trajectory) and `gsd render --run` on a hand-made run folder.

use clap::Parser;
use gsd::render::path;
use gsd::scene::synthetic;
use gsd::train::checkpoint::{self, Checkpoint, RunInfo};
use gsd::train::config::TrainConfig;

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f32>().sqrt()
}

#[test]
fn spiral_circles_the_average_pose_and_looks_at_the_focus() {
    let cams = synthetic::cameras();
    let frames = path::spiral(&cams, 30, Some(synthetic::BOUNDS), 4.0);
    assert_eq!(frames.len(), 30);
    for f in &frames {
        f.validate().unwrap();
        assert_eq!((f.width, f.height), (cams[0].width, cams[0].height));
        let c = f.center();
        assert!(
            c[0].abs() <= 0.6 && c[1].abs() <= 0.4,
            "centre {c:?} outside the rig"
        );
        // Forward axis (third row) points into the scene (+z).
        assert!(f.world_to_camera[2][2] > 0.9);
    }
    assert!(
        dist(frames[0].center(), frames[7].center()) > 0.05,
        "the path moves"
    );
}

#[test]
fn trajectory_passes_through_the_key_cameras() {
    let cams = synthetic::cameras();
    let frames = path::trajectory(&cams[..3], 5);
    assert_eq!(frames.len(), 5);
    assert!(dist(frames[0].center(), cams[0].center()) < 1e-5);
    assert!(dist(frames[2].center(), cams[1].center()) < 1e-5);
    assert!(dist(frames[4].center(), cams[2].center()) < 1e-5);
    for (i, j) in [(0, 0), (2, 1), (4, 2)] {
        for r in 0..3 {
            for c in 0..3 {
                let d = frames[i].world_to_camera[r][c] - cams[j].world_to_camera[r][c];
                assert!(d.abs() < 1e-4, "rotation of frame {i}");
            }
        }
    }
}

#[test]
fn render_run_writes_frames_and_an_animation() {
    let dir = std::env::temp_dir().join(format!("gsd_render_path_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let gt = synthetic::ground_truth(0);
    let mut config = TrainConfig::preset("synthetic").unwrap();
    config.sh_degree = 0;
    let run = RunInfo {
        scene: "synthetic".into(),
        views: "3".into(),
    };
    let zeros = gsd::splat::Splats {
        means: vec![0.0; gt.means.len()],
        log_scales: vec![0.0; gt.log_scales.len()],
        quats: vec![0.0; gt.quats.len()],
        opacities: vec![0.0; gt.opacities.len()],
        sh: vec![0.0; gt.sh.len()],
        sh_degree: 0,
    };
    let ckpt = Checkpoint {
        step: 1,
        stats: vec![0.0; 3 * gt.len()],
        splats: gt,
        adam: gsd::train::adam::AdamState {
            step: 1,
            m: zeros.clone(),
            v: zeros,
        },
        rng_state: 0,
        view_queue: vec![],
        run: run.clone(),
        config: config.clone(),
    };
    checkpoint::save(&checkpoint::checkpoint_path(&dir, 1), &ckpt).unwrap();
    gsd::train::folder::write_json(&dir.join("run.json"), &run).unwrap();
    gsd::train::folder::write_json(&dir.join("config.json"), &config).unwrap();
    let out = dir.join("frames");
    for path in ["spiral", "trajectory"] {
        let _ = std::fs::remove_dir_all(&out);
        let cli = gsd::cli::Cli::try_parse_from([
            "gsd",
            "render",
            "--run",
            dir.to_str().unwrap(),
            "--path",
            path,
            "--frames",
            "4",
            "--out",
            out.to_str().unwrap(),
        ])
        .unwrap();
        gsd::cli::run(cli).unwrap();
        for i in 0..4 {
            assert!(
                out.join(format!("frame_{i:04}.png")).exists(),
                "{path} frame {i}"
            );
        }
        assert!(
            out.join("path.gif").exists() || out.join("path.mp4").exists(),
            "{path}: no animation"
        );
    }
    let bad = gsd::cli::Cli::try_parse_from([
        "gsd",
        "render",
        "--run",
        dir.to_str().unwrap(),
        "--path",
        "zigzag",
    ])
    .unwrap();
    let e = format!("{:#}", gsd::cli::run(bad).unwrap_err());
    assert!(e.contains("zigzag"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
