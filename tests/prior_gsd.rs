//! DDIM (Eq. 4–5), the inversion to t − τ and t (src/prior/ddim.rs) and the GSD update
//! (Eq. 6–9, src/prior/gsd.rs) against an independent float64 implementation, with a
//! nonlinear stand-in noise predictor evaluated identically on both sides; plus the algebra
//! the GSD step relies on.

mod common;

use gsd::nn::{Ctx, Tensor};
use gsd::prior::ddim::{ddim_step, inversion_levels, invert, x0_estimate, Levels};
use gsd::prior::gsd::{gsd_update, sample_level, GsdSettings, GuidanceForm, Omega};
use gsd::prior::guidance::GuidancePath;
use gsd::rng::Rng;

/// SVD's ᾱ grid in f64 (scaled-linear betas 0.00085 … 0.012 over 1000 steps).
fn alphas_cumprod() -> Vec<f64> {
    let (a, b, n) = (0.00085f64.sqrt(), 0.012f64.sqrt(), 1000);
    let mut acc = 1.0;
    (0..n)
        .map(|i| {
            let s = a + (b - a) * i as f64 / (n - 1) as f64;
            acc *= 1.0 - s * s;
            acc
        })
        .collect()
}

/// ε̂(x, t) = c(t)·tanh(x) + 0.1·x, c(t) = 0.5 + t/1000.
fn eps_f64(x: &[f64], t: usize) -> Vec<f64> {
    let c = 0.5 + t as f64 / 1000.0;
    x.iter().map(|&v| c * v.tanh() + 0.1 * v).collect()
}

fn eps_gpu(ctx: &Ctx, x: &Tensor, t: usize) -> anyhow::Result<Tensor> {
    let c = 0.5 + t as f64 / 1000.0;
    let a = ctx.scale(&ctx.tanh(x)?, c as f32)?;
    ctx.add(&a, &ctx.scale(x, 0.1)?)
}

fn step_f64(x: &[f64], e: &[f64], at: f64, an: f64) -> Vec<f64> {
    x.iter()
        .zip(e)
        .map(|(&x, &e)| {
            let x0 = (x - (1.0 - at).sqrt() * e) / at.sqrt();
            an.sqrt() * x0 + (1.0 - an).sqrt() * e
        })
        .collect()
}

#[test]
fn levels_are_even_and_end_at_t() {
    assert_eq!(
        inversion_levels(500, 700, 5).unwrap(),
        vec![0, 100, 200, 300, 400, 500, 700]
    );
    assert_eq!(inversion_levels(2, 9, 4).unwrap(), vec![0, 1, 2, 9]);
    assert_eq!(inversion_levels(0, 9, 3).unwrap(), vec![0, 9]);
    assert!(inversion_levels(9, 9, 3).is_err());
    assert!(inversion_levels(5, 9, 0).is_err());
}

