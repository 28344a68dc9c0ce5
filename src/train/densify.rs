//! Adaptive density control of 3DGS (Kerbl et al. 2023, `gaussian_model.py`:
//! densify_and_clone, densify_and_split, prune_points, reset_opacity), on the GPU.
//!
//! One pass decides per Gaussian how many outputs it has (prune 0, keep 1, clone 2, split
//! `split_samples`); an exclusive scan of those counts gives every output its slot; each
//! parameter and Adam-moment array is then gathered into a new buffer. Outputs stay in parent
//! order (3DGS appends new Gaussians at the end; rendering does not depend on the order).
//! Only the new count and three totals are read back.
//!
//! [`Densify`] is the [`Strategy`] that runs it on 3DGS's schedule, with the opacity resets.

use super::adam::{Adam, Moments};
use super::config::TrainConfig;
use super::strategy::{HookCtx, Params, Strategy, StrategyDef};
use super::trainer::every;
use crate::gpu::layout::host_struct;
use crate::gpu::{dispatch, Gpu};
use crate::render::raster::{new_stats, GpuGrads, GpuSplats};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use wgpu::Buffer;

const DENSIFY: &str = include_str!("../../shaders/train/densify.wgsl");

/// The WGSL source of the densification kernels, for validation.
pub fn shader_source() -> (&'static str, &'static str) {
    ("train/densify", DENSIFY)
}

/// Adaptive density control (3DGS `densify_and_prune`) and opacity reset: the `densify`
/// section of the training config (3DGS defaults) and the thresholds the kernels use.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DensifyConfig {
    pub enabled: bool,
    /// Densify at steps from..until (exclusive), every `interval` steps.
    pub from: u32,
    /// null = half the schedule (few-shot runs stop growing early).
    pub until: Option<u32>,
    pub interval: u32,
    /// Mean view-space positional gradient above which a Gaussian is cloned or split.
    pub grad_threshold: f32,
    /// Gaussians larger than this fraction of the scene extent are split, smaller cloned.
    pub percent_dense: f32,
    /// Prune below this opacity.
    pub min_opacity: f32,
    /// Prune Gaussians with a larger screen radius (px), once the first opacity reset is past.
    pub max_screen_size: Option<f32>,
    pub split_samples: u32,
    pub split_scale_divisor: f32,
    /// Split children get opacity 1 − √(1 − α), not α (revised densification; off in 3DGS).
    pub revised_opacity: bool,
    /// Steps between opacity resets (0 = never).
    pub opacity_reset_interval: u32,
    pub opacity_reset_value: f32,
}

impl Default for DensifyConfig {
    fn default() -> Self {
        DensifyConfig {
            enabled: true,
            from: 500,
            until: None,
            interval: 100,
            grad_threshold: 0.0002,
            percent_dense: 0.01,
            min_opacity: 0.005,
            max_screen_size: Some(20.0),
            split_samples: 2,
            split_scale_divisor: 1.6,
            revised_opacity: false,
            opacity_reset_interval: 3000,
            opacity_reset_value: 0.01,
        }
    }
}

/// What one densification did. `cloned` and `split` count parents; `pruned` counts the
/// Gaussians removed from the densified set (so n_after = n_before + cloned +
/// split·(split_samples − 1) − pruned).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DensifyReport {
    pub cloned: u32,
    pub split: u32,
    pub pruned: u32,
    pub n_before: u32,
    pub n_after: u32,
}

host_struct! {
    #[repr(C)]
    #[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct Cfg {
        grad_threshold: f32,
        dense_limit: f32,
        min_opacity: f32,
        max_screen: f32,
        big_world: f32,
        log_div: f32,
        n: u32,
        samples: u32,
        seed_lo: u32,
        seed_hi: u32,
        use_screen: u32,
        stride: u32,
        moment: u32,
        len: u32,
        max_logit: f32,
        in_first: u32,
        out_first: u32,
        shift: u32,
        revised_opacity: u32,
        _pad1: u32,
        _pad2: u32,
    }
}

