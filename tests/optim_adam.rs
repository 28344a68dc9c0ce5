//! GPU Adam against a CPU f64 torch.optim.Adam, the exponential LR schedule, checkpoints.

mod common;

use common::gpu;
use gsd::gpu::Gpu;
use gsd::render::raster::{GpuGrads, GpuSplats};
use gsd::rng::Rng;
use gsd::splat::{sh_coeffs, Splats};
use gsd::train::adam::{exp_lr, Adam, LearningRates};

fn normals(rng: &mut Rng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| scale * rng.normal()).collect()
}

fn random_splats(rng: &mut Rng, n: usize, sh_degree: u32) -> Splats {
    let k = sh_coeffs(sh_degree);
    Splats {
        means: normals(rng, 3 * n, 1.0),
        log_scales: normals(rng, 3 * n, 1.0),
        quats: normals(rng, 4 * n, 1.0),
        opacities: normals(rng, n, 1.0),
        sh: normals(rng, 3 * k * n, 1.0),
        sh_degree,
    }
}

const LR: LearningRates = LearningRates {
    means: 1.6e-4,
    sh_dc: 2.5e-3,
    sh_rest: 2.5e-3 / 20.0,
    opacities: 0.05,
    log_scales: 5e-3,
    quats: 1e-3,
};

/// torch.optim.Adam (no weight decay, no amsgrad, not maximising), in f64.
struct CpuAdam {
    m: Vec<f64>,
    v: Vec<f64>,
}

impl CpuAdam {
    fn step(&mut self, p: &mut [f64], g: &[f32], lr: impl Fn(usize) -> f64, t: u32) {
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-15f64);
        let bc1 = 1.0 - b1.powi(t as i32);
        let bc2 = 1.0 - b2.powi(t as i32);
        for i in 0..p.len() {
            let g = g[i] as f64;
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
            let denom = self.v[i].sqrt() / bc2.sqrt() + eps;
            p[i] -= lr(i) / bc1 * self.m[i] / denom;
        }
    }
}

fn write_grads(gpu: &Gpu, grads: &GpuGrads, g: &Splats) {
    for (buf, data) in [
        (&grads.means, &g.means),
        (&grads.log_scales, &g.log_scales),
        (&grads.quats, &g.quats),
        (&grads.opacities, &g.opacities),
        (&grads.sh, &g.sh),
    ] {
        gpu.queue.write_buffer(buf, 0, bytemuck::cast_slice(data));
    }
}

fn arrays(s: &Splats) -> [&[f32]; 5] {
    [&s.means, &s.log_scales, &s.quats, &s.opacities, &s.sh]
}

/// Max-norm relative error: moments are sums of signed grads and parameters are O(1) values
/// moved by small steps; near zero an element-wise ratio would measure f32 rounding only.
fn norm_rel(gpu: &[f32], cpu: &[f64]) -> f64 {
    assert_eq!(gpu.len(), cpu.len());
    let scale = cpu.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    let err = gpu
        .iter()
        .zip(cpu)
        .fold(0.0f64, |a, (&x, &y)| a.max((x as f64 - y).abs()));
    err / scale
}

