//! The GSD prior judged by its effect, not by a float64 copy of its formulas:
//! - the warped-depth energy (Eq. 12–14) is lowest at the true geometry, with a depth
//!   estimator that returns each frame's exact inverse depth (and the metric-depth comparison
//!   it replaced is shown to be highest there);
//! - with the oracle prior the DDIM inversion matches closed forms: a point mass moves
//!   nothing, a Gaussian of spread s gives the exact flow's ε̂, and the update points from the
//!   render toward the reference;
//! - each guidance term's correction lowers its energy at the clean estimate (and Eq. 8's
//!   printed sign raises it).
//!
//! What the whole loop does to a scene is tested end to end in tests/train_oracle.rs.

mod common;

use gsd::nn::{Ctx, Tensor};
use gsd::prior::backend::GsdNets;
use gsd::prior::ddim::{invert, x0_estimate, Levels};
use gsd::prior::gsd::{gsd_update, guided_prediction, GsdSettings, GuidanceForm, Omega, Semantic};
use gsd::prior::gsd_render::{trajectory_cameras, GsdRender, TrajectoryDepthConfig};
use gsd::prior::gsd_step::{condition, encode_latents, guidance_energy, predict_eps, Calls};
use gsd::prior::guidance::{depth_guidance_distance, pearson_distance, GuidancePath};
use gsd::prior::mono_depth::MonoMap;
use gsd::prior::oracle::{closed_form_eps, posterior_eps};
use gsd::render::raster::{GpuSplats, Rasterizer};
use gsd::render::RenderSettings;
use gsd::scene::synthetic;

fn upload(ctx: &Ctx, v: &[f64], shape: &[usize]) -> Tensor {
    let v: Vec<f32> = v.iter().map(|&x| x as f32).collect();
    ctx.from_slice(&v, shape).unwrap()
}

