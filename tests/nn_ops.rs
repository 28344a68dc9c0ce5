//! nn ops against f64 CPU references. Forward: relative error (max |err| over the largest
//! reference magnitude) ≤ 1e-5, unary ops ≤ 4e-6. Backward: the VJP of a random upstream
//! gradient against central differences (h = 1e-6) of the f64 forward, which are exact to
//! ~1e-9, within 1e-5. Shapes are deliberately odd: not multiples of the GEMM tile or of 4,
//! batch 1 and > 1, size-1 broadcast axes.

mod common;

use common::nn::*;
use common::{ctx, gpu, max_rel_err};
use gsd::nn::{Conv2d, Ctx, CtxOptions, DType, GemmTile, Tensor, UnaryOp};

const FWD: f64 = 1e-5;
const BWD: f64 = 1e-5;

fn mm(ta: bool, tb: bool) -> impl Fn(&Ctx, &[Tensor]) -> anyhow::Result<Tensor> {
    move |c, x| c.matmul_t(&x[0], &x[1], ta, tb)
}

#[test]
fn matmul_all_transposes_odd_shapes() {
    let ctx = ctx();
    let (m, k, n) = (37, 29, 45);
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        let a: &[usize] = if ta { &[k, m] } else { &[m, k] };
        let b: &[usize] = if tb { &[n, k] } else { &[k, n] };
        check(
            &format!("matmul ta={ta} tb={tb}"),
            &ctx,
            &[a, b],
            (-1.0, 1.0),
            &mm(ta, tb),
            &|x| matmul(&x[0], &x[1], ta, tb),
            FWD,
            BWD,
        );
    }
}

#[test]
fn matmul_aligned_shapes_use_vector_path() {
    let ctx = ctx();
    // multiples of 4 but not of the 64 tile; K spans several K steps
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        let (m, k, n) = (68, 36, 72);
        let a: &[usize] = if ta { &[k, m] } else { &[m, k] };
        let b: &[usize] = if tb { &[n, k] } else { &[k, n] };
        check(
            &format!("matmul aligned ta={ta} tb={tb}"),
            &ctx,
            &[a, b],
            (-1.0, 1.0),
            &mm(ta, tb),
            &|x| matmul(&x[0], &x[1], ta, tb),
            FWD,
            BWD,
        );
    }
}

/// Aligned shapes past one CPU-kernel tile in M and N (32 × 256 there) with K not a multiple
/// of 8, each transpose (small enough for the per-element finite differences).
#[test]
fn matmul_aligned_shapes_span_tiles() {
    let ctx = ctx();
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        let (m, k, n) = (40, 12, 264);
        let a: &[usize] = if ta { &[k, m] } else { &[m, k] };
        let b: &[usize] = if tb { &[n, k] } else { &[k, n] };
        check(
            &format!("matmul tiles ta={ta} tb={tb}"),
            &ctx,
            &[a, b],
            (-1.0, 1.0),
            &mm(ta, tb),
            &|x| matmul(&x[0], &x[1], ta, tb),
            FWD,
            BWD,
        );
    }
}

#[test]
fn matmul_batched_broadcast() {
    let ctx = ctx();
    check(
        "matmul [2,3,5,7]x[3,7,6]",
        &ctx,
        &[&[2, 3, 5, 7], &[3, 7, 6]],
        (-1.0, 1.0),
        &mm(false, false),
        &|x| matmul(&x[0], &x[1], false, false),
        FWD,
        BWD,
    );
    check(
        "matmul [2,1,5,8]x[1,3,8,4] tb",
        &ctx,
        &[&[2, 1, 5, 8], &[1, 3, 4, 8]],
        (-1.0, 1.0),
        &mm(false, true),
        &|x| matmul(&x[0], &x[1], false, true),
        FWD,
        BWD,
    );
    check(
        "matmul batch 1",
        &ctx,
        &[&[1, 9, 3], &[1, 3, 1]],
        (-1.0, 1.0),
        &mm(false, false),
        &|x| matmul(&x[0], &x[1], false, false),
        FWD,
        BWD,
    );
}

#[test]
fn matmul_aligned_batched_broadcast() {
    let ctx = ctx();
    check(
        "matmul aligned [2,3,8,12]x[3,12,8]",
        &ctx,
        &[&[2, 3, 8, 12], &[3, 12, 8]],
        (-1.0, 1.0),
        &mm(false, false),
        &|x| matmul(&x[0], &x[1], false, false),
        FWD,
        BWD,
    );
}

