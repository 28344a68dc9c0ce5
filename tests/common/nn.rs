//! The nn tests' references: f64 CPU ops, finite-difference VJPs and a GPU-vs-CPU op
//! checker.

use super::max_rel_err;
use gsd::nn::{Ctx, Tensor};

/// Deterministic uniform values in [lo, hi).
pub fn rand(n: usize, seed: u64, lo: f64, hi: f64) -> Vec<f64> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            lo + (hi - lo) * ((s >> 11) as f64 / (1u64 << 53) as f64)
        })
        .collect()
}

/// A CPU tensor in f64.
#[derive(Clone, Debug)]
pub struct T {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl T {
    pub fn new(shape: &[usize], data: Vec<f64>) -> T {
        assert_eq!(shape.iter().product::<usize>(), data.len());
        T {
            shape: shape.to_vec(),
            data,
        }
    }
}

pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// Multi-index of flat index `i` in `shape`.
pub fn unravel(mut i: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for d in (0..shape.len()).rev() {
        idx[d] = i % shape[d];
        i /= shape[d];
    }
    idx
}

pub fn broadcast(a: &[usize], b: &[usize]) -> Vec<usize> {
    let n = a.len().max(b.len());
    (0..n)
        .map(|i| {
            let da = if i + a.len() >= n {
                a[i + a.len() - n]
            } else {
                1
            };
            let db = if i + b.len() >= n {
                b[i + b.len() - n]
            } else {
                1
            };
            da.max(db)
        })
        .collect()
}

/// Element of `t` read at output multi-index `idx` under broadcasting.
pub fn at_bcast(t: &T, idx: &[usize]) -> f64 {
    let off = idx.len() - t.shape.len();
    let st = strides(&t.shape);
    let mut o = 0;
    for d in 0..t.shape.len() {
        if t.shape[d] != 1 {
            o += idx[off + d] * st[d];
        }
    }
    t.data[o]
}

pub fn binary(a: &T, b: &T, f: impl Fn(f64, f64) -> f64) -> T {
    let shape = broadcast(&a.shape, &b.shape);
    let n = shape.iter().product();
    let data = (0..n)
        .map(|i| {
            let idx = unravel(i, &shape);
            f(at_bcast(a, &idx), at_bcast(b, &idx))
        })
        .collect();
    T { shape, data }
}

pub fn map(a: &T, f: impl Fn(f64) -> f64) -> T {
    T::new(&a.shape, a.data.iter().map(|&x| f(x)).collect())
}

/// Batched matmul with numpy broadcasting of batch axes; `ta`/`tb` transpose the last two.
pub fn matmul(a: &T, b: &T, ta: bool, tb: bool) -> T {
    let (ra, rb) = (a.shape.len(), b.shape.len());
    let (ar, ac) = (a.shape[ra - 2], a.shape[ra - 1]);
    let (br, bc) = (b.shape[rb - 2], b.shape[rb - 1]);
    let (m, k) = if ta { (ac, ar) } else { (ar, ac) };
    let n = if tb { br } else { bc };
    let batch = broadcast(&a.shape[..ra - 2], &b.shape[..rb - 2]);
    let nb: usize = batch.iter().product();
    let mut shape = batch.clone();
    shape.extend([m, n]);
    let mut data = vec![0.0; nb * m * n];
    let boff = |t: &T, idx: &[usize]| -> usize {
        let bs = &t.shape[..t.shape.len() - 2];
        let st = strides(bs);
        let off = idx.len() - bs.len();
        let mat = t.shape[t.shape.len() - 2] * t.shape[t.shape.len() - 1];
        (0..bs.len())
            .map(|d| {
                if bs[d] == 1 {
                    0
                } else {
                    idx[off + d] * st[d] * mat
                }
            })
            .sum()
    };
    for bi in 0..nb {
        let idx = unravel(bi, &batch);
        let (oa, ob) = (boff(a, &idx), boff(b, &idx));
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0;
                for l in 0..k {
                    let av = if ta {
                        a.data[oa + l * ac + i]
                    } else {
                        a.data[oa + i * ac + l]
                    };
                    let bv = if tb {
                        b.data[ob + j * bc + l]
                    } else {
                        b.data[ob + l * bc + j]
                    };
                    s += av * bv;
                }
                data[(bi * m + i) * n + j] = s;
            }
        }
    }
    T { shape, data }
}

