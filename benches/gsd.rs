//! `cargo bench --bench gsd`: one GSD step.
//! - `gsd_render`: the render half (src/prior/gsd_render.rs) on a random forward-facing scene,
//!   per phase: the trajectory's forward renders, the frames tensor, the warped-depth targets,
//!   L_depth, and the backward of a frames gradient plus L_depth into the Gaussians.
//! - `gsd step tiny`: one whole step on the tiny backend as the trainer runs it, unguided
//!   (Eq. 6) and guided (Eq. 7–14), with each phase's time (`Ctx::phase`: render,
//!   frames_tensor, targets, vae_encode, inversion (the DDIM arithmetic), unet, vae_decode,
//!   dino, dpt, guidance_backward (decoder, DINO and DPT backward), vae_encode_backward,
//!   depth_loss, rasterizer_backward, other) and the share outside the networks (goal < 20 %).
//! - `gsd plan`: the full-size step at the defaults: FLOPs from the shapes, the weights'
//!   bytes, and with GSD_BENCH_FULL=1 the activation peak of each phase measured on the
//!   full-size networks with seeded random weights (no files) and extrapolated to the
//!   defaults; the goal is a step that fits a 24 GB GPU.
//!
//! Medians after warm-ups, one summary line per case. `GSD_BENCH_QUICK=1` runs 3 times;
//! `GSD_BENCH_N` sets the Gaussian count of the render half (default 10k).

use gsd::gpu::Gpu;
use gsd::nets::dpt::midas_input_size;
use gsd::nets::svd_unet::{UNetSpatioTemporalConditionModel, UNetSpatioTemporalConfig};
use gsd::nets::svd_vae::AutoencoderKLTemporalDecoder;
use gsd::nets::{ClipVisionModel, DptForDepthEstimation, ViTModel, Weights};
use gsd::nn::{Ctx, Tensor};
use gsd::prior::backend::GsdNets;
use gsd::prior::gsd::{GsdSettings, Semantic};
use gsd::prior::gsd_render::{prior_size_in, trajectory_cameras, GsdRender, TrajectoryDepthConfig};
use gsd::prior::gsd_step::{self, StepInputs};
use gsd::prior::mono_depth::MonoMap;
use gsd::prior::video::VideoSettings;
use gsd::render::demo::random_scene;
use gsd::render::raster::{GpuGrads, GpuSplats, Rasterizer};
use gsd::render::RenderSettings;
use gsd::train::gsd::GsdConfig;
use std::sync::Arc;
use std::time::Instant;

#[path = "common/seeded.rs"]
mod seeded;
#[path = "common/svd_plan.rs"]
mod svd_plan;
use seeded::values;
use svd_plan::*;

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
        let pm = MonoMap::resized(&gpu, &mono, (w, h), (w, h), true).unwrap();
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
    tiny_step(&gpu, &ctx, &g, &rast, runs.min(3));
    full_size_plan(
        &ctx,
        std::env::var("GSD_BENCH_FULL").is_ok_and(|v| v == "1"),
    );
}

/// Network phases of a step (the rest is render, warp, losses, the rasterizer backward, the
/// DDIM arithmetic and glue).
const NETWORK: [&str; 7] = [
    "vae_encode",
    "unet",
    "vae_decode",
    "dino",
    "dpt",
    "guidance_backward",
    "vae_encode_backward",
];

