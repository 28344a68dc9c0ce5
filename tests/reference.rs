//! The float64 reference renderer against gsplat's CUDA fixtures, plus sanity
//! checks on random scenes.

mod common;

use common::splat::{load_gsplat_case, random_scene, GsplatCase};
use common::{max_abs_diff, rel_err, to_f64};
use gsd::render::reference::{fd_gradients, render_f64, render_params, RefOutput, RefParams};
use gsd::render::RenderSettings;

/// The settings the fixtures were rendered with (gsplat/README.md).
fn gsplat_settings() -> RenderSettings {
    RenderSettings {
        sh_degree: 3,
        background: [0.0; 3],
        near: 0.01,
        far: 1e12,
        eps2d: 0.3,
        detach_view_dir: true,
    }
}

/// Splits an H·W·4 image into (H·W·3 rgb, H·W alpha).
fn split_rgba(img: &[f32]) -> (Vec<f64>, Vec<f64>) {
    let rgb = img
        .chunks_exact(4)
        .flat_map(|p| p[..3].iter().map(|&v| v as f64))
        .collect();
    let alpha = img.chunks_exact(4).map(|p| p[3] as f64).collect();
    (rgb, alpha)
}

/// Gathers per-Gaussian vectors of the visible Gaussians: (ours, fixture's).
fn visible_pairs(
    out: &RefOutput,
    fixture: &[f32],
    width: usize,
    ours: impl Fn(&gsd::render::reference::RefProjected) -> Vec<f64>,
) -> (Vec<f64>, Vec<f64>) {
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for (i, g) in out.projected.iter().enumerate() {
        if let Some(g) = g {
            a.extend(ours(g));
            b.extend(to_f64(&fixture[i * width..(i + 1) * width]));
        }
    }
    (a, b)
}

fn check_forward(name: &str) {
    let Some(case) = load_gsplat_case(name) else {
        return;
    };
    let out = render_f64(&case.splats, &case.cam, &gsplat_settings());
    let (rgb, alpha) = split_rgba(&case.out_img);
    let e_rgb = max_abs_diff(&out.rgb, &rgb);
    let e_alpha = max_abs_diff(&out.alpha, &alpha);
    let visible = out.projected.iter().filter(|g| g.is_some()).count();
    let (xy, xy_ref) = visible_pairs(&out, &case.xys, 2, |g| g.xy.to_vec());
    let (co, co_ref) = visible_pairs(&out, &case.conics, 3, |g| g.conic.to_vec());
    let (de, de_ref) = visible_pairs(&out, &case.depths, 1, |g| vec![g.depth]);
    let (e_xy, e_co, e_de) = (
        rel_err(&xy, &xy_ref),
        rel_err(&co, &co_ref),
        rel_err(&de, &de_ref),
    );
    eprintln!(
        "{name}: {visible}/{} visible; out_img max abs err rgb {e_rgb:.2e} alpha {e_alpha:.2e}; \
         rel err xys {e_xy:.2e} conics {e_co:.2e} depths {e_de:.2e}",
        case.splats.len()
    );
    assert!(visible > 0, "{name}: nothing visible");
    assert!(e_rgb <= 1e-5 && e_alpha <= 1e-5, "{name}: image differs");
    assert!(
        e_xy <= 1e-4 && e_co <= 1e-4 && e_de <= 1e-4,
        "{name}: projection differs"
    );
}

#[test]
fn reproduces_gsplat_tiny_forward() {
    check_forward("tiny_case");
}

#[test]
fn reproduces_gsplat_basic_forward() {
    check_forward("basic_case");
}

/// Central differences of the fixture's loss Σ v_out_img·out_img.
fn fixture_fd(case: &GsplatCase) -> (RefParams, RefParams) {
    let p = RefParams::from_splats(&case.splats);
    let (v_rgb, v_alpha) = split_rgba(&case.v_out_img);
    let g = fd_gradients(
        &p,
        &case.cam,
        &gsplat_settings(),
        &v_rgb,
        &v_alpha,
        &[],
        1e-6,
    );
    (p, g)
}

fn check_gradients(name: &str) {
    let Some(case) = load_gsplat_case(name) else {
        return;
    };
    let (_p, g) = fixture_fd(&case);
    let groups = [
        ("v_coeffs", &g.sh, &case.v_coeffs),
        ("v_opacities", &g.opacities, &case.v_opacities),
        ("v_scales", &g.log_scales, &case.v_scales),
        ("v_quats", &g.quats, &case.v_quats),
        ("v_means", &g.means, &case.v_means),
    ];
    let mut failed = Vec::new();
    for (label, fd, fixture) in groups {
        let e = rel_err(fd, &to_f64(fixture));
        eprintln!("{name}: {label} rel err {e:.2e}");
        if e > 1e-3 {
            failed.push(label);
        }
    }
    assert!(failed.is_empty(), "{name}: gradients differ: {failed:?}");
}

