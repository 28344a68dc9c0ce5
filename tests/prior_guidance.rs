//! Guidance terms (src/prior/guidance.rs): 1 − PCC and L1 against float64 with gradients
//! against finite differences, and ∇_{x_t} of an energy on x̂₀ along both paths (decoder
//! only; through the noise predictor) against analytic and finite-difference gradients.

mod common;

use gsd::nn::{Ctx, Tensor};
use gsd::prior::guidance::{
    gamma, guidance_gradient, guidance_weight, guided_eps, l1_distance, pearson_distance,
    GuidancePath,
};

fn up(ctx: &Ctx, v: &[f64], shape: &[usize]) -> Tensor {
    ctx.from_slice(&v.iter().map(|&x| x as f32).collect::<Vec<_>>(), shape)
        .unwrap()
}

fn pcc_distance_f64(d: &[f64], m: &[f64], mask: &[f64]) -> f64 {
    let n: f64 = mask.iter().sum();
    let md = d.iter().zip(mask).map(|(a, k)| a * k).sum::<f64>() / n;
    let mm = m.iter().zip(mask).map(|(a, k)| a * k).sum::<f64>() / n;
    let (mut c, mut vd, mut vm) = (0.0, 0.0, 0.0);
    for i in 0..d.len() {
        let (a, b) = ((d[i] - md) * mask[i], (m[i] - mm) * mask[i]);
        c += a * b;
        vd += a * a;
        vm += b * b;
    }
    1.0 - c / (vd * vm).sqrt()
}

/// Central differences of a float64 function.
fn fd(f: &dyn Fn(&[f64]) -> f64, x: &[f64], h: f64) -> Vec<f64> {
    (0..x.len())
        .map(|i| {
            let (mut a, mut b) = (x.to_vec(), x.to_vec());
            a[i] += h;
            b[i] -= h;
            (f(&a) - f(&b)) / (2.0 * h)
        })
        .collect()
}

#[test]
fn pearson_distance_matches_float64_and_differences() {
    let ctx = common::ctx();
    let n = 7 * 9;
    let d = common::nn::rand(n, 1, 0.5, 3.0);
    let m: Vec<f64> = d
        .iter()
        .zip(common::nn::rand(n, 2, -1.0, 1.0))
        .map(|(a, e)| 2.0 - 0.7 * a + 0.4 * e)
        .collect();
    let mask: Vec<f64> = (0..n).map(|i| if i % 5 == 3 { 0.0 } else { 1.0 }).collect();
    let shape = [1, 7, 9];
    let dt = up(&ctx, &d, &shape).with_grad();
    let l = pearson_distance(&ctx, &dt, &up(&ctx, &m, &shape), &up(&ctx, &mask, &shape)).unwrap();
    let want = pcc_distance_f64(&d, &m, &mask);
    let got = ctx.scalar(&l).unwrap() as f64;
    eprintln!("1 − PCC: {got} vs {want}");
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    let g = ctx.to_vec(ctx.backward(&l).unwrap().get(&dt).unwrap());
    let num = fd(&|x| pcc_distance_f64(x, &m, &mask), &d, 1e-5);
    let e = common::max_rel_err(&g, &num);
    eprintln!("∂(1 − PCC)/∂d vs finite differences: {e:.1e}");
    assert!(e < 2e-3, "{e}");
    for (i, &k) in mask.iter().enumerate() {
        if k == 0.0 {
            assert_eq!(g[i], 0.0, "masked pixel {i} gets no gradient");
        }
    }
    // invariant to a positive scale and a shift of either map
    let m2: Vec<f64> = m.iter().map(|v| 3.0 * v - 5.0).collect();
    let l2 = pearson_distance(&ctx, &dt, &up(&ctx, &m2, &shape), &up(&ctx, &mask, &shape)).unwrap();
    assert!((ctx.scalar(&l2).unwrap() as f64 - want).abs() < 1e-5);
}

