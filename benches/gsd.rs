//! `cargo bench --bench gsd`: one GSD step. The render half (src/prior/gsd_render.rs)
//! on a random forward-facing scene: the trajectory's forward renders, the frames tensor, the
//! warped-depth targets, L_depth, and the backward of a frames gradient plus L_depth into the
//! Gaussians; then the network half (src/prior/gsd_step.rs) on the tiny backend, unguided
//! (Eq. 6) and guided (Eq. 7–14), as a ratio to the render half of the same process. Median
//! of the runs after two warm-ups, one summary line per case.
//! `GSD_BENCH_QUICK=1` runs 3 times; `GSD_BENCH_N` sets the Gaussian count (default 10k).

use gsd::gpu::Gpu;
use gsd::nn::Ctx;
use gsd::prior::backend::GsdNets;
use gsd::prior::gsd_render::{trajectory_cameras, GsdRender, PriorMono, TrajectoryDepthConfig};
use gsd::prior::gsd_step::{self, GsdSettings, Semantic, StepInputs};
use gsd::render::raster::{GpuGrads, GpuSplats, Rasterizer};
use gsd::render::RenderSettings;
use gsd::splat::demo::random_scene;
use std::sync::Arc;
use std::time::Instant;

const FRAMES: usize = 4;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    let gpu = Arc::new(Gpu::new(None).expect("GPU adapter"));
    eprintln!("adapter: {}", gpu.info.name);
    let ctx = Ctx::new(gpu.clone());
    let quick = std::env::var("GSD_BENCH_QUICK").is_ok();
    let runs = if quick { 3 } else { 10 };
    let n = std::env::var("GSD_BENCH_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000);
    let g = GsdRender::new(&gpu);
    let rast = Rasterizer::new(&gpu);
    let settings = RenderSettings::default();
    let cfg = TrajectoryDepthConfig::default();
    for (w, h) in [(64u32, 64u32), (256, 192)] {
        let (splats, vj) = random_scene(42, n, w, h);
        let mut vk = vj;
        vk.world_to_camera[0][3] = -0.3;
        let cams = trajectory_cameras(&vj, &vk, FRAMES, 3, (w, h)).unwrap();
        let gs = GpuSplats::upload(&gpu, &splats).unwrap();
        let into = GpuGrads::new(&gpu, &gs);
        let px = (w * h) as usize;
        let mono: Vec<f32> = (0..px).map(|p| 1.0 + (p % w as usize) as f32).collect();
        let pm = PriorMono::new(&gpu, &mono, (w, h), (w, h), true).unwrap();
        let grad = ctx
            .from_slice(
                &vec![1e-3; FRAMES * 3 * px],
                &[FRAMES, 3, h as usize, w as usize],
            )
            .unwrap();
        let phases = [
            "render",
            "frames_tensor",
            "targets",
            "depth_loss",
            "backward",
        ];
        let mut times: Vec<Vec<f64>> = vec![Vec::new(); phases.len()];
        let mut totals = Vec::new();
        for i in 0..runs + 2 {
            let mut t = Instant::now();
            let start = t;
            let mut lap = |k: usize, times: &mut Vec<Vec<f64>>| {
                ctx.sync();
                let now = Instant::now();
                if i >= 2 {
                    times[k].push((now - t).as_secs_f64() * 1e3);
                }
                t = now;
            };
            let r = g.render(&gpu, &rast, &gs, &cams, &settings).unwrap();
            lap(0, &mut times);
            let frames = g.frames_tensor(&ctx, &r).unwrap();
            lap(1, &mut times);
            let targets = g.warped_targets(&gpu, &ctx, &r, &pm, &cfg).unwrap();
            lap(2, &mut times);
            let loss = g.depth_loss(&gpu, &r, &targets, &cfg).unwrap();
            lap(3, &mut times);
            g.backward(&gpu, &ctx, &rast, &gs, &r, Some(&grad), Some(&loss), &into)
                .unwrap();
            lap(4, &mut times);
            drop(frames);
            if i >= 2 {
                totals.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
        // the rasterizer alone, for the non-rasterizer share
        let (v_img, v_depth) = (
            gpu.buffer("v_img", 16 * px as u64),
            gpu.buffer("v_depth", 4 * px as u64),
        );
        let stats = gsd::render::raster::new_stats(&gpu, gs.n);
        let mut raster_only = Vec::new();
        for i in 0..runs + 2 {
            let t = Instant::now();
            for c in &cams {
                let f = rast.forward(&gpu, &gs, c, &settings).unwrap();
                rast.backward(&gpu, &gs, &f, &v_img, &v_depth, &into, &stats);
            }
            gpu.wait();
            if i >= 2 {
                raster_only.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        let parts: Vec<String> = phases
            .iter()
            .zip(&times)
            .map(|(p, v)| format!("{p} {:.1}", median(v.clone())))
            .collect();
        println!(
            "gsd_render {FRAMES} frames {w}x{h} {n} Gaussians: {:.1} ms per step (median of {runs}; ms: {}; rasterizer forward+backward alone {:.1})",
            median(totals),
            parts.join(", "),
            median(raster_only)
        );
    }
    network_half(&gpu, &ctx, &g, &rast, runs.min(3));
}

/// The tiny backend's step on 4 frames at 16×16 (F = the tiny UNet's 4), unguided and
/// guided, against the render half of the same frames.
fn network_half(gpu: &Gpu, ctx: &Ctx, g: &GsdRender, rast: &Rasterizer, runs: usize) {
    let nets = GsdNets::tiny(ctx, 1).expect("tiny backend");
    let (w, h) = (16u32, 16u32);
    let (splats, vj) = random_scene(7, 2000, w, h);
    let mut vk = vj;
    vk.world_to_camera[0][3] = -0.3;
    let cams = trajectory_cameras(&vj, &vk, FRAMES, 2, (w, h)).unwrap();
    let gs = GpuSplats::upload(gpu, &splats).unwrap();
    let settings = RenderSettings::default();
    let time = |f: &mut dyn FnMut()| -> f64 {
        let mut v = Vec::new();
        for i in 0..runs + 1 {
            let t = Instant::now();
            f();
            ctx.sync();
            if i >= 1 {
                v.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        median(v)
    };
    let render_ms = time(&mut || {
        let r = g.render(gpu, rast, &gs, &cams, &settings).unwrap();
        g.frames_tensor(ctx, &r).unwrap();
    });
    let r = g.render(gpu, rast, &gs, &cams, &settings).unwrap();
    let frames = g.frames_tensor(ctx, &r).unwrap();
    let y = ctx.narrow(&frames, 0, 0, 1).unwrap();
    let aug = ctx.zeros(y.shape()).unwrap();
    let depth = ctx
        .from_slice(&vec![1.0; FRAMES * 256], &[FRAMES, 16, 16])
        .unwrap();
    let mask = ctx
        .from_slice(&vec![1.0; FRAMES * 256], &[FRAMES, 16, 16])
        .unwrap();
    for (case, semantic, depth_on) in [
        ("unguided", Semantic::Off, false),
        ("guided", Semantic::Dino, true),
    ] {
        let s = GsdSettings {
            semantic,
            depth_guidance: depth_on,
            ..Default::default()
        };
        let cond = gsd_step::condition(ctx, &nets, &s, &y, &y, &aug).unwrap();
        let ms = time(&mut || {
            let inp = StepInputs {
                frames: &frames,
                cond: &cond,
                s: 1,
                warped: depth_on.then_some((&depth, &mask)),
                t: 200,
                start_noise: None,
                preview: false,
            };
            gsd_step::gsd_step(ctx, &nets, &s, &inp).unwrap();
        });
        println!(
            "gsd step tiny {case} {FRAMES} frames {w}x{h}: {ms:.1} ms (median of {runs}; {:.1}x the render half's {render_ms:.1} ms)",
            ms / render_ms.max(1e-9)
        );
    }
}
