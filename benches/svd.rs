//! Stable Video Diffusion throughput: `cargo bench --bench svd`. One line per case:
//! `svd <net> <config> <case> <shape> ms=<median> gflop=<FLOPs of one call, from the shapes>
//! gflops=<gflop / median> vs_gemm=<gflops / the GEMM baseline's> peak_mib=<pool bytes>
//! dispatches=<per call>`.
//! The baseline, `svd gemm 2048x2048x1024` (as benches/nn.rs measures it, f16 weights where
//! the adapter has f16), runs first in the same process; the networks are GEMM-bound, so
//! vs_gemm says how much of the adapter's matrix throughput a call reaches.
//!
//! - `unet tiny`: the fixture config (tests/fixtures/svd/unet), B=1, 3 frames of 12×16 latents;
//!   `unet full`: the published img2vid-xt config, one call at 2 frames of 256×256 px (latent
//!   32×32; the goal is vs_gemm ≥ 0.5); `unet plan`: the peak device memory a 14-frame
//!   576×1024 call needs by the plan below, computed from the shapes (not run);
//! - `vae tiny|full`: encode (posterior mean), decode (2 frames as one video) and encode with
//!   the input gradient through `encode_checkpointed` (what the GSD loop needs), 2 frames of
//!   64×64 (tiny) or SVD_BENCH_VAE_SIZE² px (full, default 256);
//! - `clip tiny|full`: the image encoder (`image_embeds`), B=1 at the config's image_size
//!   (the fixture's 32, the published 224).
//!
//! Full-size cases use seeded random weights made in memory (no files), f16 on the device
//! where the adapter has it, and run only with SVD_BENCH_FULL=1 (minutes on lavapipe).
//! Environment: SVD_BENCH_RUNS timed runs per case (default 3; full cases run once after the
//! warm-up), SVD_BENCH_FULL=1 the full-size cases, SVD_BENCH_FULL_LATENT the full UNet's
//! latent side (default 32; 16 for a 128×128 px call on slow adapters), SVD_BENCH_VAE_SIZE
//! the full VAE's H = W (default 256), SVD_BENCH_ONLY=unet|vae|clip one network.
//!
//! FLOPs count convs, linears and the attention products (2 per multiply-add); norms,
//! activations and copies are not counted (a backward as 2× the forward plus the
//! checkpoint's recomputation). Peak bytes: the buffer pool's live + free bytes after the
//! timed runs (the pool is trimmed before them and keeps what it allocates), so weights
//! included.

use gsd::nets::svd_unet::{UNetSpatioTemporalConditionModel, UNetSpatioTemporalConfig};
use gsd::nets::svd_vae::{AutoencoderKLTemporalDecoder, AutoencoderKLTemporalDecoderConfig};
use gsd::nets::{ClipVisionConfig, ClipVisionModel, Weights};
use gsd::nn::{Ctx, Tensor};
use std::sync::Arc;
use std::time::Instant;

/// Frames of the VAE cases.
const FRAMES: usize = 2;

/// Seeded values in [-0.5, 0.5).
fn values(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1664525).wrapping_add(1013904223);
            (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        })
        .collect()
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// What [`time`] measured.
struct Timing {
    /// Median of the timed runs.
    ms: f64,
    /// Pool live + free bytes after the runs.
    peak_bytes: u64,
    /// Dispatches of one call (the warm-up's).
    dispatches: u64,
}

/// Times `f` (each call submitted and waited for): one warm-up, then `runs` timed calls.
/// The caller decides about gradients (`ctx.no_grad()` for inference cases).
fn time(ctx: &Ctx, runs: usize, f: &dyn Fn() -> Tensor) -> Timing {
    // recorded uploads may still use idle pool buffers: submit them before the trim
    ctx.sync();
    ctx.trim_pool();
    let d0 = ctx.dispatch_count();
    drop(f());
    ctx.sync();
    let dispatches = ctx.dispatch_count() - d0;
    let mut ms: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let t = Instant::now();
            let y = f();
            ctx.sync();
            drop(y);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let s = ctx.pool_stats();
    Timing {
        ms: ms[ms.len() / 2],
        peak_bytes: s.live_bytes + s.free_bytes,
        dispatches,
    }
}

/// The summary line of one case; returns its GFLOP/s.
fn report(what: &str, flops: f64, t: &Timing, gemm: f64, extra: &str) -> f64 {
    let gflops = flops / t.ms / 1e6;
    println!(
        "svd {what} ms={:.1} gflop={:.4} gflops={gflops:.2} vs_gemm={:.3} peak_mib={} \
         dispatches={}{extra}",
        t.ms,
        flops / 1e9,
        gflops / gemm,
        t.peak_bytes >> 20,
        t.dispatches
    );
    gflops
}