/// One whole GSD step on the tiny backend, as the trainer's objective runs it (render,
/// frames tensor, warped targets, the network step, L_depth, the rasterizer backward), 4
/// frames at 16×16, unguided and guided: each phase's median over the runs and the share of
/// the step outside the networks (goal < 20 %).
fn tiny_step(gpu: &Gpu, ctx: &Ctx, g: &GsdRender, rast: &Rasterizer, runs: usize) {
    let nets = GsdNets::tiny(ctx, 1).expect("tiny backend");
    let (w, h) = (16u32, 16u32);
    let (splats, vj) = random_scene(7, 2000, w, h);
    let mut vk = vj;
    vk.world_to_camera[0][3] = -0.3;
    let cams = trajectory_cameras(&vj, &vk, FRAMES, 2, (w, h)).unwrap();
    let gs = GpuSplats::upload(gpu, &splats).unwrap();
    let into = GpuGrads::new(gpu, &gs);
    let settings = RenderSettings::default();
    let px = (w * h) as usize;
    let mono: Vec<f32> = (0..px).map(|p| 1.0 + (p % w as usize) as f32).collect();
    let pm = MonoMap::resized(gpu, &mono, (w, h), (w, h), true).unwrap();
    let dcfg = TrajectoryDepthConfig::default();
    let r = g.render(gpu, rast, &gs, &cams, &settings).unwrap();
    let frames = g.frames_tensor(ctx, &r).unwrap();
    let y = ctx.narrow(&frames, 0, 0, 1).unwrap();
    let aug = ctx.zeros(y.shape()).unwrap();
    drop((r, frames));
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
        let mut per_phase: Vec<(&'static str, Vec<f64>)> = Vec::new();
        let mut totals = Vec::new();
        for i in 0..runs + 1 {
            ctx.sync();
            ctx.start_profile();
            let t = Instant::now();
            let r = ctx.phase("render", || g.render(gpu, rast, &gs, &cams, &settings));
            let r = r.unwrap();
            let frames = ctx
                .phase("frames_tensor", || g.frames_tensor(ctx, &r))
                .unwrap();
            let targets = ctx
                .phase("targets", || g.warped_targets(gpu, ctx, &r, &pm, &dcfg))
                .unwrap();
            let out = gsd_step::gsd_step(
                ctx,
                &nets,
                &s,
                &StepInputs {
                    frames: &frames,
                    cond: &cond,
                    s: 1,
                    warped: depth_on.then_some((&targets.depth, &targets.mask)),
                    t: 200,
                    start_noise: None,
                    trajectory: None,
                    preview: false,
                },
            )
            .unwrap();
            let loss = ctx
                .phase("depth_loss", || g.depth_loss(gpu, &r, &targets, &dcfg))
                .unwrap();
            ctx.phase("rasterizer_backward", || {
                let grad = Some(&out.grad_frames);
                g.backward(gpu, ctx, rast, &gs, &r, grad, Some(&loss), &into)
            })
            .unwrap();
            ctx.sync();
            let total = t.elapsed().as_secs_f64() * 1e3;
            let phases = ctx.take_profile();
            if i == 0 {
                continue; // warm-up (pipelines compiled)
            }
            let named: f64 = phases.iter().map(|p| p.ms).sum();
            for (name, ms) in phases
                .iter()
                .map(|p| (p.name, p.ms))
                .chain([("other", total - named)])
            {
                match per_phase.iter_mut().find(|(n, _)| *n == name) {
                    Some((_, v)) => v.push(ms),
                    None => per_phase.push((name, vec![ms])),
                }
            }
            totals.push(total);
        }
        let total = median(totals);
        let parts: Vec<(&str, f64)> = per_phase.into_iter().map(|(n, v)| (n, median(v))).collect();
        let network: f64 = parts
            .iter()
            .filter(|(n, _)| NETWORK.contains(n))
            .map(|(_, ms)| ms)
            .sum();
        let list: Vec<String> = parts.iter().map(|(n, ms)| format!("{n} {ms:.1}")).collect();
        println!(
            "gsd step tiny {case} {FRAMES} frames {w}x{h}: {total:.1} ms (median of {runs}; ms: {}); \
             non-network share {:.1}% (goal < 20%)",
            list.join(", "),
            100.0 * (1.0 - network / total.max(1e-9))
        );
    }
}

/// Tensor bytes `f` needs beyond what is live before it: the most that was live at once
/// (the pool's free lists, which keep one buffer per size class ever used, are left out:
/// at full size im2col buffers are capped by `conv_col_bytes` while at the measured sizes
/// they are not, so the free lists do not extrapolate).
fn extra_bytes(ctx: &Ctx, f: impl FnOnce()) -> u64 {
    ctx.trim_pool();
    let base = ctx.pool_stats().live_bytes;
    f();
    ctx.sync();
    ctx.pool_stats().peak_live_bytes.saturating_sub(base)
}

/// The line a + b·x through two measured (x, bytes) points, at x.
fn extrapolate(p: [(usize, u64); 2], x: usize) -> u64 {
    let [(x1, y1), (x2, y2)] = p.map(|(x, y)| (x as f64, y as f64));
    (y1 + (y2 - y1) / (x2 - x1) * (x as f64 - x1)).max(0.0) as u64
}

fn mib(b: u64) -> u64 {
    b >> 20
}

/// [`extra_bytes`] of `net` on a seeded input of `shape` that requires its gradient, and
/// the backward of a fixed pseudo-random projection of the output.
fn grad_bytes(ctx: &Ctx, shape: &[usize], net: impl Fn(&Tensor) -> Tensor) -> u64 {
    extra_bytes(ctx, || {
        let n = shape.iter().product();
        let x = ctx.from_slice(&values(n, 3), shape).unwrap().with_grad();
        let y = net(&x);
        let p = ctx.from_slice(&values(y.numel(), 9), y.shape()).unwrap();
        let loss = ctx.sum_all(&ctx.mul(&y, &p).unwrap()).unwrap();
        drop(ctx.backward(&loss).unwrap());
    })
}

