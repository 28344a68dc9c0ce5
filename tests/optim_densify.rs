//! GPU densification (3DGS clone/split/prune, reset_opacity) on a handmade set with known
//! outcomes, against a CPU reference of the decision rule on a random set, and for determinism.

mod common;

use common::gpu;
use gsd::gpu::Gpu;
use gsd::render::raster::GpuSplats;
use gsd::rng::Rng;
use gsd::splat::{sh_coeffs, Splats};
use gsd::train::adam::{Adam, AdamState};
use gsd::train::densify::{densify_and_prune, reset_opacity, DensifyConfig, DensifyReport};

/// One Gaussian of a handmade set: scales (not logs), opacity logit, and its stats.
struct G {
    scale: [f32; 3],
    opacity: f32,
    grad_sum: f32,
    visible: f32,
    radius: f32,
}

const EXTENT: f32 = 10.0; // clone/split boundary 0.1, world-size prune 1.0

fn handmade() -> Vec<G> {
    let g = |scale, opacity, grad_sum, visible, radius| G {
        scale,
        opacity,
        grad_sum,
        visible,
        radius,
    };
    vec![
        g([0.05, 0.02, 0.03], 2.0, 0.0001, 5.0, 3.0), // 0 keep (low gradient)
        g([0.05, 0.02, 0.03], 0.0, 0.005, 5.0, 3.0),  // 1 clone (avg 0.001, small)
        g([0.5, 0.2, 0.3], 0.5, 0.005, 5.0, 3.0),     // 2 split (large)
        g([0.05, 0.05, 0.05], -6.0, 0.0, 5.0, 3.0),   // 3 prune: opacity 0.0025
        g([0.05, 0.05, 0.05], 1.0, 0.0, 5.0, 30.0),   // 4 prune: 30 px > 20
        g([2.0, 0.1, 0.1], 1.0, 0.0, 5.0, 3.0),       // 5 prune: 2.0 > 0.1·extent
        g([1.2, 0.1, 0.1], 1.0, 0.002, 1.0, 30.0),    // 6 split; children 0.75 < 1.0 stay
        g([0.05, 0.05, 0.05], 1.0, 0.0, 0.0, 0.0),    // 7 keep (never visible)
        g([0.05, 0.05, 0.05], -6.0, 0.01, 2.0, 3.0),  // 8 clone, then both pruned (faint)
    ]
}

fn splats_of(gs: &[G], sh_degree: u32, rng: &mut Rng) -> Splats {
    let k = sh_coeffs(sh_degree);
    let n = gs.len();
    Splats {
        means: (0..3 * n).map(|_| rng.range(-3.0, 3.0)).collect(),
        log_scales: gs.iter().flat_map(|g| g.scale.map(f32::ln)).collect(),
        quats: (0..4 * n).map(|_| rng.normal()).collect(),
        opacities: gs.iter().map(|g| g.opacity).collect(),
        sh: (0..3 * k * n).map(|_| rng.normal()).collect(),
        sh_degree,
    }
}

fn stats_of(gs: &[G]) -> Vec<f32> {
    gs.iter()
        .flat_map(|g| [g.grad_sum, g.visible, g.radius])
        .collect()
}

/// Moments with distinct non-zero values, so carried and zeroed ones are told apart.
fn moments_like(s: &Splats, rng: &mut Rng) -> Splats {
    let fill = |v: &[f32], rng: &mut Rng| v.iter().map(|_| rng.range(0.5, 1.5)).collect();
    Splats {
        means: fill(&s.means, rng),
        log_scales: fill(&s.log_scales, rng),
        quats: fill(&s.quats, rng),
        opacities: fill(&s.opacities, rng),
        sh: fill(&s.sh, rng),
        sh_degree: s.sh_degree,
    }
}

struct Out {
    report: DensifyReport,
    splats: Splats,
    adam: AdamState,
    stats: Vec<f32>,
    stats_len: u64,
}

