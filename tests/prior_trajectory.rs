//! Virtual camera trajectories (paper §3.4): end points, constant steps, extrapolation, and a
//! path between two real fern train views.

mod common;

use gsd::prior::{pick_pair, trajectory};
use gsd::render::Camera;
use gsd::rng::Rng;
use std::path::PathBuf;

/// World-to-camera of a camera at `c` rotated by `angle` about the unit `axis`.
fn camera(axis: [f64; 3], angle: f64, c: [f64; 3], f: f32) -> Camera {
    let (s, co) = angle.sin_cos();
    let [x, y, z] = axis;
    let v = 1.0 - co;
    let r = [
        [co + x * x * v, x * y * v - z * s, x * z * v + y * s],
        [y * x * v + z * s, co + y * y * v, y * z * v - x * s],
        [z * x * v - y * s, z * y * v + x * s, co + z * z * v],
    ];
    let mut m = [[0.0f32; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[i][j] as f32;
        }
        m[i][3] = -(0..3).map(|k| r[i][k] * c[k]).sum::<f64>() as f32;
    }
    m[3][3] = 1.0;
    Camera {
        width: 64,
        height: 48,
        fx: f,
        fy: f * 1.01,
        cx: 32.0,
        cy: 24.5,
        world_to_camera: m,
    }
}

fn pair() -> (Camera, Camera) {
    let n = (1.0f64 + 4.0 + 9.0).sqrt();
    let a = camera([1.0 / n, 2.0 / n, 3.0 / n], 0.3, [0.5, -1.0, 2.0], 60.0);
    let b = camera([0.0, 1.0, 0.0], -0.4, [1.5, 0.0, 1.0], 70.0);
    (a, b)
}

fn assert_same(x: &Camera, y: &Camera, what: &str) {
    assert_eq!((x.width, x.height), (y.width, y.height), "{what}: size");
    let close = |p: f32, q: f32| (p - q).abs() <= 1e-6 * p.abs().max(1.0);
    for (p, q) in [(x.fx, y.fx), (x.fy, y.fy), (x.cx, y.cx), (x.cy, y.cy)] {
        assert!(close(p, q), "{what}: intrinsics {p} vs {q}");
    }
    for i in 0..4 {
        for j in 0..4 {
            let (p, q) = (x.world_to_camera[i][j], y.world_to_camera[i][j]);
            assert!(close(p, q), "{what}: world_to_camera[{i}][{j}] {p} vs {q}");
        }
    }
}

fn rot(c: &Camera) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| c.world_to_camera[i][j] as f64))
}

/// Angle of R₂R₁ᵀ, from atan2(|skew|, trace) (accurate at small angles too).
fn angle_between(a: &Camera, b: &Camera) -> f64 {
    let (ra, rb) = (rot(a), rot(b));
    let m: [[f64; 3]; 3] =
        [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| rb[i][k] * ra[j][k]).sum()));
    let s = [m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]];
    let sin2 = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
    sin2.atan2(m[0][0] + m[1][1] + m[2][2] - 1.0)
}