#[test]
fn l1_distance_matches_float64() {
    let ctx = common::ctx();
    let a = common::nn::rand(40, 3, -1.0, 1.0);
    let b = common::nn::rand(40, 4, -1.0, 1.0);
    let at = up(&ctx, &a, &[5, 8]).with_grad();
    let l = l1_distance(&ctx, &at, &up(&ctx, &b, &[5, 8])).unwrap();
    let want = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f64>() / 40.0;
    assert!((ctx.scalar(&l).unwrap() as f64 - want).abs() < 1e-6);
    let g = ctx.to_vec(ctx.backward(&l).unwrap().get(&at).unwrap());
    for i in 0..40 {
        assert_eq!(g[i], ((a[i] - b[i]).signum() / 40.0) as f32);
    }
}

#[test]
fn guidance_gradient_along_both_paths() {
    let ctx = common::ctx();
    let n = 24;
    let x = common::nn::rand(n, 5, -1.5, 1.5);
    let w = common::nn::rand(n, 6, -1.0, 1.0);
    let ab: f64 = 0.6;
    let c = 0.8;
    let xt = up(&ctx, &x, &[2, 3, 4]);
    let wt = up(&ctx, &w, &[2, 3, 4]);
    // ε̂(x) = c·tanh(x); energy Σ w·x̂₀²
    let x0_f64 = |x: &[f64], eps: &[f64]| -> Vec<f64> {
        x.iter()
            .zip(eps)
            .map(|(x, e)| (x - (1.0 - ab).sqrt() * e) / ab.sqrt())
            .collect()
    };
    let energy_f64 = |x0: &[f64]| x0.iter().zip(&w).map(|(a, k)| k * a * a).sum::<f64>();
    let eps_of = |x: &[f64]| x.iter().map(|v| c * v.tanh()).collect::<Vec<f64>>();
    for path in [GuidancePath::Decoder, GuidancePath::Unet] {
        let (g, value, eps) = guidance_gradient(
            &ctx,
            &xt,
            ab,
            path,
            &mut |x| ctx.scale(&ctx.tanh(x)?, c as f32),
            &mut |x0| ctx.sum_all(&ctx.mul(&wt, &ctx.square(x0)?)?),
        )
        .unwrap();
        let eps0 = eps_of(&x);
        assert!(common::max_rel_err(&ctx.to_vec(&eps), &eps0) < 1e-6);
        let want_value = energy_f64(&x0_f64(&x, &eps0));
        assert!((value as f64 - want_value).abs() < 1e-4 * want_value.abs().max(1.0));
        let want = match path {
            // ε̂ constant: ∂E/∂x_t = 2·w·x̂₀/√ᾱ
            GuidancePath::Decoder => x0_f64(&x, &eps0)
                .iter()
                .zip(&w)
                .map(|(a, k)| 2.0 * k * a / ab.sqrt())
                .collect::<Vec<f64>>(),
            GuidancePath::Unet => fd(&|x| energy_f64(&x0_f64(x, &eps_of(x))), &x, 1e-5),
        };
        let e = common::max_rel_err(&ctx.to_vec(&g), &want);
        eprintln!("{path:?}: ∇_x_t rel err {e:.1e}");
        assert!(e < 1e-4, "{path:?}: {e}");
    }
}

#[test]
fn guided_prediction_is_eq8() {
    let ctx = common::ctx();
    let e = common::nn::rand(10, 7, -1.0, 1.0);
    let g = common::nn::rand(10, 8, -1.0, 1.0);
    let ab = 0.3f64;
    let lambda = guidance_weight(ab, 0.5);
    assert!((gamma(ab) - (0.3f64 / 0.7).sqrt()).abs() < 1e-12);
    assert!((lambda - 0.5 * gamma(ab)).abs() < 1e-12);
    let f = guided_eps(&ctx, &up(&ctx, &e, &[10]), &up(&ctx, &g, &[10]), lambda).unwrap();
    let want: Vec<f64> = e.iter().zip(&g).map(|(e, g)| e - lambda * g).collect();
    assert!(common::max_rel_err(&ctx.to_vec(&f), &want) < 1e-6);
}
