//! Binary ops with numpy broadcasting, scalar ops and unary activations.

use super::{bits, collapse, pad8};
use crate::nn::ctx::groups;
use crate::nn::kernels::{run_name, run_source, ELEMENTWISE};
use crate::nn::tensor::{broadcast_shape, broadcast_strides, Tensor};
use crate::nn::Ctx;
use anyhow::Result;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BinaryOp {
    Add = 0,
    Sub = 1,
    Mul = 2,
    Div = 3,
}

/// Unary ops; the discriminant is the kernel's op code.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UnaryOp {
    Relu,
    /// 0.5·x·(1 + erf(x/√2))
    Gelu,
    /// 0.5·x·(1 + tanh(√(2/π)(x + 0.044715x³)))
    GeluTanh,
    /// x·σ(1.702x)
    QuickGelu,
    Silu,
    Sigmoid,
    Tanh,
    Exp,
    Log,
    Sqrt,
    /// a·x + b
    Affine(f32, f32),
    Square,
    /// x^p (for x > 0)
    Powf(f32),
    Abs,
    Recip,
    Rsqrt,
}

impl UnaryOp {
    fn code(self) -> (u32, f32, f32) {
        match self {
            UnaryOp::Relu => (1, 0.0, 0.0),
            UnaryOp::Gelu => (2, 0.0, 0.0),
            UnaryOp::GeluTanh => (3, 0.0, 0.0),
            UnaryOp::QuickGelu => (4, 0.0, 0.0),
            UnaryOp::Silu => (5, 0.0, 0.0),
            UnaryOp::Sigmoid => (6, 0.0, 0.0),
            UnaryOp::Tanh => (7, 0.0, 0.0),
            UnaryOp::Exp => (8, 0.0, 0.0),
            UnaryOp::Log => (9, 0.0, 0.0),
            UnaryOp::Sqrt => (10, 0.0, 0.0),
            UnaryOp::Affine(a, b) => (11, a, b),
            UnaryOp::Square => (12, 0.0, 0.0),
            UnaryOp::Powf(p) => (13, p, 0.0),
            UnaryOp::Abs => (14, 0.0, 0.0),
            UnaryOp::Recip => (15, 0.0, 0.0),
            UnaryOp::Rsqrt => (16, 0.0, 0.0),
        }
    }
}

const WG: usize = 256;

/// Whether a collapsed broadcast (`dims`, one stride list per operand) can run four
/// elements at a time: an innermost axis of a multiple of 4 that each operand strides by 1
/// (every other stride a multiple of 4, so that runs start on a vec4) or by 0.
fn vec4_ok(dims: &[usize], strides: &[Vec<usize>]) -> bool {
    let Some(&inner) = dims.last() else {
        return false;
    };
    inner.is_multiple_of(4)
        && strides.iter().all(|s| match s.last() {
            Some(0) => true,
            Some(1) => s[..s.len() - 1].iter().all(|v| v.is_multiple_of(4)),
            _ => false,
        })
}

impl Ctx {
    /// Kernel `entry` and its workgroup count for `n` items (elements, or vec4s for the
    /// `*4` entry points).
    fn elementwise_kernel(&self, entry: &str, n: usize) -> (wgpu::ComputePipeline, u32) {
        let run = self.elementwise_run();
        let name = run_name("nn/elementwise", run);
        let k = self.kernel(&name, entry, || run_source(ELEMENTWISE, run));
        (k, groups(n.div_ceil(run), WG))
    }

