//! The built-in synthetic scene: deterministic, fast, forward-facing, with known depth.

mod common;

use gsd::scene::{self, make_split, synthetic, ViewCount};

#[test]
fn synthetic_scene_is_deterministic_and_complete() {
    let gpu = common::gpu();
    let t = std::time::Instant::now();
    let a = synthetic::build(&gpu, 0).unwrap();
    let secs = t.elapsed().as_secs_f64();
    assert!(secs < 20.0, "synthetic scene took {secs:.1} s");
    let b = synthetic::build(&gpu, 0).unwrap();
    assert_eq!(a, b, "same seed, same scene");
    let c = synthetic::build(&gpu, 1).unwrap();
    assert_ne!(a.views[0].image, c.views[0].image, "the seed matters");
    assert_eq!(a.views.len(), synthetic::COLS * synthetic::ROWS);
    for v in &a.views {
        assert_eq!((v.camera.width, v.camera.height), (256, 192));
        let mean = v.image.iter().sum::<f32>() / v.image.len() as f32;
        assert!(mean > 0.1 && mean < 0.9, "view {} mean {mean}", v.id);
    }
    let split = make_split(&a, ViewCount::Few(3)).unwrap();
    assert_eq!(split.test, vec![0, 8, 16]);
    assert_eq!(split.train.len(), 3);
    assert!(split.train.iter().all(|i| i % 8 != 0));
    let pts = a.points.as_ref().unwrap();
    assert!(pts.positions.len() > 500);
    assert!(scene::camera_extent(&a, &split.train) > 0.1);
}

/// PSNR of `a` against `b` (both in [0, 1]).
fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let mse = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    -10.0 * mse.log10()
}

#[test]
fn a_lower_resolution_is_the_same_scene_smaller() {
    let gpu = common::gpu();
    let full = synthetic::build(&gpu, 0).unwrap();
    let half = synthetic::build_at(&gpu, 0, 2).unwrap();
    let (w, h) = (128usize, 96usize);
    for (f, v) in full.views.iter().zip(&half.views).step_by(5) {
        assert_eq!((v.camera.width, v.camera.height), (128, 96));
        // a 2×2 box filter of the full-size image: intrinsics scaled with the size keep
        // every edge in place: ~39 dB; half a pixel off in cx gives ~31
        let mut down = vec![0f32; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let at =
                        |dy: usize, dx: usize| f.image[((2 * y + dy) * 2 * w + 2 * x + dx) * 3 + c];
                    down[(y * w + x) * 3 + c] = 0.25 * (at(0, 0) + at(0, 1) + at(1, 0) + at(1, 1));
                }
            }
        }
        let p = psnr(&v.image, &down);
        assert!(
            p > 35.0,
            "view {}: {p:.1} dB against the downsampled full size",
            v.id
        );
    }
    let e = format!("{:#}", synthetic::build_at(&gpu, 0, 3).unwrap_err());
    assert!(e.contains("synthetic") && e.contains("resolution 3"), "{e}");
}

#[test]
fn ground_truth_depth_is_within_bounds() {
    let gpu = common::gpu();
    let cam = synthetic::cameras()[5];
    let depth = synthetic::render_depth(&gpu, 0, &cam).unwrap();
    assert_eq!(depth.len(), 256 * 192);
    let [near, far] = synthetic::BOUNDS;
    let hit: Vec<f32> = depth.iter().copied().filter(|&z| z > 0.0).collect();
    assert!(
        hit.len() > depth.len() * 9 / 10,
        "the backdrop fills the view"
    );
    let (lo, hi) = hit
        .iter()
        .fold((f32::MAX, 0.0f32), |(a, b), &z| (a.min(z), b.max(z)));
    assert!(
        lo > near && hi < far,
        "depth {lo}..{hi} outside bounds {near}..{far}"
    );
    // Objects in front of the backdrop (z = 5) show as nearer depth somewhere.
    assert!(hit.iter().any(|&z| z < 4.0));
}

#[test]
fn extent_scale_multiplies_the_camera_extent() {
    use gsd::train::checkpoint::RunInfo;
    use gsd::train::config::TrainConfig;
    use gsd::train::folder;
    use gsd::train::trainer::Trainer;
    let gpu = common::gpu();
    let run = RunInfo {
        scene: "synthetic".into(),
        views: "3".into(),
    };
    let extent = |scale: f32| {
        let mut cfg = TrainConfig::preset("synthetic").unwrap();
        cfg.extent_scale = scale;
        let scene = folder::load_scene(&gpu, &run, &cfg).unwrap();
        let split = folder::split(&scene, &run).unwrap();
        let cams = scene::camera_extent(&scene, &split.train);
        (Trainer::new(&gpu, scene, split, cfg).unwrap().extent, cams)
    };
    let (one, cams) = extent(1.0);
    assert_eq!(one, cams);
    let (three, _) = extent(3.0);
    assert!(
        (three - 3.0 * cams).abs() <= 1e-6 * cams,
        "{three} vs 3 × {cams}"
    );
    let mut bad = TrainConfig::preset("synthetic").unwrap();
    for v in [0.0, -1.0, f32::NAN] {
        bad.extent_scale = v;
        let e = format!("{:#}", bad.validate().unwrap_err());
        assert!(e.contains("extent_scale"), "{v}: {e}");
    }
}

/// PSNR of two RGB images.
fn psnr_rgb(a: &[f32], b: &[f32]) -> f64 {
    let se: f64 = a.iter().zip(b).map(|(p, q)| ((p - q) as f64).powi(2)).sum();
    -10.0 * (se / a.len() as f64).log10()
}

/// The ground truth must be recoverable: a model a hair away from it renders nearly the same
/// images. A flat, overlapping backdrop failed this (28 dB in the central views: its colour at
/// cell edges was decided by the sort order of coplanar splats, which follows the camera).
#[test]
fn ground_truth_is_robust_to_tiny_depth_changes() {
    let gpu = common::gpu();
    let gt = synthetic::ground_truth(0);
    let mut moved = gt.clone();
    let mut rng = gsd::rng::Rng::new(7);
    for i in 0..synthetic::BACKDROP_GAUSSIANS {
        moved.means[3 * i + 2] += 0.005 * (2.0 * rng.uniform() - 1.0);
    }
    let (want, got) = (
        synthetic::render_rig(&gpu, &gt).unwrap(),
        synthetic::render_rig(&gpu, &moved).unwrap(),
    );
    let psnr: Vec<f64> = want.iter().zip(&got).map(|(a, b)| psnr_rgb(a, b)).collect();
    println!("PSNR per rig view after ±0.005 in depth: {psnr:.1?}");
    assert_eq!(psnr.len(), synthetic::COLS * synthetic::ROWS);
    for (view, p) in psnr.iter().enumerate() {
        assert!(*p > 45.0, "view {view}: {p:.1} dB");
    }
}