/// The workgroup-memory kernel with the GPU and CPU tiles, whatever the adapter picks.
#[test]
fn matmul_tiled_kernel_with_each_tile() {
    for tile in [GemmTile::GPU, GemmTile::CPU] {
        let ctx = Ctx::with_options(
            gpu(),
            CtxOptions {
                gemm_tile: Some(tile),
                ..Default::default()
            },
        );
        for (m, k, n) in [(37, 29, 45), (68, 36, 72)] {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let a: &[usize] = if ta { &[k, m] } else { &[m, k] };
                let b: &[usize] = if tb { &[n, k] } else { &[k, n] };
                check(
                    &format!("tiled {tile:?} {m}x{k}x{n} ta={ta} tb={tb}"),
                    &ctx,
                    &[a, b],
                    (-1.0, 1.0),
                    &mm(ta, tb),
                    &|x| matmul(&x[0], &x[1], ta, tb),
                    FWD,
                    BWD,
                );
            }
        }
    }
}

#[test]
fn matmul_shape_errors() {
    let ctx = ctx();
    let a = ctx.zeros(&[3, 4]).unwrap();
    let b = ctx.zeros(&[5, 6]).unwrap();
    assert!(ctx.matmul(&a, &b).is_err());
    assert!(ctx.matmul(&ctx.zeros(&[4]).unwrap(), &b).is_err());
    assert!(ctx.linear(&a, &b, None).is_err());
}

fn linear_ref(x: &[T]) -> T {
    let y = matmul(&x[0], &x[1], false, true);
    match x.get(2) {
        Some(b) => binary(&y, b, |p, q| p + q),
        None => y,
    }
}

#[test]
fn linear_with_bias() {
    let ctx = ctx();
    check(
        "linear",
        &ctx,
        &[&[2, 5, 33], &[19, 33], &[19]],
        (-1.0, 1.0),
        &|c, x| c.linear(&x[0], &x[1], Some(&x[2])),
        &linear_ref,
        FWD,
        BWD,
    );
    check(
        "linear aligned",
        &ctx,
        &[&[70, 64], &[68, 64], &[68]],
        (-1.0, 1.0),
        &|c, x| c.linear(&x[0], &x[1], Some(&x[2])),
        &linear_ref,
        FWD,
        BWD,
    );
}

fn f16_round(v: &[f64]) -> Vec<f64> {
    v.iter().map(|&x| half::f16::from_f64(x).to_f64()).collect()
}

/// f16-stored weights (or their f32 fallback) × f32 activations, accumulated in f32.
fn f16_weights(ctx: &Ctx, expect: DType) {
    for (rows, n_in, n_out) in [(13, 37, 21), (64, 64, 68), (40, 12, 264)] {
        let x = as_f32(&T::new(&[rows, n_in], rand(rows * n_in, 1, -1.0, 1.0)));
        let w = T::new(&[n_out, n_in], f16_round(&rand(n_in * n_out, 2, -1.0, 1.0)));
        let b = as_f32(&T::new(&[n_out], rand(n_out, 3, -1.0, 1.0)));
        let wv: Vec<f32> = w.data.iter().map(|&v| v as f32).collect();
        let wt = ctx.weight(&wv, &w.shape).unwrap();
        assert_eq!(wt.dtype(), expect);
        let xt = upload(ctx, &x).with_grad();
        let bt = upload(ctx, &b);
        let y = ctx.linear(&xt, &wt, Some(&bt)).unwrap();
        let want = linear_ref(&[x.clone(), w.clone(), b.clone()]);
        let e = max_rel_err(&ctx.to_vec(&y), &want.data);
        assert!(e < FWD, "f16 linear {rows}x{n_in}x{n_out}: rel err {e:.2e}");
        // x·W with the f16 weight as the untransposed right-hand side (dx of linear)
        let g = T::new(&want.shape, rand(want.data.len(), 4, -1.0, 1.0));
        let grads = ctx.backward_with(&[(&y, &upload(ctx, &g))]).unwrap();
        let dx = matmul(&g, &w, false, false);
        let e = max_rel_err(&ctx.to_vec(grads.get(&xt).unwrap()), &dx.data);
        assert!(e < FWD, "f16 linear backward: rel err {e:.2e}");
    }
}

#[test]
fn linear_f16_weights() {
    let ctx = ctx();
    let expect = if ctx.gpu.info.f16 {
        DType::F16
    } else {
        DType::F32
    };
    f16_weights(&ctx, expect);
}

#[test]
fn linear_f16_fallback_to_f32() {
    let ctx = Ctx::with_options(
        gpu(),
        CtxOptions {
            f16: false,
            ..Default::default()
        },
    );
    assert!(!ctx.f16_weights());
    f16_weights(&ctx, DType::F32);
}

