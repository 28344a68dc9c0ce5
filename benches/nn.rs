//! nn kernel throughput: `cargo bench --bench nn`. One line per case:
//! `nn gemm M×N×K A·Wᵀ|A·B w=F32|F16 ms=<median> gflops=<2MNK / median>`, then conv2d
//! fused attention and whole networks. NN_BENCH_ONLY=1024,conv,sdpa,dino,dpt picks cases.
//! GSD_NN_GEMM=BM,BN,BK,TM,TN picks the GEMM tile; NN_BENCH_RUNS the timed runs (default 7).
//! GEMM lines end with `cpu_ms=<least process CPU ms of a run>` (all threads; a fairer
//! figure than wall time on a loaded machine).
//! NN_BENCH_ROWS compares CPU-kernel variants at 1024³ (see `main`).

use gsd::nets::dpt::{DPTConfig, DptForDepthEstimation};
use gsd::nets::{presets, ViTConfig, ViTModel, Weights};
use gsd::nn::{Conv2d, Ctx, CtxOptions, GemmTile, Tensor};
use std::sync::Arc;
use std::time::Instant;

#[path = "common/seeded.rs"]
mod seeded;
use seeded::values;

fn runs() -> usize {
    std::env::var("NN_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(7)
}

/// CPU time of this process (all threads, the CPU adapter's workers included) in ms: the
/// sum of /proc/self/task/*/schedstat (Linux; 0 elsewhere). Threads that ended are not
/// counted, so only differences over a span where the threads live are meaningful.
fn cpu_ms() -> f64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    let mut ns = 0u64;
    for e in dir.flatten() {
        if let Ok(s) = std::fs::read_to_string(e.path().join("schedstat")) {
            ns += s
                .split_whitespace()
                .next()
                .and_then(|x| x.parse::<u64>().ok())
                .unwrap_or(0);
        }
    }
    ns as f64 / 1e6
}

thread_local! {
    /// Least CPU ms of one timed run of the last `time` call.
    static LAST_CPU_MS: std::cell::Cell<f64> = const { std::cell::Cell::new(0.0) };
}

/// Median ms of `f` (each run submitted and waited for), after one warm-up; the least CPU
/// ms of a run lands in LAST_CPU_MS.
fn time(ctx: &Ctx, f: &dyn Fn() -> Tensor) -> f64 {
    let _ng = ctx.no_grad();
    drop(f());
    ctx.sync();
    let mut cpu = f64::INFINITY;
    let mut ms: Vec<f64> = (0..runs())
        .map(|_| {
            let c = cpu_ms();
            let t = Instant::now();
            let y = f();
            ctx.sync();
            drop(y);
            let ms = t.elapsed().as_secs_f64() * 1e3;
            cpu = cpu.min(cpu_ms() - c);
            ms
        })
        .collect();
    LAST_CPU_MS.set(cpu);
    ms.sort_by(f64::total_cmp);
    ms[ms.len() / 2]
}

fn last_cpu_ms() -> f64 {
    LAST_CPU_MS.get()
}

fn gemm(ctx: &Ctx, m: usize, n: usize, k: usize, f16: bool) {
    let a = ctx.from_slice(&values(m * k, 1), &[m, k]).unwrap();
    let wv = values(n * k, 2);
    // weights stored [out, in] as in `linear`: C = A·Wᵀ
    let w = if f16 {
        ctx.weight(&wv, &[n, k]).unwrap()
    } else {
        ctx.from_slice(&wv, &[n, k]).unwrap()
    };
    let ms = time(ctx, &|| ctx.linear(&a, &w, None).unwrap());
    println!(
        "nn gemm {m}x{n}x{k} A·Wᵀ w={:?} ms={ms:.2} gflops={:.1} cpu_ms={:.1}",
        w.dtype(),
        2.0 * (m * n * k) as f64 / ms / 1e6,
        last_cpu_ms()
    );
}

/// C = A·B with B stored K×N (no transpose).
fn gemm_kn(ctx: &Ctx, m: usize, n: usize, k: usize) {
    let a = ctx.from_slice(&values(m * k, 1), &[m, k]).unwrap();
    let b = ctx.from_slice(&values(n * k, 2), &[k, n]).unwrap();
    let ms = time(ctx, &|| ctx.matmul(&a, &b).unwrap());
    println!(
        "nn gemm {m}x{n}x{k} A·B w=F32 ms={ms:.2} gflops={:.1} cpu_ms={:.1}",
        2.0 * (m * n * k) as f64 / ms / 1e6,
        last_cpu_ms()
    );
}