#[test]
fn inversion_matches_float64() {
    let ctx = common::ctx();
    let ab = alphas_cumprod();
    let ab32: Vec<f32> = ab.iter().map(|&v| v as f32).collect();
    let z: Vec<f64> = common::nn::rand(2 * 4 * 5 * 6, 3, -1.5, 1.5);
    let noise: Vec<f64> = common::nn::rand(z.len(), 4, -2.0, 2.0);
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let shape = [2, 4, 5, 6];
    let z0 = ctx.from_slice(&f32s(&z), &shape).unwrap();
    let n = ctx.from_slice(&f32s(&noise), &shape).unwrap();
    for (t_prev, t, steps, start) in [(480, 500, 4, true), (200, 900, 3, false), (0, 300, 1, true)]
    {
        let mut seen = vec![];
        let inv = invert(
            &ctx,
            &z0,
            &ab32,
            Levels { t_prev, t, steps },
            start.then_some(&n),
            &mut |x, level| {
                seen.push(level);
                eps_gpu(&ctx, x, level)
            },
        )
        .unwrap();
        // float64: the same path, written out
        let ab = |i: usize| ab32[i] as f64;
        let mut x: Vec<f64> = z
            .iter()
            .zip(&noise)
            .map(|(&z, &e)| ab(0).sqrt() * z + if start { (1.0 - ab(0)).sqrt() * e } else { 0.0 })
            .collect();
        let levels = inversion_levels(t_prev, t, steps).unwrap();
        assert_eq!(inv.levels, levels);
        assert_eq!(
            seen,
            levels[..levels.len() - 1].to_vec(),
            "one prediction per step"
        );
        for w in levels[..levels.len() - 1].windows(2) {
            x = step_f64(&x, &eps_f64(&x, w[0]), ab(w[0]), ab(w[1]));
        }
        let e_prev = eps_f64(&x, t_prev);
        let x_t = step_f64(&x, &e_prev, ab(t_prev), ab(t));
        let (ex, ee, et) = (
            common::max_rel_err(&ctx.to_vec(&inv.x_prev), &x),
            common::max_rel_err(&ctx.to_vec(&inv.eps_prev), &e_prev),
            common::max_rel_err(&ctx.to_vec(&inv.x_t), &x_t),
        );
        eprintln!("t−τ {t_prev}, t {t}, K {steps}: x_prev {ex:.1e}, eps {ee:.1e}, x_t {et:.1e}");
        assert!(ex < 1e-5 && ee < 1e-5 && et < 1e-5);
    }
}

#[test]
fn step_and_estimate_are_consistent() {
    let ctx = common::ctx();
    let x = common::nn::rand(60, 8, -2.0, 2.0);
    let e = common::nn::rand(60, 9, -2.0, 2.0);
    let f = |v: &[f64]| {
        ctx.from_slice(&v.iter().map(|&a| a as f32).collect::<Vec<_>>(), &[60])
            .unwrap()
    };
    let (xt, et) = (f(&x), f(&e));
    let (a1, a2) = (0.7, 0.2);
    // a step to the same level is the identity; stepping up then down with the same ε̂ returns
    let same = ctx.to_vec(&ddim_step(&ctx, &xt, &et, a1, a1).unwrap());
    assert!(common::max_rel_err(&same, &x) < 1e-6);
    let up = ddim_step(&ctx, &xt, &et, a1, a2).unwrap();
    let back = ctx.to_vec(&ddim_step(&ctx, &up, &et, a2, a1).unwrap());
    assert!(common::max_rel_err(&back, &x) < 1e-5);
    // x̂₀ is the same from either level (the DDIM path keeps x̂₀ fixed for a fixed ε̂)
    let x0a = ctx.to_vec(&x0_estimate(&ctx, &xt, &et, a1).unwrap());
    let x0b = ctx.to_vec(&x0_estimate(&ctx, &up, &et, a2).unwrap());
    let x0a64: Vec<f64> = x0a.iter().map(|&v| v as f64).collect();
    assert!(common::max_rel_err(&x0b, &x0a64) < 1e-5);
}

/// The float64 inversion path of [`invert`]: (x_{t−τ}, x_t, ε̂_{t−τ}).
fn invert_f64(
    z: &[f64],
    noise: Option<&[f64]>,
    ab: &dyn Fn(usize) -> f64,
    l: Levels,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut x: Vec<f64> = (0..z.len())
        .map(|i| ab(0).sqrt() * z[i] + noise.map_or(0.0, |n| (1.0 - ab(0)).sqrt() * n[i]))
        .collect();
    let levels = inversion_levels(l.t_prev, l.t, l.steps).unwrap();
    for w in levels[..levels.len() - 1].windows(2) {
        x = step_f64(&x, &eps_f64(&x, w[0]), ab(w[0]), ab(w[1]));
    }
    let e_prev = eps_f64(&x, l.t_prev);
    let x_t = step_f64(&x, &e_prev, ab(l.t_prev), ab(l.t));
    (x, x_t, e_prev)
}