#[test]
fn f16_tensor_reads_back_and_casts() {
    let ctx = ctx();
    let v = [0.5f32, -2.0, 3.25, 1e-3, 7.0];
    let t = ctx.weight(&v, &[5]).unwrap();
    let back = ctx.to_vec(&t);
    for (a, b) in back.iter().zip(v) {
        assert!((a - b).abs() <= 1e-3 * b.abs(), "{a} vs {b}");
    }
    let y = ctx.scale(&t, 2.0).unwrap();
    assert_eq!(y.dtype(), DType::F32);
    assert!((ctx.to_vec(&y)[2] - 6.5).abs() < 1e-6);
}

#[test]
fn binary_ops_broadcast() {
    for ctx in both_kernel_sets() {
        binary_cases(&ctx);
    }
}

/// Scalar and vec4 paths: innermost axes of odd and multiple-of-4 sizes, operands that
/// stride it by 1 or 0, and runs that cross rows.
fn binary_cases(ctx: &Ctx) {
    let shapes: [(&[usize], &[usize]); 8] = [
        (&[3, 5], &[3, 5]),
        (&[2, 1, 5], &[3, 1]),
        (&[4], &[2, 3, 4]),
        (&[2, 3, 4], &[]),
        (&[4, 8], &[4, 8]),
        (&[2, 3, 8], &[3, 1]),
        (&[3, 4, 20], &[20]),
        (&[5, 1, 36], &[5, 3, 1]),
    ];
    type F = fn(f64, f64) -> f64;
    let ops: [(&str, F); 4] = [
        ("add", |a, b| a + b),
        ("sub", |a, b| a - b),
        ("mul", |a, b| a * b),
        ("div", |a, b| a / b),
    ];
    for (sa, sb) in shapes {
        for (i, (name, f)) in ops.iter().enumerate() {
            let op = [
                gsd::nn::BinaryOp::Add,
                gsd::nn::BinaryOp::Sub,
                gsd::nn::BinaryOp::Mul,
                gsd::nn::BinaryOp::Div,
            ][i];
            check(
                &format!("{name} {sa:?} {sb:?}"),
                ctx,
                &[sa, sb],
                (0.5, 2.0),
                &move |c, x| c.binary(op, &x[0], &x[1]),
                &|x| binary(&x[0], &x[1], f),
                FWD,
                BWD,
            );
        }
    }
}

#[test]
fn unary_ops() {
    for ctx in both_kernel_sets() {
        // 201 elements (scalar path) and 132 (vec4 path)
        for shape in [[3, 67], [4, 33]] {
            unary_cases(&ctx, &shape);
        }
    }
}

fn unary_cases(ctx: &Ctx, shape: &[usize]) {
    type F = fn(f64) -> f64;
    let cases: [(UnaryOp, F, (f64, f64)); 16] = [
        (UnaryOp::Relu, |x| x.max(0.0), (-2.0, 2.0)),
        (UnaryOp::Gelu, gelu, (-4.0, 4.0)),
        (UnaryOp::GeluTanh, gelu_tanh, (-4.0, 4.0)),
        (UnaryOp::QuickGelu, |x| x * sigmoid(1.702 * x), (-4.0, 4.0)),
        (UnaryOp::Silu, |x| x * sigmoid(x), (-4.0, 4.0)),
        (UnaryOp::Sigmoid, sigmoid, (-4.0, 4.0)),
        (UnaryOp::Tanh, f64::tanh, (-3.0, 3.0)),
        (UnaryOp::Exp, f64::exp, (-3.0, 3.0)),
        (UnaryOp::Log, f64::ln, (0.2, 3.0)),
        (UnaryOp::Sqrt, f64::sqrt, (0.2, 3.0)),
        (
            UnaryOp::Affine(-1.5, 0.25),
            |x| -1.5 * x + 0.25,
            (-2.0, 2.0),
        ),
        (UnaryOp::Square, |x| x * x, (-2.0, 2.0)),
        (UnaryOp::Powf(1.7), |x| x.powf(1.7), (0.2, 3.0)),
        (UnaryOp::Abs, f64::abs, (-2.0, 2.0)),
        (UnaryOp::Recip, |x| 1.0 / x, (0.5, 3.0)),
        (UnaryOp::Rsqrt, |x| 1.0 / x.sqrt(), (0.5, 3.0)),
    ];
    for (op, f, range) in cases {
        check(
            &format!("{op:?} {shape:?}"),
            ctx,
            &[shape],
            range,
            &move |c, x| c.unary(op, &x[0]),
            &|x| map(&x[0], f),
            // exp/log/pow go through the GPU's transcendental functions (a few ulp)
            1e-6 * 4.0,
            BWD,
        );
    }
}