/// `nn gemm 2048x2048x1024 A·Wᵀ` as benches/nn.rs measures it: the baseline of the ratios.
fn large_gemm(ctx: &Ctx, runs: usize) -> f64 {
    let (m, n, k) = (2048, 2048, 1024);
    let a = ctx.from_slice(&values(m * k, 1), &[m, k]).unwrap();
    let w = ctx.weight(&values(n * k, 2), &[n, k]).unwrap();
    let _ng = ctx.no_grad();
    let t = time(ctx, runs, &|| ctx.linear(&a, &w, None).unwrap());
    let gflops = 2.0 * (m * n * k) as f64 / t.ms / 1e6;
    println!(
        "svd gemm {m}x{n}x{k} A·Wᵀ w={:?} ms={:.2} gflops={gflops:.1} (baseline)",
        w.dtype(),
        t.ms
    );
    gflops
}

/// FLOPs of one UNet call on [B, F, C, h, w], walking the blocks as the model builds them.
struct Count {
    flops: f64,
    /// batch·frames
    bf: f64,
    batch: f64,
    frames: f64,
    temb: f64,
}

impl Count {
    fn linear(&mut self, rows: f64, n_in: usize, n_out: usize) {
        self.flops += 2.0 * rows * (n_in * n_out) as f64;
    }

    fn conv(&mut self, c_in: usize, c_out: usize, k: usize, h: usize, w: usize) {
        self.flops += 2.0 * self.bf * (h * w * c_in * c_out * k) as f64;
    }

    fn resnet(&mut self, c_in: usize, c_out: usize, h: usize, w: usize) {
        self.conv(c_in, c_out, 9, h, w);
        self.conv(c_out, c_out, 9, h, w);
        if c_in != c_out {
            self.conv(c_in, c_out, 1, h, w);
        }
        // temporal (3,1,1) convs and both time projections
        self.conv(c_out, c_out, 3, h, w);
        self.conv(c_out, c_out, 3, h, w);
        self.linear(2.0 * self.bf, self.temb as usize, c_out);
    }

    /// One BasicTransformerBlock's attention + feed-forward over `n` tokens of width `c`,
    /// self-attention in groups of `len` tokens, cross-attention to one context token of `dc`.
    fn block(&mut self, n: f64, c: usize, len: f64, dc: usize) {
        let c2 = (c * c) as f64;
        self.flops += 2.0 * n * c2 * 4.0 + 4.0 * n * len * c as f64; // attn1
        self.flops += 2.0 * n * c2 * 2.0 + 2.0 * 2.0 * self.batch * (dc * c) as f64; // attn2 q, out, k, v
        self.flops += 4.0 * n * c as f64; // attn2 products with one key
        self.flops += 2.0 * n * c2 * 12.0; // GEGLU: C→8C, 4C→C
    }

    fn transformer(&mut self, c: usize, layers: usize, dc: usize, h: usize, w: usize) {
        let hw = (h * w) as f64;
        let n = self.bf * hw;
        self.linear(n, c, c);
        self.linear(n, c, c);
        self.linear(self.frames, c, 4 * c);
        self.linear(self.frames, 4 * c, c);
        for _ in 0..layers {
            self.block(n, c, hw, dc);
            self.flops += 2.0 * n * (c * c) as f64 * 12.0; // ff_in
            self.block(n, c, self.frames, dc);
        }
    }
}