#[test]
fn adam_matches_torch_reference() {
    let gpu = gpu();
    let mut rng = Rng::new(7);
    let (n, deg) = (1000, 3);
    let k3 = 3 * sh_coeffs(deg);
    let s = random_splats(&mut rng, n, deg);
    let gs = GpuSplats::upload(&gpu, &s).unwrap();
    let grads = GpuGrads::new(&gpu, &gs);
    let mut adam = Adam::new(&gpu, &gs);
    let mut cpu_p: Vec<Vec<f64>> = arrays(&s)
        .iter()
        .map(|a| a.iter().map(|&x| x as f64).collect())
        .collect();
    let mut cpu: Vec<CpuAdam> = cpu_p
        .iter()
        .map(|p| CpuAdam {
            m: vec![0.0; p.len()],
            v: vec![0.0; p.len()],
        })
        .collect();
    let lr_of = |group: usize, i: usize| -> f64 {
        match group {
            0 => LR.means as f64,
            1 => LR.log_scales as f64,
            2 => LR.quats as f64,
            3 => LR.opacities as f64,
            _ if i % k3 < 3 => LR.sh_dc as f64,
            _ => LR.sh_rest as f64,
        }
    };
    for t in 1..=6u32 {
        // Grads of varied magnitude, some exactly zero (Gaussians out of view).
        let g = random_splats(&mut rng, n, deg);
        let g = Splats {
            opacities: g
                .opacities
                .iter()
                .map(|&x| if x > 1.0 { 0.0 } else { x * 1e-3 })
                .collect(),
            ..g
        };
        write_grads(&gpu, &grads, &g);
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        adam.step(&gpu, &mut enc, &gs, &grads, &LR);
        gpu.queue.submit(Some(enc.finish()));
        for (gi, ga) in arrays(&g).iter().enumerate() {
            cpu[gi].step(&mut cpu_p[gi], ga, |i| lr_of(gi, i), t);
        }
    }
    assert_eq!(adam.step, 6);
    let got = gs.download(&gpu);
    let state = adam.download(&gpu);
    for (gi, name) in ["means", "log_scales", "quats", "opacities", "sh"]
        .iter()
        .enumerate()
    {
        let p = norm_rel(arrays(&got)[gi], &cpu_p[gi]);
        // The update itself, to f32 resolution of the parameters (catches wrong rates).
        let p0 = arrays(&s)[gi];
        let du: Vec<f32> = arrays(&got)[gi]
            .iter()
            .zip(p0)
            .map(|(a, b)| a - b)
            .collect();
        let dc: Vec<f64> = cpu_p[gi]
            .iter()
            .zip(p0)
            .map(|(a, &b)| a - b as f64)
            .collect();
        let u = norm_rel(&du, &dc);
        let m = norm_rel(arrays(&state.m)[gi], &cpu[gi].m);
        let v = norm_rel(arrays(&state.v)[gi], &cpu[gi].v);
        eprintln!("{name}: param {p:.2e} update {u:.2e} m {m:.2e} v {v:.2e}");
        assert!(p <= 1e-6 && m <= 1e-6 && v <= 1e-6, "{name}: {p} {m} {v}");
        assert!(u <= 1e-3, "{name}: update {u}");
    }
    // Parameters did move (the test is not vacuous).
    assert!(got.means.iter().zip(&s.means).any(|(a, b)| a != b));
}

#[test]
fn adam_state_round_trips() {
    let gpu = gpu();
    let mut rng = Rng::new(3);
    let s = random_splats(&mut rng, 300, 1);
    let gs = GpuSplats::upload(&gpu, &s).unwrap();
    let grads = GpuGrads::new(&gpu, &gs);
    write_grads(&gpu, &grads, &random_splats(&mut rng, 300, 1));
    let mut adam = Adam::new(&gpu, &gs);
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    adam.step(&gpu, &mut enc, &gs, &grads, &LR);
    adam.step(&gpu, &mut enc, &gs, &grads, &LR);
    gpu.queue.submit(Some(enc.finish()));
    let state = adam.download(&gpu);
    assert_eq!(state.step, 2);
    assert_eq!(state.m.len(), 300);
    let back = Adam::upload(&gpu, &state, 300).download(&gpu);
    assert_eq!(back, state);
}

#[test]
fn exp_lr_is_log_linear() {
    let (a, b) = (1.6e-4f32, 1.6e-6f32);
    assert_eq!(exp_lr(0, 30_000, a, b), a);
    assert!((exp_lr(30_000, 30_000, a, b) - b).abs() <= b * 1e-6);
    assert!((exp_lr(40_000, 30_000, a, b) - b).abs() <= b * 1e-6);
    // Half way is the geometric mean.
    let mid = exp_lr(15_000, 30_000, a, b);
    assert!((mid - 1.6e-5).abs() <= 1.6e-5 * 1e-6, "{mid}");
    let q = exp_lr(7_500, 30_000, a, b) as f64;
    let want = (a as f64).powf(0.75) * (b as f64).powf(0.25);
    assert!((q - want).abs() <= want * 1e-6);
    assert_eq!(exp_lr(5, 10, 0.0, 0.0), 0.0);
}

#[test]
fn adam_chunked_dispatch_gives_same_bits() {
    let mut rng = Rng::new(8);
    let s = random_splats(&mut rng, 2000, 3);
    let g = random_splats(&mut rng, 2000, 3);
    let run = |gpu: &Gpu| {
        let gs = GpuSplats::upload(gpu, &s).unwrap();
        let grads = GpuGrads::new(gpu, &gs);
        write_grads(gpu, &grads, &g);
        let mut adam = Adam::new(gpu, &gs);
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        for _ in 0..3 {
            adam.step(gpu, &mut enc, &gs, &grads, &LR);
        }
        gpu.queue.submit(Some(enc.finish()));
        (gs.download(gpu), adam.download(gpu))
    };
    let whole = run(&gpu());
    // 64 KiB bindings: the SH group (96K values) runs in several chunks.
    let mut small = common::own_gpu();
    small.info.max_storage_binding = 1 << 16;
    assert!(run(&small) == whole);
}

#[test]
fn train_shaders_validate() {
    for (name, src) in [
        gsd::train::adam::shader_source(),
        gsd::train::densify::shader_source(),
    ] {
        let module = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::empty(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}: {e:?}"));
    }
}