#[test]
fn reproduces_gsplat_tiny_gradients() {
    check_gradients("tiny_case");
}

#[test]
fn reproduces_gsplat_basic_gradients() {
    check_gradients("basic_case");
}

#[test]
fn random_scenes_are_sane() {
    for seed in 0..4 {
        let (splats, cam) = random_scene(seed, 300, 128, 128);
        let s = RenderSettings {
            background: [0.2, 0.3, 0.4],
            ..Default::default()
        };
        let t0 = std::time::Instant::now();
        let out = render_f64(&splats, &cam, &s);
        let dt = t0.elapsed();
        let visible = out.projected.iter().filter(|g| g.is_some()).count();
        eprintln!("seed {seed}: {visible}/300 visible, rendered in {dt:?}");
        assert!(
            visible > 100 && visible < 300,
            "seed {seed}: culling looks wrong"
        );
        assert!(out.rgb.iter().chain(&out.depth).all(|v| v.is_finite()));
        assert!(out.alpha.iter().all(|&a| (0.0..=1.0).contains(&a)));
        assert!(out.rgb.iter().all(|&v| v >= 0.0));
        assert!(
            out.alpha.iter().any(|&a| a > 0.5),
            "seed {seed}: image is empty"
        );
        // Depth is an alpha-weighted z, so depth / alpha lies in the depth range.
        for (d, a) in out.depth.iter().zip(&out.alpha) {
            assert!(
                *d >= 0.0 && *d <= 10.0 * a + 1e-12,
                "depth {d} for alpha {a}"
            );
        }
    }
}

/// Norms of the 4-vectors in `q`.
fn quat_norms(q: &[f64]) -> Vec<f64> {
    q.chunks_exact(4)
        .map(|v| v.iter().map(|x| x * x).sum::<f64>().sqrt())
        .collect()
}

/// What a gsplat that skipped the normalisation Jacobian would give, mapped to
/// the unnormalised q: (I − q̂q̂ᵀ)·g/|q|. Compared with the raw fixture value
/// this tells the two conventions apart when |q| ≠ 1.
fn through_normalisation(q: &[f64], g: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(g.len());
    for (qi, gi) in q.chunks_exact(4).zip(g.chunks_exact(4)) {
        let n = qi.iter().map(|x| x * x).sum::<f64>().sqrt();
        let qh: Vec<f64> = qi.iter().map(|x| x / n).collect();
        let radial: f64 = qh.iter().zip(gi).map(|(a, b)| a * b).sum();
        out.extend((0..4).map(|k| (gi[k] - radial * qh[k]) / n));
    }
    out
}