/// A 3×3 conv c→c over n pictures of size², weights f32 or f16 (as the SVD UNet's are).
fn conv(ctx: &Ctx, n: usize, c: usize, size: usize, f16: bool) {
    let x = ctx
        .from_slice(&values(n * c * size * size, 3), &[n, c, size, size])
        .unwrap();
    let wv = values(c * c * 9, 4);
    let w = if f16 {
        ctx.weight(&wv, &[c, c, 3, 3]).unwrap()
    } else {
        ctx.from_slice(&wv, &[c, c, 3, 3]).unwrap()
    };
    let p = Conv2d {
        padding: (1, 1),
        ..Default::default()
    };
    let ms = time(ctx, &|| ctx.conv2d(&x, &w, None, p).unwrap());
    let flops = 2.0 * (n * c * c * 9 * size * size) as f64;
    println!(
        "nn conv2d 3x3 {c}->{c} {n}x{size}x{size} w={:?} ms={ms:.2} gflops={:.1}",
        w.dtype(),
        flops / ms / 1e6
    );
}

/// The memory-bound ops around the GEMMs of a UNet level (SVD level 1 at 2 frames of
/// 256×256 px: 2048 tokens × 320 channels), with GB/s counted as one read and one write of
/// the tensor per op.
fn rowwise(ctx: &Ctx) {
    let (n, c, hw) = (2, 320, 1024);
    let x = ctx
        .from_slice(&values(n * c * hw, 5), &[n, c, 32, 32])
        .unwrap();
    let t = ctx.reshape(&x, &[n * hw, c]).unwrap();
    let w = ctx.from_slice(&values(c, 6), &[c]).unwrap();
    let bytes = (2 * 4 * n * c * hw) as f64;
    let cases: [(&str, &dyn Fn() -> Tensor); 5] = [
        ("layer_norm 2048x320", &|| {
            ctx.layer_norm(&t, Some(&w), Some(&w), 1e-5).unwrap()
        }),
        ("group_norm 2x320x32x32 g=32", &|| {
            ctx.group_norm(&x, 32, Some(&w), Some(&w), 1e-6).unwrap()
        }),
        ("add 2048x320 + [320]", &|| ctx.add(&t, &w).unwrap()),
        ("silu 2048x320", &|| ctx.silu(&t).unwrap()),
        ("permute 2x320x1024 -> 2x1024x320", &|| {
            ctx.permute(&ctx.reshape(&x, &[n, c, hw]).unwrap(), &[0, 2, 1])
                .unwrap()
        }),
    ];
    for (name, f) in cases {
        let ms = time(ctx, f);
        println!("nn {name} ms={ms:.3} gbps={:.2}", bytes / ms / 1e6);
    }
}

