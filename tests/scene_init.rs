//! Initial Gaussians, nearest-neighbour scales, PLY points, random points
//! in the train frusta, and the in-memory (synthetic) scene.

mod common;

use gsd::render::camera::Camera;
use gsd::scene::init::{self, mean_sq_dist_3nn, read_points_ply, write_points_ply, SH_C0};
use gsd::scene::{
    self, describe, init_splats, initial_points, make_split, InitPoints, PointCloud, Scene,
    SceneFormat, Subset, View, ViewCount,
};
use std::path::PathBuf;

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_test_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut rng = init::Rng::new(seed);
    (0..n)
        .map(|i| {
            // Clustered plus a few far outliers, like real SfM points.
            let s = if i % 50 == 0 { 100.0 } else { 1.0 };
            [0, 1, 2].map(|_| (rng.uniform() - 0.5) * s)
        })
        .collect()
}

#[test]
fn knn_matches_brute_force() {
    let pts = cloud(700, 3);
    let fast = mean_sq_dist_3nn(&pts);
    for (i, p) in pts.iter().enumerate() {
        let mut d: Vec<f32> = pts
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, q)| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum())
            .collect();
        d.sort_by(f32::total_cmp);
        let want = (d[0] + d[1] + d[2]) / 3.0;
        assert!(
            (fast[i] - want).abs() <= 1e-5 * want.max(1e-6),
            "{i}: {} vs {want}",
            fast[i]
        );
    }
}

#[test]
fn knn_is_fast_on_many_points() {
    let pts = cloud(200_000, 5);
    let t = std::time::Instant::now();
    let d = mean_sq_dist_3nn(&pts);
    assert_eq!(d.len(), pts.len());
    assert!(t.elapsed().as_secs_f32() < 10.0, "{:?}", t.elapsed());
}

#[test]
fn init_splats_follows_3dgs() {
    let pts = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 2.0, 0.0],
        [0.0, 0.0, 3.0],
        [0.0, 0.0, 0.0],
    ];
    let cols = [[1.0, 0.5, 0.0]; 5];
    let s = init_splats(&pts, &cols, 3);
    s.validate().unwrap();
    assert_eq!(s.len(), 5);
    // Point 1: neighbours at squared distances 1 (twice: 0 and 4) and 5.
    let want = (0.5f32 * ((1.0 + 1.0 + 5.0) / 3.0f32).ln()).max(0.5 * 1e-7f32.ln());
    assert!((s.log_scales[3] - want).abs() < 1e-5);
    assert_eq!(s.log_scales[3], s.log_scales[5]);
    // Points 0 and 4 coincide: clamped, finite.
    assert!(s.log_scales.iter().all(|v| v.is_finite()));
    assert_eq!(&s.quats[..4], &[1.0, 0.0, 0.0, 0.0]);
    assert!((1.0 / (1.0 + (-s.opacities[0]).exp()) - 0.1).abs() < 1e-6);
    let k = 16;
    assert!((s.sh[0] - 0.5 / SH_C0).abs() < 1e-5 && s.sh[1] == 0.0);
    assert!((s.sh[2] + 0.5 / SH_C0).abs() < 1e-5);
    assert!(s.sh[3..k * 3].iter().all(|&v| v == 0.0));
    assert_eq!(init_splats(&[], &[], 0).len(), 0);
    assert_eq!(init_splats(&pts[..1], &cols[..1], 0).log_scales[0], 0.0);
}

#[test]
fn ply_round_trip() {
    let dir = tempdir("init_ply");
    let pc = PointCloud {
        positions: vec![[1.0, 2.5, -3.0], [0.0, 0.0, 1e-3]],
        colors: vec![[1.0, 0.0, 0.5], [0.2, 0.4, 0.6]],
    };
    let p = dir.join("p.ply");
    write_points_ply(&p, &pc).unwrap();
    let back = read_points_ply(&p).unwrap();
    assert_eq!(back.positions, pc.positions);
    assert!((back.colors[0][2] - 128.0 / 255.0).abs() < 1e-6);
}

/// Two cameras side by side looking down +z (world = camera axes).
fn synthetic_scene() -> Scene {
    let views = (0..9)
        .map(|i| {
            let mut m = [[0.0f32; 4]; 4];
            for (k, row) in m.iter_mut().enumerate() {
                row[k] = 1.0;
            }
            m[0][3] = -(i as f32) * 0.2; // centre at x = 0.2 i
            View {
                name: format!("v{i}"),
                id: i,
                subset: Subset::All,
                camera: Camera {
                    width: 8,
                    height: 6,
                    fx: 8.0,
                    fy: 8.0,
                    cx: 4.0,
                    cy: 3.0,
                    world_to_camera: m,
                },
                image: vec![0.5; 8 * 6 * 3],
                mask: None,
                bounds: Some([1.0, 3.0]),
            }
        })
        .collect();
    Scene::from_views("synthetic", SceneFormat::Synthetic, views).unwrap()
}