fn run(
    gpu: &Gpu,
    s: &Splats,
    m: &Splats,
    v: &Splats,
    stats: &[f32],
    cfg: &DensifyConfig,
    seed: u64,
) -> Out {
    let mut gs = GpuSplats::upload(gpu, s).unwrap();
    let state = AdamState {
        step: 7,
        m: m.clone(),
        v: v.clone(),
    };
    let mut adam = Adam::upload(gpu, &state, gs.n);
    let mut st = gpu.buffer_from("stats", stats);
    let report = densify_and_prune(gpu, &mut gs, &mut adam, &mut st, cfg, EXTENT, seed).unwrap();
    let n = gs.n as usize;
    Out {
        report,
        splats: gs.download(gpu),
        adam: adam.download(gpu),
        stats: gpu.read(&st, 3 * n),
        stats_len: st.size(),
    }
}

/// Row `i` of an array with `stride` values per Gaussian.
fn row(v: &[f32], stride: usize, i: usize) -> &[f32] {
    &v[stride * i..stride * (i + 1)]
}

fn rotation(q: &[f32]) -> [[f64; 3]; 3] {
    let n = q.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
    let (w, x, y, z) = (
        q[0] as f64 / n,
        q[1] as f64 / n,
        q[2] as f64 / n,
        q[3] as f64 / n,
    );
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// The standard-normal sample behind a split child: Rᵀ(child − mean) / scale.
fn child_z(s: &Splats, parent: usize, child_mean: &[f32]) -> [f64; 3] {
    let r = rotation(row(&s.quats, 4, parent));
    let m = row(&s.means, 3, parent);
    let d: Vec<f64> = (0..3).map(|k| child_mean[k] as f64 - m[k] as f64).collect();
    let mut z = [0.0; 3];
    for (a, za) in z.iter_mut().enumerate() {
        let local: f64 = (0..3).map(|b| r[b][a] * d[b]).sum();
        *za = local / (s.log_scales[3 * parent + a] as f64).exp();
    }
    z
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Role {
    Original,
    Copy,
    Child(usize),
}

/// CPU reference of the decision rule: (parent, role) per output, and the report totals.
fn reference(s: &Splats, stats: &[f32], cfg: &DensifyConfig) -> (Vec<(usize, Role)>, [u32; 3]) {
    let sigmoid = |x: f32| 1.0 / (1.0 + (-x).exp());
    let (dense, big_world) = (cfg.percent_dense * EXTENT, 0.1 * EXTENT);
    let log_div = (cfg.split_scale_divisor as f64).ln() as f32;
    let mut out = Vec::new();
    let mut totals = [0u32; 3];
    for i in 0..s.len() {
        let (sum, cnt, radius) = (stats[3 * i], stats[3 * i + 1], stats[3 * i + 2]);
        let avg = if cnt > 0.0 { sum / cnt } else { 0.0 };
        let ls = row(&s.log_scales, 3, i)
            .iter()
            .cloned()
            .fold(f32::MIN, f32::max);
        let max_scale = ls.exp();
        let faint = sigmoid(s.opacities[i]) < cfg.min_opacity;
        let screen = cfg.max_screen_size;
        let big = |r: f32, sc: f32| screen.is_some_and(|m| r > m || sc > big_world);
        let roles: Vec<Role> = if avg >= cfg.grad_threshold && max_scale <= dense {
            totals[0] += 1;
            vec![Role::Original, Role::Copy]
        } else if avg >= cfg.grad_threshold {
            totals[1] += 1;
            (0..cfg.split_samples as usize).map(Role::Child).collect()
        } else {
            vec![Role::Original]
        };
        let child = matches!(roles[0], Role::Child(_));
        let pruned = faint
            || if child {
                big(0.0, (ls - log_div).exp())
            } else {
                big(radius, max_scale)
            };
        if pruned {
            totals[2] += roles.len() as u32;
        } else {
            out.extend(roles.into_iter().map(|r| (i, r)));
        }
    }
    (out, totals)
}

/// Checks every output against its parent; returns the split children's z samples.
fn check_outputs(s: &Splats, m: &Splats, o: &Out, map: &[(usize, Role)]) -> Vec<f64> {
    let k3 = 3 * sh_coeffs(s.sh_degree);
    assert_eq!(o.splats.len(), map.len());
    let mut zs = Vec::new();
    for (j, &(p, role)) in map.iter().enumerate() {
        // Rotation, opacity and colour are inherited exactly by every output.
        assert_eq!(row(&o.splats.quats, 4, j), row(&s.quats, 4, p), "quats {j}");
        assert_eq!(o.splats.opacities[j], s.opacities[p]);
        assert_eq!(row(&o.splats.sh, k3, j), row(&s.sh, k3, p));
        let fresh = role != Role::Original;
        for (a, b, stride) in [
            (&o.adam.m.means, &m.means, 3),
            (&o.adam.m.log_scales, &m.log_scales, 3),
            (&o.adam.m.quats, &m.quats, 4),
            (&o.adam.m.opacities, &m.opacities, 1),
            (&o.adam.m.sh, &m.sh, k3),
        ] {
            let got = row(a, stride, j);
            if fresh {
                assert!(got.iter().all(|&x| x == 0.0), "moment of new output {j}");
            } else {
                assert_eq!(got, row(b, stride, p), "moment of output {j}");
            }
        }
        match role {
            Role::Child(_) => {
                for k in 0..3 {
                    let want = s.log_scales[3 * p + k].exp() / 1.6;
                    let got = o.splats.log_scales[3 * j + k].exp();
                    assert!((got - want).abs() <= 1e-6 * want, "child scale {j}");
                }
                let z = child_z(s, p, row(&o.splats.means, 3, j));
                assert!(z.iter().all(|x| x.abs() < 6.0), "child {j} z {z:?}");
                zs.extend(z);
            }
            _ => {
                assert_eq!(row(&o.splats.means, 3, j), row(&s.means, 3, p));
                assert_eq!(row(&o.splats.log_scales, 3, j), row(&s.log_scales, 3, p));
            }
        }
    }
    assert!(o.stats.iter().all(|&x| x == 0.0), "stats reset");
    assert_eq!(o.stats_len, (12 * map.len()).max(4) as u64);
    zs
}

#[test]
fn handmade_set_clones_splits_prunes() {
    let gpu = gpu();
    let mut rng = Rng::new(11);
    let gs = handmade();
    let s = splats_of(&gs, 1, &mut rng);
    let (m, v) = (moments_like(&s, &mut rng), moments_like(&s, &mut rng));
    let cfg = DensifyConfig::default();
    let o = run(&gpu, &s, &m, &v, &stats_of(&gs), &cfg, 1);
    let want = DensifyReport {
        cloned: 2,
        split: 2,
        pruned: 5,
        n_before: 9,
        n_after: 8,
    };
    assert_eq!(o.report, want);
    use Role::*;
    let map = [
        (0, Original),
        (1, Original),
        (1, Copy),
        (2, Child(0)),
        (2, Child(1)),
        (6, Child(0)),
        (6, Child(1)),
        (7, Original),
    ];
    let (cpu_map, _) = reference(&s, &stats_of(&gs), &cfg);
    assert_eq!(cpu_map, map);
    check_outputs(&s, &m, &o, &map);
    assert_ne!(row(&o.splats.means, 3, 3), row(&o.splats.means, 3, 4));
    assert_eq!(o.adam.step, 7);

    // Without the size limits only opacity prunes: 4 and 5 stay.
    let cfg = DensifyConfig {
        max_screen_size: None,
        ..cfg
    };
    let o = run(&gpu, &s, &m, &v, &stats_of(&gs), &cfg, 1);
    assert_eq!((o.report.pruned, o.report.n_after), (3, 10));
    let (cpu_map, _) = reference(&s, &stats_of(&gs), &cfg);
    check_outputs(&s, &m, &o, &cpu_map);
}

fn random_set(n: usize, rng: &mut Rng) -> (Splats, Vec<f32>) {
    let s = Splats {
        means: (0..3 * n).map(|_| rng.range(-5.0, 5.0)).collect(),
        // scales from 0.001 to 3: both sides of 0.1 (clone/split) and 1.0 (world-size prune)
        log_scales: (0..3 * n).map(|_| rng.range(-7.0, 1.1)).collect(),
        quats: (0..4 * n).map(|_| rng.normal()).collect(),
        opacities: (0..n).map(|_| rng.range(-7.0, 4.0)).collect(),
        sh: (0..3 * 4 * n).map(|_| rng.normal()).collect(),
        sh_degree: 1,
    };
    let stats = (0..n)
        .flat_map(|_| {
            let visible = if rng.uniform() < 0.1 {
                0.0
            } else {
                rng.below(20) as f32
            };
            let avg = rng.range(0.0, 0.0006);
            [avg * visible, visible, rng.range(0.0, 40.0)]
        })
        .collect();
    (s, stats)
}

/// Revised densification: split children get opacity 1 − √(1 − α) (so two of them stacked
/// composite to α); every other output, and everything else of a child, is as without it.
#[test]
fn revised_opacity_applies_to_split_children_only() {
    let gpu = gpu();
    let mut rng = Rng::new(11);
    let gs = handmade();
    let s = splats_of(&gs, 1, &mut rng);
    let (m, v) = (moments_like(&s, &mut rng), moments_like(&s, &mut rng));
    let base = DensifyConfig::default();
    let cfg = DensifyConfig {
        revised_opacity: true,
        ..base
    };
    let plain = run(&gpu, &s, &m, &v, &stats_of(&gs), &base, 1);
    let o = run(&gpu, &s, &m, &v, &stats_of(&gs), &cfg, 1);
    let (map, _) = reference(&s, &stats_of(&gs), &cfg);
    assert!(map.iter().any(|&(_, r)| matches!(r, Role::Child(_))));
    let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
    for (j, &(p, role)) in map.iter().enumerate() {
        let got = o.splats.opacities[j];
        if let Role::Child(_) = role {
            let a = sigmoid(s.opacities[p] as f64);
            let want = 1.0 - (1.0 - a).sqrt();
            let b = sigmoid(got as f64);
            assert!((b - want).abs() < 1e-6, "child {j}: {b} vs {want}");
            // two children over each other composite to the parent's opacity
            assert!((1.0 - (1.0 - b) * (1.0 - b) - a).abs() < 2e-6);
        } else {
            assert_eq!(got, s.opacities[p], "output {j}");
        }
    }
    assert_eq!(o.splats.means, plain.splats.means);
    assert_eq!(o.splats.log_scales, plain.splats.log_scales);
    assert_eq!(o.splats.sh, plain.splats.sh);
}

#[test]
fn random_set_matches_cpu_rule() {
    let gpu = gpu();
    let mut rng = Rng::new(5);
    let (s, stats) = random_set(10_000, &mut rng);
    let (m, v) = (moments_like(&s, &mut rng), moments_like(&s, &mut rng));
    let cfg = DensifyConfig::default();
    let o = run(&gpu, &s, &m, &v, &stats, &cfg, 42);
    let (map, totals) = reference(&s, &stats, &cfg);
    eprintln!("{:?}", o.report);
    assert_eq!(
        [o.report.cloned, o.report.split, o.report.pruned],
        totals,
        "report"
    );
    assert_eq!(o.report.n_after as usize, map.len());
    assert!(
        totals.iter().all(|&t| t > 100),
        "every branch exercised: {totals:?}"
    );
    let zs = check_outputs(&s, &m, &o, &map);
    // The children are N(0, diag(scale²)) around the parent, in its frame.
    let mean = zs.iter().sum::<f64>() / zs.len() as f64;
    let var = zs.iter().map(|z| (z - mean).powi(2)).sum::<f64>() / zs.len() as f64;
    eprintln!("split samples: {} mean {mean:.4} var {var:.4}", zs.len());
    for k in 0..3 {
        let d: Vec<f64> = zs.iter().skip(k).step_by(3).cloned().collect();
        let vk = d.iter().map(|z| z * z).sum::<f64>() / d.len() as f64;
        eprintln!("dim {k}: var {vk:.4}");
        assert!((vk - 1.0).abs() < 0.08, "dim {k}: var {vk}");
    }
    assert!(zs.len() > 1000 && mean.abs() < 0.05 && (var - 1.0).abs() < 0.05);
}

#[test]
fn densify_is_deterministic() {
    let gpu = gpu();
    let mut rng = Rng::new(9);
    let (s, stats) = random_set(5_000, &mut rng);
    let (m, v) = (moments_like(&s, &mut rng), moments_like(&s, &mut rng));
    let cfg = DensifyConfig::default();
    let bits = |o: &Out| -> Vec<u32> {
        [&o.splats, &o.adam.m, &o.adam.v]
            .iter()
            .flat_map(|x| {
                [&x.means, &x.log_scales, &x.quats, &x.opacities, &x.sh]
                    .into_iter()
                    .flatten()
                    .map(|f| f.to_bits())
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let a = run(&gpu, &s, &m, &v, &stats, &cfg, 3);
    let b = run(&gpu, &s, &m, &v, &stats, &cfg, 3);
    assert_eq!(a.report, b.report);
    assert!(bits(&a) == bits(&b), "two runs differ");
    // Gathers chunked to fit a small binding limit give the same bits (the random stream is
    // keyed by the global parent index).
    let mut small = common::own_gpu();
    small.info.max_storage_binding = 1 << 16;
    let d = run(&small, &s, &m, &v, &stats, &cfg, 3);
    assert_eq!(a.report, d.report);
    assert!(bits(&a) == bits(&d), "chunked run differs");
    let c = run(&gpu, &s, &m, &v, &stats, &cfg, 4);
    assert_eq!(a.report, c.report);
    assert_ne!(
        a.splats.means, c.splats.means,
        "the seed moves split children"
    );
}

#[test]
fn empty_and_all_pruned_sets() {
    let gpu = gpu();
    let mut rng = Rng::new(2);
    let (mut s, stats) = random_set(300, &mut rng);
    s.opacities.iter_mut().for_each(|o| *o = -10.0);
    let m = moments_like(&s, &mut rng);
    let o = run(&gpu, &s, &m, &m, &stats, &DensifyConfig::default(), 0);
    assert_eq!((o.report.n_before, o.report.n_after), (300, 0));
    let empty = Splats {
        sh_degree: 1,
        ..Default::default()
    };
    let o = run(
        &gpu,
        &empty,
        &empty,
        &empty,
        &[],
        &DensifyConfig::default(),
        0,
    );
    assert_eq!(o.report.n_after, 0);
}

#[test]
fn reset_opacity_clamps_and_zeroes_moments() {
    let gpu = gpu();
    let mut rng = Rng::new(4);
    let (s, _) = random_set(1000, &mut rng);
    let (m, v) = (moments_like(&s, &mut rng), moments_like(&s, &mut rng));
    let gs = GpuSplats::upload(&gpu, &s).unwrap();
    let state = AdamState {
        step: 3,
        m: m.clone(),
        v: v.clone(),
    };
    let mut adam = Adam::upload(&gpu, &state, gs.n);
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    reset_opacity(&gpu, &mut enc, &gs, &mut adam, 0.01);
    gpu.queue.submit(Some(enc.finish()));
    let got = gs.download(&gpu);
    let cap = (0.01f64 / 0.99).ln() as f32;
    for (g, o) in got.opacities.iter().zip(&s.opacities) {
        assert_eq!(*g, o.min(cap));
        assert!(1.0 / (1.0 + (-g).exp()) <= 0.01 + 1e-7);
    }
    assert!(s.opacities.iter().any(|&o| o < cap) && s.opacities.iter().any(|&o| o > cap));
    let st = adam.download(&gpu);
    assert_eq!(st.step, 3);
    assert!(st
        .m
        .opacities
        .iter()
        .chain(&st.v.opacities)
        .all(|&x| x == 0.0));
    assert_eq!(st.m.means, m.means);
    assert_eq!(st.v.sh, v.sh);
    assert_eq!(got.means, s.means);
}