#[test]
fn gelu_erf_is_accurate_over_the_whole_range() {
    let ctx = ctx();
    let n = 20001;
    let x: Vec<f64> = (0..n)
        .map(|i| -8.0 + 16.0 * i as f64 / (n - 1) as f64)
        .collect();
    let xt = upload(&ctx, &as_f32(&T::new(&[n], x.clone())));
    let y = ctx.to_vec(&ctx.gelu(&xt).unwrap());
    for (i, &xi) in x.iter().enumerate() {
        let xf = xi as f32 as f64;
        let want = gelu(xf);
        // erf error ~1e-7 absolute, scaled by 0.5·|x|, plus f32 rounding of the result
        let tol = 2e-7 * xf.abs().max(1.0);
        assert!(
            (y[i] as f64 - want).abs() <= tol,
            "gelu({xf}) = {} want {want}",
            y[i]
        );
    }
}

#[test]
fn scalar_ops() {
    let ctx = ctx();
    check(
        "scale",
        &ctx,
        &[&[5, 3]],
        (-1.0, 1.0),
        &|c, x| c.add_scalar(&c.scale(&x[0], 3.0)?, -0.5),
        &|x| map(&x[0], |v| 3.0 * v - 0.5),
        FWD,
        BWD,
    );
}

#[test]
fn softmax_last_axis() {
    for ctx in both_kernel_sets() {
        softmax_last_axis_on(&ctx);
    }
}

fn softmax_last_axis_on(ctx: &Ctx) {
    for shape in [&[7usize, 33][..], &[2, 3, 130], &[1, 1]] {
        check(
            &format!("softmax {shape:?}"),
            ctx,
            &[shape],
            (-4.0, 4.0),
            &|c, x| c.softmax(&x[0]),
            &|x| rows(&x[0], softmax_row),
            FWD,
            BWD,
        );
    }
}

#[test]
fn layer_norm_affine() {
    for ctx in both_kernel_sets() {
        layer_norm_affine_on(&ctx);
    }
}

fn layer_norm_affine_on(ctx: &Ctx) {
    let eps = 1e-5;
    check(
        "layer_norm",
        ctx,
        &[&[2, 5, 37], &[37], &[37]],
        (-2.0, 2.0),
        &|c, x| c.layer_norm(&x[0], Some(&x[1]), Some(&x[2]), eps as f32),
        &|x| {
            let y = rows(&x[0], |r| normalize_row(r, eps));
            binary(&binary(&y, &x[1], |a, b| a * b), &x[2], |a, b| a + b)
        },
        FWD,
        BWD,
    );
    check(
        "layer_norm wide",
        ctx,
        &[&[3, 300]],
        (-2.0, 2.0),
        &|c, x| c.layer_norm(&x[0], None, None, eps as f32),
        &|x| rows(&x[0], |r| normalize_row(r, eps)),
        FWD,
        BWD,
    );
}

#[test]
fn group_norm_affine() {
    for ctx in both_kernel_sets() {
        group_norm_affine_on(&ctx);
    }
}

fn group_norm_affine_on(ctx: &Ctx) {
    let eps = 1e-5;
    let (n, c, h, w, groups) = (2, 6, 5, 3, 3);
    check(
        "group_norm",
        ctx,
        &[&[n, c, h, w], &[c], &[c]],
        (-2.0, 2.0),
        &|cx, x| cx.group_norm(&x[0], groups, Some(&x[1]), Some(&x[2]), eps as f32),
        &|x| {
            let per = c / groups * h * w;
            let flat = T::new(&[n * groups, per], x[0].data.clone());
            let y = rows(&flat, |r| normalize_row(r, eps));
            let y = T::new(&[n, c, h, w], y.data);
            let wr = T::new(&[c, 1, 1], x[1].data.clone());
            let br = T::new(&[c, 1, 1], x[2].data.clone());
            binary(&binary(&y, &wr, |a, b| a * b), &br, |a, b| a + b)
        },
        FWD,
        BWD,
    );
}