impl Cfg {
    fn new(cfg: &DensifyConfig, scene_extent: f32, n: u32, seed: u64) -> Cfg {
        Cfg {
            grad_threshold: cfg.grad_threshold,
            dense_limit: cfg.percent_dense * scene_extent,
            min_opacity: cfg.min_opacity,
            max_screen: cfg.max_screen_size.unwrap_or(0.0),
            big_world: 0.1 * scene_extent,
            log_div: (cfg.split_scale_divisor as f64).ln() as f32,
            n,
            samples: cfg.split_samples,
            seed_lo: seed as u32,
            seed_hi: (seed >> 32) as u32,
            use_screen: cfg.max_screen_size.is_some() as u32,
            revised_opacity: cfg.revised_opacity as u32,
            ..Default::default()
        }
    }
}

fn pipeline(gpu: &Gpu, entry: &str) -> wgpu::ComputePipeline {
    gpu.pipeline("train/densify", DENSIFY, entry)
}

/// Per-Gaussian decisions, their output counts and the exclusive scan of the counts.
struct Plan {
    offsets: Buffer,
    counts: Buffer,
    actions: Buffer,
    totals: Buffer,
}

fn plan(gpu: &Gpu, splats: &GpuSplats, stats: &Buffer, cfg: &Cfg) -> Plan {
    let n = splats.n;
    let p = Plan {
        offsets: gpu.buffer("densify_offsets", 4 * (n as u64 + 1)),
        counts: gpu.buffer("densify_counts", 4 * n as u64),
        actions: gpu.buffer("densify_actions", 4 * n as u64),
        totals: gpu.buffer("densify_totals", 12),
    };
    let u = gpu.params("densify_cfg", cfg);
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    dispatch(
        gpu,
        &mut enc,
        &pipeline(gpu, "decide"),
        &[
            (0, u.as_entire_binding()),
            (1, stats.as_entire_binding()),
            (2, splats.log_scales.as_entire_binding()),
            (3, splats.opacities.as_entire_binding()),
            (4, p.counts.as_entire_binding()),
            (5, p.actions.as_entire_binding()),
            (6, p.totals.as_entire_binding()),
        ],
        n.div_ceil(256),
    );
    crate::render::sort::exclusive_scan(gpu, &mut enc, &p.counts, &p.offsets, n);
    gpu.queue.submit(Some(enc.finish()));
    p
}

/// Output → (parent index, role) maps.
struct Map {
    src: Buffer,
    role: Buffer,
}

fn expand(gpu: &Gpu, enc: &mut wgpu::CommandEncoder, plan: &Plan, cfg: &Cfg, n_out: u32) -> Map {
    let m = Map {
        src: gpu.buffer("densify_src", 4 * n_out as u64),
        role: gpu.buffer("densify_role", 4 * n_out as u64),
    };
    let u = gpu.params("densify_cfg", cfg);
    dispatch(
        gpu,
        enc,
        &pipeline(gpu, "expand"),
        &[
            (0, u.as_entire_binding()),
            (4, plan.counts.as_entire_binding()),
            (5, plan.actions.as_entire_binding()),
            (7, plan.offsets.as_entire_binding()),
            (8, m.src.as_entire_binding()),
            (9, m.role.as_entire_binding()),
        ],
        cfg.n.div_ceil(256),
    );
    m
}

/// A range of parents and the range of outputs they map to.
#[derive(Debug, Clone, Copy)]
struct Chunk {
    p0: u32,
    p1: u32,
    o0: u32,
    o1: u32,
}