/// Shows the fixtures actually discriminate between the plausible gradient
/// conventions, and records the cases they cannot decide.
fn check_conventions(name: &str) {
    let Some(case) = load_gsplat_case(name) else {
        return;
    };
    let (p, g) = fixture_fd(&case);
    let n = p.len();

    // Quaternions: the fixture is d/dq of the unnormalised q (normalisation
    // Jacobian included), not the gradient w.r.t. q̂.
    let norms = quat_norms(&p.quats);
    let (qmin, qmax) = norms
        .iter()
        .fold((f64::MAX, 0.0f64), |(a, b), &x| (a.min(x), b.max(x)));
    let v_quats = to_f64(&case.v_quats);
    let e_incl = rel_err(&g.quats, &v_quats);
    let e_excl = rel_err(&g.quats, &through_normalisation(&p.quats, &v_quats));
    let radial: Vec<f64> = p
        .quats
        .chunks_exact(4)
        .zip(v_quats.chunks_exact(4))
        .map(|(q, v)| q.iter().zip(v).map(|(a, b)| a * b).sum::<f64>())
        .collect();
    eprintln!(
        "{name}: |q| in [{qmin:.3}, {qmax:.3}]; v_quats vs d/dq rel {e_incl:.1e}; \
         'd/dq̂ then projected' rel {e_excl:.1e}; max |q·v_quats| {:.1e} (0 iff normalisation Jacobian included)",
        radial.iter().fold(0.0f64, |a, &x| a.max(x.abs()))
    );
    assert!(e_incl < 1e-3);
    assert!(
        e_excl > 1e-2,
        "fixture cannot tell the quaternion conventions apart"
    );

    // Scales: gradient w.r.t. log scale (d/ds would be d/dlog s / s).
    let v_scales = to_f64(&case.v_scales);
    let per_scale: Vec<f64> = g
        .log_scales
        .iter()
        .zip(&p.log_scales)
        .map(|(d, l)| d / l.exp())
        .collect();
    let e_s = rel_err(&per_scale, &v_scales);
    eprintln!("{name}: v_scales as d/d(scale) would have rel err {e_s:.1e}");
    assert!(
        e_s > 1e-2,
        "fixture cannot tell log-scale from scale gradients"
    );

    // Opacities: gradient w.r.t. the logit (d/dσ would be d/dlogit / σ(1−σ)).
    let v_op = to_f64(&case.v_opacities);
    let per_sigmoid: Vec<f64> = g
        .opacities
        .iter()
        .zip(&p.opacities)
        .map(|(d, l)| {
            let s = 1.0 / (1.0 + (-l).exp());
            d / (s * (1.0 - s))
        })
        .collect();
    let e_o = rel_err(&per_sigmoid, &v_op);
    eprintln!("{name}: v_opacities as d/d(sigmoid) would have rel err {e_o:.1e}");
    assert!(e_o > 1e-2);

    // View direction: the detached FD matches; the attached one must not.
    let (v_rgb, v_alpha) = split_rgba(&case.v_out_img);
    let attached = RenderSettings {
        detach_view_dir: false,
        ..gsplat_settings()
    };
    let g_att = fd_gradients(&p, &case.cam, &attached, &v_rgb, &v_alpha, &[], 1e-6);
    let e_att = rel_err(&g_att.means, &to_f64(&case.v_means));
    eprintln!("{name}: v_means vs attached view-dir FD rel err {e_att:.1e}");
    assert!(
        e_att > 1e-3,
        "fixture cannot tell a detached view direction"
    );

    // Cases the fixture cannot decide: alpha clamped at 0.99, the Jacobian's
    // x/z, y/z clamp, and the transmittance stop.
    let out = render_params(&p, &case.cam, &gsplat_settings());
    let mut peak_alpha: f64 = 0.0;
    let mut clamped_j = 0;
    let lim = 1.3 * 0.5 * case.cam.width as f64 / case.cam.fx as f64;
    let lim_y = 1.3 * 0.5 * case.cam.height as f64 / case.cam.fy as f64;
    for gp in out.projected.iter().flatten() {
        // Peak alpha of a Gaussian is its opacity (σ ≥ 0, σ = 0 at the mean).
        peak_alpha = peak_alpha.max(gp.opacity);
        let u = (gp.xy[0] - case.cam.cx as f64) / case.cam.fx as f64;
        let v = (gp.xy[1] - case.cam.cy as f64) / case.cam.fy as f64;
        clamped_j += usize::from(u.abs() > lim || v.abs() > lim_y);
    }
    // The Jacobian clamp in the backward: rebuild v_means from the fixture's
    // v_xy and v_conics both ways. The clamp-aware chain rule must reproduce
    // the fixture for every Gaussian; the clamp-ignoring one must not where the
    // clamp is active.
    let (mut aware, mut naive, mut fixture) = (Vec::new(), Vec::new(), Vec::new());
    let (mut aware_c, mut naive_c, mut fixture_c) = (Vec::new(), Vec::new(), Vec::new());
    for (i, gp) in out.projected.iter().enumerate() {
        let Some(gp) = gp else { continue };
        let u = (gp.xy[0] - case.cam.cx as f64) / case.cam.fx as f64;
        let v = (gp.xy[1] - case.cam.cy as f64) / case.cam.fy as f64;
        let (a, b) = (
            chain_rule_v_means(&case, &p, i, true),
            chain_rule_v_means(&case, &p, i, false),
        );
        let f = to_f64(&case.v_means[3 * i..3 * i + 3]);
        if u.abs() > lim || v.abs() > lim_y {
            aware_c.extend(a);
            naive_c.extend(b);
            fixture_c.extend(f.iter().copied());
        }
        aware.extend(a);
        naive.extend(b);
        fixture.extend(f);
    }
    let e_chain = rel_err(&aware, &fixture);
    eprintln!("{name}: v_means by chain rule from v_xy, v_conics: clamp-aware rel {e_chain:.1e}");
    assert!(e_chain < 1e-3, "chain-rule reconstruction is wrong");
    if !fixture_c.is_empty() {
        let (ea, en) = (rel_err(&aware_c, &fixture_c), rel_err(&naive_c, &fixture_c));
        eprintln!(
            "{name}: on the clamped Gaussians: clamp-aware rel {ea:.1e}, clamp-ignoring rel {en:.1e}"
        );
        assert!(ea < 1e-3 && en > 1e-2, "clamp convention undecided");
    }
    // Projection denominator: exactly z, or z + 1e-6 as some gsplat versions have?
    let shifted: Vec<f64> = out
        .projected
        .iter()
        .flatten()
        .flat_map(|gp| {
            let k = gp.depth / (gp.depth + 1e-6);
            [
                (gp.xy[0] - case.cam.cx as f64) * k + case.cam.cx as f64,
                (gp.xy[1] - case.cam.cy as f64) * k + case.cam.cy as f64,
            ]
        })
        .collect();
    let (xy, xy_ref) = visible_pairs(&out, &case.xys, 2, |gp| gp.xy.to_vec());
    eprintln!(
        "{name}: xys rel err with 1/z {:.1e}, with 1/(z + 1e-6) {:.1e}",
        rel_err(&xy, &xy_ref),
        rel_err(&shifted, &xy_ref)
    );
    let max_alpha = out.alpha.iter().fold(0.0f64, |a, &b| a.max(b));
    eprintln!(
        "{name}: {n} Gaussians; max opacity {peak_alpha:.4} (alpha clamp at 0.99 {}exercised); \
         {clamped_j} with the Jacobian clamp active; max pixel alpha {max_alpha:.4} \
         (transmittance stop {}possible)",
        if peak_alpha > 0.99 { "" } else { "NOT " },
        if max_alpha > 0.98 { "" } else { "NOT " },
    );
}