/// erf to ~1e-13: Taylor series below 3, asymptotic continued expansion of erfc above.
pub fn erf(x: f64) -> f64 {
    let a = x.abs();
    let r = if a < 3.0 {
        let mut term = a;
        let mut sum = a;
        let mut n = 0.0;
        loop {
            n += 1.0;
            term *= -a * a / n;
            let t = term / (2.0 * n + 1.0);
            sum += t;
            if t.abs() < 1e-17 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc(a) = exp(-a²)/(a√π) · Σ (−1)^n (2n−1)!! / (2a²)^n, truncated at its smallest term
        let mut term = 1.0;
        let mut sum = 1.0;
        for n in 1..40 {
            let next = -term * (2 * n - 1) as f64 / (2.0 * a * a);
            if next.abs() > term.abs() {
                break;
            }
            term = next;
            sum += term;
        }
        1.0 - (-a * a).exp() / (a * std::f64::consts::PI.sqrt()) * sum
    };
    r.copysign(x)
}

pub fn gelu(x: f64) -> f64 {
    0.5 * x * (1.0 + erf(x / 2f64.sqrt()))
}

pub fn gelu_tanh(x: f64) -> f64 {
    0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
}

pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Row-wise over the last axis.
pub fn rows(a: &T, f: impl Fn(&[f64]) -> Vec<f64>) -> T {
    let c = *a.shape.last().unwrap();
    let data = a.data.chunks(c).flat_map(f).collect();
    T::new(&a.shape, data)
}

pub fn softmax_row(r: &[f64]) -> Vec<f64> {
    let m = r.iter().cloned().fold(f64::MIN, f64::max);
    let e: Vec<f64> = r.iter().map(|x| (x - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.iter().map(|x| x / s).collect()
}

pub fn normalize_row(r: &[f64], eps: f64) -> Vec<f64> {
    let n = r.len() as f64;
    let mean = r.iter().sum::<f64>() / n;
    let var = r.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
    r.iter().map(|x| (x - mean) / (var + eps).sqrt()).collect()
}

/// Sum over `axes` (keepdim false).
pub fn sum_axes(a: &T, axes: &[usize]) -> T {
    let shape: Vec<usize> = (0..a.shape.len())
        .filter(|d| !axes.contains(d))
        .map(|d| a.shape[d])
        .collect();
    let mut data = vec![0.0; shape.iter().product()];
    let st = strides(&shape);
    for (i, &v) in a.data.iter().enumerate() {
        let idx = unravel(i, &a.shape);
        let o: usize = (0..a.shape.len())
            .filter(|d| !axes.contains(d))
            .zip(&st)
            .map(|(d, s)| idx[d] * s)
            .sum();
        data[o] += v;
    }
    T { shape, data }
}

pub fn permute(a: &T, perm: &[usize]) -> T {
    let shape: Vec<usize> = perm.iter().map(|&p| a.shape[p]).collect();
    let st = strides(&a.shape);
    let n = a.data.len();
    let data = (0..n)
        .map(|i| {
            let idx = unravel(i, &shape);
            let o: usize = perm.iter().enumerate().map(|(d, &p)| idx[d] * st[p]).sum();
            a.data[o]
        })
        .collect();
    T { shape, data }
}

/// NCHW conv2d with groups.
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    x: &T,
    w: &T,
    b: Option<&T>,
    stride: (usize, usize),
    pad: (usize, usize),
    dil: (usize, usize),
    groups: usize,
) -> T {
    let (n, c, h, wd) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
    let (oc, cg, kh, kw) = (w.shape[0], w.shape[1], w.shape[2], w.shape[3]);
    let oh = (h + 2 * pad.0 - dil.0 * (kh - 1) - 1) / stride.0 + 1;
    let ow = (wd + 2 * pad.1 - dil.1 * (kw - 1) - 1) / stride.1 + 1;
    let ocg = oc / groups;
    let mut out = vec![0.0; n * oc * oh * ow];
    for ni in 0..n {
        for o in 0..oc {
            let g = o / ocg;
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut s = b.map_or(0.0, |b| b.data[o]);
                    for ci in 0..cg {
                        let cin = g * cg + ci;
                        for ky in 0..kh {
                            for kx in 0..kw {
                                let iy = (oy * stride.0 + ky * dil.0) as isize - pad.0 as isize;
                                let ix = (ox * stride.1 + kx * dil.1) as isize - pad.1 as isize;
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= wd as isize {
                                    continue;
                                }
                                s += x.data[((ni * c + cin) * h + iy as usize) * wd + ix as usize]
                                    * w.data[((o * cg + ci) * kh + ky) * kw + kx];
                            }
                        }
                    }
                    out[((ni * oc + o) * oh + oy) * ow + ox] = s;
                }
            }
        }
    }
    let _ = c;
    T::new(&[n, oc, oh, ow], out)
}