/// Splits the parents so every gather binding fits the storage-binding limit (SH arrays of a
/// million Gaussians exceed e.g. lavapipe's 128 MiB). Needs the scan at each chunk boundary:
/// one u32 read back per extra chunk.
fn chunks(gpu: &Gpu, plan: &Plan, n: u32, n_out: u32, samples: u32, k3: u32) -> Result<Vec<Chunk>> {
    let align = (gpu.info.min_storage_offset_alignment as u64 / 4).max(1);
    let limit = gpu.info.max_storage_binding.min(gpu.info.max_buffer_size) / 4;
    let widest = k3.max(4) as u64 * samples.max(2) as u64;
    // parents per chunk: a multiple of `align` so input offsets stay aligned; the output
    // binding starts up to `align` elements early
    let per = (limit.saturating_sub(align) / widest) / align * align;
    anyhow::ensure!(
        per > 0,
        "the storage-binding limit is too small for densification"
    );
    let per = per.min(u32::MAX as u64) as u32;
    let mut out = Vec::new();
    let mut p0 = 0;
    let mut o0 = 0;
    while p0 < n {
        let p1 = n.min(p0.saturating_add(per));
        let o1 = if p1 == n {
            n_out
        } else {
            gpu.read_at::<u32>(&plan.offsets, p1 as usize, 1)[0]
        };
        out.push(Chunk { p0, p1, o0, o1 });
        (p0, o0) = (p1, o1);
    }
    Ok(out)
}

/// Elements [start, start+len) of a 4-byte-element buffer.
fn range(buf: &Buffer, start: u64, len: u64) -> wgpu::BindingResource<'_> {
    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
        buffer: buf,
        offset: 4 * start,
        size: std::num::NonZeroU64::new(4 * len.max(1)),
    })
}

/// Everything a gather needs besides the arrays.
struct Gatherer<'a> {
    gpu: &'a Gpu,
    map: &'a Map,
    cfg: Cfg,
    n_out: u32,
    chunks: Vec<Chunk>,
}

impl Gatherer<'_> {
    /// A new array of `stride` values per output Gaussian; `entry` selects the rule; `extra`
    /// are further per-parent inputs (binding, buffer, stride).
    fn run(
        &self,
        enc: &mut wgpu::CommandEncoder,
        entry: &str,
        input: &Buffer,
        stride: u32,
        moment: bool,
        extra: &[(u32, &Buffer, u32)],
    ) -> Buffer {
        let out = self
            .gpu
            .buffer("densified", 4 * self.n_out as u64 * stride as u64);
        let pipeline = pipeline(self.gpu, entry);
        let align = (self.gpu.info.min_storage_offset_alignment / 4).max(1);
        for c in &self.chunks {
            let outputs = c.o1 - c.o0;
            if outputs == 0 {
                continue;
            }
            let first = c.o0 * stride;
            let bind_start = first / align * align;
            let shift = first - bind_start;
            // gather_means handles one Gaussian per thread, the others one element
            let len = if entry == "gather_means" {
                outputs
            } else {
                outputs * stride
            };
            let cfg = Cfg {
                stride,
                moment: moment as u32,
                len,
                in_first: c.p0,
                out_first: c.o0,
                shift,
                ..self.cfg
            };
            let u = self.gpu.params("densify_cfg", &cfg);
            let parents = (c.p1 - c.p0) as u64;
            let mut bindings = vec![
                (0, u.as_entire_binding()),
                (8, self.map.src.as_entire_binding()),
                (9, self.map.role.as_entire_binding()),
                (
                    10,
                    range(input, c.p0 as u64 * stride as u64, parents * stride as u64),
                ),
                (
                    11,
                    range(&out, bind_start as u64, (shift + outputs * stride) as u64),
                ),
            ];
            for &(b, buf, st) in extra {
                bindings.push((b, range(buf, c.p0 as u64 * st as u64, parents * st as u64)));
            }
            dispatch(self.gpu, enc, &pipeline, &bindings, len.div_ceil(256));
        }
        out
    }

    fn moments(&self, enc: &mut wgpu::CommandEncoder, m: &Moments, k3: u32) -> Moments {
        Moments {
            means: self.run(enc, "gather", &m.means, 3, true, &[]),
            log_scales: self.run(enc, "gather", &m.log_scales, 3, true, &[]),
            quats: self.run(enc, "gather", &m.quats, 4, true, &[]),
            opacities: self.run(enc, "gather", &m.opacities, 1, true, &[]),
            sh: self.run(enc, "gather", &m.sh, k3, true, &[]),
        }
    }
}

