//! The built-in synthetic scene: deterministic, fast, forward-facing, with known depth.

use gsd::gpu::Gpu;
use gsd::scene::{self, make_split, synthetic, ViewCount};

#[test]
fn synthetic_scene_is_deterministic_and_complete() {
    let gpu = Gpu::new(None).unwrap();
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

#[test]
fn ground_truth_depth_is_within_bounds() {
    let gpu = Gpu::new(None).unwrap();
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
