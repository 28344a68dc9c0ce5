//! One GSD step on the tiny backend (src/prior/gsd_step.rs) against independent references:
//! the unguided step against Eq. 4–6 in float64 on the tiny UNet's own predictions, the
//! guidance gradient (decoder and UNet paths) against central finite differences of the
//! energy, each ablation switch against what it names, and the frames gradient against
//! finite differences of the encoder.

mod common;

use gsd::nn::{Ctx, Tensor};
use gsd::prior::backend::GsdNets;
use gsd::prior::ddim::{invert, x0_estimate, Levels};
use gsd::prior::gsd::{GsdSettings, GuidanceForm, Omega, Semantic};
use gsd::prior::gsd_step::{
    condition, dpt_depth, encode_latents, gsd_step, guidance_energy, predict_eps, Calls,
    GsdCondition, StepInputs,
};
use gsd::prior::guidance::{guidance_gradient, GuidancePath};
use gsd::prior::svd::SvdCondition;

/// Frames of the tests: 4 frames of 8×8 pixels (latents [1, 4, 4, 4, 4] with the tiny VAE).
const F: usize = 4;
const H: usize = 8;
const W: usize = 8;

fn upload(ctx: &Ctx, v: &[f64], shape: &[usize]) -> Tensor {
    let v: Vec<f32> = v.iter().map(|&x| x as f32).collect();
    ctx.from_slice(&v, shape).unwrap()
}

fn host(ctx: &Ctx, t: &Tensor) -> Vec<f64> {
    ctx.to_vec(t).iter().map(|&x| x as f64).collect()
}