/// Fused attention forward, one head of 64 (4·L²·64 FLOPs counted).
fn attention(ctx: &Ctx, l: usize) {
    let d = 64;
    let q = ctx.from_slice(&values(l * d, 5), &[1, l, d]).unwrap();
    let k = ctx.from_slice(&values(l * d, 6), &[1, l, d]).unwrap();
    let v = ctx.from_slice(&values(l * d, 7), &[1, l, d]).unwrap();
    let ms = time(ctx, &|| ctx.sdpa(&q, &k, &v, 0.125).unwrap());
    println!(
        "nn sdpa L={l} d={d} ms={ms:.1} gflops={:.2}",
        4.0 * (l * l * d) as f64 / ms / 1e6
    );
    if l > 1024 {
        return;
    }
    // forward and backward (the backward recomputes the probabilities twice)
    let (q, k, v) = (q.with_grad(), k.with_grad(), v.with_grad());
    let g = ctx.from_slice(&values(l * d, 8), &[1, l, d]).unwrap();
    let mut ms: Vec<f64> = (0..runs())
        .map(|_| {
            let t = Instant::now();
            let y = ctx.sdpa(&q, &k, &v, 0.125).unwrap();
            let grads = ctx.backward_with(&[(&y, &g)]).unwrap();
            ctx.sync();
            drop(grads);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    println!("nn sdpa fwd+bwd L={l} d={d} ms={:.1}", ms[ms.len() / 2]);
}

/// DINO ViT-S/16 (the real config, random weights) at 224²: forward, and forward plus the
/// input gradient the semantic guidance needs.
fn dino(ctx: &Ctx) {
    let config = ViTConfig::from_json(presets::DINO_VITS16).unwrap();
    let model = ViTModel::new(ctx, &config, &Weights::random(1)).unwrap();
    let x = ctx
        .from_slice(&values(3 * 224 * 224, 9), &[1, 3, 224, 224])
        .unwrap();
    let ms = time(ctx, &|| model.forward(ctx, &x).unwrap());
    println!("nn dino vits16 224x224 forward ms={ms:.1}");
    let x = x.with_grad();
    let mut ms: Vec<f64> = (0..runs())
        .map(|_| {
            let t = Instant::now();
            let y = model.forward(ctx, &x).unwrap();
            let loss = ctx.mean_all(&y).unwrap();
            let grads = ctx.backward(&loss).unwrap();
            ctx.sync();
            drop(grads);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    println!(
        "nn dino vits16 224x224 forward+input_grad ms={:.1}",
        ms[ms.len() / 2]
    );
}

/// DPT-Hybrid (the real config, random weights) at 384×512, the input `gsd depth` gives a 4:3
/// photo: forward only, 2 timed runs (NN_BENCH_NET_RUNS) after a warm-up.
fn dpt_hybrid(ctx: &Ctx) {
    let config = DPTConfig::from_json(presets::DPT_HYBRID_MIDAS).unwrap();
    let model = DptForDepthEstimation::new(ctx, &config, &Weights::random(2)).unwrap();
    let x = ctx
        .from_slice(&values(3 * 384 * 512, 10), &[1, 3, 384, 512])
        .unwrap();
    let _ng = ctx.no_grad();
    let runs = std::env::var("NN_BENCH_NET_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2usize);
    let mut ms: Vec<f64> = (0..=runs)
        .map(|_| {
            let t = Instant::now();
            let y = model.forward(ctx, &x).unwrap();
            ctx.sync();
            drop(y);
            t.elapsed().as_secs_f64() * 1e3
        })
        .skip(1)
        .collect();
    ms.sort_by(f64::total_cmp);
    println!(
        "nn dpt_hybrid 384x512 forward ms={:.0} pool_mib={}",
        ms[ms.len() / 2],
        {
            let s = ctx.pool_stats();
            (s.live_bytes + s.free_bytes) >> 20
        }
    );
}

fn main() {
    let gpu = Arc::new(gsd::gpu::Gpu::new(None).expect("a wgpu adapter"));
    eprintln!("adapter: {} (f16: {})", gpu.info.name, gpu.info.f16);
    let opts = CtxOptions {
        gemm_tile: std::env::var("GSD_NN_GEMM")
            .ok()
            .and_then(|s| GemmTile::parse(&s)),
        ..Default::default()
    };
    let ctx = Ctx::with_options(gpu, opts);
    eprintln!(
        "gemm: {} (subgroups {} of {}..{} lanes)",
        if ctx.gemm_rows() {
            "matmul_rows (CPU kernel) for aligned shapes".to_string()
        } else {
            format!("tiled {:?}", ctx.gemm_tile())
        },
        ctx.gpu.info.subgroups,
        ctx.gpu.info.subgroup_min,
        ctx.gpu.info.subgroup_max
    );
    // NN_BENCH_ROWS=V1;V2;… (each `-` for the built-in CPU kernel or a GSD_NN_ROWS_WGSL
    // value PATH:TM:BN): the 1024³ GEMMs of every variant in turn, NN_BENCH_ROUNDS times
    // (default 3), so variants are compared under the same load; nothing else runs.
    if let Ok(list) = std::env::var("NN_BENCH_ROWS") {
        let rounds = std::env::var("NN_BENCH_ROUNDS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(3);
        for round in 0..rounds {
            for v in list.split(';').filter(|v| !v.is_empty()) {
                if v == "-" {
                    std::env::remove_var("GSD_NN_ROWS_WGSL");
                } else {
                    std::env::set_var("GSD_NN_ROWS_WGSL", v);
                }
                println!("round {round} rows {v}");
                for f16 in [false, true] {
                    gemm(&ctx, 1024, 1024, 1024, f16);
                }
                gemm_kn(&ctx, 1024, 1024, 1024);
            }
        }
        return;
    }
    let only = std::env::var("NN_BENCH_ONLY").unwrap_or_default();
    for (m, n, k) in [(256, 256, 256), (1024, 1024, 1024), (2048, 2048, 1024)] {
        if !only.is_empty() && !only.contains(&m.to_string()) {
            continue;
        }
        for f16 in [false, true] {
            gemm(&ctx, m, n, k, f16);
        }
        gemm_kn(&ctx, m, n, k);
    }
    if only.is_empty() || only.contains("conv") {
        conv(&ctx, 1, 64, 128, false);
        // the SVD UNet's first and deepest levels at 2 frames of 256×256 px
        conv(&ctx, 2, 320, 32, true);
        conv(&ctx, 2, 1280, 4, true);
    }
    if only.is_empty() || only.contains("rowwise") {
        rowwise(&ctx);
    }
    if only.is_empty() || only.contains("dino") {
        dino(&ctx);
    }
    if only.is_empty() || only.contains("dpt") {
        dpt_hybrid(&ctx);
    }
    if only.is_empty() || only.contains("sdpa") {
        for l in [1024, 4096] {
            attention(&ctx, l);
        }
    }
}