#[test]
fn random_points_fill_the_train_frusta() {
    let s = synthetic_scene();
    let split = make_split(&s, ViewCount::Few(2)).unwrap();
    assert_eq!(split.train, vec![1, 7]);
    let pts = initial_points(
        &s,
        &split,
        &InitPoints::Random {
            count: 5000,
            seed: 1,
        },
    )
    .unwrap();
    assert_eq!(pts.positions.len(), 5000);
    let inside = |p: &[f32; 3]| {
        p[2] >= 1.0 - 1e-4
            && p[2] <= 3.0 + 1e-4
            && split.train.iter().any(|&i| {
                let c = -s.views[i].camera.world_to_camera[0][3];
                let u = 8.0 * (p[0] - c) / p[2] + 4.0;
                let v = 8.0 * p[1] / p[2] + 3.0;
                (-1e-3..=8.001).contains(&u) && (-1e-3..=6.001).contains(&v)
            })
    };
    assert!(pts.positions.iter().all(inside));
    // Uniform over the union: compare with rejection sampling in a box
    // (fraction beyond z = 2 and left of x = 0.8, the middle).
    let mut rng = init::Rng::new(9);
    let reference: Vec<[f32; 3]> = (0..400_000)
        .map(|_| {
            let u = [0, 1, 2].map(|_| rng.uniform());
            [-1.5 + 4.5 * u[0], -1.2 + 2.4 * u[1], 1.0 + 2.0 * u[2]]
        })
        .filter(inside)
        .collect();
    let frac = |set: &[[f32; 3]], f: &dyn Fn(&[f32; 3]) -> bool| {
        set.iter().filter(|p| f(p)).count() as f32 / set.len() as f32
    };
    for test in [
        &(|p: &[f32; 3]| p[2] > 2.0) as &dyn Fn(&[f32; 3]) -> bool,
        &|p| p[0] < 0.8,
    ] {
        let (a, b) = (frac(&pts.positions, test), frac(&reference, test));
        assert!((a - b).abs() < 0.03, "{a} vs {b}");
    }
    let other = initial_points(
        &s,
        &split,
        &InitPoints::Random {
            count: 5000,
            seed: 2,
        },
    )
    .unwrap();
    assert_ne!(other, pts);
}

#[test]
fn sfm_train_reads_the_cache_and_describe_reports() {
    let s = synthetic_scene();
    let split = make_split(&s, ViewCount::Few(3)).unwrap();
    let cache = tempdir("init_cache");
    let init = InitPoints::SfmTrain {
        cache_dir: Some(cache.clone()),
    };
    let msg = format!("{:#}", initial_points(&s, &split, &init).unwrap_err());
    // `init auto` prints only the first line before falling back to random points: the whole
    // command and the warning must be on it
    let command = format!(
        "`scripts/triangulate_train_views.sh {} 3 {}`",
        s.root.display(),
        cache.display()
    );
    assert_eq!(msg.lines().count(), 1, "{msg}");
    assert!(
        msg.contains("points_train_3.ply")
            && msg.contains(&command)
            && msg.contains("results will differ from the paper's tables"),
        "{msg}"
    );
    let pc = PointCloud {
        positions: vec![[0.0, 0.0, 2.0]; 4],
        colors: vec![[0.5; 3]; 4],
    };
    write_points_ply(&cache.join("points_train_3.ply"), &pc).unwrap();
    let got = initial_points(&s, &split, &init).unwrap();
    assert_eq!(got.positions.len(), 4);
    assert!(
        initial_points(&s, &split, &InitPoints::SfmAll).is_err(),
        "no scene points"
    );
    let text = describe(&s, &split, &got);
    assert!(
        text.contains("synthetic") && text.contains("initial points: 4"),
        "{text}"
    );
    // Train centres x = 0.2, 0.8, 1.4: mean 0.8, max distance 0.6.
    assert_eq!(split.train, vec![1, 4, 7]);
    assert!((scene::camera_extent(&s, &split.train) - 0.66).abs() < 1e-5);
}

#[test]
fn from_views_checks_sizes() {
    let mut s = synthetic_scene();
    s.views[3].image.pop();
    let msg = format!("{:#}", s.validate().unwrap_err());
    assert!(msg.contains("v3") && msg.contains("8x6x3"), "{msg}");
    let mut s = synthetic_scene();
    s.views[2].mask = Some(vec![1.0; 7]);
    assert!(format!("{:#}", s.validate().unwrap_err()).contains("mask"));
}

#[test]
fn fern_triangulated_points_when_cached() {
    let Some(fern) = common::data("llff/fern") else {
        return;
    };
    // a cache that a run writes, not a fixture: its absence stays a plain skip
    let ply = init::default_cache_dir("fern").join("points_train_3.ply");
    if !ply.exists() {
        println!("skipping: {} not cached", ply.display());
        return;
    }
    let opts = scene::LoadOptions::default();
    let s = scene::load_scene(fern.to_str().unwrap(), &opts).unwrap();
    let split = make_split(&s, ViewCount::Few(3)).unwrap();
    let pts = initial_points(&s, &split, &InitPoints::SfmTrain { cache_dir: None }).unwrap();
    assert!(pts.positions.len() > 100);
    // Triangulated in the poses' frame: in front of the train cameras.
    for &i in &split.train {
        let m = s.views[i].camera.world_to_camera;
        let front = pts
            .positions
            .iter()
            .filter(|p| m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3] > 0.0)
            .count();
        assert!(front as f32 > 0.99 * pts.positions.len() as f32);
    }
}
