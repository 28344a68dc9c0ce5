//! Camera paths for videos: the LLFF spiral of NeRF's `render_path_spiral` and an
//! interpolated trajectory through the dataset's own cameras. All in OpenCV axes.

use super::camera::Camera;
use glam::{Mat3, Quat, Vec3};

/// A camera at `eye` looking at `target`, image "down" as close to `down` as possible
/// (intrinsics left at zero: the caller sets them).
pub fn look_at(eye: [f32; 3], target: [f32; 3], down: [f32; 3]) -> Camera {
    let f = (Vec3::from(target) - Vec3::from(eye)).normalize();
    pose_camera(Vec3::from(eye), f, Vec3::from(down))
}

/// World-to-camera from a centre, a forward axis and an approximate down axis.
fn pose_camera(center: Vec3, forward: Vec3, down: Vec3) -> Camera {
    let f = forward.normalize();
    let x = down.cross(f).normalize();
    let y = f.cross(x);
    from_axes(center, [x, y, f])
}

fn from_axes(center: Vec3, axes: [Vec3; 3]) -> Camera {
    let mut m = [[0.0f32; 4]; 4];
    for (row, a) in m.iter_mut().zip(axes) {
        *row = [a.x, a.y, a.z, -a.dot(center)];
    }
    m[3][3] = 1.0;
    Camera {
        width: 0,
        height: 0,
        fx: 0.0,
        fy: 0.0,
        cx: 0.0,
        cy: 0.0,
        world_to_camera: m,
    }
}

/// The camera's axes in world coordinates (x right, y down, z forward).
fn axes(c: &Camera) -> [Vec3; 3] {
    let m = &c.world_to_camera;
    [0, 1, 2].map(|i| Vec3::new(m[i][0], m[i][1], m[i][2]))
}

fn with_intrinsics(mut c: Camera, like: &Camera) -> Camera {
    c.width = like.width;
    c.height = like.height;
    c.fx = like.fx;
    c.fy = like.fy;
    c.cx = like.cx;
    c.cy = like.cy;
    c
}

/// NeRF's spiral: around the average pose of `cams`, radii = 90th percentile of the camera
/// offsets in that pose's frame, two turns with z moving at half rate, every frame looking at
/// the focus point. `bounds` (near, far) give the focus depth as NeRF does
/// (1 / ((1−0.75)/(0.9·near) + 0.75/(5·far))); without them the focus is `fallback_focus`.
pub fn spiral(
    cams: &[Camera],
    frames: usize,
    bounds: Option<[f32; 2]>,
    fallback_focus: f32,
) -> Vec<Camera> {
    if cams.is_empty() || frames == 0 {
        return Vec::new();
    }
    let centers: Vec<Vec3> = cams.iter().map(|c| Vec3::from(c.center())).collect();
    let mean = centers.iter().copied().sum::<Vec3>() / centers.len() as f32;
    let all: Vec<[Vec3; 3]> = cams.iter().map(axes).collect();
    let fwd = all.iter().map(|a| a[2]).sum::<Vec3>().normalize();
    let down = all.iter().map(|a| a[1]).sum::<Vec3>().normalize();
    let x = down.cross(fwd).normalize();
    let y = fwd.cross(x);
    let rads = [x, y, fwd].map(|axis| {
        let mut d: Vec<f32> = centers
            .iter()
            .map(|c| (*c - mean).dot(axis).abs())
            .collect();
        percentile90(&mut d)
    });
    let focus = match bounds {
        Some([near, far]) if near > 0.0 && far > near => {
            let (close, inf, dt) = (0.9 * near, 5.0 * far, 0.75);
            1.0 / ((1.0 - dt) / close + dt / inf)
        }
        _ => fallback_focus,
    };
    let target = mean + fwd * focus;
    (0..frames)
        .map(|i| {
            let th = 2.0 * std::f32::consts::TAU * i as f32 / frames as f32;
            let c = mean
                + x * (th.cos() * rads[0])
                + y * (th.sin() * rads[1])
                + fwd * ((0.5 * th).sin() * rads[2]);
            with_intrinsics(pose_camera(c, target - c, down), &cams[0])
        })
        .collect()
}

fn percentile90(v: &mut [f32]) -> f32 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return 0.0;
    }
    // numpy's linear interpolation
    let pos = 0.9 * (v.len() - 1) as f32;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f32)
}

/// `frames` cameras along the dataset's cameras in order: centres interpolated linearly,
/// rotations by slerp, intrinsics of the nearer key camera.
pub fn trajectory(cams: &[Camera], frames: usize) -> Vec<Camera> {
    if cams.is_empty() || frames == 0 {
        return Vec::new();
    }
    if cams.len() == 1 {
        return vec![cams[0]; frames];
    }
    let rot = |c: &Camera| {
        let a = axes(c);
        // rows of world_to_camera are the axes: the matrix with them as rows
        Quat::from_mat3(&Mat3::from_cols(a[0], a[1], a[2]).transpose())
    };
    (0..frames)
        .map(|i| {
            let t = i as f32 / (frames.max(2) - 1) as f32 * (cams.len() - 1) as f32;
            let k = (t.floor() as usize).min(cams.len() - 2);
            let s = t - k as f32;
            let (a, b) = (&cams[k], &cams[k + 1]);
            let c = Vec3::from(a.center()).lerp(Vec3::from(b.center()), s);
            let q = rot(a).slerp(rot(b), s);
            let m = Mat3::from_quat(q).transpose();
            let axes = [m.x_axis, m.y_axis, m.z_axis];
            with_intrinsics(from_axes(c, axes), if s < 0.5 { a } else { b })
        })
        .collect()
}