fn centre(c: &Camera) -> [f64; 3] {
    c.center().map(|v| v as f64)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

fn assert_sane(c: &Camera, what: &str) {
    c.validate().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(c.fx > 0.0 && c.fy > 0.0, "{what}: focal");
    let r = rot(c);
    for i in 0..3 {
        for j in 0..3 {
            let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((d - want).abs() < 1e-5, "{what}: R Rᵀ[{i}][{j}] = {d}");
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    assert!((det - 1.0).abs() < 1e-5, "{what}: det R = {det}");
}

#[test]
fn ends_are_the_two_views() {
    let (a, b) = pair();
    for (n, s) in [(2, 2), (5, 5), (10, 4), (30, 12)] {
        let path = trajectory(&a, &b, n, s);
        assert_eq!(path.len(), n);
        assert_same(&path[0], &a, &format!("n={n} s={s} frame 0"));
        assert_same(&path[s - 1], &b, &format!("n={n} s={s} frame s-1"));
    }
}

#[test]
fn steps_are_constant_including_extrapolation() {
    let (a, b) = pair();
    let (n, s) = (12, 5);
    let path = trajectory(&a, &b, n, s);
    let total = angle_between(&a, &b);
    let step_len = dist(centre(&a), centre(&b)) / (s - 1) as f64;
    for (i, w) in path.windows(2).enumerate() {
        let ang = angle_between(&w[0], &w[1]);
        assert!(
            (ang - total / (s - 1) as f64).abs() < 1e-5,
            "frame {i}: angular step {ang} vs {}",
            total / (s - 1) as f64
        );
        let d = dist(centre(&w[0]), centre(&w[1]));
        assert!(
            (d - step_len).abs() < 1e-5,
            "frame {i}: position step {d} vs {step_len}"
        );
        assert_sane(&w[1], &format!("frame {}", i + 1));
    }
    // Beyond s the path stays on the line through both centres.
    let (ca, cb) = (centre(&a), centre(&b));
    let last = centre(&path[n - 1]);
    let t = (n - 1) as f64 / (s - 1) as f64;
    let want = [0, 1, 2].map(|k| ca[k] + t * (cb[k] - ca[k]));
    assert!(
        dist(last, want) < 1e-5,
        "extrapolated centre {last:?} vs {want:?}"
    );
    // and on the same rotation geodesic: the angle from a grows linearly
    let ang = angle_between(&a, &path[6]);
    assert!((ang - total * 6.0 / 4.0).abs() < 1e-5, "angle {ang}");
}

#[test]
fn extrapolated_focal_stays_positive() {
    let (a, mut b) = pair();
    b.fx = 10.0;
    b.fy = 5.0;
    for c in trajectory(&a, &b, 40, 2) {
        assert!(c.fx > 0.0 && c.fy > 0.0, "focal {} {}", c.fx, c.fy);
    }
}

#[test]
fn pick_pair_is_distinct_seeded_and_covers_all_pairs() {
    let train = [3usize, 8, 11];
    let mut rng = Rng::new(5);
    let mut seen = std::collections::HashSet::new();
    for _ in 0..200 {
        let (j, k) = pick_pair(&train, &mut rng);
        assert_ne!(j, k);
        assert!(train.contains(&j) && train.contains(&k));
        seen.insert((j, k));
    }
    assert_eq!(seen.len(), 6, "every ordered pair should come up: {seen:?}");
    let (mut r1, mut r2) = (Rng::new(9), Rng::new(9));
    for _ in 0..10 {
        assert_eq!(pick_pair(&train, &mut r1), pick_pair(&train, &mut r2));
    }
}

fn fern_dir() -> Option<PathBuf> {
    let p = common::data("llff/fern/poses_bounds.npy")?;
    Some(p.parent().unwrap().to_path_buf())
}

#[test]
fn fern_path_between_train_views_renders() {
    use gsd::render::raster::{GpuSplats, Rasterizer};
    use gsd::scene::{self, init_splats, initial_points, make_split, InitPoints, ViewCount};
    let Some(dir) = fern_dir() else { return };
    let s = scene::load_scene(dir.to_str().unwrap(), &Default::default()).expect("fern loads");
    let split = make_split(&s, ViewCount::Few(3)).unwrap();
    let (j, k) = pick_pair(&split.train, &mut Rng::new(1));
    let (a, b) = (&s.views[j].camera, &s.views[k].camera);
    let path = trajectory(a, b, 8, 5);
    assert_same(&path[0], a, "fern frame 0");
    assert_same(&path[4], b, "fern frame s-1");
    for (i, c) in path.iter().enumerate() {
        assert_sane(c, &format!("fern frame {i}"));
    }
    let pts = initial_points(
        &s,
        &split,
        &InitPoints::Random {
            count: 3000,
            seed: 2,
        },
    )
    .unwrap();
    let splats = init_splats(&pts.positions, &pts.colors, 0);
    let gpu = common::gpu();
    let gs = GpuSplats::upload(&gpu, &splats).unwrap();
    let r = Rasterizer::new(&gpu);
    for (i, c) in path.iter().enumerate().step_by(3) {
        let f = r.forward(&gpu, &gs, c, &Default::default()).unwrap();
        let px = (c.width * c.height) as usize;
        let img: Vec<f32> = gpu.read(&f.img, 4 * px);
        assert!(
            img.iter().all(|v| v.is_finite()),
            "frame {i}: non-finite pixels"
        );
        let covered = img.chunks(4).filter(|p| p[3] > 0.1).count();
        assert!(
            covered > px / 10,
            "frame {i}: only {covered} of {px} pixels covered"
        );
    }
}