#[test]
fn sum_and_mean_over_axes() {
    let ctx = ctx();
    check(
        "sum axis 1",
        &ctx,
        &[&[3, 4, 5]],
        (-1.0, 1.0),
        &|c, x| c.sum(&x[0], &[1], false),
        &|x| sum_axes(&x[0], &[1]),
        FWD,
        BWD,
    );
    check(
        "sum axes 0,2 (long reduction)",
        &ctx,
        &[&[30, 3, 7]],
        (-1.0, 1.0),
        &|c, x| c.sum(&x[0], &[0, -1], false),
        &|x| sum_axes(&x[0], &[0, 2]),
        FWD,
        BWD,
    );
    check(
        "mean keepdim",
        &ctx,
        &[&[4, 6]],
        (-1.0, 1.0),
        &|c, x| c.mean(&x[0], &[1], true),
        &|x| {
            let s = sum_axes(&x[0], &[1]);
            T::new(&[4, 1], s.data.iter().map(|v| v / 6.0).collect())
        },
        FWD,
        BWD,
    );
    check(
        "mean_all",
        &ctx,
        &[&[5, 7]],
        (-1.0, 1.0),
        &|c, x| c.mean_all(&x[0]),
        &|x| T::new(&[], vec![x[0].data.iter().sum::<f64>() / 35.0]),
        FWD,
        BWD,
    );
}

#[test]
fn shape_ops() {
    for ctx in both_kernel_sets() {
        shape_ops_on(&ctx);
    }
}

fn shape_ops_on(ctx: &Ctx) {
    check(
        "permute",
        ctx,
        &[&[2, 3, 4, 5]],
        (-1.0, 1.0),
        &|c, x| c.permute(&x[0], &[2, 0, 3, 1]),
        &|x| permute(&x[0], &[2, 0, 3, 1]),
        0.0,
        BWD,
    );
    check(
        "transpose+reshape",
        ctx,
        &[&[3, 4]],
        (-1.0, 1.0),
        &|c, x| c.reshape(&c.transpose(&x[0], 0, 1)?, &[2, 6]),
        &|x| T::new(&[2, 6], permute(&x[0], &[1, 0]).data),
        0.0,
        BWD,
    );
    check(
        "narrow",
        ctx,
        &[&[3, 7, 2]],
        (-1.0, 1.0),
        &|c, x| c.narrow(&x[0], 1, 2, 4),
        &|x| {
            let data = (0..3 * 4 * 2)
                .map(|i| {
                    let idx = unravel(i, &[3, 4, 2]);
                    x[0].data[(idx[0] * 7 + idx[1] + 2) * 2 + idx[2]]
                })
                .collect();
            T::new(&[3, 4, 2], data)
        },
        0.0,
        BWD,
    );
    check(
        "concat",
        ctx,
        &[&[2, 3, 2], &[2, 1, 2], &[2, 4, 2]],
        (-1.0, 1.0),
        &|c, x| c.concat(&[&x[0], &x[1], &x[2]], 1),
        &|x| {
            let mut data = vec![];
            for i in 0..2 {
                for (t, len) in x.iter().zip([3, 1, 4]) {
                    data.extend_from_slice(&t.data[i * len * 2..(i + 1) * len * 2]);
                }
            }
            T::new(&[2, 8, 2], data)
        },
        0.0,
        BWD,
    );
    check(
        "pad",
        ctx,
        &[&[2, 3]],
        (-1.0, 1.0),
        &|c, x| c.pad(&x[0], &[(1, 0), (2, 1)]),
        &|x| {
            let mut data = vec![0.0; 3 * 6];
            for i in 0..2 {
                for j in 0..3 {
                    data[(i + 1) * 6 + j + 2] = x[0].data[i * 3 + j];
                }
            }
            T::new(&[3, 6], data)
        },
        0.0,
        BWD,
    );
    check(
        "expand",
        ctx,
        &[&[3, 1]],
        (-1.0, 1.0),
        &|c, x| c.expand(&x[0], &[2, 3, 4]),
        &|x| binary(&x[0], &T::new(&[2, 3, 4], vec![0.0; 24]), |a, _| a),
        0.0,
        BWD,
    );
}

/// The adapter's kernels and the GPU kernels (on lavapipe: the CPU-adapter variants of the
/// GEMM, row, elementwise and copy kernels, then the ones GPUs get).
fn both_kernel_sets() -> [Ctx; 2] {
    let gpu_kernels = CtxOptions {
        cpu_kernels: false,
        ..Default::default()
    };
    [ctx(), Ctx::with_options(gpu(), gpu_kernels)]
}

/// Grouped convs (channel-major columns) and groups = 1 (pixel-major columns, the weight
/// as the GEMM's right operand), with unaligned and aligned GEMM sizes, on the adapter's
/// kernels and on the GPU kernels.
#[test]
fn conv2d_variants() {
    let cases = [
        // (n, c, h, w, oc, k, stride, pad, dil, groups)
        (1, 3, 7, 6, 5, (3, 3), (1, 1), (1, 1), (1, 1), 1),
        (2, 4, 9, 8, 6, (3, 2), (2, 1), (1, 0), (1, 1), 2),
        (2, 2, 8, 7, 3, (3, 3), (1, 2), (2, 1), (2, 1), 1),
        (1, 4, 5, 5, 4, (1, 1), (1, 1), (0, 0), (1, 1), 4),
        (3, 4, 6, 5, 8, (3, 3), (2, 2), (1, 1), (1, 1), 1),
    ];
    for ctx in both_kernel_sets() {
        conv2d_cases(&ctx, &cases);
    }
}

