//! Virtual camera trajectories between two training views (paper §3.4, Fig. 3).
//!
//! A trajectory of `n` frames puts view v_j at frame 1 (index 0) and v_k at frame s
//! (index s−1). Frame i sits at t = i / (s−1) on the path: t ∈ [0, 1] interpolates and
//! t > 1 extrapolates past v_k, so frames s+1..n see the scene from beyond the second view.
//! Camera centres move on the straight line through both centres, rotations on the geodesic
//! through both rotations (slerp, continued past t = 1 through the exponential map of the
//! relative rotation), and intrinsics move linearly (clamped positive when extrapolated).

use crate::render::Camera;
use crate::rng::Rng;

type M3 = [[f64; 3]; 3];

/// The `n` cameras of the path from `a` (index 0) through `b` (index `s`−1), 1 < s ≤ n.
/// Every frame has `a`'s image size (few-shot training views share one size).
pub fn trajectory(a: &Camera, b: &Camera, n: usize, s: usize) -> Vec<Camera> {
    assert!(
        s > 1 && s <= n,
        "trajectory: need 1 < s ≤ n (s = {s}, n = {n})"
    );
    let ra = rotation(a);
    let (axis, angle) = log_rotation(&mul(&rotation(b), &transpose(&ra)));
    let (ca, cb) = (center(a), center(b));
    (0..n)
        .map(|i| {
            let t = i as f64 / (s - 1) as f64;
            // Left-multiplying R_a by exp(t·ω) walks the geodesic from R_a (t = 0) to R_b (t = 1)
            // with a constant angular step per frame, and keeps going the same way for t > 1.
            let r = mul(&rodrigues(axis, t * angle), &ra);
            let c = [0, 1, 2].map(|k| ca[k] + t * (cb[k] - ca[k]));
            camera_at(a, b, t, &r, c)
        })
        .collect()
}

/// Two distinct training views chosen uniformly at random (ordered: v_j, v_k).
pub fn pick_pair(train: &[usize], rng: &mut Rng) -> (usize, usize) {
    assert!(train.len() >= 2, "pick_pair: need two training views");
    let i = rng.below(train.len());
    let mut j = rng.below(train.len() - 1);
    if j >= i {
        j += 1;
    }
    (train[i], train[j])
}

fn camera_at(a: &Camera, b: &Camera, t: f64, r: &M3, c: [f64; 3]) -> Camera {
    // Extrapolated focal lengths could cross zero; a tenth of the smaller one is a floor
    // far below any useful zoom and keeps the projection valid.
    let lerp = |x: f32, y: f32| x as f64 + t * (y as f64 - x as f64);
    let focal = |x: f32, y: f32| lerp(x, y).max(0.1 * x.min(y) as f64) as f32;
    let mut m = [[0.0f32; 4]; 4];
    for row in 0..3 {
        let tr = -(r[row][0] * c[0] + r[row][1] * c[1] + r[row][2] * c[2]);
        for col in 0..3 {
            m[row][col] = r[row][col] as f32;
        }
        m[row][3] = tr as f32;
    }
    m[3][3] = 1.0;
    Camera {
        width: a.width,
        height: a.height,
        fx: focal(a.fx, b.fx),
        fy: focal(a.fy, b.fy),
        cx: lerp(a.cx, b.cx) as f32,
        cy: lerp(a.cy, b.cy) as f32,
        world_to_camera: m,
    }
}

fn rotation(c: &Camera) -> M3 {
    let m = &c.world_to_camera;
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| m[i][j] as f64))
}

fn center(c: &Camera) -> [f64; 3] {
    let r = rotation(c);
    let m = &c.world_to_camera;
    let t = [m[0][3] as f64, m[1][3] as f64, m[2][3] as f64];
    [0, 1, 2].map(|j| -(r[0][j] * t[0] + r[1][j] * t[1] + r[2][j] * t[2]))
}

fn mul(a: &M3, b: &M3) -> M3 {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

fn transpose(a: &M3) -> M3 {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| a[j][i]))
}

/// Axis and angle (in [0, π]) of a rotation matrix, through its unit quaternion, which is
/// well conditioned at every angle (the trace formula is not near 0 and π).
fn log_rotation(m: &M3) -> ([f64; 3], f64) {
    let [w, x, y, z] = quaternion(m);
    let s = (x * x + y * y + z * z).sqrt();
    if s < 1e-15 {
        return ([1.0, 0.0, 0.0], 0.0);
    }
    // The quaternion has w ≥ 0, so this is the shorter way round.
    let angle = 2.0 * s.atan2(w);
    ([x / s, y / s, z / s], angle)
}

/// Unit quaternion (w ≥ 0) of a rotation matrix (Shepperd's method).
fn quaternion(m: &M3) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = 2.0 * (tr + 1.0).sqrt();
        [
            0.25 * s,
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = 2.0 * (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt();
        [
            (m[2][1] - m[1][2]) / s,
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = 2.0 * (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt();
        [
            (m[0][2] - m[2][0]) / s,
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
        ]
    } else {
        let s = 2.0 * (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt();
        [
            (m[1][0] - m[0][1]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
        ]
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / n)
}

/// Rotation by `angle` about the unit `axis`.
fn rodrigues(axis: [f64; 3], angle: f64) -> M3 {
    let (s, c) = angle.sin_cos();
    let [x, y, z] = axis;
    let v = 1.0 - c;
    [
        [c + x * x * v, x * y * v - z * s, x * z * v + y * s],
        [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
        [z * x * v - y * s, z * y * v + x * s, c + z * z * v],
    ]
}