fn unet_flops(c: &UNetSpatioTemporalConfig, b: usize, f: usize, h: usize, w: usize) -> f64 {
    let lv = c.levels().expect("valid config");
    let ch = &c.block_out_channels;
    let n = ch.len();
    let mut k = Count {
        flops: 0.0,
        bf: (b * f) as f64,
        batch: b as f64,
        frames: f as f64,
        temb: (4 * ch[0]) as f64,
    };
    k.conv(c.in_channels, ch[0], 9, h, w);
    let (mut hh, mut ww) = (h, w);
    let mut sizes = vec![];
    let mut c_in = ch[0];
    for (i, &c_i) in ch.iter().enumerate() {
        for l in 0..lv.layers[i] {
            k.resnet(if l == 0 { c_in } else { c_i }, c_i, hh, ww);
            if c.down_block_types[i].starts_with("CrossAttn") {
                k.transformer(c_i, lv.transformer_layers[i], lv.cross_dim[i], hh, ww);
            }
        }
        sizes.push((hh, ww));
        if i + 1 < n {
            hh = hh.div_ceil(2);
            ww = ww.div_ceil(2);
            k.conv(c_i, c_i, 9, hh, ww);
        }
        c_in = c_i;
    }
    let top = ch[n - 1];
    k.resnet(top, top, hh, ww);
    k.transformer(
        top,
        lv.transformer_layers[n - 1],
        lv.cross_dim[n - 1],
        hh,
        ww,
    );
    k.resnet(top, top, hh, ww);
    let mut prev = top;
    for i in 0..n {
        let lvl = n - 1 - i;
        let c_out = ch[lvl];
        let skip_in = ch[lvl.saturating_sub(1)];
        let layers = lv.layers[lvl] + 1;
        (hh, ww) = sizes[lvl];
        for l in 0..layers {
            let skip = if l + 1 == layers { skip_in } else { c_out };
            k.resnet(if l == 0 { prev } else { c_out } + skip, c_out, hh, ww);
            if c.up_block_types[i].starts_with("CrossAttn") {
                let t = lv.transformer_layers[lvl];
                k.transformer(c_out, t, lv.cross_dim[lvl], hh, ww);
            }
        }
        if i + 1 < n {
            let (uh, uw) = sizes[lvl - 1];
            k.conv(c_out, c_out, 9, uh, uw);
        }
        prev = c_out;
    }
    k.conv(ch[0], c.out_channels, 9, h, w);
    k.flops
}

/// Bytes of the weights as the loader stores them (with `f16`: rank ≥ 2 as f16, the rest f32).
fn weight_bytes(ctx: &Ctx, c: &UNetSpatioTemporalConfig, f16: bool) -> (u64, usize) {
    let w = Weights::shapes_only();
    UNetSpatioTemporalConditionModel::new(ctx, c, &w).expect("builds");
    let req = w.requested();
    let bytes = req
        .iter()
        .map(|(_, s)| {
            let half = f16 && s.len() >= 2;
            s.iter().product::<usize>() as u64 * if half { 2 } else { 4 }
        })
        .sum();
    let params = req.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    (bytes, params)
}

/// The plan's peak for a no-grad call on [B·F] frames of h×w latents: the weights, every
/// skip state (held until its up layer), the hidden state at the deepest point, and the
/// largest transient of one block: in a level-ℓ transformer with C channels over N tokens,
/// ~14 N·C-sized f32 tensors alive at once (residual, norms, q/k/v before and after the
/// head permute, attention output, sums) plus the GEGLU projection [N, 8C] (run in row
/// blocks under the binding limit, so one block's worth where N·8C exceeds it).
fn planned_peak(
    ctx: &Ctx,
    c: &UNetSpatioTemporalConfig,
    f16: bool,
    (bf, h, w): (usize, usize, usize),
) -> u64 {
    let (weights, _) = weight_bytes(ctx, c, f16);
    let lv = c.levels().expect("valid config");
    let ch = &c.block_out_channels;
    let limit = ctx
        .gpu
        .info
        .max_storage_binding
        .min(ctx.gpu.info.max_buffer_size);
    let f32s = |n: usize| n as u64 * 4;
    let (mut hh, mut ww) = (h, w);
    let mut skips = f32s(bf * ch[0] * h * w);
    let mut transient = 0u64;
    for (i, &c_i) in ch.iter().enumerate() {
        let n = bf * hh * ww;
        skips += f32s(n * c_i) * lv.layers[i] as u64;
        let geglu = f32s(n * 8 * c_i).min(limit);
        transient = transient.max(14 * f32s(n * c_i) + geglu);
        if i + 1 < ch.len() {
            hh = hh.div_ceil(2);
            ww = ww.div_ceil(2);
            skips += f32s(bf * c_i * hh * ww);
        }
    }
    weights + skips + transient
}

