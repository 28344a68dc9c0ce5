//! `cargo bench --bench raster`: forward and forward+backward time of random forward-facing
//! scenes (degree-3 SH), median of ≥10 runs after warm-up, plus a per-pass breakdown.

use gsd::gpu::Gpu;
use gsd::render::demo::random_scene;
use gsd::render::raster::{new_stats, GpuGrads, GpuSplats, Rasterizer};
use gsd::render::RenderSettings;
use std::time::Instant;

/// CPU time of this process (all threads, lavapipe's workers included) in ms: less sensitive
/// than wall time to other load on a shared machine.
fn cpu_ms() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(11) + ticks(12)) * 10.0
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    let gpu = Gpu::new(None).expect("GPU adapter");
    eprintln!("adapter: {}", gpu.info.name);
    let quick = std::env::var("GSD_BENCH_QUICK").is_ok();
    // GSD_BENCH_RUNS, GSD_BENCH_N (one Gaussian count) and GSD_BENCH_SIZE (one image size)
    // narrow the bench, e.g. for scripts/gpu_check.sh or for counting
    // instructions under callgrind, which is repeatable on a loaded machine.
    let env_usize = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<usize>().ok());
    let runs = env_usize("GSD_BENCH_RUNS").unwrap_or(if quick { 3 } else { 10 });
    let one_n = env_usize("GSD_BENCH_N").map(|n| vec![n]);
    // GSD_BENCH_SIZE=WxH: one image size
    let one_size: Option<Vec<(u32, u32)>> = std::env::var("GSD_BENCH_SIZE").ok().map(|v| {
        let (w, h) = v.split_once('x').expect("GSD_BENCH_SIZE=WxH");
        vec![(
            w.parse().expect("GSD_BENCH_SIZE width"),
            h.parse().expect("GSD_BENCH_SIZE height"),
        )]
    });
    let sizes: &[(u32, u32)] = if let Some(s) = &one_size {
        s
    } else if quick {
        &[(504, 378)]
    } else {
        &[(504, 378), (1008, 756)]
    };
    let counts: &[usize] = if let Some(n) = &one_n {
        n
    } else if quick {
        &[100_000]
    } else {
        &[10_000, 100_000, 500_000]
    };
    let s = RenderSettings::default();
    let r = Rasterizer::new(&gpu);
    for &n in counts {
        for &(w, h) in sizes {
            let (splats, cam) = random_scene(42, n, w, h);
            let gs = GpuSplats::upload(&gpu, &splats).unwrap();
            let grads = GpuGrads::new(&gpu, &gs);
            let stats = new_stats(&gpu, gs.n);
            let px = (w * h) as u64;
            let v_img = gpu.buffer_from("v_img", &vec![1e-3f32; 4 * px as usize]);
            let v_depth = gpu.buffer("v_depth", 4 * px);
            let mut fwd = Vec::new();
            let mut both = Vec::new();
            let mut isect = 0;
            let (mut cpu_f, mut cpu_b) = (0.0, 0.0);
            for i in 0..runs + 2 {
                let c0 = cpu_ms();
                let t = Instant::now();
                let f = r.forward(&gpu, &gs, &cam, &s).unwrap();
                gpu.wait();
                let tf = t.elapsed().as_secs_f64() * 1e3;
                let c1 = cpu_ms();
                r.backward(&gpu, &gs, &f, &v_img, &v_depth, &grads, &stats);
                gpu.wait();
                let tb = t.elapsed().as_secs_f64() * 1e3;
                if i >= 2 {
                    cpu_f += c1 - c0;
                    cpu_b += cpu_ms() - c1;
                }
                isect = f.num_intersections;
                if i >= 2 {
                    fwd.push(tf);
                    both.push(tb);
                }
            }
            println!(
                "raster n={n} size={w}x{h} fwd_ms={:.1} fwd_bwd_ms={:.1} intersections={isect} cpu_fwd_ms={:.0} cpu_bwd_ms={:.0}",
                median(fwd),
                median(both),
                cpu_f / runs as f64,
                cpu_b / runs as f64
            );
            // per-pass breakdown (serialised, so the sum exceeds the pipelined time slightly)
            let p = Rasterizer::with_profiling(&gpu);
            for i in 0..2 {
                let f = p.forward(&gpu, &gs, &cam, &s).unwrap();
                p.backward(&gpu, &gs, &f, &v_img, &v_depth, &grads, &stats);
                gpu.wait();
                if i == 0 {
                    p.take_profile(); // warm-up
                }
            }
            let passes: Vec<String> = p
                .take_profile()
                .iter()
                .map(|(k, v)| format!("{k}={v:.1}"))
                .collect();
            println!("  passes_ms n={n} size={w}x{h} {}", passes.join(" "));
        }
    }
}
