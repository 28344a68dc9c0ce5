//! Autodiff engine: a composite MLP's gradients (input and every parameter) against central
//! differences of an f64 CPU forward (relative error ≤ 1e-5), accumulation over reused
//! tensors, VJPs, no-grad mode, graph consumption, release of saved activations, and
//! checkpointing (same gradients, fewer live buffers).

mod common;

use common::nn::*;
use common::{ctx, max_rel_err};
use gsd::nn::{Ctx, Tensor};

const TOL: f64 = 1e-5;

/// y = LN(gelu(x·w1ᵀ + b1))·g + beta, then ·w2ᵀ + b2; loss = mean(y ⊙ t).
fn mlp_gpu(ctx: &Ctx, p: &[Tensor], target: &Tensor) -> anyhow::Result<Tensor> {
    let h = ctx.gelu(&ctx.linear(&p[0], &p[1], Some(&p[2]))?)?;
    let h = ctx.layer_norm(&h, Some(&p[3]), Some(&p[4]), 1e-5)?;
    let y = ctx.linear(&h, &p[5], Some(&p[6]))?;
    ctx.mean_all(&ctx.mul(&y, target)?)
}

fn mlp_cpu(p: &[T], target: &T) -> T {
    let lin = |x: &T, w: &T, b: &T| binary(&matmul(x, w, false, true), b, |u, v| u + v);
    let h = map(&lin(&p[0], &p[1], &p[2]), gelu);
    let h = rows(&h, |r| normalize_row(r, 1e-5));
    let h = binary(&binary(&h, &p[3], |u, v| u * v), &p[4], |u, v| u + v);
    let y = lin(&h, &p[5], &p[6]);
    let s: f64 = binary(&y, target, |u, v| u * v).data.iter().sum();
    T::new(&[], vec![s / y.data.len() as f64])
}

fn mlp_params() -> (Vec<T>, T) {
    let shapes: [&[usize]; 7] = [&[2, 3, 7], &[11, 7], &[11], &[11], &[11], &[5, 11], &[5]];
    let p = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let n = s.iter().product();
            let (lo, hi) = if i == 3 { (0.5, 1.5) } else { (-1.0, 1.0) };
            as_f32(&T::new(s, rand(n, 40 + i as u64, lo, hi)))
        })
        .collect();
    let t = as_f32(&T::new(&[2, 3, 5], rand(30, 99, -1.0, 1.0)));
    (p, t)
}

#[test]
fn mlp_gradients_wrt_input_and_weights_match_finite_differences() {
    let ctx = ctx();
    let (p, t) = mlp_params();
    let ps: Vec<Tensor> = p.iter().map(|x| upload(&ctx, x).with_grad()).collect();
    let tt = upload(&ctx, &t);
    let loss = mlp_gpu(&ctx, &ps, &tt).unwrap();
    let want = mlp_cpu(&p, &t).data[0];
    let got = ctx.scalar(&loss).unwrap() as f64;
    assert!(
        (got - want).abs() <= 1e-6 * want.abs().max(1e-3),
        "loss {got} vs {want}"
    );
    let grads = ctx.backward(&loss).unwrap();
    assert_eq!(grads.len(), 7);
    let fd = vjp_fd(&|x: &[T]| mlp_cpu(x, &t), &p, &[1.0], 1e-6);
    let names = ["x", "w1", "b1", "ln_w", "ln_b", "w2", "b2"];
    for (i, x) in ps.iter().enumerate() {
        let g = ctx.to_vec(grads.get(x).unwrap());
        let e = max_rel_err(&g, &fd[i]);
        eprintln!("mlp d{}: rel err {e:.2e}", names[i]);
        assert!(e <= TOL, "d{}: rel err {e:.2e}", names[i]);
    }
}

#[test]
fn reused_tensor_accumulates_gradients() {
    let ctx = ctx();
    let v = [0.5f32, -1.0, 2.0];
    let x = ctx.from_slice(&v, &[3]).unwrap().with_grad();
    // y = x·x + 3x  →  dy/dx = 2x + 3
    let y = ctx
        .add(&ctx.mul(&x, &x).unwrap(), &ctx.scale(&x, 3.0).unwrap())
        .unwrap();
    let grads = ctx.backward(&ctx.sum_all(&y).unwrap()).unwrap();
    let g = ctx.to_vec(grads.get(&x).unwrap());
    for (gi, xi) in g.iter().zip(v) {
        assert!((gi - (2.0 * xi + 3.0)).abs() < 1e-6);
    }
}

#[test]
fn vjp_with_a_seed_gradient() {
    let ctx = ctx();
    let x = ctx
        .from_slice(&[1.0, 2.0, 3.0, 4.0], &[2, 2])
        .unwrap()
        .with_grad();
    let y = ctx.scale(&x, 2.0).unwrap();
    let seed = ctx.from_slice(&[1.0, 0.0, -1.0, 0.5], &[2, 2]).unwrap();
    let grads = ctx.backward_with(&[(&y, &seed)]).unwrap();
    assert_eq!(
        ctx.to_vec(grads.get(&x).unwrap()),
        vec![2.0, 0.0, -2.0, 1.0]
    );
    let bad = ctx.zeros(&[4]).unwrap();
    let y = ctx.scale(&x, 2.0).unwrap();
    assert!(ctx.backward_with(&[(&y, &bad)]).is_err());
    assert!(ctx.backward(&y).is_err(), "backward of a non-scalar");
}

