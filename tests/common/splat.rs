//! gsplat fixtures and random scenes of the rasterizer tests.

use gsd::render::Camera;
use gsd::splat::Splats;

/// One gsplat CUDA render and its backward (see gsplat/README.md).
pub struct GsplatCase {
    pub splats: Splats,
    pub cam: Camera,
    /// H·W·4: RGB + alpha.
    pub out_img: Vec<f32>,
    pub xys: Vec<f32>,
    pub conics: Vec<f32>,
    pub depths: Vec<f32>,
    /// H·W·4 upstream gradient.
    pub v_out_img: Vec<f32>,
    pub v_xy: Vec<f32>,
    pub v_conics: Vec<f32>,
    pub v_means: Vec<f32>,
    pub v_scales: Vec<f32>,
    pub v_quats: Vec<f32>,
    pub v_coeffs: Vec<f32>,
    pub v_opacities: Vec<f32>,
}

/// The camera the gsplat fixtures were rendered with (README).
pub fn gsplat_camera() -> Camera {
    let (w, h) = (123u32, 82u32);
    let f = 0.5 * w as f32; // 0.5·W / tan(45°)
    Camera {
        width: w,
        height: h,
        fx: f,
        fy: f,
        cx: 0.5 * w as f32,
        cy: 0.5 * h as f32,
        world_to_camera: [
            [1.0, 0.0, 0.0, -0.123],
            [0.0, 1.0, 0.0, -0.456],
            [0.0, 0.0, 1.0, 8.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
    }
}

/// Loads `gsplat/{name}.safetensors` from the shared reference folder; None (skip) if absent.
pub fn load_gsplat_case(name: &str) -> Option<GsplatCase> {
    let path = super::reference(&format!("gsplat/{name}.safetensors"))?;
    let bytes =
        std::fs::read(&path).unwrap_or_else(|e| panic!("{}: cannot read: {e}", path.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .unwrap_or_else(|e| panic!("{}: not a safetensors file: {e}", path.display()));
    let get = |key: &str| -> Vec<f32> {
        let t = st
            .tensor(key)
            .unwrap_or_else(|e| panic!("{}: tensor {key}: {e}", path.display()));
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "{key} is not f32");
        t.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let splats = Splats {
        means: get("means"),
        log_scales: get("scales"),
        quats: get("quats"),
        opacities: get("opacities"),
        sh: get("coeffs"),
        sh_degree: 3,
    };
    splats.validate().expect("fixture splats are consistent");
    Some(GsplatCase {
        splats,
        cam: gsplat_camera(),
        out_img: get("out_img"),
        xys: get("xys"),
        conics: get("conics"),
        depths: get("depths"),
        v_out_img: get("v_out_img"),
        v_xy: get("v_xy"),
        v_conics: get("v_conics"),
        v_means: get("v_means"),
        v_scales: get("v_scales"),
        v_quats: get("v_quats"),
        v_coeffs: get("v_coeffs"),
        v_opacities: get("v_opacities"),
    })
}

pub use gsd::rng::Rng;

/// Row-major 3×3 rotation Rx(a)·Ry(b).
fn rotation_xy(a: f32, b: f32) -> [[f32; 3]; 3] {
    let (sa, ca) = a.sin_cos();
    let (sb, cb) = b.sin_cos();
    let rx = [[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]];
    let ry = [[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]];
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| rx[i][k] * ry[k][j]).sum()))
}

/// A w×h camera with a non-trivial rotation whose view space has the world
/// origin at (0, 0, 5), plus `n` Gaussians covering the awkward cases: behind
/// the camera and inside the near plane, centred on tile borders, extremely
/// thin (one log-scale ≈ −7), very large, and near-zero opacity. SH degree 3
/// with modest coefficients. Gaussians are placed in view space, then mapped
/// to world space, so each category lands where intended.
pub fn random_scene(seed: u64, n: usize, w: u32, h: u32) -> (Splats, Camera) {
    let mut rng = Rng::new(seed);
    let rot = rotation_xy(rng.range(-0.4, 0.4), rng.range(-0.6, 0.6));
    let trans = [0.0f32, 0.0, 5.0];
    let f = 0.8 * w as f32;
    let cam = Camera {
        width: w,
        height: h,
        fx: f,
        fy: f,
        cx: 0.5 * w as f32,
        cy: 0.5 * h as f32,
        world_to_camera: [
            [rot[0][0], rot[0][1], rot[0][2], trans[0]],
            [rot[1][0], rot[1][1], rot[1][2], trans[1]],
            [rot[2][0], rot[2][1], rot[2][2], trans[2]],
            [0.0, 0.0, 0.0, 1.0],
        ],
    };
    let k = gsd::splat::sh_coeffs(3);
    let mut s = Splats {
        sh_degree: 3,
        ..Default::default()
    };
    for i in 0..n {
        let g = random_gaussian(&mut rng, i % 6, &cam);
        // world = Rᵀ(view − t)
        let d = [
            g.view[0] - trans[0],
            g.view[1] - trans[1],
            g.view[2] - trans[2],
        ];
        s.means
            .extend((0..3).map(|j| (0..3).map(|i| rot[i][j] * d[i]).sum::<f32>()));
        s.log_scales.extend(g.log_scales);
        for _ in 0..4 {
            s.quats.push(rng.range(-1.0, 1.0));
        }
        s.quats[4 * i] += 1.5; // keep |q| away from 0
        s.opacities.push(g.logit);
        for c in 0..k * 3 {
            let amp = if c < 3 { 0.8 } else { 0.25 };
            s.sh.push(rng.range(-amp, amp));
        }
    }
    s.validate().expect("random scene is consistent");
    (s, cam)
}

struct RandomGaussian {
    view: [f32; 3],
    log_scales: [f32; 3],
    logit: f32,
}

/// One Gaussian of category `kind` (0 regular, 1 behind/near, 2 tile border,
/// 3 thin, 4 large, 5 near-transparent), in view space.
fn random_gaussian(rng: &mut Rng, kind: usize, cam: &Camera) -> RandomGaussian {
    let z = rng.range(2.5, 8.0);
    // A view-space point at pixel (u, v) and depth z.
    let at_pixel =
        |u: f32, v: f32, z: f32| [(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z];
    let (w, h) = (cam.width as f32, cam.height as f32);
    let mut view = at_pixel(
        rng.range(-0.1 * w, 1.1 * w),
        rng.range(-0.1 * h, 1.1 * h),
        z,
    );
    let mut log_scales = [
        rng.range(-3.0, -1.5),
        rng.range(-3.0, -1.5),
        rng.range(-3.0, -1.5),
    ];
    let mut logit = rng.range(-2.0, 3.0);
    match kind {
        1 => {
            // Behind the camera, or between the camera and the near plane.
            view[2] = if rng.uniform() < 0.5 { -z } else { 0.005 };
        }
        2 => {
            let tu = (rng.range(0.0, (cam.width / 16) as f32)).round() * 16.0;
            let tv = (rng.range(0.0, (cam.height / 16) as f32)).round() * 16.0;
            view = at_pixel(tu + rng.range(-0.5, 0.5), tv + rng.range(-0.5, 0.5), z);
        }
        3 => log_scales[(rng.next_u64() % 3) as usize] = -7.0 + rng.range(-0.2, 0.2),
        4 => {
            log_scales = [
                rng.range(-0.5, 0.3),
                rng.range(-0.5, 0.3),
                rng.range(-0.5, 0.3),
            ]
        }
        5 => logit = rng.range(-9.0, -7.0),
        _ => {}
    }
    RandomGaussian {
        view,
        log_scales,
        logit,
    }
}