type ConvCase = (
    usize,
    usize,
    usize,
    usize,
    usize,
    (usize, usize),
    (usize, usize),
    (usize, usize),
    (usize, usize),
    usize,
);

fn conv2d_cases(ctx: &Ctx, cases: &[ConvCase]) {
    for &(n, c, h, w, oc, k, stride, padding, dilation, groups) in cases {
        let p = Conv2d {
            stride,
            padding,
            dilation,
            groups,
        };
        check(
            &format!(
                "conv2d {:?}",
                (n, c, h, w, oc, k, stride, padding, dilation, groups)
            ),
            ctx,
            &[&[n, c, h, w], &[oc, c / groups, k.0, k.1], &[oc]],
            (-1.0, 1.0),
            &move |cx, x| cx.conv2d(&x[0], &x[1], Some(&x[2]), p),
            &move |x| conv2d(&x[0], &x[1], Some(&x[2]), stride, padding, dilation, groups),
            FWD,
            BWD,
        );
    }
}

/// Convs over the im2col budget run per sample and in bands of output rows; the result and
/// the gradients must not change (budgets of one row up to several).
#[test]
fn conv2d_in_bands_matches_one_pass() {
    let cases = [
        // (n, c, h, w, oc, k, stride, pad, dil, groups)
        (2, 4, 11, 7, 6, (3, 3), (2, 1), (2, 1), (1, 1), 2),
        (1, 3, 13, 6, 4, (3, 2), (1, 1), (1, 0), (2, 1), 1),
        (2, 2, 9, 9, 3, (1, 1), (1, 1), (0, 0), (1, 1), 1),
    ];
    for budget in [1u64, 3 * 4 * 9 * 7 * 2] {
        let ctx = Ctx::with_options(
            gpu(),
            CtxOptions {
                conv_col_bytes: Some(budget),
                ..Default::default()
            },
        );
        for (n, c, h, w, oc, k, stride, padding, dilation, groups) in cases {
            let p = Conv2d {
                stride,
                padding,
                dilation,
                groups,
            };
            check(
                &format!(
                    "conv2d in bands, budget {budget} B, {:?}",
                    (n, c, h, w, oc, k, stride, padding, dilation, groups)
                ),
                &ctx,
                &[&[n, c, h, w], &[oc, c / groups, k.0, k.1], &[oc]],
                (-1.0, 1.0),
                &move |cx, x| cx.conv2d(&x[0], &x[1], Some(&x[2]), p),
                &move |x| conv2d(&x[0], &x[1], Some(&x[2]), stride, padding, dilation, groups),
                FWD,
                BWD,
            );
        }
    }
}

#[test]
fn conv2d_shape_errors() {
    let ctx = ctx();
    let x = ctx.zeros(&[1, 3, 4, 4]).unwrap();
    let w = ctx.zeros(&[2, 2, 3, 3]).unwrap();
    assert!(ctx.conv2d(&x, &w, None, Conv2d::default()).is_err());
    let w = ctx.zeros(&[2, 3, 5, 5]).unwrap();
    assert!(ctx.conv2d(&x, &w, None, Conv2d::default()).is_err());
    let w = ctx.zeros(&[2, 3, 0, 3]).unwrap();
    assert!(ctx.conv2d(&x, &w, None, Conv2d::default()).is_err());
    assert!(ctx
        .conv_transpose2d(&x, &w, None, Conv2d::default(), (0, 0))
        .is_err());
    let w = ctx.zeros(&[2, 3, 3, 3]).unwrap();
    let zero_stride = Conv2d {
        stride: (0, 1),
        ..Default::default()
    };
    assert!(ctx.conv2d(&x, &w, None, zero_stride).is_err());
}

/// An MLP block forward and backward, for the pool test.
fn mlp_step(ctx: &Ctx, x: &Tensor, w1: &Tensor, w2: &Tensor) -> f32 {
    let h = ctx.gelu(&ctx.linear(x, w1, None).unwrap()).unwrap();
    let y = ctx
        .layer_norm(&ctx.linear(&h, w2, None).unwrap(), None, None, 1e-5)
        .unwrap();
    let loss = ctx.mean_all(&ctx.square(&y).unwrap()).unwrap();
    let grads = ctx.backward(&loss).unwrap();
    let g = grads.get(w1).unwrap().clone();
    drop(grads);
    ctx.scalar(&loss).unwrap() + ctx.to_vec(&g)[0] * 0.0
}