fn host(ctx: &Ctx, t: &Tensor) -> Vec<f64> {
    ctx.to_vec(t).iter().map(|&x| x as f64).collect()
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// The SVD schedule's ᾱ (the grid every backend uses).
fn alphas() -> Vec<f32> {
    let ctx = common::ctx();
    GsdNets::tiny(&ctx, 1)
        .unwrap()
        .video
        .alphas_cumprod()
        .to_vec()
}

/// A trajectory of the synthetic scene's ground truth between two neighbouring rig cameras:
/// per frame the metric depth (0 where nothing is rendered), and the warped targets built
/// from frame 1's exact inverse depth as the trainer builds them (aligned to the render,
/// warped to every frame). The warp of a Gaussian scene's blended depth is not exact at
/// occlusion edges, so the energy at the truth grows with the baseline (≈ 0.05 per frame for
/// a trajectory across half the rig): the neighbouring pair keeps that below the threshold.
#[test]
fn depth_guidance_energy_is_lowest_at_the_true_geometry() {
    let gpu = common::gpu();
    let ctx = common::ctx();
    let scene = synthetic::build(&gpu, 0).unwrap();
    let gt = GpuSplats::upload(&gpu, &synthetic::ground_truth(0)).unwrap();
    let rast = Rasterizer::new(&gpu);
    let render = GsdRender::new(&gpu);
    let (w, h) = (256u32, 192u32);
    let n = 6;
    let cams =
        trajectory_cameras(&scene.views[1].camera, &scene.views[2].camera, n, n, (w, h)).unwrap();
    let settings = RenderSettings {
        sh_degree: 0,
        ..Default::default()
    };
    let traj = render.render(&gpu, &rast, &gt, &cams, &settings).unwrap();
    let px = (w * h) as usize;
    let depth_of = |f: &gsd::render::raster::Frame| -> Vec<f64> {
        let d: Vec<f32> = gpu.read(&f.depth, px);
        let img: Vec<f32> = gpu.read(&f.img, 4 * px);
        (0..px)
            .map(|p| {
                let a = img[4 * p + 3] as f64;
                if a > 0.5 {
                    d[p] as f64 / a
                } else {
                    0.0
                }
            })
            .collect()
    };
    let z: Vec<Vec<f64>> = traj.frames.iter().map(depth_of).collect();
    let inv = |z: &[f64]| -> Vec<f64> {
        z.iter()
            .map(|&v| if v > 0.0 { 1.0 / v } else { 0.0 })
            .collect()
    };
    // y^j's "DPT" map: the exact inverse depth of frame 1 (v_j)
    let mono_host: Vec<f32> = inv(&z[0]).iter().map(|&v| v as f32).collect();
    let mono = MonoMap::resized(&gpu, &mono_host, (w, h), (w, h), true).unwrap();
    let cfg = TrajectoryDepthConfig::default();
    let targets = render
        .warped_targets(&gpu, &ctx, &traj, &mono, &cfg)
        .unwrap();
    let share = ctx.scalar(&targets.share).unwrap();
    assert!(share > 0.5, "the warp covers {share} of the frames");
    let stack = |maps: &[Vec<f64>]| -> Tensor {
        let all: Vec<f64> = maps.iter().flatten().copied().collect();
        upload(&ctx, &all, &[n, h as usize, w as usize])
    };
    let energy = |pred: &Tensor| -> f64 {
        let e = depth_guidance_distance(&ctx, pred, &targets.depth, &targets.mask).unwrap();
        ctx.scalar(&e).unwrap() as f64 / n as f64
    };
    // the estimator's inverse depth of the true geometry, and of the geometry inverted
    // (near and far swapped within each frame's depth range)
    let truth = stack(&z.iter().map(|z| inv(z)).collect::<Vec<_>>());
    let inverted: Vec<Vec<f64>> = z
        .iter()
        .map(|z| {
            let valid = z.iter().copied().filter(|&v| v > 0.0);
            let (lo, hi) = valid.fold((f64::MAX, 0f64), |(a, b), v| (a.min(v), b.max(v)));
            let flipped: Vec<f64> = z
                .iter()
                .map(|&v| if v > 0.0 { lo + hi - v } else { 0.0 })
                .collect();
            inv(&flipped)
        })
        .collect();
    let (e_true, e_inv) = (energy(&truth), energy(&stack(&inverted)));
    eprintln!("Eq. 14 per frame: true geometry {e_true:.4}, inverted {e_inv:.4}");
    assert!(e_true <= 0.02, "energy at the true geometry {e_true}");
    assert!(e_inv >= 1.5, "energy of the inverted geometry {e_inv}");
    // the comparison this replaced (inverse depth against the metric warped depth) is
    // highest at the true geometry: what the step used to descend toward inverted depth
    let mut wrong = 0.0;
    for i in 0..n {
        let pick = |t: &Tensor| ctx.narrow(t, 0, i, 1).unwrap();
        let p = pearson_distance(
            &ctx,
            &pick(&truth),
            &pick(&targets.depth),
            &pick(&targets.mask),
        )
        .unwrap();
        wrong += ctx.scalar(&p).unwrap() as f64 / n as f64;
    }
    eprintln!("metric-depth comparison at the true geometry: {wrong:.4}");
    assert!(wrong >= 1.5, "{wrong}");
}

fn oracle_settings(steps: usize) -> GsdSettings {
    GsdSettings {
        weight: 1.0,
        omega: Omega::One,
        tau: 50,
        inversion_steps: steps,
        rho: 0.0,
        guidance_path: GuidancePath::Decoder,
        guidance_form: GuidanceForm::Target,
        ..GsdSettings::default()
    }
}

#[test]
fn point_mass_oracle_moves_nothing() {
    let ctx = common::ctx();
    let ab = alphas();
    let shape = [1, 3, 3, 8, 8];
    let nel: usize = shape.iter().product();
    let z0 = upload(&ctx, &common::nn::rand(nel, 1, -1.0, 1.0), &shape);
    let z_ref = upload(&ctx, &common::nn::rand(nel, 2, -1.0, 1.0), &shape);
    for t in [60, 250, 500] {
        let u = gsd_update(
            &ctx,
            &oracle_settings(3),
            &z0,
            &ab,
            t,
            None,
            &mut |x, level| posterior_eps(&ctx, x, &z_ref, 0.0, ab[level] as f64),
            None,
        )
        .unwrap();
        let g = host(&ctx, &u.grad_z0);
        // ε̂ itself is √ᾱ₀·(z₀ − z_ref)/√(1 − ᾱ₀) ≈ 34·|z₀ − z_ref|: the difference vanishes
        // to float precision of that
        let eps_scale = (ab[0] as f64 / (1.0 - ab[0] as f64)).sqrt();
        let m = g.iter().fold(0f64, |m, v| m.max(v.abs()));
        eprintln!("t {t}: max |Eq. 6 update| {m:.2e} (ε̂ scale {eps_scale:.1})");
        assert!(m < 1e-5 * eps_scale * 2.0, "{m}");
    }
}

/// ε̂ at t and t − τ after the inversion against the exact flow. On a fine grid (a step per
/// level up to t − τ) ε̂_{t−τ} is within 5e-3 relative (measured ≤ 2.7e-3) and ε̂_t within
/// 2.5e-2 (the last step spans τ levels by construction; measured 1.8e-2 at t = 100, 3.9e-3
/// at 500). At the default K = 3 the coarse steps are off by 4 % (t = 100) to 27 % (t = 500),
/// nearly alike at both levels: the bound is 0.3. And the update is a positive multiple of
/// z₀ − z_ref.
#[test]
fn gaussian_oracle_inversion_matches_the_exact_flow() {
    let ctx = common::ctx();
    let ab = alphas();
    let shape = [1, 2, 3, 4, 4];
    let nel: usize = shape.iter().product();
    let z0v = common::nn::rand(nel, 3, -1.0, 1.0);
    let zrv = common::nn::rand(nel, 4, -1.0, 1.0);
    let (z0, z_ref) = (upload(&ctx, &z0v, &shape), upload(&ctx, &zrv, &shape));
    let spread = 0.5;
    for (steps, tol_t, tol_p) in [(0usize, 2.5e-2, 5e-3), (3, 0.3, 0.3)] {
        for t in [100usize, 300, 500] {
            let t_prev = t - 50;
            let k = if steps == 0 { t_prev } else { steps };
            let mut predict =
                |x: &Tensor, level: usize| posterior_eps(&ctx, x, &z_ref, spread, ab[level] as f64);
            let inv = invert(
                &ctx,
                &z0,
                &ab,
                Levels {
                    t_prev,
                    t,
                    steps: k,
                },
                None,
                &mut predict,
            )
            .unwrap();
            let eps_t = host(&ctx, &predict(&inv.x_t, t).unwrap());
            let eps_p = host(&ctx, &inv.eps_prev);
            let exact = |level: usize| -> Vec<f64> {
                (0..nel)
                    .map(|i| {
                        closed_form_eps(z0v[i], zrv[i], spread, ab[0] as f64, ab[level] as f64)
                    })
                    .collect()
            };
            let err_t = common::max_rel_err(&eps_t, &exact(t));
            let err_p = common::max_rel_err(&eps_p, &exact(t_prev));
            eprintln!("K {k} t {t}: ε̂_t rel err {err_t:.2e}, ε̂_(t−τ) {err_p:.2e}");
            assert!(err_t < tol_t && err_p < tol_p, "{err_t} {err_p}");
        }
    }
    // the update ω(ε̂_t − ε̂_{t−τ}) is c·(z₀ − z_ref) with c > 0: descent pulls z₀ to z_ref
    let u = gsd_update(
        &ctx,
        &oracle_settings(3),
        &z0,
        &ab,
        300,
        None,
        &mut |x, level| posterior_eps(&ctx, x, &z_ref, spread, ab[level] as f64),
        None,
    )
    .unwrap();
    let g = host(&ctx, &u.grad_z0);
    let d: Vec<f64> = z0v.iter().zip(&zrv).map(|(a, b)| a - b).collect();
    let cos = g.iter().zip(&d).map(|(a, b)| a * b).sum::<f64>() / (norm(&g) * norm(&d));
    eprintln!("cos(update, z₀ − z_ref) = {cos:.6}");
    assert!(cos > 0.999, "{cos}");
}

#[derive(Clone, Copy, Debug)]
enum Term {
    Dino,
    Pixel,
    Depth,
}

/// One guided correction at level t with a small ρ, for one guidance term on the tiny
/// backend: the energy at x̂₀(x_t, F_t) against x̂₀(x_t, ε̂_t), in both forms.
fn correction(term: Term) {
    let ctx = common::ctx();
    let nets = GsdNets::tiny(&ctx, 5).unwrap();
    let (f, h, w) = (4, 8, 8);
    let rand = |shape: &[usize], seed: u64, lo: f64, hi: f64| {
        let n = shape.iter().product();
        upload(&ctx, &common::nn::rand(n, seed, lo, hi), shape)
    };
    let s = GsdSettings {
        semantic: match term {
            Term::Dino => Semantic::Dino,
            Term::Pixel => Semantic::Pixel,
            Term::Depth => Semantic::Off,
        },
        depth_guidance: matches!(term, Term::Depth),
        ..GsdSettings::default()
    };
    let frames = rand(&[f, 3, h, w], 1, 0.15, 0.85);
    let y_j = rand(&[1, 3, h, w], 2, 0.1, 0.9);
    let y_k = rand(&[1, 3, h, w], 3, 0.1, 0.9);
    let aug = rand(&[1, 3, h, w], 4, -1.0, 1.0);
    let depth = rand(&[f, h, w], 5, 0.5, 3.0);
    let mask = upload(&ctx, &vec![1.0; f * h * w], &[f, h, w]);
    let cond = condition(&ctx, &nets, &s, &y_j, &y_k, &aug).unwrap();
    let calls = Calls::default();
    let warped = Some((&depth, &mask));
    let energy_of = |x0: &Tensor| -> Tensor {
        guidance_energy(&ctx, &nets, &s, &cond, 1, warped, x0, &calls)
            .unwrap()
            .total
    };
    let e_of = |x0: &Tensor| -> f64 {
        let _ng = ctx.no_grad();
        ctx.scalar(&energy_of(x0)).unwrap() as f64
    };
    let z0 = {
        let _ng = ctx.no_grad();
        encode_latents(&ctx, &nets, &frames).unwrap()
    };
    let t = 300;
    let ab = nets.video.alphas_cumprod()[t] as f64;
    let n = rand(z0.shape(), 6, -1.7, 1.7);
    let x_t = gsd::prior::ddim::lincomb(&ctx, ab.sqrt(), &z0, (1.0 - ab).sqrt(), &n).unwrap();
    let mut eps_of = |x: &Tensor| predict_eps(&ctx, &nets, &cond.video, x, t, &calls);
    // ρ for a step of 1 % of x̂₀ (the shift of x̂₀ is ρ·∇_{x_t}D)
    let probe = GsdSettings {
        weight: 1.0,
        omega: Omega::One,
        tau: 50,
        inversion_steps: 3,
        rho: 1.0,
        guidance_path: GuidancePath::Decoder,
        guidance_form: GuidanceForm::Target,
        ..GsdSettings::default()
    };
    let (f1, eps, e0) = guided_prediction(&ctx, &probe, &x_t, ab, &mut eps_of, &mut |x0| {
        Ok(energy_of(x0))
    })
    .unwrap();
    let x0_eps = x0_estimate(&ctx, &x_t, &eps, ab).unwrap();
    let shift = norm(&host(
        &ctx,
        &ctx.sub(&x0_estimate(&ctx, &x_t, &f1, ab).unwrap(), &x0_eps)
            .unwrap(),
    ));
    let rho = 0.01 * norm(&host(&ctx, &x0_eps)) / shift;
    let base = e_of(&x0_eps);
    assert!((base - e0 as f64).abs() < 1e-4 * base.abs().max(1e-3));
    let mut energy_after = |form: GuidanceForm| -> f64 {
        let s = GsdSettings {
            rho,
            guidance_form: form,
            ..probe.clone()
        };
        let (f, _, _) =
            guided_prediction(&ctx, &s, &x_t, ab, &mut eps_of, &mut |x0| Ok(energy_of(x0)))
                .unwrap();
        e_of(&x0_estimate(&ctx, &x_t, &f, ab).unwrap())
    };
    let target = energy_after(GuidanceForm::Target);
    let literal = energy_after(GuidanceForm::Literal);
    eprintln!("{term:?}: energy at x̂₀(ε̂) {base:.6}, x̂₀(F) {target:.6}, printed sign {literal:.6}");
    assert!(target < base, "{term:?}: {target} ≥ {base}");
    assert!(
        literal > base,
        "{term:?}: the printed sign should raise the energy"
    );
}

#[test]
fn dino_guidance_lowers_its_energy() {
    correction(Term::Dino);
}

#[test]
fn pixel_guidance_lowers_its_energy() {
    correction(Term::Pixel);
}

#[test]
fn depth_guidance_lowers_its_energy() {
    correction(Term::Depth);
}

/// The oracle prior in the step as the trainer runs it (trajectory render of a model, the
/// oracle's reference render of the same cameras, Eq. 6): no update at all when the model
/// is the reference, and one that points from the model's frames toward the reference's
/// when it is not.
#[test]
fn oracle_step_is_zero_at_the_truth_and_points_to_it() {
    use gsd::prior::gsd_step::{gsd_step, StepInputs};
    use gsd::prior::oracle::OracleConfig;
    use gsd::prior::video::Trajectory;
    let gpu = common::gpu();
    let ctx = Ctx::new(gpu.clone());
    let scene = synthetic::build(&gpu, 0).unwrap();
    let oracle = OracleConfig {
        reference: "synthetic".into(),
        ..OracleConfig::default()
    };
    let nets = GsdNets::oracle(&ctx, 3, &oracle, &synthetic::ground_truth(0)).unwrap();
    let s = GsdSettings {
        semantic: Semantic::Off,
        depth_guidance: false,
        ..GsdSettings::default()
    };
    let (w, h) = (64u32, 48u32);
    let cams =
        trajectory_cameras(&scene.views[1].camera, &scene.views[9].camera, 4, 2, (w, h)).unwrap();
    let settings = RenderSettings {
        sh_degree: 0,
        ..Default::default()
    };
    let rast = Rasterizer::new(&gpu);
    let render = GsdRender::new(&gpu);
    let y = upload(
        &ctx,
        &vec![0.5; 3 * (w * h) as usize],
        &[1, 3, h as usize, w as usize],
    );
    let cond = condition(&ctx, &nets, &s, &y, &y, &y).unwrap();
    let step = |splats: &gsd::splat::Splats| -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let gs = GpuSplats::upload(&gpu, splats).unwrap();
        let traj = render.render(&gpu, &rast, &gs, &cams, &settings).unwrap();
        let frames = render.frames_tensor(&ctx, &traj).unwrap();
        let out = gsd_step(
            &ctx,
            &nets,
            &s,
            &StepInputs {
                frames: &frames,
                cond: &cond,
                s: 1,
                warped: None,
                t: 300,
                start_noise: None,
                trajectory: Some(Trajectory {
                    cams: &cams,
                    settings: &settings,
                    seed: 1,
                }),
                preview: false,
            },
        )
        .unwrap();
        let gt = GpuSplats::upload(&gpu, &synthetic::ground_truth(0)).unwrap();
        let r = render.render(&gpu, &rast, &gt, &cams, &settings).unwrap();
        let reference = render.frames_tensor(&ctx, &r).unwrap();
        (
            host(&ctx, &out.grad_frames),
            host(&ctx, &frames),
            host(&ctx, &reference),
        )
    };
    let truth = synthetic::ground_truth(0);
    let (g, _, _) = step(&truth);
    let m = g.iter().fold(0f64, |m, v| m.max(v.abs()));
    eprintln!("max |∂/∂frames| at the truth: {m:.2e}");
    assert!(m < 1e-6, "{m}");
    let mut off = truth.clone();
    for v in off.sh.iter_mut().step_by(3) {
        *v += 0.3;
    }
    let (g, x, r) = step(&off);
    let d: Vec<f64> = x.iter().zip(&r).map(|(a, b)| a - b).collect();
    let cos = g.iter().zip(&d).map(|(a, b)| a * b).sum::<f64>() / (norm(&g) * norm(&d));
    eprintln!("cos(∂/∂frames, frames − reference) = {cos:.6}");
    assert!(cos > 0.99, "{cos}");
}