/// The full-size step at the defaults (img2vid's 14 frames; LLFF's 504×378 at long side
/// 512 → 512×384; K inversion steps, semantic and depth guidance through the decoder, no
/// CFG): FLOPs from the shapes and the weights' bytes; with GSD_BENCH_FULL=1 also the
/// activation peak of each phase, measured on the full-size networks (seeded random f16
/// weights) at two small sizes and extrapolated linearly in frames × pixels (every
/// activation is linear in them: attention is fused, so no buffer grows with tokens²).
fn full_size_plan(ctx: &Ctx, measure: bool) {
    let s = GsdSettings::default();
    let v = VideoSettings::default();
    let f = 14usize;
    let (w, h) = prior_size_in(504, 378, GsdConfig::default().long_side, 64);
    let (w, h) = (w as usize, h as usize);
    let (lh, lw) = (h / 8, w / 8);
    let unet_c = UNetSpatioTemporalConfig::published();
    let vae_c = vae_published();
    let dino_c = dino_vits16_published();
    let dpt_c = dpt_hybrid_published();
    let (dw, dh) = midas_input_size(w, h, dpt_c.image_size);
    let k = s.inversion_steps;
    // K inversion steps, ε̂ at t − τ (the decoder-path guidance reuses it), ε̂ at t
    let unet_calls = k + 2;
    // checkpointed passes run forward, then recompute + backward (2×) in the backward; the
    // guidance runs at x_t and x_{t−τ}
    let parts = [
        ("vae_encode+backward", 4.0 * encode_flops(&vae_c, f, h, w)),
        (
            "unet",
            unet_calls as f64 * unet_flops(&unet_c, 1, f, lh, lw),
        ),
        (
            "vae_decode+backward",
            2.0 * 4.0 * decode_flops(&vae_c, f, lh, lw),
        ),
        ("dino+backward", 2.0 * 3.0 * vit_flops(&dino_c)),
        (
            "dpt+backward",
            2.0 * 3.0 * f as f64 * dpt_hybrid_flops(&dpt_c, dh, dw),
        ),
    ];
    let total: f64 = parts.iter().map(|(_, v)| v).sum();
    let list: Vec<String> = parts
        .iter()
        .map(|(n, v)| format!("{n} {:.2}", v / 1e12))
        .collect();
    println!(
        "gsd plan full-size defaults: {f} frames {w}x{h} (latent {lw}x{lh}, DPT at {dw}x{dh}), \
         K={k}, {unet_calls} UNet calls, guided (DINO + depth, decoder path), no CFG: {:.1} TFLOP \
         per step (TFLOP: {})",
        total / 1e12,
        list.join(", ")
    );
    let f16 = ctx.gpu.info.f16;
    let shapes = |build: &dyn Fn(&Weights)| {
        let w = Weights::shapes_only();
        build(&w);
        requested_bytes(&w, f16)
    };
    let weights = [
        (
            "unet",
            shapes(&|w| drop(UNetSpatioTemporalConditionModel::new(ctx, &unet_c, w).unwrap())),
        ),
        (
            "vae",
            shapes(&|w| drop(AutoencoderKLTemporalDecoder::new(ctx, &vae_c, w).unwrap())),
        ),
        (
            "clip",
            shapes(&|w| drop(ClipVisionModel::new(ctx, &clip_published(), w).unwrap())),
        ),
        (
            "dino",
            shapes(&|w| drop(ViTModel::new(ctx, &dino_c, w).unwrap())),
        ),
        (
            "dpt",
            shapes(&|w| drop(DptForDepthEstimation::new(ctx, &dpt_c, w).unwrap())),
        ),
    ];
    let weight_total: u64 = weights.iter().map(|(_, (b, _))| b).sum();
    let list: Vec<String> = weights
        .iter()
        .map(|(n, (b, p))| format!("{n} {} ({:.0}M params)", mib(*b), *p as f64 / 1e6))
        .collect();
    println!(
        "gsd plan weights (f16: {f16}): {} MiB ({})",
        mib(weight_total),
        list.join(", ")
    );
    if !measure {
        eprintln!(
            "gsd plan: activation peaks skipped (GSD_BENCH_FULL=1 measures them on the \
             full-size networks; minutes on lavapipe)"
        );
        return;
    }
    let rw = |seed| Weights::random(seed).with_f16(f16);
    let grad_enabled = ctx.enable_grad();
    // UNet, no gradient: 2 frames of 8×8 and 16×16 latents
    let unet = UNetSpatioTemporalConditionModel::new(ctx, &unet_c, &rw(11)).unwrap();
    let dc = unet_c.levels().unwrap().cross_dim[0];
    let unet_at = |fr: usize, side: usize| {
        let bytes = extra_bytes(ctx, || {
            let _ng = ctx.no_grad();
            let x = ctx
                .from_slice(&values(fr * 8 * side * side, 1), &[1, fr, 8, side, side])
                .unwrap();
            let c = ctx.from_slice(&values(dc, 2), &[1, 1, dc]).unwrap();
            drop(
                unet.forward(ctx, &x, &[0.4], &c, &[6.0, 127.0, 0.02])
                    .unwrap(),
            );
        });
        (fr * side * side, bytes)
    };
    let unet_pts = [unet_at(2, 8), unet_at(2, 16)];
    let unet_plan = extrapolate(unet_pts, f * lh * lw);
    drop(unet);
    // VAE encoder with its input gradient (checkpointed chunks): 1 frame of 32² and 64² px
    let vae = AutoencoderKLTemporalDecoder::new(ctx, &vae_c, &rw(12)).unwrap();
    let enc_at = |side: usize| {
        let bytes = grad_bytes(ctx, &[1, 3, side, side], |x| {
            vae.encode_checkpointed(ctx, x, v.encode_chunk)
                .unwrap()
                .mean
        });
        (side * side, bytes)
    };
    let enc_pts = [enc_at(32), enc_at(64)];
    let enc_plan = extrapolate(enc_pts, v.encode_chunk.min(f) * h * w);
    // temporal decoder with its latent gradient: 2 frames of 4×4 and 8×8 latents
    let dec_at = |side: usize| {
        let bytes = grad_bytes(ctx, &[2, 4, side, side], |z| {
            vae.decode_chunked_checkpointed(ctx, z, v.decode_chunk)
                .unwrap()
        });
        (2 * 64 * side * side, bytes)
    };
    let dec_pts = [dec_at(4), dec_at(8)];
    let dec_plan = extrapolate(dec_pts, v.decode_chunk.min(f) * h * w);
    let by_chunk: Vec<String> = [14, 8, 7, 4, 2, 1]
        .iter()
        .map(|&c| format!("{c}: {}", mib(extrapolate(dec_pts, c * h * w))))
        .collect();
    drop(vae);
    // DPT with its input gradient, 1 frame of 128×96 and 256×192 px; DINO at its 224
    let dpt = DptForDepthEstimation::new(ctx, &dpt_c, &rw(13)).unwrap();
    let dpt_at = |(pw, ph): (usize, usize)| {
        let bytes = grad_bytes(ctx, &[1, 3, ph, pw], |x| dpt.forward(ctx, x).unwrap());
        (pw * ph, bytes)
    };
    let dpt_pts = [dpt_at((128, 96)), dpt_at((256, 192))];
    // dpt_depth checkpoints each frame: one frame's activations, plus every frame's input
    // and output kept for the backward
    let dpt_plan = extrapolate(dpt_pts, dw * dh) + (f as u64 - 1) * 4 * 4 * (dw * dh) as u64;
    drop(dpt);
    let dino = ViTModel::new(ctx, &dino_c, &rw(14)).unwrap();
    let side = dino_c.image_size;
    let dino_plan = grad_bytes(ctx, &[1, 3, side, side], |x| dino.forward(ctx, x).unwrap());
    drop((dino, grad_enabled));
    let pts =
        |p: [(usize, u64); 2]| format!("{}@{} {}@{}", mib(p[0].1), p[0].0, mib(p[1].1), p[1].0);
    println!(
        "gsd plan measured MiB@frames·px: unet no-grad {} (latent px); vae encode+grad {}; \
         vae decode+grad {} (latent px·64); dpt+grad {}; dino+grad {} at {side}²",
        pts(unet_pts),
        pts(enc_pts),
        pts(dec_pts),
        pts(dpt_pts),
        mib(dino_plan)
    );
    println!(
        "gsd plan decoder+grad MiB by decode_chunk at {w}x{h}: {}",
        by_chunk.join(", ")
    );
    // the guidance energy holds the decoded frames' DPT and DINO graphs while the decoder's
    // checkpoints recompute in their backward: counted together (an upper bound)
    let guidance = dec_plan + dpt_plan + dino_plan;
    let phases = [
        ("unet call", unet_plan),
        ("encoder backward", enc_plan),
        ("guidance (decoder + dpt + dino with grad)", guidance),
    ];
    let peak = weight_total + phases.iter().map(|(_, b)| *b).max().unwrap_or(0);
    let list: Vec<String> = phases
        .iter()
        .map(|(n, b)| format!("{n} {}", mib(*b)))
        .collect();
    println!(
        "gsd plan peak at the defaults: {} MiB = weights {} + the largest phase (MiB: {}; decoder \
         {} (decode_chunk {}), dpt {} ({f} frames, one at a time), dino {}); fits 24 GiB: {}",
        mib(peak),
        mib(weight_total),
        list.join(", "),
        mib(dec_plan),
        v.decode_chunk,
        mib(dpt_plan),
        mib(dino_plan),
        if peak <= 24 << 30 { "yes" } else { "no" }
    );
}