fn rand_t(ctx: &Ctx, shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor {
    let n = shape.iter().product();
    upload(ctx, &common::nn::rand(n, seed, lo, hi), shape)
}

/// Standard-normal-ish noise (sum of uniforms, unit variance).
fn noise(ctx: &Ctx, shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let u = common::nn::rand(3 * n, seed, -1.0, 1.0);
    let v: Vec<f64> = u.chunks(3).map(|c| c.iter().sum::<f64>()).collect();
    upload(ctx, &v, shape)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn max_rel(a: &[f64], b: &[f64]) -> f64 {
    let m = b.iter().fold(0f64, |m, v| m.max(v.abs()));
    a.iter().zip(b).fold(0f64, |e, (x, y)| e.max((x - y).abs())) / m
}

struct Scene {
    ctx: Ctx,
    nets: GsdNets,
    frames: Tensor,
    y_j: Tensor,
    y_k: Tensor,
    aug: Tensor,
    depth: Tensor,
    mask: Tensor,
}

fn scene() -> Scene {
    let ctx = common::ctx();
    let mut nets = GsdNets::tiny(&ctx, 5).unwrap();
    // all F frames decoded jointly, so that every latent reaches frame s's DINO energy
    // (with pairs, half of a random direction does not, and the finite difference of the
    // smaller derivative drowns in f32 rounding); the chunked decode's gradient is checked
    // against torch in tests/nets_svd_vae.rs
    nets.video_settings.decode_chunk = F;
    let frames = rand_t(&ctx, &[F, 3, H, W], 1, 0.15, 0.85);
    let y_j = rand_t(&ctx, &[1, 3, H, W], 2, 0.1, 0.9);
    let y_k = rand_t(&ctx, &[1, 3, H, W], 3, 0.1, 0.9);
    let aug = noise(&ctx, &[1, 3, H, W], 4);
    let depth = rand_t(&ctx, &[F, H, W], 5, 0.5, 3.0);
    // a warp mask with holes
    let m: Vec<f64> = common::nn::rand(F * H * W, 6, 0.0, 1.0)
        .iter()
        .map(|&u| if u < 0.2 { 0.0 } else { 1.0 })
        .collect();
    let mask = upload(&ctx, &m, &[F, H, W]);
    Scene {
        ctx,
        nets,
        frames,
        y_j,
        y_k,
        aug,
        depth,
        mask,
    }
}

impl Scene {
    fn cond(&self, s: &GsdSettings) -> GsdCondition {
        condition(&self.ctx, &self.nets, s, &self.y_j, &self.y_k, &self.aug).unwrap()
    }
}

fn unguided() -> GsdSettings {
    GsdSettings {
        semantic: Semantic::Off,
        depth_guidance: false,
        inversion_steps: 2,
        tau: 40,
        t_min: 50,
        weight: 0.7,
        omega: Omega::Sigma,
        ..GsdSettings::default()
    }
}

/// The DDIM inversion of Eq. 4–5 in float64: x₀ = √ᾱ₀·z₀ + √(1 − ᾱ₀)·n, K even steps (levels
/// round(i·(t − τ)/K)) then one to t, ε̂ from the tiny UNet at the float64 state rounded to
/// f32. Returns (x_{t−τ}, x_t, ε̂_{t−τ}).
#[allow(clippy::too_many_arguments)]
fn invert_f64(
    sc: &Scene,
    cond: &GsdCondition,
    z0: &[f64],
    start: Option<&[f64]>,
    t_prev: usize,
    t: usize,
    k: usize,
    shape: &[usize],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let ctx = &sc.ctx;
    let ab = |i: usize| sc.nets.video.alphas_cumprod()[i] as f64;
    let eps = |x: &[f64], level: usize| -> Vec<f64> {
        let _ng = ctx.no_grad();
        let e = predict_eps(
            ctx,
            &sc.nets,
            &cond.video,
            &upload(ctx, x, shape),
            level,
            &Calls::default(),
        );
        host(ctx, &e.unwrap())
    };
    let step = |x: &[f64], e: &[f64], a: f64, b: f64| -> Vec<f64> {
        x.iter()
            .zip(e)
            .map(|(&x, &e)| {
                let x0 = (x - (1.0 - a).sqrt() * e) / a.sqrt();
                b.sqrt() * x0 + (1.0 - b).sqrt() * e
            })
            .collect()
    };
    let mut x: Vec<f64> = match start {
        Some(n) => z0
            .iter()
            .zip(n)
            .map(|(&z, &n)| ab(0).sqrt() * z + (1.0 - ab(0)).sqrt() * n)
            .collect(),
        None => z0.iter().map(|&z| ab(0).sqrt() * z).collect(),
    };
    let mut levels: Vec<usize> = (0..=k)
        .map(|i| ((i * t_prev) as f64 / k as f64).round() as usize)
        .collect();
    levels.dedup();
    for w in levels.windows(2) {
        x = step(&x, &eps(&x, w[0]), ab(w[0]), ab(w[1]));
    }
    let e_prev = eps(&x, t_prev);
    let x_t = step(&x, &e_prev, ab(t_prev), ab(t));
    (x, x_t, e_prev)
}

#[test]
fn unguided_step_is_eq6_in_float64() {
    let sc = scene();
    let ctx = &sc.ctx;
    let s = unguided();
    let cond = sc.cond(&s);
    let (t, k) = (300, s.inversion_steps);
    let start = noise(ctx, &[1, F, 4, H / 2, W / 2], 7);
    let out = gsd_step(
        ctx,
        &sc.nets,
        &s,
        &StepInputs {
            frames: &sc.frames,
            cond: &cond,
            s: 2,
            warped: None,
            t,
            start_noise: Some(&start),
            trajectory: None,
            preview: false,
        },
    )
    .unwrap();
    let z0 = {
        let _ng = ctx.no_grad();
        encode_latents(ctx, &sc.nets, &sc.frames).unwrap()
    };
    let shape = z0.shape().to_vec();
    let (_, x_t, e_prev) = invert_f64(
        &sc,
        &cond,
        &host(ctx, &z0),
        Some(&host(ctx, &start)),
        t - s.tau,
        t,
        k,
        &shape,
    );
    let e_t = host(ctx, &{
        let _ng = ctx.no_grad();
        predict_eps(
            ctx,
            &sc.nets,
            &cond.video,
            &upload(ctx, &x_t, &shape),
            t,
            &Calls::default(),
        )
        .unwrap()
    });
    let ab_t = sc.nets.video.alphas_cumprod()[t] as f64;
    let omega = ((1.0 - ab_t) / ab_t).sqrt();
    let want: Vec<f64> = e_t
        .iter()
        .zip(&e_prev)
        .map(|(a, b)| s.weight * omega * (a - b))
        .collect();
    let got = host(ctx, &out.grad_z0);
    let err = max_rel(&got, &want);
    let norm = e_t
        .iter()
        .zip(&e_prev)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    eprintln!(
        "Eq. 6: grad_z0 max rel err {err:.2e}, ‖ε_t − ε_prev‖ {norm:.4} (step {}), terms {:?}",
        out.terms.diff_norm, out.terms
    );
    assert!(err < 1e-4, "grad_z0 vs float64 Eq. 6: {err:.2e}");
    assert!(((out.terms.diff_norm as f64) - norm).abs() < 1e-4 * norm);
    // both guidance terms off: no DINO, no DPT, no energy; K steps + ε̂_{t−τ} + ε̂_t
    let tm = &out.terms;
    assert_eq!((tm.dino_calls, tm.dpt_calls, tm.unet_calls), (0, 0, k + 2));
    assert_eq!((tm.energy_t, tm.energy_prev), (0.0, None));
    assert_eq!((tm.semantic, tm.depth), (None, None));
    assert_eq!((tm.t, tm.t_prev), (t, t - s.tau));
    assert!(out.x0_frames.is_none());
}

#[test]
fn inversion_on_the_tiny_unet_is_eq4_in_float64() {
    let sc = scene();
    let ctx = &sc.ctx;
    let s = unguided();
    let cond = sc.cond(&s);
    let z0 = {
        let _ng = ctx.no_grad();
        encode_latents(ctx, &sc.nets, &sc.frames).unwrap()
    };
    let shape = z0.shape().to_vec();
    let ab = &sc.nets.video.alphas_cumprod();
    let (t_prev, t, k) = (550, 600, 3);
    let calls = Calls::default();
    let inv = invert(
        ctx,
        &z0,
        ab,
        Levels {
            t_prev,
            t,
            steps: k,
        },
        None,
        &mut |x, level| predict_eps(ctx, &sc.nets, &cond.video, x, level, &calls),
    )
    .unwrap();
    assert_eq!(calls.unet.get(), k + 1);
    let (x_prev, x_t, e_prev) = invert_f64(&sc, &cond, &host(ctx, &z0), None, t_prev, t, k, &shape);
    let errs = [
        max_rel(&host(ctx, &inv.x_prev), &x_prev),
        max_rel(&host(ctx, &inv.x_t), &x_t),
        max_rel(&host(ctx, &inv.eps_prev), &e_prev),
    ];
    eprintln!(
        "inversion vs float64: x_prev {:.2e}, x_t {:.2e}, eps {:.2e}",
        errs[0], errs[1], errs[2]
    );
    assert!(errs.iter().all(|&e| e < 2e-5), "{errs:?}");
}

fn guided() -> GsdSettings {
    GsdSettings {
        semantic: Semantic::Dino,
        depth_guidance: true,
        eta_semantic: 0.5,
        eta_depth: 2.0,
        inversion_steps: 1,
        tau: 40,
        t_min: 50,
        ..GsdSettings::default()
    }
}

/// ⟨∇_{x_t} E, δ⟩ from [`guidance_gradient`] against the central difference of E(x̂₀(x_t ± hδ))
/// along a random δ, with ε̂ fixed (decoder path) or recomputed (UNet path).
fn check_guidance_gradient(path: GuidancePath, semantic: Semantic, depth_guidance: bool, tol: f64) {
    let sc = scene();
    let ctx = &sc.ctx;
    let s = GsdSettings {
        guidance_path: path,
        semantic,
        depth_guidance,
        ..guided()
    };
    let cond = sc.cond(&s);
    let level = 300;
    let ab = sc.nets.video.alphas_cumprod()[level] as f64;
    let shape = [1, F, 4, H / 2, W / 2];
    let x_t = noise(ctx, &shape, 8);
    let calls = Calls::default();
    let warped = Some((&sc.depth, &sc.mask));
    let energy_at =
        |x0: &Tensor| guidance_energy(ctx, &sc.nets, &s, &cond, 1, warped, x0, &calls).unwrap();
    let (g, value, eps) = guidance_gradient(
        ctx,
        &x_t,
        ab,
        path,
        &mut |x| predict_eps(ctx, &sc.nets, &cond.video, x, level, &calls),
        &mut |x0| Ok(energy_at(x0).total),
    )
    .unwrap();
    let n = F * 4 * (H / 2) * (W / 2);
    let delta = common::nn::rand(n, 9, -1.0, 1.0);
    let analytic = dot(&host(ctx, &g), &delta);
    let e_of = |sign: f64, h: f64| -> f64 {
        let _ng = ctx.no_grad();
        let xv: Vec<f64> = host(ctx, &x_t)
            .iter()
            .zip(&delta)
            .map(|(x, d)| x + sign * h * d)
            .collect();
        let x = upload(ctx, &xv, &shape);
        let e = match path {
            GuidancePath::Decoder => eps.clone(),
            GuidancePath::Unet => {
                predict_eps(ctx, &sc.nets, &cond.video, &x, level, &calls).unwrap()
            }
        };
        let x0 = x0_estimate(ctx, &x, &e, ab).unwrap();
        ctx.scalar(&energy_at(&x0).total).unwrap() as f64
    };
    let h = 2e-3;
    let fd = (e_of(1.0, h) - e_of(-1.0, h)) / (2.0 * h);
    let rel = (analytic - fd).abs() / fd.abs().max(1e-12);
    eprintln!("{path:?}: E = {value:.5}, ⟨∇E, δ⟩ = {analytic:.6e}, central difference {fd:.6e}, rel {rel:.2e}");
    assert!(fd.abs() > 1e-3, "the energy does not depend on x_t: {fd}");
    assert!(
        rel < tol,
        "{path:?}: gradient {analytic} vs finite difference {fd}"
    );
}

#[test]
fn guidance_gradient_through_the_decoder_matches_finite_differences() {
    // DINO (GELU, LayerNorm, softmax) is smooth: measured 8e-5
    check_guidance_gradient(GuidancePath::Decoder, Semantic::Dino, false, 2e-3);
    // the random tiny DPT's ReLUs make 1 − PCC piecewise smooth with many kinks: central
    // differences of the depth energy scatter by ~1% over h ∈ [6e-4, 1e-2] and sit 1.5% from
    // the gradient (a linear functional of the same DPT depth agrees to 5e-4, so the kinks,
    // amplified by the PCC's normalisation, are what the tolerance covers)
    check_guidance_gradient(GuidancePath::Decoder, Semantic::Off, true, 3e-2);
}

#[test]
fn guidance_gradient_through_the_unet_matches_finite_differences() {
    // measured 3e-4: the UNet is smooth (GroupNorm, SiLU, GELU, softmax)
    check_guidance_gradient(GuidancePath::Unet, Semantic::Pixel, false, 2e-3);
}

fn run(
    sc: &Scene,
    s: &GsdSettings,
    frame: usize,
    warped: bool,
) -> gsd::prior::gsd_step::StepOutput {
    let cond = sc.cond(s);
    gsd_step(
        &sc.ctx,
        &sc.nets,
        s,
        &StepInputs {
            frames: &sc.frames,
            cond: &cond,
            s: frame,
            warped: warped.then_some((&sc.depth, &sc.mask)),
            t: 250,
            start_noise: None,
            trajectory: None,
            preview: true,
        },
    )
    .unwrap()
}

/// mean |frame − y| over the pixels of one decoded frame, in float64.
fn pixel_l1(ctx: &Ctx, frames: &Tensor, frame: usize, y: &Tensor) -> f64 {
    let a = host(ctx, frames);
    let b = host(ctx, y);
    let n = b.len();
    a[frame * n..(frame + 1) * n]
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .sum::<f64>()
        / n as f64
}

#[test]
fn full_guidance_runs_each_network_and_sums_the_terms() {
    let sc = scene();
    let s = guided();
    sc.ctx.start_profile();
    let out = run(&sc, &s, 2, true);
    let phases = sc.ctx.take_profile();
    let tm = &out.terms;
    eprintln!("{tm:?}\n{phases:?}");
    // the bench's per-phase breakdown counts each network call where it happens, and
    // profiling (a sync at each phase edge) changes no number
    let calls: Vec<(&str, usize)> = phases.iter().map(|p| (p.name, p.calls)).collect();
    let k = s.inversion_steps;
    assert_eq!(
        calls,
        [
            ("vae_encode", 1),
            ("inversion", 1),
            // K inversion steps, ε̂ at t − τ, ε̂ at t; the target form guides level t only
            ("unet", k + 2),
            ("vae_decode", 1),
            ("dino", 1),
            ("dpt", 1),
            ("guidance_backward", 1),
            ("vae_encode_backward", 1),
        ]
    );
    assert!(phases.iter().all(|p| p.ms >= 0.0));
    // the printed form guides both levels: one more decode, DINO and DPT (the decoder path
    // still reuses the inversion's ε̂ at t − τ)
    let literal = GsdSettings {
        guidance_form: GuidanceForm::Literal,
        ..guided()
    };
    let lt = run(&sc, &literal, 2, true).terms;
    assert_eq!((lt.unet_calls, lt.dino_calls, lt.dpt_calls), (k + 2, 2, 2));
    assert!(lt.energy_prev.is_some());
    let plain = run(&sc, &s, 2, true);
    assert_eq!(
        sc.ctx.to_vec(&plain.grad_frames),
        sc.ctx.to_vec(&out.grad_frames)
    );
    // the condition carries y^j's DPT depth for the warp
    let cond = sc.cond(&s);
    let want = {
        let _ng = sc.ctx.no_grad();
        dpt_depth(&sc.ctx, &sc.nets, &sc.y_j, H, W).unwrap()
    };
    let dj = cond.depth_j.as_ref().unwrap();
    assert_eq!(dj.shape(), [1, H, W]);
    assert_eq!(sc.ctx.to_vec(dj), sc.ctx.to_vec(&want));
    assert!(sc.cond(&unguided()).depth_j.is_none());
    assert_eq!((tm.unet_calls, tm.dino_calls, tm.dpt_calls), (k + 2, 1, 1));
    let (sem, dep) = (tm.semantic.unwrap() as f64, tm.depth.unwrap() as f64);
    let want = s.eta_semantic * sem + s.eta_depth * dep;
    assert!((tm.energy_t as f64 - want).abs() < 1e-5 * want, "{tm:?}");
    // Σ over 4 frames of 1 − PCC ∈ [0, 2]
    assert!(dep > 0.0 && dep < 8.0 && sem > 0.0);
    assert_eq!(out.x0_frames.as_ref().unwrap().shape(), [F, 3, H, W]);
    assert!(tm.diff_norm > 0.0);
}

#[test]
fn semantic_off_runs_no_dino_and_leaves_the_depth_energy() {
    let sc = scene();
    let s = GsdSettings {
        semantic: Semantic::Off,
        ..guided()
    };
    let out = run(&sc, &s, 2, true);
    let tm = &out.terms;
    assert_eq!((tm.dino_calls, tm.dpt_calls), (0, 1));
    assert_eq!(tm.semantic, None);
    let want = s.eta_depth * tm.depth.unwrap() as f64;
    assert!(
        (tm.energy_t as f64 - want).abs() < 1e-6 * want.max(1.0),
        "{tm:?}"
    );
}

#[test]
fn pixel_guidance_on_the_last_frame_runs_no_dino_and_no_dpt_without_depth() {
    // pixel-level guidance, limited trajectory (v_k at the last frame), depth guidance off
    let sc = scene();
    let s = GsdSettings {
        semantic: Semantic::Pixel,
        depth_guidance: false,
        ..guided()
    };
    let out = run(&sc, &s, F - 1, false);
    let tm = &out.terms;
    assert_eq!((tm.dino_calls, tm.dpt_calls), (0, 0));
    assert_eq!(tm.depth, None);
    // D_sem is the L1 of decoded frame F − 1 (the x̂₀ at t) against y^k
    let want = pixel_l1(&sc.ctx, out.x0_frames.as_ref().unwrap(), F - 1, &sc.y_k);
    let sem = tm.semantic.unwrap() as f64;
    eprintln!("pixel D_sem {sem:.6} vs float64 {want:.6}");
    assert!((sem - want).abs() < 1e-5 * want, "{sem} vs {want}");
    assert!((tm.energy_t as f64 - s.eta_semantic * sem).abs() < 1e-6);
}

#[test]
fn frames_gradient_is_the_encoder_vjp_of_the_latent_gradient() {
    let sc = scene();
    let ctx = &sc.ctx;
    let s = GsdSettings {
        inversion_steps: 1,
        ..unguided()
    };
    let cond = sc.cond(&s);
    let out = gsd_step(
        ctx,
        &sc.nets,
        &s,
        &StepInputs {
            frames: &sc.frames,
            cond: &cond,
            s: 1,
            warped: None,
            t: 200,
            start_noise: None,
            trajectory: None,
            preview: true,
        },
    )
    .unwrap();
    assert_eq!(out.grad_frames.shape(), [F, 3, H, W]);
    assert_eq!(out.x0_frames.as_ref().unwrap().shape(), [F, 3, H, W]);
    let g = host(ctx, &out.grad_z0);
    let n = F * 3 * H * W;
    let delta = common::nn::rand(n, 10, -1.0, 1.0);
    let analytic = dot(&host(ctx, &out.grad_frames), &delta);
    let f0 = host(ctx, &sc.frames);
    let proj = |sign: f64, h: f64| -> f64 {
        let _ng = ctx.no_grad();
        let v: Vec<f64> = f0
            .iter()
            .zip(&delta)
            .map(|(x, d)| x + sign * h * d)
            .collect();
        let z = encode_latents(ctx, &sc.nets, &upload(ctx, &v, &[F, 3, H, W])).unwrap();
        dot(&host(ctx, &z), &g)
    };
    // Richardson extrapolation of two central differences cancels their h² error (the tiny
    // encoder's GroupNorms over 16-pixel groups are strongly curved)
    let central = |h: f64| (proj(1.0, h) - proj(-1.0, h)) / (2.0 * h);
    let (c1, c2) = (central(4e-3), central(2e-3));
    let fd = (4.0 * c2 - c1) / 3.0;
    eprintln!("central differences h 4e-3: {c1:.6e}, 2e-3: {c2:.6e}");
    let rel = (analytic - fd).abs() / fd.abs();
    eprintln!("⟨grad_frames, δ⟩ {analytic:.6e}, central difference of ⟨encode, grad_z0⟩ {fd:.6e}, rel {rel:.2e}");
    assert!(fd.abs() > 1e-6);
    assert!(rel < 2e-3, "{analytic} vs {fd}");
}

#[test]
fn bad_inputs_are_refused_before_any_network_runs() {
    let sc = scene();
    let ctx = &sc.ctx;
    let s = guided();
    let cond = sc.cond(&s);
    let base = StepInputs {
        frames: &sc.frames,
        cond: &cond,
        s: 1,
        warped: Some((&sc.depth, &sc.mask)),
        t: 250,
        start_noise: None,
        trajectory: None,
        preview: false,
    };
    let err = |inp: StepInputs, s: &GsdSettings| -> String {
        format!("{:#}", gsd_step(ctx, &sc.nets, s, &inp).err().unwrap())
    };
    let e = err(StepInputs { s: F, ..base }, &s);
    assert!(e.contains("frame s"), "{e}");
    let e = err(
        StepInputs {
            warped: None,
            ..base
        },
        &s,
    );
    assert!(e.contains("no warped depth"), "{e}");
    let e = err(StepInputs { t: 10, ..base }, &s);
    assert!(e.contains("level t"), "{e}");
    let odd = rand_t(ctx, &[1, 3, 6, 8], 13, 0.0, 1.0);
    let e = format!(
        "{:#}",
        condition(ctx, &sc.nets, &s, &odd, &odd, &odd)
            .err()
            .unwrap()
    );
    assert!(e.contains("multiples of 4"), "{e}");
    let small = rand_t(ctx, &[F, 3, H, W / 2], 11, 0.0, 1.0);
    let e = err(
        StepInputs {
            frames: &small,
            ..base
        },
        &s,
    );
    assert!(e.contains("frames of shape"), "{e}");
    let pixel = GsdSettings {
        semantic: Semantic::Pixel,
        ..guided()
    };
    let e = err(StepInputs { ..base }, &pixel);
    assert!(e.contains("semantic"), "{e}");
    let bad = GsdSettings {
        t_min: 600,
        t_max: 500,
        ..guided()
    };
    assert!(bad.validate().is_err());
    GsdSettings::default().validate().unwrap();
    // the settings round-trip through serde with their snake_case names
    let j = serde_json::to_string(&GsdSettings::default()).unwrap();
    assert!(j.contains("\"guidance_path\":\"decoder\"") && j.contains("\"semantic\":\"dino\""));
    let back: GsdSettings = serde_json::from_str(&j).unwrap();
    assert_eq!(back, GsdSettings::default());
    let partial: GsdSettings =
        serde_json::from_str(r#"{"semantic": "pixel", "guidance_path": "unet"}"#).unwrap();
    assert_eq!(partial.semantic, Semantic::Pixel);
    assert_eq!(partial.guidance_path, GuidancePath::Unet);
}

#[test]
fn classifier_free_guidance_mixes_the_unconditional_prediction_per_frame() {
    let mut sc = scene();
    sc.nets.video_settings.min_guidance_scale = 1.5;
    sc.nets.video_settings.max_guidance_scale = 3.0;
    let ctx = &sc.ctx;
    let s = unguided();
    let gcond = sc.cond(&s);
    let cond: &SvdCondition = gcond.video.get("svd").unwrap();
    assert_eq!(cond.image_embeddings.shape()[0], 2, "CFG doubles the batch");
    let level = 400;
    let shape = [1, F, 4, H / 2, W / 2];
    let x = noise(ctx, &shape, 12);
    let _ng = ctx.no_grad();
    let calls = Calls::default();
    let got = host(
        ctx,
        &predict_eps(ctx, &sc.nets, &gcond.video, &x, level, &calls).unwrap(),
    );
    assert_eq!(calls.unet.get(), 1, "one UNet call for both halves");
    // the two halves by hand: zero embedding and zero image latents for the unconditional one
    let unet = &sc.nets.svd().unwrap().unet;
    let sigma = ((1.0 - sc.nets.video.alphas_cumprod()[level] as f64)
        / sc.nets.video.alphas_cumprod()[level] as f64)
        .sqrt();
    let c_noise = (0.25 * sigma.ln()) as f32;
    let ids = &cond.added_time_ids[..3];
    let half = |emb: &Tensor, lat: &Tensor| -> Vec<f64> {
        let lat = ctx
            .expand(&ctx.reshape(lat, &[1, 1, 4, H / 2, W / 2]).unwrap(), &shape)
            .unwrap();
        let input = ctx.concat(&[&x, &lat], 2).unwrap();
        host(
            ctx,
            &unet.forward(ctx, &input, &[c_noise], emb, ids).unwrap(),
        )
    };
    let emb_c = ctx.narrow(&cond.image_embeddings, 0, 1, 1).unwrap();
    let v_c = half(&emb_c, &cond.image_latents);
    let v_u = half(
        &ctx.zeros(emb_c.shape()).unwrap(),
        &ctx.zeros(cond.image_latents.shape()).unwrap(),
    );
    let ab = sc.nets.video.alphas_cumprod()[level] as f64;
    let xv = host(ctx, &x);
    let per_frame = xv.len() / F;
    let want: Vec<f64> = (0..xv.len())
        .map(|i| {
            let f = i / per_frame;
            let g = 1.5 + (3.0 - 1.5) * f as f64 / (F - 1) as f64;
            let v = v_u[i] + g * (v_c[i] - v_u[i]);
            (1.0 - ab).sqrt() * xv[i] + ab.sqrt() * v
        })
        .collect();
    let err = max_rel(&got, &want);
    eprintln!("CFG ε̂ vs the halves by hand: {err:.2e}");
    assert!(err < 1e-5, "{err}");
}

/// With gradients recorded, DPT runs one checkpointed picture at a time: the same depths as
/// one batched call without gradients, and the input gradient equals the per-picture ones
/// stacked (each picture's through its own single-picture call).
#[test]
fn dpt_depth_per_picture_checkpoints_match_the_batch() {
    let sc = scene();
    let ctx = &sc.ctx;
    let batched = {
        let _ng = ctx.no_grad();
        dpt_depth(ctx, &sc.nets, &sc.frames, H, W).unwrap()
    };
    let _rec = ctx.enable_grad();
    let x = sc.frames.detach().with_grad();
    let d = dpt_depth(ctx, &sc.nets, &x, H, W).unwrap();
    assert_eq!(ctx.to_vec(&d), ctx.to_vec(&batched));
    let proj = rand_t(ctx, d.shape(), 8, -1.0, 1.0);
    let loss = ctx.sum_all(&ctx.mul(&d, &proj).unwrap()).unwrap();
    let g = host(ctx, ctx.backward(&loss).unwrap().get(&x).unwrap());
    let per = 3 * H * W;
    for i in 0..F {
        let xi = ctx
            .narrow(&sc.frames, 0, i, 1)
            .unwrap()
            .detach()
            .with_grad();
        let di = dpt_depth(ctx, &sc.nets, &xi, H, W).unwrap();
        let pi = ctx.narrow(&proj, 0, i, 1).unwrap();
        let li = ctx.sum_all(&ctx.mul(&di, &pi).unwrap()).unwrap();
        let gi = host(ctx, ctx.backward(&li).unwrap().get(&xi).unwrap());
        assert!(max_rel(&g[i * per..(i + 1) * per], &gi) < 1e-5, "frame {i}");
    }
}