fn unet_case(
    ctx: &Ctx,
    name: &str,
    config: &UNetSpatioTemporalConfig,
    weights: &Weights,
    (b, f, h, w): (usize, usize, usize, usize),
    (runs, gemm): (usize, f64),
) -> f64 {
    ctx.trim_pool();
    let t = Instant::now();
    let model = UNetSpatioTemporalConditionModel::new(ctx, config, weights).expect("builds");
    ctx.sync();
    let load_s = t.elapsed().as_secs_f64();
    let sample = ctx
        .from_slice(&values(b * f * 8 * h * w, 1), &[b, f, 8, h, w])
        .unwrap();
    let dc = config.levels().unwrap().cross_dim[0];
    let context = ctx.from_slice(&values(b * dc, 2), &[b, 1, dc]).unwrap();
    let ids: Vec<f32> = (0..b).flat_map(|_| [6.0, 127.0, 0.02]).collect();
    let ts = vec![0.4; b];
    let _ng = ctx.no_grad();
    let timing = time(ctx, runs, &|| {
        model.forward(ctx, &sample, &ts, &context, &ids).unwrap()
    });
    let planned = planned_peak(ctx, config, weights.f16, (b * f, h, w));
    report(
        &format!("unet {name} b={b} f={f} latent={h}x{w}"),
        unet_flops(config, b, f, h, w),
        &timing,
        gemm,
        &format!(" planned_peak_mib={} load_s={load_s:.1}", planned >> 20),
    )
}

fn unet_cases(ctx: &Ctx, runs: usize, gemm: f64, full_cases: bool) {
    let tiny_text = include_str!("../tests/fixtures/svd/unet/config.json");
    let tiny = UNetSpatioTemporalConfig::from_json(tiny_text).unwrap();
    let tiny_w = Weights::random(1);
    unet_case(ctx, "tiny", &tiny, &tiny_w, (1, 3, 12, 16), (runs, gemm));
    let full = UNetSpatioTemporalConfig::published();
    let (wb, params) = weight_bytes(ctx, &full, true);
    let plan = planned_peak(ctx, &full, true, (14, 72, 128));
    println!(
        "svd unet plan f=14 576x1024 (latent 72x128) params={params} weights_mib={} \
         planned_peak_mib={} gflop={:.0} (computed, not run)",
        wb >> 20,
        plan >> 20,
        unet_flops(&full, 1, 14, 72, 128) / 1e9
    );
    if full_cases {
        let weights = Weights::random(7).with_f16(ctx.gpu.info.f16);
        let side = env_usize("SVD_BENCH_FULL_LATENT", 32);
        let ratio = unet_case(ctx, "full", &full, &weights, (1, 2, side, side), (1, gemm)) / gemm;
        println!("svd unet full / gemm gflops ratio={ratio:.2} (goal >= 0.5)");
    }
}

/// FLOPs of the VAE's convolutions, linear layers and attention products.
struct VaeFlops {
    total: f64,
}

impl VaeFlops {
    fn conv(&mut self, n: usize, cin: usize, cout: usize, taps: usize, h: usize, w: usize) {
        self.total += 2.0 * (n * cin * cout * taps * h * w) as f64;
    }

    fn resnet(&mut self, n: usize, cin: usize, cout: usize, h: usize, w: usize) {
        self.conv(n, cin, cout, 9, h, w);
        self.conv(n, cout, cout, 9, h, w);
        if cin != cout {
            self.conv(n, cin, cout, 1, h, w);
        }
    }

    /// SpatioTemporalResBlock: the 2-D block and two (3, 1, 1) convs.
    fn st_resnet(&mut self, n: usize, cin: usize, cout: usize, h: usize, w: usize) {
        self.resnet(n, cin, cout, h, w);
        self.conv(n, cout, cout, 3, h, w);
        self.conv(n, cout, cout, 3, h, w);
    }

    fn attention(&mut self, n: usize, c: usize, h: usize, w: usize) {
        let l = h * w;
        self.total += 2.0 * (4 * n * l * c * c) as f64 + 4.0 * (n * l * l * c) as f64;
    }
}

fn encode_flops(c: &AutoencoderKLTemporalDecoderConfig, n: usize, h: usize, w: usize) -> f64 {
    let bc = &c.block_out_channels;
    let mut f = VaeFlops { total: 0.0 };
    let (mut h, mut w) = (h, w);
    f.conv(n, c.in_channels, bc[0], 9, h, w);
    let mut prev = bc[0];
    for (i, &out) in bc.iter().enumerate() {
        for j in 0..c.layers_per_block {
            f.resnet(n, if j == 0 { prev } else { out }, out, h, w);
        }
        if i + 1 < bc.len() {
            (h, w) = ((h - 2) / 2 + 1, (w - 2) / 2 + 1);
            f.conv(n, out, out, 9, h, w);
        }
        prev = out;
    }
    f.resnet(n, prev, prev, h, w);
    f.attention(n, prev, h, w);
    f.resnet(n, prev, prev, h, w);
    f.conv(n, prev, 2 * c.latent_channels, 9, h, w);
    f.conv(n, 2 * c.latent_channels, 2 * c.latent_channels, 1, h, w);
    f.total
}