#[test]
fn no_grad_records_nothing_and_detach_cuts_the_graph() {
    let ctx = ctx();
    let x = ctx.from_slice(&[1.0, 2.0], &[2]).unwrap().with_grad();
    {
        let _g = ctx.no_grad();
        let y = ctx.exp(&x).unwrap();
        assert!(!y.requires_grad());
        assert!(!ctx.is_recording());
    }
    assert!(ctx.is_recording());
    let y = ctx.exp(&x).unwrap();
    assert!(y.requires_grad());
    let z = ctx.mul(&y.detach(), &x).unwrap();
    let grads = ctx.backward(&ctx.sum_all(&z).unwrap()).unwrap();
    // d/dx (stop(eˣ)·x) = eˣ
    let g = ctx.to_vec(grads.get(&x).unwrap());
    assert!((g[0] - 1f32.exp()).abs() < 1e-5 && (g[1] - 2f32.exp()).abs() < 1e-5);
    let untracked = ctx.from_slice(&[1.0], &[1]).unwrap();
    let grads = ctx.backward(&ctx.sum_all(&untracked).unwrap()).unwrap();
    assert!(grads.is_empty());
}

#[test]
fn second_backward_through_a_consumed_graph_is_an_error() {
    let ctx = ctx();
    let x = ctx.from_slice(&[1.0, 2.0], &[2]).unwrap().with_grad();
    let loss = ctx.sum_all(&ctx.square(&x).unwrap()).unwrap();
    ctx.backward(&loss).unwrap();
    assert!(ctx.backward(&loss).is_err());
}

#[test]
fn backward_releases_saved_activations() {
    let ctx = ctx();
    let (p, t) = mlp_params();
    let ps: Vec<Tensor> = p.iter().map(|x| upload(&ctx, x).with_grad()).collect();
    let tt = upload(&ctx, &t);
    ctx.sync();
    let base = ctx.pool_stats().live_bytes;
    let loss = mlp_gpu(&ctx, &ps, &tt).unwrap();
    let held = ctx.pool_stats().live_bytes;
    assert!(held > base + 1000, "the graph should hold activations");
    let grads = ctx.backward(&loss).unwrap();
    drop(grads);
    // `loss` is still alive, but its graph's closures have run: only its own buffer remains
    let after = ctx.pool_stats().live_bytes;
    assert!(after <= base + 16, "{base} -> {held} -> {after} bytes live");
    drop(loss);
}

/// Two GELU-linear layers as one checkpointed block; the weights are captured, not inputs.
fn block(w1: Tensor, w2: Tensor) -> impl Fn(&Ctx, &[Tensor]) -> anyhow::Result<Vec<Tensor>> {
    move |ctx, x| {
        let h = ctx.gelu(&ctx.linear(&x[0], &w1, None)?)?;
        let h = ctx.gelu(&ctx.linear(&h, &w2, None)?)?;
        Ok(vec![h, ctx.square(&x[0])?])
    }
}

#[test]
fn checkpoint_gives_the_same_gradients_with_fewer_live_buffers() {
    let ctx = ctx();
    let x = upload(&ctx, &T::new(&[33, 16], rand(33 * 16, 1, -1.0, 1.0))).with_grad();
    let w1 = upload(&ctx, &T::new(&[40, 16], rand(640, 2, -0.5, 0.5))).with_grad();
    let w2 = upload(&ctx, &T::new(&[16, 40], rand(640, 3, -0.5, 0.5))).with_grad();
    let f = block(w1.clone(), w2.clone());
    let loss_of = |outs: &[Tensor]| {
        let a = ctx.mean_all(&outs[0]).unwrap();
        let b = ctx.mean_all(&outs[1]).unwrap();
        ctx.add(&a, &b).unwrap()
    };
    ctx.sync();
    let base = ctx.pool_stats().live_bytes;
    let plain = f(&ctx, std::slice::from_ref(&x)).unwrap();
    let plain_live = ctx.pool_stats().live_bytes - base;
    let g_plain = ctx.backward(&loss_of(&plain)).unwrap();
    drop(plain);
    let base = ctx.pool_stats().live_bytes;
    let ck = ctx
        .checkpoint(std::slice::from_ref(&x), block(w1.clone(), w2.clone()))
        .unwrap();
    let ck_live = ctx.pool_stats().live_bytes - base;
    assert!(
        ck_live < plain_live,
        "checkpointed block holds {ck_live} bytes, plain {plain_live}"
    );
    let g_ck = ctx.backward(&loss_of(&ck)).unwrap();
    for (name, t) in [("x", &x), ("w1", &w1), ("w2", &w2)] {
        let a = ctx.to_vec(g_plain.get(t).unwrap());
        let b = ctx.to_vec(g_ck.get(t).unwrap());
        let b64: Vec<f64> = b.iter().map(|&v| v as f64).collect();
        let e = max_rel_err(&a, &b64);
        assert!(e < 1e-6, "checkpointed d{name} differs: {e:.2e}");
    }
}

#[test]
fn checkpoint_under_no_grad_just_runs() {
    let ctx = ctx();
    let x = ctx.from_slice(&[1.0; 16], &[1, 16]).unwrap();
    let w = ctx.from_slice(&[0.1; 256], &[16, 16]).unwrap();
    let _g = ctx.no_grad();
    let y = ctx.checkpoint(&[x], block(w.clone(), w)).unwrap();
    assert!(!y[0].requires_grad());
}