/// 3DGS densify_and_prune: clone small Gaussians with a large average view-space gradient,
/// split large ones into `split_samples` children drawn from their own distribution, then
/// prune faint (and, with `max_screen_size`, oversized) ones from the result. Parameters,
/// Adam moments (zero for new Gaussians) and `stats` (reset to zero) are replaced by buffers
/// for the new set. `seed` fixes the split samples: the same inputs give bit-identical outputs.
/// Gradient buffers sized for the old set must be re-created ([`crate::render::raster::GpuGrads::new`]).
pub fn densify_and_prune(
    gpu: &Gpu,
    splats: &mut GpuSplats,
    adam: &mut Adam,
    stats: &mut Buffer,
    cfg: &DensifyConfig,
    scene_extent: f32,
    seed: u64,
) -> Result<DensifyReport> {
    anyhow::ensure!(
        adam.n == splats.n,
        "Adam state sized for another splat count"
    );
    anyhow::ensure!(cfg.split_samples >= 1, "split_samples must be at least 1");
    let n = splats.n;
    let c = Cfg::new(cfg, scene_extent, n, seed);
    let mut report = DensifyReport {
        cloned: 0,
        split: 0,
        pruned: 0,
        n_before: n,
        n_after: n,
    };
    if n == 0 {
        *stats = new_stats(gpu, 0);
        return Ok(report);
    }
    // Decide and expand bind whole arrays (stats and log-scales: 12 bytes per Gaussian);
    // only the gathers of the wider arrays are chunked.
    gpu.check_binding("the densification statistics", 12 * n as u64)?;
    let plan = plan(gpu, splats, stats, &c);
    let n_out = gpu.read_at::<u32>(&plan.offsets, n as usize, 1)[0];
    let totals = gpu.read::<u32>(&plan.totals, 3);
    let k3 = 3 * splats.coeffs();
    let chunks = chunks(gpu, &plan, n, n_out, cfg.split_samples, k3)?;
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    let map = expand(gpu, &mut enc, &plan, &c, n_out);
    let g = Gatherer {
        gpu,
        map: &map,
        cfg: c,
        n_out,
        chunks,
    };
    let means = g.run(
        &mut enc,
        "gather_means",
        &splats.means,
        3,
        false,
        &[(2, &splats.log_scales, 3), (12, &splats.quats, 4)],
    );
    let log_scales = g.run(
        &mut enc,
        "gather_log_scales",
        &splats.log_scales,
        3,
        false,
        &[],
    );
    let quats = g.run(&mut enc, "gather", &splats.quats, 4, false, &[]);
    let opacities = g.run(
        &mut enc,
        "gather_opacities",
        &splats.opacities,
        1,
        false,
        &[],
    );
    let sh = g.run(&mut enc, "gather", &splats.sh, k3, false, &[]);
    let m = g.moments(&mut enc, &adam.m, k3);
    let v = g.moments(&mut enc, &adam.v, k3);
    gpu.queue.submit(Some(enc.finish()));
    splats.means = means;
    splats.log_scales = log_scales;
    splats.quats = quats;
    splats.opacities = opacities;
    splats.sh = sh;
    splats.n = n_out;
    adam.m = m;
    adam.v = v;
    adam.n = n_out;
    // 3DGS densification_postfix: gradient accumulators and max radii restart at zero.
    *stats = new_stats(gpu, n_out);
    report.cloned = totals[0];
    report.split = totals[1];
    report.pruned = totals[2];
    report.n_after = n_out;
    Ok(report)
}