#[test]
fn gsd_update_is_eq6_without_guidance_and_eq7_with_it() {
    let ctx = common::ctx();
    let ab32: Vec<f32> = alphas_cumprod().iter().map(|&v| v as f32).collect();
    let ab = |i: usize| ab32[i] as f64;
    let z: Vec<f64> = common::nn::rand(3 * 4 * 6, 11, -1.2, 1.2);
    let noise: Vec<f64> = common::nn::rand(z.len(), 12, -2.0, 2.0);
    let w: Vec<f64> = common::nn::rand(z.len(), 13, -1.0, 1.0);
    let shape = [3, 4, 6];
    let up = |v: &[f64]| {
        ctx.from_slice(&v.iter().map(|&x| x as f32).collect::<Vec<_>>(), &shape)
            .unwrap()
    };
    let (z0, n, wt) = (up(&z), up(&noise), up(&w));
    let s = GsdSettings {
        weight: 0.7,
        omega: Omega::OneMinusAlphaBar,
        tau: 40,
        inversion_steps: 3,
        rho: 0.05,
        guidance_path: GuidancePath::Decoder,
        guidance_form: GuidanceForm::Literal,
        ..GsdSettings::default()
    };
    let t = 420;
    let l = Levels {
        t_prev: t - s.tau,
        t,
        steps: s.inversion_steps,
    };
    let (x_prev, x_t, e_prev) = invert_f64(&z, Some(&noise), &ab, l);
    let scale = s.weight * (1.0 - ab(t));

    // Eq. 6: ω(t)·(ε̂(x_t, t) − ε̂(x_{t−τ}, t−τ)), scaled by λ_GSD
    let mut calls = 0;
    let u = gsd_update(
        &ctx,
        &s,
        &z0,
        &ab32,
        t,
        Some(&n),
        &mut |x, level| {
            calls += 1;
            eps_gpu(&ctx, x, level)
        },
        None,
    )
    .unwrap();
    assert_eq!(
        calls,
        s.inversion_steps + 2,
        "K inversion steps + one prediction at t"
    );
    let e_t = eps_f64(&x_t, t);
    let want: Vec<f64> = (0..z.len()).map(|i| scale * (e_t[i] - e_prev[i])).collect();
    let err = common::max_rel_err(&ctx.to_vec(&u.grad_z0), &want);
    eprintln!("Eq. 6 update: rel err {err:.1e}");
    assert!(err < 1e-5, "{err}");
    assert_eq!(
        (u.t, u.t_prev, u.energy_t, u.energy_prev),
        (t, t - s.tau, 0.0, None)
    );
    let sds = norm_of(&want) / s.weight;
    assert!((u.sds_norm as f64 - sds).abs() < 1e-4 * sds);
    assert_eq!(u.guidance_norm, 0.0);
    let norm = (want.iter().map(|v| v * v).sum::<f64>()).sqrt() / scale;
    assert!((u.diff_norm as f64 - norm).abs() < 1e-4 * norm);

    // Eq. 7–9 as printed, with the energy Σ w·x̂₀² on the decoder path:
    // F = ε̂ − γ·ρ·2·w·x̂₀/√ᾱ at both levels
    let energy = |x0: &Tensor| ctx.sum_all(&ctx.mul(&wt, &ctx.square(x0)?)?);
    // the guided update in settings `s` and its count of predictions
    let guided_update = |s: &GsdSettings| {
        let mut calls = 0;
        let u = gsd_update(
            &ctx,
            s,
            &z0,
            &ab32,
            t,
            Some(&n),
            &mut |x, level| {
                calls += 1;
                eps_gpu(&ctx, x, level)
            },
            Some(&mut |x0: &Tensor| energy(x0)),
        )
        .unwrap();
        (u, calls)
    };
    let (u, calls) = guided_update(&s);
    assert_eq!(
        calls,
        s.inversion_steps + 2,
        "the decoder path reuses the inversion's ε̂ at t − τ"
    );
    let guided = |x: &[f64], level: usize, sign: f64| -> (Vec<f64>, f64) {
        let a = ab(level);
        let e = eps_f64(x, level);
        let x0: Vec<f64> = x
            .iter()
            .zip(&e)
            .map(|(x, e)| (x - (1.0 - a).sqrt() * e) / a.sqrt())
            .collect();
        let lambda = (a / (1.0 - a)).sqrt() * s.rho;
        let energy = x0.iter().zip(&w).map(|(v, k)| k * v * v).sum::<f64>();
        let f = (0..x.len())
            .map(|i| e[i] - sign * lambda * 2.0 * w[i] * x0[i] / a.sqrt())
            .collect();
        (f, energy)
    };
    let (f_t, en_t) = guided(&x_t, t, 1.0);
    let (f_p, en_p) = guided(&x_prev, t - s.tau, 1.0);
    let want: Vec<f64> = (0..z.len()).map(|i| scale * (f_t[i] - f_p[i])).collect();
    let err = common::max_rel_err(&ctx.to_vec(&u.grad_z0), &want);
    eprintln!("Eq. 7 update: rel err {err:.1e}");
    assert!(err < 1e-5, "{err}");
    assert!(
        (u.energy_t as f64 - en_t).abs() < 1e-4 * en_t.abs()
            && (u.energy_prev.unwrap() as f64 - en_p).abs() < 1e-4 * en_p.abs(),
        "energies {} {:?} vs {en_t} {en_p}",
        u.energy_t,
        u.energy_prev
    );

    // the target form: F_t = ε̂_t + γ·ρ·2·w·x̂₀/√ᾱ, F_{t−τ} = ε̂_{t−τ} unguided
    let s = GsdSettings {
        guidance_form: GuidanceForm::Target,
        ..s
    };
    let (u, calls) = guided_update(&s);
    assert_eq!(calls, s.inversion_steps + 2);
    let (f_t, en_t) = guided(&x_t, t, -1.0);
    let want: Vec<f64> = (0..z.len()).map(|i| scale * (f_t[i] - e_prev[i])).collect();
    let err = common::max_rel_err(&ctx.to_vec(&u.grad_z0), &want);
    eprintln!("target-form update: rel err {err:.1e}");
    assert!(err < 1e-5, "{err}");
    assert!((u.energy_t as f64 - en_t).abs() < 1e-4 * en_t.abs());
    assert_eq!(
        u.energy_prev, None,
        "the target form measures no energy at t − τ"
    );
    let sds: Vec<f64> = (0..z.len())
        .map(|i| scale / s.weight * (e_t[i] - e_prev[i]))
        .collect();
    let guidance: Vec<f64> = (0..z.len()).map(|i| want[i] / s.weight - sds[i]).collect();
    assert!((u.sds_norm as f64 - norm_of(&sds)).abs() < 1e-4 * norm_of(&sds));
    let gn = norm_of(&guidance);
    assert!(
        (u.guidance_norm as f64 - gn).abs() < 1e-3 * gn,
        "{} vs {gn}",
        u.guidance_norm
    );
}

fn norm_of(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

#[test]
fn levels_are_drawn_in_range_and_reproducibly() {
    let mut a = Rng::new(5);
    let v: Vec<usize> = (0..2000).map(|_| sample_level(&mut a, 20, 980)).collect();
    assert!(v.iter().all(|&t| (20..=980).contains(&t)));
    let mut c = Rng::new(6);
    let mut hit = [false; 11];
    for _ in 0..1000 {
        hit[sample_level(&mut c, 20, 30) - 20] = true;
    }
    assert!(
        hit.iter().all(|&h| h),
        "every level, both ends included, is drawn"
    );
    let mut b = Rng::new(5);
    assert!(v.iter().all(|&t| t == sample_level(&mut b, 20, 980)));
    assert!((Omega::Sigma.at(0.2) - 2.0).abs() < 1e-12);
    assert_eq!(Omega::One.at(0.2), 1.0);
}