#[test]
fn pool_reuses_buffers_on_a_second_identical_step() {
    let ctx = ctx();
    let x = upload(&ctx, &T::new(&[9, 20], rand(180, 1, -1.0, 1.0)));
    let w1 = upload(&ctx, &T::new(&[30, 20], rand(600, 2, -0.3, 0.3))).with_grad();
    let w2 = upload(&ctx, &T::new(&[10, 30], rand(300, 3, -0.3, 0.3))).with_grad();
    let first = mlp_step(&ctx, &x, &w1, &w2);
    let before = ctx.pool_stats();
    let second = mlp_step(&ctx, &x, &w1, &w2);
    let after = ctx.pool_stats();
    assert_eq!(first, second);
    assert_eq!(
        after.allocations, before.allocations,
        "second step allocated: {before:?} -> {after:?}"
    );
    assert!(after.reuses > before.reuses);
    assert_eq!(after.live_bytes, before.live_bytes, "a step leaked buffers");
}

#[test]
fn attention_composite() {
    let ctx = ctx();
    let scale = 0.3;
    check(
        "attention",
        &ctx,
        &[&[2, 5, 6], &[2, 7, 6], &[2, 7, 3]],
        (-1.0, 1.0),
        &move |c, x| c.attention(&x[0], &x[1], &x[2], scale as f32),
        &move |x| {
            let s = map(&matmul(&x[0], &x[1], false, true), |v| v * scale);
            matmul(&rows(&s, softmax_row), &x[2], false, false)
        },
        FWD,
        BWD,
    );
}

#[test]
fn upsample_nearest_and_avg_pool() {
    let ctx = ctx();
    check(
        "upsample_nearest",
        &ctx,
        &[&[2, 3, 4, 5]],
        (-1.0, 1.0),
        &|c, x| c.upsample_nearest(&x[0], 2, 3),
        &|x| {
            let data = (0..2 * 3 * 8 * 15)
                .map(|i| {
                    let d = unravel(i, &[2, 3, 8, 15]);
                    x[0].data[((d[0] * 3 + d[1]) * 4 + d[2] / 2) * 5 + d[3] / 3]
                })
                .collect();
            T::new(&[2, 3, 8, 15], data)
        },
        0.0,
        BWD,
    );
    check(
        "avg_pool",
        &ctx,
        &[&[2, 3, 6, 4]],
        (-1.0, 1.0),
        &|c, x| c.avg_pool(&x[0], 3, 2),
        &|x| {
            let data = (0..2 * 3 * 2 * 2)
                .map(|i| {
                    let d = unravel(i, &[2, 3, 2, 2]);
                    let mut s = 0.0;
                    for a in 0..3 {
                        for b in 0..2 {
                            s += x[0].data
                                [((d[0] * 3 + d[1]) * 6 + d[2] * 3 + a) * 4 + d[3] * 2 + b];
                        }
                    }
                    s / 6.0
                })
                .collect();
            T::new(&[2, 3, 2, 2], data)
        },
        FWD,
        BWD,
    );
    assert!(ctx
        .avg_pool(&ctx.zeros(&[1, 1, 5, 4]).unwrap(), 2, 2)
        .is_err());
}

#[test]
fn conv_transpose2d_variants() {
    let ctx = ctx();
    let cases = [
        // (n, cin, h, w, cout, k, stride, pad, dil, groups, output_padding)
        (1, 3, 4, 5, 2, (3, 3), (2, 2), (1, 1), (1, 1), 1, (1, 0)),
        (2, 4, 3, 3, 6, (2, 3), (1, 2), (0, 1), (2, 1), 2, (0, 1)),
        (1, 2, 5, 4, 3, (4, 4), (2, 2), (1, 1), (1, 1), 1, (0, 0)),
    ];
    for (n, cin, h, w, cout, k, stride, padding, dilation, groups, op) in cases {
        let p = Conv2d {
            stride,
            padding,
            dilation,
            groups,
        };
        check(
            &format!(
                "conv_transpose2d {:?}",
                (n, cin, h, w, cout, k, stride, padding, dilation, groups, op)
            ),
            &ctx,
            &[&[n, cin, h, w], &[cin, cout / groups, k.0, k.1], &[cout]],
            (-1.0, 1.0),
            &move |cx, x| cx.conv_transpose2d(&x[0], &x[1], Some(&x[2]), p, op),
            &move |x| {
                conv_transpose2d(
                    &x[0],
                    &x[1],
                    Some(&x[2]),
                    stride,
                    padding,
                    dilation,
                    groups,
                    op,
                )
            },
            FWD,
            BWD,
        );
    }
}

