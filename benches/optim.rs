//! `cargo bench --bench optim`: one Adam step over all groups and one densify_and_prune, for
//! degree-3 SH at N = 100K and 1M. Prints `optim op=<adam|densify> n=<N> ms=<median>`
//! (Adam: median of 15 runs after 2 warm-ups, and
//! cpu_ms = process CPU time per run; densify: 3 runs on fresh copies, after 1 warm-up).

use gsd::gpu::Gpu;
use gsd::render::raster::{GpuGrads, GpuSplats};
use gsd::rng::Rng;
use gsd::splat::{sh_coeffs, Splats};
use gsd::train::adam::{Adam, LearningRates};
use gsd::train::densify::{densify_and_prune, DensifyConfig};
use std::time::Instant;

/// Process CPU time (user + system, all threads: lavapipe's workers included) in ms, from
/// /proc/self/stat (10 ms ticks); 0 where that file does not exist.
fn cpu_ms() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // fields after the parenthesised command name; utime and stime are the 14th and 15th
    let rest = &s[s.rfind(')').map_or(0, |i| i + 2)..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) * 10.0
}

const EXTENT: f32 = 10.0;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn random_splats(n: usize, rng: &mut Rng) -> Splats {
    let k = sh_coeffs(3);
    Splats {
        means: (0..3 * n).map(|_| rng.range(-5.0, 5.0)).collect(),
        // about half below the clone/split boundary (0.1), a few above 1.0
        log_scales: (0..3 * n).map(|_| rng.range(-4.0, -1.0)).collect(),
        quats: (0..4 * n).map(|_| rng.range(-1.0, 1.0)).collect(),
        opacities: (0..n).map(|_| rng.range(-6.0, 4.0)).collect(),
        sh: (0..3 * k * n).map(|_| rng.range(-1.0, 1.0)).collect(),
        sh_degree: 3,
    }
}

/// Stats where roughly a third of the Gaussians pass the gradient threshold.
fn random_stats(n: usize, rng: &mut Rng) -> Vec<f32> {
    (0..n)
        .flat_map(|_| [rng.range(0.0, 0.0006) * 10.0, 10.0, rng.range(0.0, 25.0)])
        .collect()
}

fn bench_adam(gpu: &Gpu, s: &Splats) {
    let gs = GpuSplats::upload(gpu, s).unwrap();
    let grads = GpuGrads::new(gpu, &gs);
    let mut adam = Adam::new(gpu, &gs);
    let lr = LearningRates {
        means: 1.6e-4,
        sh_dc: 2.5e-3,
        sh_rest: 1.25e-4,
        opacities: 0.05,
        log_scales: 5e-3,
        quats: 1e-3,
    };
    let mut run = || {
        let t = Instant::now();
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        adam.step(gpu, &mut enc, &gs, &grads, &lr);
        gpu.queue.submit(Some(enc.finish()));
        gpu.wait();
        t.elapsed().as_secs_f64() * 1e3
    };
    for _ in 0..2 {
        run();
    }
    let runs = 15;
    let c0 = cpu_ms();
    let ms = median((0..runs).map(|_| run()).collect());
    let cpu = (cpu_ms() - c0) / runs as f64;
    println!("optim op=adam n={} ms={ms:.3} cpu_ms={cpu:.1}", s.len());
}

fn bench_densify(gpu: &Gpu, s: &Splats, stats: &[f32]) {
    let cfg = DensifyConfig::default();
    let run = |report: bool| {
        let mut gs = GpuSplats::upload(gpu, s).unwrap();
        let mut adam = Adam::new(gpu, &gs);
        let mut st = gpu.buffer_from("stats", stats);
        gpu.wait();
        let t = Instant::now();
        let r = densify_and_prune(gpu, &mut gs, &mut adam, &mut st, &cfg, EXTENT, 1).unwrap();
        gpu.wait();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if report {
            eprintln!("  {r:?}");
        }
        ms
    };
    run(true);
    let ms = median((0..3).map(|_| run(false)).collect());
    println!("optim op=densify n={} ms={ms:.3}", s.len());
}

fn main() {
    let gpu = Gpu::new(None).expect("a wgpu adapter");
    eprintln!("adapter: {}", gpu.info.name);
    // OPTIM_BENCH=adam skips densify
    let adam_only = std::env::var("OPTIM_BENCH").is_ok_and(|v| v == "adam");
    for n in [100_000, 1_000_000] {
        let mut rng = Rng::new(n as u64);
        let s = random_splats(n, &mut rng);
        let stats = random_stats(n, &mut rng);
        bench_adam(&gpu, &s);
        if !adam_only {
            bench_densify(&gpu, &s, &stats);
        }
    }
}