/// VJP by central differences of an f64 function: ∂(Σ g·f(x))/∂x_i for every input.
pub fn vjp_fd(f: &dyn Fn(&[T]) -> T, inputs: &[T], g: &[f64], h: f64) -> Vec<Vec<f64>> {
    let dot = |y: &T| y.data.iter().zip(g).map(|(a, b)| a * b).sum::<f64>();
    let mut out = vec![];
    for k in 0..inputs.len() {
        let mut grad = vec![0.0; inputs[k].data.len()];
        for (i, gi) in grad.iter_mut().enumerate() {
            let mut xs = inputs.to_vec();
            let x0 = xs[k].data[i];
            xs[k].data[i] = x0 + h;
            let up = dot(&f(&xs));
            xs[k].data[i] = x0 - h;
            let dn = dot(&f(&xs));
            *gi = (up - dn) / (2.0 * h);
        }
        out.push(grad);
    }
    out
}

pub fn upload(ctx: &Ctx, t: &T) -> Tensor {
    let v: Vec<f32> = t.data.iter().map(|&x| x as f32).collect();
    ctx.from_slice(&v, &t.shape).unwrap()
}

/// The inputs rounded to f32, as the GPU sees them.
pub fn as_f32(t: &T) -> T {
    map(t, |x| x as f32 as f64)
}

/// Checks an op's forward against `cpu` and its VJP (random upstream gradient) against
/// central differences of `cpu`, on random inputs in [lo, hi).
#[allow(clippy::too_many_arguments)]
pub fn check(
    name: &str,
    ctx: &Ctx,
    shapes: &[&[usize]],
    range: (f64, f64),
    gpu_op: &dyn Fn(&Ctx, &[Tensor]) -> anyhow::Result<Tensor>,
    cpu: &dyn Fn(&[T]) -> T,
    tol_fwd: f64,
    tol_bwd: f64,
) {
    let inputs: Vec<T> = shapes
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let n = s.iter().product();
            as_f32(&T::new(s, rand(n, 17 + k as u64 * 101, range.0, range.1)))
        })
        .collect();
    let xs: Vec<Tensor> = inputs.iter().map(|t| upload(ctx, t).with_grad()).collect();
    let y = gpu_op(ctx, &xs).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    let want = cpu(&inputs);
    assert_eq!(y.shape(), want.shape.as_slice(), "{name}: output shape");
    let e = max_rel_err(&ctx.to_vec(&y), &want.data);
    assert!(
        e <= tol_fwd,
        "{name}: forward rel err {e:.3e} > {tol_fwd:.1e}"
    );
    let g = as_f32(&T::new(&want.shape, rand(want.data.len(), 5, -1.0, 1.0)));
    let gt = upload(ctx, &g);
    let grads = ctx.backward_with(&[(&y, &gt)]).unwrap();
    let fd = vjp_fd(cpu, &inputs, &g.data, 1e-6);
    for (k, x) in xs.iter().enumerate() {
        let gx = grads
            .get(x)
            .unwrap_or_else(|| panic!("{name}: no gradient for input {k}"));
        assert_eq!(gx.shape(), x.shape(), "{name}: gradient {k} shape");
        let e = max_rel_err(&ctx.to_vec(gx), &fd[k]);
        assert!(
            e <= tol_bwd,
            "{name}: backward of input {k} rel err {e:.3e} > {tol_bwd:.1e}"
        );
        eprintln!("{name}: input {k} backward rel err {e:.2e}");
    }
}