fn decode_flops(c: &AutoencoderKLTemporalDecoderConfig, n: usize, h: usize, w: usize) -> f64 {
    let bc = &c.block_out_channels;
    let last = *bc.last().unwrap();
    let mut f = VaeFlops { total: 0.0 };
    let (mut h, mut w) = (h, w);
    f.conv(n, c.latent_channels, last, 9, h, w);
    f.st_resnet(n, last, last, h, w);
    if c.layers_per_block > 1 {
        f.attention(n, last, h, w);
        f.st_resnet(n, last, last, h, w);
    }
    let mut prev = last;
    for (i, &out) in bc.iter().rev().enumerate() {
        for j in 0..=c.layers_per_block {
            f.st_resnet(n, if j == 0 { prev } else { out }, out, h, w);
        }
        if i + 1 < bc.len() {
            (h, w) = (2 * h, 2 * w);
            f.conv(n, out, out, 9, h, w);
        }
        prev = out;
    }
    f.conv(n, bc[0], c.out_channels, 9, h, w);
    f.conv(n, c.out_channels, c.out_channels, 3, h, w);
    f.total
}

fn vae_case(
    ctx: &Ctx,
    name: &str,
    config: &AutoencoderKLTemporalDecoderConfig,
    size: usize,
    (runs, gemm): (usize, f64),
) {
    let f16 = name == "full" && ctx.gpu.info.f16;
    let weights = Weights::random(16).with_f16(f16);
    let vae = AutoencoderKLTemporalDecoder::new(ctx, config, &weights).expect("VAE");
    let s = config.downscale();
    let (h, w) = (size, size);
    // images in [-1, 1], as the pipeline feeds the encoder
    let pixels: Vec<f32> = values(FRAMES * 3 * h * w, 1)
        .iter()
        .map(|v| 2.0 * v)
        .collect();
    let x = ctx.from_slice(&pixels, &[FRAMES, 3, h, w]).unwrap();
    let latents: Vec<f32> = values(FRAMES * 4 * (h / s) * (w / s), 2)
        .iter()
        .map(|v| 2.0 * v)
        .collect();
    let z = ctx
        .from_slice(&latents, &[FRAMES, 4, h / s, w / s])
        .unwrap();
    let line = |case: &str, flops: f64, t: Timing| {
        report(
            &format!("vae {name} {case} {FRAMES}x3x{h}x{w}"),
            flops,
            &t,
            gemm,
            "",
        );
    };
    let enc = encode_flops(config, FRAMES, h, w);
    let dec = decode_flops(config, FRAMES, h / s, w / s);
    {
        let _ng = ctx.no_grad();
        line(
            "encode",
            enc,
            time(ctx, runs, &|| vae.encode(ctx, &x).unwrap().mean),
        );
        line(
            "decode",
            dec,
            time(ctx, runs, &|| vae.decode(ctx, &z, FRAMES).unwrap()),
        );
    }
    let grad = || {
        let xg = x.with_grad();
        let post = vae.encode_checkpointed(ctx, &xg, 1).unwrap();
        let g = ctx.backward(&ctx.sum_all(&post.mean).unwrap()).unwrap();
        g.get(&xg).expect("input gradient").clone()
    };
    // forward, recomputed forward, and a backward of about twice the forward
    line("encode_grad_chunk1", 4.0 * enc, time(ctx, runs, &grad));
}

/// vae/config.json of stabilityai/stable-video-diffusion-img2vid[-xt]
/// (../shared/reference/svd/configs_img2vid_xt.json).
fn vae_published() -> AutoencoderKLTemporalDecoderConfig {
    AutoencoderKLTemporalDecoderConfig::from_json(
        r#"{"_class_name": "AutoencoderKLTemporalDecoder", "block_out_channels": [128, 256, 512, 512],
            "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D",
            "DownEncoderBlock2D"], "force_upcast": true, "in_channels": 3, "latent_channels": 4,
            "layers_per_block": 2, "out_channels": 3, "sample_size": 768, "scaling_factor": 0.18215}"#,
    )
    .unwrap()
}