#[test]
fn gsplat_tiny_conventions() {
    check_conventions("tiny_case");
}

#[test]
fn gsplat_basic_conventions() {
    check_conventions("basic_case");
}

/// Row-major 3×3 rotation of the normalised quaternion (w, x, y, z) — restated
/// here so the diagnostic does not lean on the code under test.
fn rotmat(q: &[f64]) -> [[f64; 3]; 3] {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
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

/// v_means of Gaussian `i` by the chain rule from the fixture's own v_xy and
/// v_conics (the fixture camera has R = I, so view and world axes agree).
/// `clamp_aware` picks the Jacobian's derivative where x/z or y/z is clamped:
/// true differentiates the clamped tx = z·lim (no x-derivative), false
/// pretends tx = x while still using the clamped value.
fn chain_rule_v_means(case: &GsplatCase, p: &RefParams, i: usize, clamp_aware: bool) -> [f64; 3] {
    let cam = &case.cam;
    let (fx, fy) = (cam.fx as f64, cam.fy as f64);
    let lim = [
        1.3 * 0.5 * cam.width as f64 / fx,
        1.3 * 0.5 * cam.height as f64 / fy,
    ];
    let pv: Vec<f64> = (0..3)
        .map(|k| p.means[3 * i + k] + cam.world_to_camera[k][3] as f64)
        .collect();
    let (x, y, z) = (pv[0], pv[1], pv[2]);
    let clamped = [(x / z).abs() > lim[0], (y / z).abs() > lim[1]];
    let tx = z * (x / z).clamp(-lim[0], lim[0]);
    let ty = z * (y / z).clamp(-lim[1], lim[1]);
    let j = [
        [fx / z, 0.0, -fx * tx / (z * z)],
        [0.0, fy / z, -fy * ty / (z * z)],
    ];
    let gj = dl_dj(case, p, i, &j);

    let (vx, vy) = (case.v_xy[2 * i] as f64, case.v_xy[2 * i + 1] as f64);
    let mut g = [
        fx / z * vx,
        fy / z * vy,
        -fx * x / (z * z) * vx - fy * y / (z * z) * vy,
    ];
    // J00 = fx/z, J11 = fy/z.
    g[2] += -fx / (z * z) * gj[0][0] - fy / (z * z) * gj[1][1];
    // J02 = −fx·tx/z², J12 = −fy·ty/z² with t = (x, y) unclamped or z·lim.
    for (axis, (f, t)) in [(fx, tx), (fy, ty)].into_iter().enumerate() {
        let g_j = gj[axis][2];
        if clamped[axis] && clamp_aware {
            g[2] += f * t / (z * z * z) * g_j;
        } else {
            g[axis] += -f / (z * z) * g_j;
            g[2] += 2.0 * f * t / (z * z * z) * g_j;
        }
    }
    g
}

/// dL/dJ (2×3) from the fixture's v_conics: Σ = J·V·Jᵀ + eps·I, C = Σ⁻¹,
/// dL/dΣ = −C·Ḡ·C with Ḡ the symmetric split of v_conics, dL/dJ = 2·dL/dΣ·J·V.
fn dl_dj(case: &GsplatCase, p: &RefParams, i: usize, j: &[[f64; 3]; 2]) -> [[f64; 3]; 2] {
    let r = rotmat(&p.quats[4 * i..4 * i + 4]);
    let sc: Vec<f64> = p.log_scales[3 * i..3 * i + 3]
        .iter()
        .map(|v| v.exp())
        .collect();
    let v = |a: usize, b: usize| {
        (0..3)
            .map(|k| r[a][k] * sc[k] * r[b][k] * sc[k])
            .sum::<f64>()
    };
    let jv = |a: usize, b: usize| (0..3).map(|k| j[a][k] * v(k, b)).sum::<f64>();
    let eps = gsplat_settings().eps2d as f64;
    let cov = |a: usize, b: usize| {
        (0..3).map(|k| jv(a, k) * j[b][k]).sum::<f64>() + if a == b { eps } else { 0.0 }
    };
    let det = cov(0, 0) * cov(1, 1) - cov(0, 1) * cov(0, 1);
    let c = [
        [cov(1, 1) / det, -cov(0, 1) / det],
        [-cov(0, 1) / det, cov(0, 0) / det],
    ];
    let vc = &case.v_conics[3 * i..3 * i + 3];
    let gc = [
        [vc[0] as f64, 0.5 * vc[1] as f64],
        [0.5 * vc[1] as f64, vc[2] as f64],
    ];
    let cg = |a: usize, b: usize| (0..2).map(|k| c[a][k] * gc[k][b]).sum::<f64>();
    let gs = |a: usize, b: usize| -(0..2).map(|k| cg(a, k) * c[k][b]).sum::<f64>();
    std::array::from_fn(|a| {
        std::array::from_fn(|b| 2.0 * (0..2).map(|k| gs(a, k) * jv(k, b)).sum::<f64>())
    })
}

/// One Gaussian at the image centre: depth / alpha is its view z, and the SH
/// degree setting truncates the basis.
#[test]
fn single_gaussian_depth_and_sh_degree() {
    let (mut splats, cam) = random_scene(7, 1, 64, 64);
    // Put it on the optical axis at view depth 5 (the world origin).
    splats.means = vec![0.0; 3];
    splats.opacities = vec![1.0];
    let s = RenderSettings::default();
    let out = render_f64(&splats, &cam, &s);
    let c = 32 * 64 + 32;
    assert!(out.alpha[c] > 0.5);
    assert!((out.depth[c] / out.alpha[c] - 5.0).abs() < 1e-5);

    // Degree 1 active: the degree 2–3 coefficients must not matter.
    let s1 = RenderSettings { sh_degree: 1, ..s };
    let a = render_f64(&splats, &cam, &s1);
    for k in 4..16 {
        for ch in 0..3 {
            splats.sh[k * 3 + ch] = 0.0;
        }
    }
    let b = render_f64(&splats, &cam, &s1);
    assert_eq!(a.rgb, b.rgb);
    assert_ne!(a.rgb, out.rgb);
}

/// Opaque Gaussians stacked on the axis: each α is clamped to 0.99, so after
/// the first T = 0.01 and the second would take T to 1e-4: it is dropped and
/// ends the pixel, leaving alpha = 0.99 and only the front colour.
#[test]
fn transmittance_stop_drops_the_last_gaussian() {
    let (mut splats, mut cam) = random_scene(3, 3, 64, 64);
    // Identity rotation so world z is the optical axis (origin at view z = 5).
    for (r, row) in cam.world_to_camera.iter_mut().take(3).enumerate() {
        for (k, v) in row.iter_mut().take(3).enumerate() {
            *v = if r == k { 1.0 } else { 0.0 };
        }
    }
    splats.means = vec![0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 2.0];
    splats.log_scales = vec![0.0; 9];
    splats.opacities = vec![12.0; 3];
    let s = RenderSettings::default();
    let out = render_f64(&splats, &cam, &s);
    let c = 32 * 64 + 32;
    let alpha_max = gsd::render::ALPHA_MAX as f64;
    assert!(
        (out.alpha[c] - alpha_max).abs() < 1e-12,
        "alpha {}",
        out.alpha[c]
    );
    let front = out.projected.iter().flatten().fold(
        None,
        |best: Option<&gsd::render::reference::RefProjected>, g| match best {
            Some(b) if b.depth <= g.depth => Some(b),
            _ => Some(g),
        },
    );
    let front = front.expect("something visible");
    for ch in 0..3 {
        assert!((out.rgb[3 * c + ch] - front.color[ch] * alpha_max).abs() < 1e-9);
    }
}