fn attention_ref(x: &[T], scale: f64) -> T {
    let s = map(&matmul(&x[0], &x[1], false, true), |v| v * scale);
    matmul(&rows(&s, softmax_row), &x[2], false, false)
}

#[test]
fn fused_attention_matches_the_composite() {
    for cpu_kernels in [true, false] {
        fused_attention(&Ctx::with_options(
            gpu(),
            CtxOptions {
                cpu_kernels,
                ..Default::default()
            },
        ));
    }
}

fn fused_attention(ctx: &Ctx) {
    let scale = 0.35;
    for (lead, lq, lk, d, dv) in [
        (vec![2usize, 3], 5usize, 7usize, 8usize, 4usize),
        (vec![1], 1, 9, 4, 12),
        (vec![2], 33, 17, 12, 8),
    ] {
        let shape = |l: usize, d: usize| {
            let mut s = lead.clone();
            s.extend([l, d]);
            s
        };
        let (sq, sk, sv) = (shape(lq, d), shape(lk, d), shape(lk, dv));
        check(
            &format!(
                "sdpa {sq:?} {sk:?} {sv:?} cpu_kernels={}",
                ctx.cpu_kernels()
            ),
            ctx,
            &[&sq, &sk, &sv],
            (-1.5, 1.5),
            &move |c, x| c.sdpa(&x[0], &x[1], &x[2], scale as f32),
            &move |x| attention_ref(x, scale),
            FWD,
            BWD,
        );
    }
    let q = ctx.zeros(&[1, 4, 6]).unwrap();
    assert!(
        ctx.sdpa(&q, &q, &q, 1.0).is_err(),
        "head size 6 is not a multiple of 4"
    );
}

#[test]
fn resize_bilinear_both_alignments_and_nearest() {
    let ctx = ctx();
    for align in [false, true] {
        for (h, w, oh, ow) in [(4, 5, 7, 3), (6, 3, 3, 8), (1, 4, 2, 4)] {
            check(
                &format!("bilinear {h}x{w}->{oh}x{ow} align={align}"),
                &ctx,
                &[&[2, 3, h, w]],
                (-1.0, 1.0),
                &move |c, x| c.resize_bilinear(&x[0], oh, ow, align),
                &move |x| resize_bilinear(&x[0], oh, ow, align),
                FWD,
                BWD,
            );
        }
    }
    check(
        "nearest 4x5->6x2",
        &ctx,
        &[&[1, 2, 4, 5]],
        (-1.0, 1.0),
        &|c, x| c.resize_nearest(&x[0], 6, 2),
        &|x| {
            let data = (0..2 * 6 * 2)
                .map(|i| {
                    let d = unravel(i, &[1, 2, 6, 2]);
                    let (sy, sx) = (d[2] * 4 / 6, d[3] * 5 / 2);
                    x[0].data[(d[1] * 4 + sy) * 5 + sx]
                })
                .collect();
            T::new(&[1, 2, 6, 2], data)
        },
        FWD,
        BWD,
    );
}

/// Values from torch.nn.functional.interpolate on [0, 1, 2, 3] (as a 1×4 image).
#[test]
fn resize_matches_known_pytorch_values() {
    let ctx = ctx();
    let x = ctx
        .from_slice(&[0.0, 1.0, 2.0, 3.0], &[1, 1, 1, 4])
        .unwrap();
    let y = ctx.resize_bilinear(&x, 1, 8, false).unwrap();
    assert_eq!(
        ctx.to_vec(&y),
        vec![0.0, 0.25, 0.75, 1.25, 1.75, 2.25, 2.75, 3.0]
    );
    let y = ctx.resize_bilinear(&x, 1, 7, true).unwrap();
    assert_eq!(ctx.to_vec(&y), vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]);
    let y = ctx.resize_nearest(&x, 1, 6).unwrap();
    assert_eq!(ctx.to_vec(&y), vec![0.0, 0.0, 1.0, 2.0, 2.0, 3.0]);
}

#[test]
fn tensors_above_the_binding_limit_are_errors() {
    let ctx = ctx();
    let limit = ctx
        .gpu
        .info
        .max_storage_binding
        .min(ctx.gpu.info.max_buffer_size);
    let n = (limit / 4) as usize + 1024;
    assert!(ctx.zeros(&[n]).is_err());
    assert!(ctx.zeros(&[usize::MAX / 2, 4]).is_err());
    // an outer product whose result would pass the limit
    let side = ((limit / 4) as f64).sqrt() as usize + 100;
    let a = ctx.zeros(&[side, 4]).unwrap();
    assert!(ctx.matmul_t(&a, &a, false, true).is_err());
}
