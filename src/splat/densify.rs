//! Adaptive density control of 3DGS (Kerbl et al. 2023, `gaussian_model.py`:
//! densify_and_clone, densify_and_split, prune_points, reset_opacity), on the GPU.
//!
//! One pass decides per Gaussian how many outputs it has (prune 0, keep 1, clone 2, split
//! `split_samples`); an exclusive scan of those counts gives every output its slot; each
//! parameter and Adam-moment array is then gathered into a new buffer. Outputs stay in parent
//! order (3DGS appends new Gaussians at the end; rendering does not depend on the order).
//! Only the new count and three totals are read back.

use crate::gpu::{dispatch, Gpu};
use crate::render::raster::{new_stats, GpuSplats};
use crate::render::sort::RadixSort;
use crate::train::adam::{Adam, Moments};
use anyhow::Result;
use wgpu::Buffer;

const DENSIFY: &str = include_str!("../../shaders/train/densify.wgsl");

/// The WGSL source of the densification kernels, for validation.
pub fn shader_source() -> (&'static str, &'static str) {
    ("train/densify", DENSIFY)
}

/// Densification thresholds (3DGS defaults in [`Default`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DensifyConfig {
    /// Average ‖∂L/∂mean2d‖ (NDC units) at or above which a Gaussian is densified.
    pub grad_threshold: f32,
    /// Fraction of the scene extent separating small (cloned) from large (split) Gaussians.
    pub percent_dense: f32,
    /// Gaussians with sigmoid(opacity) below this are pruned.
    pub min_opacity: f32,
    /// Also prune Gaussians wider than this many pixels or larger than 0.1·extent
    /// (3DGS enables it after the first opacity reset).
    pub max_screen_size: Option<f32>,
    /// Children per split Gaussian (3DGS N).
    pub split_samples: u32,
    /// Children's scales are the parent's divided by this (3DGS 0.8·N).
    pub split_scale_divisor: f32,
}

impl Default for DensifyConfig {
    fn default() -> Self {
        DensifyConfig {
            grad_threshold: 0.0002,
            percent_dense: 0.01,
            min_opacity: 0.005,
            max_screen_size: Some(20.0),
            split_samples: 2,
            split_scale_divisor: 1.6,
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

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Cfg {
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
    _pad: u32,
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
    let u = gpu.uniform("densify_cfg", cfg);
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
    RadixSort::new(gpu).exclusive_scan(gpu, &mut enc, &p.counts, &p.offsets, n);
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
    let u = gpu.uniform("densify_cfg", cfg);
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

/// Everything a gather needs besides the arrays.
struct Gatherer<'a> {
    gpu: &'a Gpu,
    map: &'a Map,
    cfg: Cfg,
    n_out: u32,
}

impl Gatherer<'_> {
    /// A new array of `stride` values per output Gaussian; `entry` selects the rule.
    fn run(
        &self,
        enc: &mut wgpu::CommandEncoder,
        entry: &str,
        input: &Buffer,
        stride: u32,
        moment: bool,
        extra: &[(u32, &Buffer)],
    ) -> Buffer {
        let per_thread = if entry == "gather_means" { 3 } else { 1 };
        let len = self.n_out * stride / per_thread;
        let out = self
            .gpu
            .buffer("densified", 4 * (self.n_out * stride) as u64);
        if len == 0 {
            return out;
        }
        let cfg = Cfg {
            stride,
            moment: moment as u32,
            len,
            ..self.cfg
        };
        let u = self.gpu.uniform("densify_cfg", &cfg);
        let mut bindings = vec![
            (0, u.as_entire_binding()),
            (8, self.map.src.as_entire_binding()),
            (9, self.map.role.as_entire_binding()),
            (10, input.as_entire_binding()),
            (11, out.as_entire_binding()),
        ];
        bindings.extend(extra.iter().map(|(b, buf)| (*b, buf.as_entire_binding())));
        dispatch(
            self.gpu,
            enc,
            &pipeline(self.gpu, entry),
            &bindings,
            len.div_ceil(256),
        );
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
    let plan = plan(gpu, splats, stats, &c);
    let n_out = gpu.read_at::<u32>(&plan.offsets, n as usize, 1)[0];
    let totals = gpu.read::<u32>(&plan.totals, 3);
    let k3 = 3 * splats.coeffs();
    gpu.check_binding(
        "the densified SH coefficients",
        4 * n_out as u64 * k3 as u64,
    )?;
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    let map = expand(gpu, &mut enc, &plan, &c, n_out);
    let g = Gatherer {
        gpu,
        map: &map,
        cfg: c,
        n_out,
    };
    let means = g.run(
        &mut enc,
        "gather_means",
        &splats.means,
        3,
        false,
        &[(2, &splats.log_scales), (12, &splats.quats)],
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
    let opacities = g.run(&mut enc, "gather", &splats.opacities, 1, false, &[]);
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
    let u = gpu.uniform("densify_cfg", &c);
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