fn vae_cases(ctx: &Ctx, runs: usize, gemm: f64, full_cases: bool) {
    let tiny_text = include_str!("../tests/fixtures/svd/vae/config.json");
    let tiny = AutoencoderKLTemporalDecoderConfig::from_json(tiny_text).unwrap();
    vae_case(ctx, "tiny", &tiny, 64, (runs, gemm));
    if full_cases {
        let size = env_usize("SVD_BENCH_VAE_SIZE", 256);
        vae_case(ctx, "full", &vae_published(), size, (1, gemm));
    }
}

/// FLOPs of one CLIP vision call on B images: the patch conv, per layer the q/k/v/out
/// projections, both attention products over all tokens and the MLP, and the projection of
/// the class token.
fn clip_flops(c: &ClipVisionConfig, b: usize) -> f64 {
    let (d, t) = (c.hidden_size as f64, c.tokens() as f64);
    let patches = t - 1.0;
    let patch = 2.0 * patches * d * (c.num_channels * c.patch_size * c.patch_size) as f64;
    let layer = 2.0 * t * d * d * 4.0
        + 2.0 * 2.0 * t * t * d
        + 2.0 * 2.0 * t * d * c.intermediate_size as f64;
    let proj = 2.0 * d * c.projection_dim as f64;
    b as f64 * (patch + c.num_hidden_layers as f64 * layer + proj)
}

fn clip_case(
    ctx: &Ctx,
    name: &str,
    config: &ClipVisionConfig,
    weights: &Weights,
    runs: usize,
    gemm: f64,
) {
    ctx.trim_pool();
    let t = Instant::now();
    let model = ClipVisionModel::new(ctx, config, weights).expect("builds");
    ctx.sync();
    let load_s = t.elapsed().as_secs_f64();
    let (b, s) = (1, config.image_size);
    let x = ctx
        .from_slice(&values(b * 3 * s * s, 3), &[b, 3, s, s])
        .unwrap();
    let _ng = ctx.no_grad();
    let timing = time(ctx, runs, &|| model.forward(ctx, &x).unwrap());
    report(
        &format!(
            "clip {name} b={b} {s}x{s} w={}",
            if weights.f16 { "F16" } else { "F32" }
        ),
        clip_flops(config, b),
        &timing,
        gemm,
        &format!(" load_s={load_s:.1}"),
    );
}

/// image_encoder/config.json of stabilityai/stable-video-diffusion-img2vid[-xt]
/// (../shared/reference/svd/configs_img2vid_xt.json): OpenCLIP ViT-H/14.
fn clip_published() -> ClipVisionConfig {
    ClipVisionConfig::from_json(
        r#"{"architectures": ["CLIPVisionModelWithProjection"], "hidden_act": "gelu",
            "hidden_size": 1280, "image_size": 224, "intermediate_size": 5120,
            "layer_norm_eps": 1e-05, "model_type": "clip_vision_model", "num_attention_heads": 16,
            "num_channels": 3, "num_hidden_layers": 32, "patch_size": 14, "projection_dim": 1024}"#,
    )
    .unwrap()
}

fn clip_cases(ctx: &Ctx, runs: usize, gemm: f64, full_cases: bool) {
    let tiny_text = include_str!("../tests/fixtures/svd/clip/config.json");
    let tiny = ClipVisionConfig::from_json(tiny_text).unwrap();
    clip_case(ctx, "tiny", &tiny, &Weights::random(5), runs, gemm);
    if full_cases {
        let weights = Weights::random(6).with_f16(ctx.gpu.info.f16);
        clip_case(ctx, "full", &clip_published(), &weights, 1, gemm);
    }
}

fn main() {
    let gpu = Arc::new(gsd::gpu::Gpu::new(None).expect("a wgpu adapter"));
    eprintln!("adapter: {} (f16: {})", gpu.info.name, gpu.info.f16);
    let ctx = Ctx::new(gpu);
    let runs = env_usize("SVD_BENCH_RUNS", 3);
    let full_cases = std::env::var("SVD_BENCH_FULL").is_ok_and(|v| v == "1");
    let only = std::env::var("SVD_BENCH_ONLY").unwrap_or_default();
    let wanted = |net: &str| only.is_empty() || only == net;
    let gemm = large_gemm(&ctx, 7);
    if wanted("unet") {
        unet_cases(&ctx, runs, gemm, full_cases);
    }
    if wanted("vae") {
        vae_cases(&ctx, runs, gemm, full_cases);
    }
    if wanted("clip") {
        clip_cases(&ctx, runs, gemm, full_cases);
    }
    if !full_cases {
        eprintln!("svd full-size cases: skipped (SVD_BENCH_FULL=1 runs them; minutes on lavapipe)");
    }
}