    /// `a op b` with numpy broadcasting.
    pub fn binary(&self, op: BinaryOp, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let a = self.f32_of(a)?;
        let b = self.f32_of(b)?;
        let shape = broadcast_shape(a.shape(), b.shape())?;
        let out = self.empty(&shape)?;
        let n = out.numel();
        let plain = a.shape() == shape.as_slice() && b.shape() == shape.as_slice();
        let (sa, sb) = (
            broadcast_strides(a.shape(), &shape),
            broadcast_strides(b.shape(), &shape),
        );
        let (dims, st) = collapse(&shape, &[&sa, &sb]);
        let mut params = Vec::with_capacity(32);
        params.extend(pad8(&dims, 1)?);
        params.extend(pad8(&st[0], 0)?);
        params.extend(pad8(&st[1], 0)?);
        params.extend([n as u32, op as u32, plain as u32, 0, 0, 0, 0, 0]);
        let by4 = vec4_ok(&dims, &st);
        let entry = if by4 { "binary_op4" } else { "binary_op" };
        let (k, wgs) = self.elementwise_kernel(entry, if by4 { n / 4 } else { n });
        self.dispatch(
            &k,
            &params,
            &[(1, a.buffer()), (2, b.buffer()), (3, out.buffer())],
            wgs,
        );
        let (ga, gb) = (a.requires_grad(), b.requires_grad());
        let (sa, sb) = (a.shape().to_vec(), b.shape().to_vec());
        let (ad, bd, od) = (a.detach(), b.detach(), out.detach());
        Ok(self.record1(
            "binary",
            &[&a, &b],
            out,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                let (da, db) = match op {
                    BinaryOp::Add => (g.clone(), g.clone()),
                    BinaryOp::Sub => (g.clone(), ctx.neg(g)?),
                    BinaryOp::Mul => (
                        if ga { ctx.mul(g, &bd)? } else { g.clone() },
                        if gb { ctx.mul(g, &ad)? } else { g.clone() },
                    ),
                    BinaryOp::Div => {
                        let q = ctx.div(g, &bd)?;
                        let r = if gb {
                            ctx.neg(&ctx.mul(&q, &od)?)?
                        } else {
                            q.clone()
                        };
                        (q, r)
                    }
                };
                Ok(vec![
                    if ga {
                        Some(ctx.sum_to(&da, &sa)?)
                    } else {
                        None
                    },
                    if gb {
                        Some(ctx.sum_to(&db, &sb)?)
                    } else {
                        None
                    },
                ])
            }),
        ))
    }

    pub fn add(&self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.binary(BinaryOp::Add, a, b)
    }

    pub fn sub(&self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.binary(BinaryOp::Sub, a, b)
    }

    pub fn mul(&self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.binary(BinaryOp::Mul, a, b)
    }

    pub fn div(&self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.binary(BinaryOp::Div, a, b)
    }

    /// `f(x)` elementwise.
    pub fn unary(&self, op: UnaryOp, x: &Tensor) -> Result<Tensor> {
        let x = self.f32_of(x)?;
        let out = self.empty(x.shape())?;
        self.unary_into("unary_op", op, &x, None, &out);
        let xd = x.detach();
        Ok(self.record1(
            "unary",
            &[&x],
            out,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                let dx = ctx.empty(xd.shape())?;
                ctx.unary_into("unary_backward", op, &xd, Some(g), &dx);
                Ok(vec![Some(dx)])
            }),
        ))
    }

    fn unary_into(&self, entry: &str, op: UnaryOp, x: &Tensor, g: Option<&Tensor>, out: &Tensor) {
        let (code, s0, s1) = op.code();
        let n = x.numel();
        let mut params = vec![0u32; 24];
        params.extend([n as u32, code, 1, 0, bits(s0), bits(s1), 0, 0]);
        let by4 = n.is_multiple_of(4);
        let entry = if by4 {
            format!("{entry}4")
        } else {
            entry.to_string()
        };
        let (k, wgs) = self.elementwise_kernel(&entry, if by4 { n / 4 } else { n });
        let mut bufs = vec![(1, x.buffer()), (3, out.buffer())];
        if let Some(g) = g {
            bufs.push((2, g.buffer()));
        }
        self.dispatch(&k, &params, &bufs, wgs);
    }

    /// An f32 tensor with every element `value`.
    pub fn full(&self, shape: &[usize], value: f32) -> Result<Tensor> {
        let out = self.empty(shape)?;
        let n = out.numel();
        let mut params = vec![0u32; 24];
        params.extend([n as u32, 0, 0, 0, bits(value), 0, 0, 0]);
        let (k, wgs) = self.elementwise_kernel("fill", n);
        self.dispatch(&k, &params, &[(3, out.buffer())], wgs);
        Ok(out)
    }

    pub fn relu(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Relu, x)
    }

    /// GELU, exact (erf) form.
    pub fn gelu(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Gelu, x)
    }

    pub fn gelu_tanh(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::GeluTanh, x)
    }

    pub fn quick_gelu(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::QuickGelu, x)
    }

    pub fn silu(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Silu, x)
    }

    pub fn sigmoid(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Sigmoid, x)
    }

    pub fn tanh(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Tanh, x)
    }

    pub fn exp(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Exp, x)
    }

    pub fn log(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Log, x)
    }

    pub fn sqrt(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Sqrt, x)
    }

    pub fn square(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Square, x)
    }

    /// `x · s`
    pub fn scale(&self, x: &Tensor, s: f32) -> Result<Tensor> {
        self.unary(UnaryOp::Affine(s, 0.0), x)
    }

    /// `x + c`
    pub fn add_scalar(&self, x: &Tensor, c: f32) -> Result<Tensor> {
        self.unary(UnaryOp::Affine(1.0, c), x)
    }

    pub fn neg(&self, x: &Tensor) -> Result<Tensor> {
        self.unary(UnaryOp::Affine(-1.0, 0.0), x)
    }
}