/// 3DGS reset_opacity: opacity = min(opacity, `max_opacity`) and the opacity group's Adam
/// moments set to zero (replace_tensor_to_optimizer; the step count is kept).
pub fn reset_opacity(
    gpu: &Gpu,
    enc: &mut wgpu::CommandEncoder,
    splats: &GpuSplats,
    adam: &mut Adam,
    max_opacity: f32,
) {
    let p = max_opacity as f64;
    let c = Cfg {
        n: splats.n,
        max_logit: (p / (1.0 - p)).ln() as f32,
        ..Default::default()
    };
    let u = gpu.params("densify_cfg", &c);
    if splats.n > 0 {
        dispatch(
            gpu,
            enc,
            &pipeline(gpu, "reset_opacity"),
            &[
                (0, u.as_entire_binding()),
                (13, splats.opacities.as_entire_binding()),
            ],
            splats.n.div_ceil(256),
        );
    }
    enc.clear_buffer(&adam.m.opacities, 0, None);
    enc.clear_buffer(&adam.v.opacities, 0, None);
}

/// 3DGS's densify-and-prune and opacity reset schedule, after the step is measured: densify
/// every `interval` steps in from < step < until, reset opacities every
/// `opacity_reset_interval` steps (and once at `from` on a fixed white background) before
/// `until`.
pub struct Densify {
    cfg: DensifyConfig,
    until: u32,
    seed: u64,
    white: bool,
    /// What the last densification did, for the progress output.
    last: Option<(u32, DensifyReport)>,
}

/// Its registration: its settings are the config's own `densify` field (the trainer and
/// opacity decay read its window too).
pub const STRATEGY: StrategyDef = StrategyDef {
    make,
    section: None,
};

/// On when the config's `densify.enabled` is.
pub fn make(cfg: &TrainConfig) -> Option<Box<dyn Strategy>> {
    cfg.densify.enabled.then(|| {
        Box::new(Densify {
            cfg: cfg.densify,
            until: cfg.densify_until(),
            seed: cfg.seed,
            white: cfg.background == [1.0; 3] && !cfg.random_background,
            last: None,
        }) as Box<dyn Strategy>
    })
}

impl Densify {
    fn densify(&mut self, cx: &HookCtx, p: &mut Params) -> Result<()> {
        let d = &self.cfg;
        let past_reset = d.opacity_reset_interval > 0 && cx.it > d.opacity_reset_interval;
        let cfg = DensifyConfig {
            max_screen_size: if past_reset { d.max_screen_size } else { None },
            ..*d
        };
        // A seed per step keeps split sampling reproducible without extra state.
        let seed = self.seed ^ (cx.it as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let report = densify_and_prune(cx.gpu, p.splats, p.adam, p.stats, &cfg, cx.extent, seed)
            .with_context(|| format!("densification at step {}", cx.it))?;
        self.last = Some((cx.it, report));
        *p.grads = GpuGrads::new(cx.gpu, p.splats);
        Ok(())
    }
}

impl Strategy for Densify {
    fn name(&self) -> &'static str {
        "densify"
    }

    fn after_step(&mut self, cx: &HookCtx, p: &mut Params) -> Result<()> {
        let (it, d) = (cx.it, self.cfg);
        if it >= self.until {
            return Ok(());
        }
        if it > d.from && it.is_multiple_of(d.interval) {
            self.densify(cx, p)?;
        }
        if every(it, d.opacity_reset_interval) || (self.white && it == d.from) {
            let mut enc = cx.gpu.device.create_command_encoder(&Default::default());
            reset_opacity(cx.gpu, &mut enc, p.splats, p.adam, d.opacity_reset_value);
            cx.gpu.queue.submit(Some(enc.finish()));
        }
        Ok(())
    }

    fn take_note(&mut self) -> Option<String> {
        let (at, d) = self.last.take()?;
        Some(format!(
            "densify at step {at}: {} cloned, {} split, {} pruned: {} -> {} Gaussians",
            d.cloned, d.split, d.pruned, d.n_before, d.n_after
        ))
    }
}