/// NCHW transposed conv2d: x [N, Cin, H, W], w [Cin, Cout/g, KH, KW].
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d(
    x: &T,
    w: &T,
    b: Option<&T>,
    stride: (usize, usize),
    pad: (usize, usize),
    dil: (usize, usize),
    groups: usize,
    out_pad: (usize, usize),
) -> T {
    let (n, cin, h, wd) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
    let (_, cog, kh, kw) = (w.shape[0], w.shape[1], w.shape[2], w.shape[3]);
    let oh = (h - 1) * stride.0 + dil.0 * (kh - 1) + out_pad.0 + 1 - 2 * pad.0;
    let ow = (wd - 1) * stride.1 + dil.1 * (kw - 1) + out_pad.1 + 1 - 2 * pad.1;
    let cout = cog * groups;
    let cig = cin / groups;
    let mut out = vec![0.0; n * cout * oh * ow];
    for ni in 0..n {
        for ci in 0..cin {
            let g = ci / cig;
            for iy in 0..h {
                for ix in 0..wd {
                    let xv = x.data[((ni * cin + ci) * h + iy) * wd + ix];
                    for co in 0..cog {
                        for ky in 0..kh {
                            for kx in 0..kw {
                                let oy = (iy * stride.0 + ky * dil.0) as isize - pad.0 as isize;
                                let ox = (ix * stride.1 + kx * dil.1) as isize - pad.1 as isize;
                                if oy < 0 || ox < 0 || oy >= oh as isize || ox >= ow as isize {
                                    continue;
                                }
                                let o = g * cog + co;
                                out[((ni * cout + o) * oh + oy as usize) * ow + ox as usize] +=
                                    xv * w.data[((ci * cog + co) * kh + ky) * kw + kx];
                            }
                        }
                    }
                }
            }
        }
    }
    if let Some(b) = b {
        for (i, v) in out.iter_mut().enumerate() {
            *v += b.data[(i / (oh * ow)) % cout];
        }
    }
    T::new(&[n, cout, oh, ow], out)
}

/// PyTorch bilinear interpolate (NCHW, per-axis source coordinate rule).
pub fn resize_bilinear(x: &T, oh: usize, ow: usize, align: bool) -> T {
    let (n, c, h, w) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
    let src = |o: usize, out: usize, size: usize| -> (usize, usize, f64) {
        let s = if align {
            if out > 1 {
                o as f64 * (size - 1) as f64 / (out - 1) as f64
            } else {
                0.0
            }
        } else {
            ((o as f64 + 0.5) * size as f64 / out as f64 - 0.5).max(0.0)
        };
        let i0 = (s.floor() as usize).min(size - 1);
        (i0, (i0 + 1).min(size - 1), s - i0 as f64)
    };
    let mut out = vec![0.0; n * c * oh * ow];
    for p in 0..n * c {
        for oy in 0..oh {
            let (y0, y1, ly) = src(oy, oh, h);
            for ox in 0..ow {
                let (x0, x1, lx) = src(ox, ow, w);
                let at = |y: usize, xx: usize| x.data[(p * h + y) * w + xx];
                out[(p * oh + oy) * ow + ox] = (1.0 - ly)
                    * ((1.0 - lx) * at(y0, x0) + lx * at(y0, x1))
                    + ly * ((1.0 - lx) * at(y1, x0) + lx * at(y1, x1));
            }
        }
    }
    T::new(&[n, c, oh, ow], out)
}
