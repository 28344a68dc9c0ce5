//! Built-in scenes that need no files: a small demo for `gsd render` and random forward-facing
//! scenes for benchmarks and determinism tests.

use super::Camera;
use crate::rng::Rng;
use crate::splat::{sh_coeffs, Splats};

const SH_C0: f32 = 0.282_094_8;

/// A camera at the origin looking down +z with a horizontal field of view of ~60°.
pub fn demo_camera(width: u32, height: u32) -> Camera {
    let f = 0.5 * width as f32 / (30.0f32).to_radians().tan();
    Camera {
        width,
        height,
        fx: f,
        fy: f,
        cx: 0.5 * width as f32,
        cy: 0.5 * height as f32,
        world_to_camera: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
    }
}

/// One Gaussian in natural units (scales, opacity and colour before log/logit/SH).
struct Blob {
    mean: [f32; 3],
    scale: [f32; 3],
    quat: [f32; 4],
    opacity: f32,
    rgb: [f32; 3],
}

fn push(s: &mut Splats, b: Blob, rng: &mut Rng, sh_noise: f32) {
    s.means.extend_from_slice(&b.mean);
    s.log_scales.extend(b.scale.iter().map(|v| v.ln()));
    s.quats.extend_from_slice(&b.quat);
    s.opacities.push((b.opacity / (1.0 - b.opacity)).ln());
    let k = sh_coeffs(s.sh_degree);
    s.sh.extend(b.rgb.iter().map(|c| (c - 0.5) / SH_C0));
    for _ in 3..3 * k {
        s.sh.push(sh_noise * rng.normal());
    }
}

/// `n` random Gaussians in the view frustum of [`demo_camera`] between depths 2 and 10, with
/// footprints of a few pixels to tens of pixels (like a trained scene), degree-3 SH.
pub fn random_scene(seed: u64, n: usize, width: u32, height: u32) -> (Splats, Camera) {
    let cam = demo_camera(width, height);
    let mut rng = Rng::new(seed);
    let mut s = Splats {
        sh_degree: 3,
        ..Default::default()
    };
    let (tx, ty) = (0.5 * width as f32 / cam.fx, 0.5 * height as f32 / cam.fy);
    for _ in 0..n {
        let z = rng.range(2.0, 10.0);
        let mean = [
            rng.range(-1.1, 1.1) * tx * z,
            rng.range(-1.1, 1.1) * ty * z,
            z,
        ];
        let base = 0.004 * z * (rng.normal() * 0.6).exp();
        let scale = [
            base * rng.range(0.3, 1.5),
            base * rng.range(0.3, 1.5),
            base * rng.range(0.3, 1.5),
        ];
        let q = [rng.normal(), rng.normal(), rng.normal(), rng.normal()];
        let rgb = [rng.uniform(), rng.uniform(), rng.uniform()];
        let opacity = rng.range(0.05, 0.95);
        let blob = Blob {
            mean,
            scale,
            quat: q,
            opacity,
            rgb,
        };
        push(&mut s, blob, &mut rng, 0.1);
    }
    (s, cam)
}

/// The demo scene of `gsd render` without `--ply`: coloured blobs in front of a backdrop.
pub fn demo_scene() -> Splats {
    let mut rng = Rng::new(7);
    let mut s = Splats {
        sh_degree: 3,
        ..Default::default()
    };
    let id = [1.0, 0.0, 0.0, 0.0];
    // backdrop: a grid of flat discs at z = 6
    for iy in -8..=8 {
        for ix in -12..=12 {
            let t = ((ix + iy) as f32 * 0.35).sin() * 0.5 + 0.5;
            let rgb = [0.2 + 0.6 * t, 0.25, 0.8 - 0.5 * t];
            let mean = [ix as f32 * 0.3, iy as f32 * 0.3, 6.0];
            let blob = Blob {
                mean,
                scale: [0.2, 0.2, 0.01],
                quat: id,
                opacity: 0.9,
                rgb,
            };
            push(&mut s, blob, &mut rng, 0.0);
        }
    }
    // three ellipsoids
    let blobs = [
        ([-1.0, 0.3, 3.5], [1.0, 0.2, 0.1]),
        ([0.0, -0.3, 3.0], [0.1, 0.9, 0.2]),
        ([1.0, 0.3, 3.5], [0.2, 0.3, 1.0]),
    ];
    for (c, rgb) in blobs {
        for _ in 0..300 {
            let m = [
                c[0] + 0.3 * rng.normal(),
                c[1] + 0.3 * rng.normal(),
                c[2] + 0.3 * rng.normal(),
            ];
            let q = [rng.normal(), rng.normal(), rng.normal(), rng.normal()];
            let blob = Blob {
                mean: m,
                scale: [0.06, 0.04, 0.03],
                quat: q,
                opacity: 0.7,
                rgb,
            };
            push(&mut s, blob, &mut rng, 0.05);
        }
    }
    s
}
