//! Reshape (free), and the copy-kernel ops: permute, narrow, concat, pad, expand, cast.

use super::{collapse, pad8};
use crate::nn::ctx::groups;
use crate::nn::kernels::{run_name, run_source, to_f16, COPY};
use crate::nn::tensor::{axis, broadcast_strides, numel, strides, DType, Tensor};
use crate::nn::Ctx;
use anyhow::{ensure, Result};

/// One strided copy: `shape` is the index space, `si`/`so` the input/output strides.
struct Copy<'a> {
    shape: &'a [usize],
    si: &'a [usize],
    off_in: usize,
    so: &'a [usize],
    off_out: usize,
}

impl Ctx {
    fn copy_strided(&self, src: &Tensor, dst: &Tensor, c: Copy) -> Result<()> {
        let n = numel(c.shape);
        if n == 0 {
            return Ok(());
        }
        let (dims, st) = collapse(c.shape, &[c.si, c.so]);
        let mut params = Vec::with_capacity(28);
        params.extend(pad8(&dims, 1)?);
        params.extend(pad8(&st[0], 0)?);
        params.extend(pad8(&st[1], 0)?);
        params.extend([n as u32, c.off_in as u32, c.off_out as u32, 0]);
        let run = self.elementwise_run();
        let k = match src.dtype() {
            DType::F32 => self.kernel(&run_name("nn/copy", run), "copy", || run_source(COPY, run)),
            DType::F16 => self.kernel(&run_name("nn/copy_f16", run), "copy", || {
                run_source(&to_f16(COPY, "SRC"), run)
            }),
        };
        self.dispatch(
            &k,
            &params,
            &[(1, src.buffer()), (2, dst.buffer())],
            groups(n.div_ceil(run), 256),
        );
        Ok(())
    }

    /// The same data with another shape of as many elements (no copy).
    pub fn reshape(&self, x: &Tensor, shape: &[usize]) -> Result<Tensor> {
        ensure!(
            numel(shape) == x.numel(),
            "cannot reshape {:?} to {shape:?}",
            x.shape()
        );
        let out = Tensor::from_parts(
            crate::nn::autograd::next_id(),
            shape.to_vec(),
            x.dtype(),
            x.storage().clone(),
            None,
        );
        let back = x.shape().to_vec();
        Ok(self.record1(
            "reshape",
            &[x],
            out,
            Box::new(move |ctx, g, _| {
                Ok(vec![Some(
                    ctx.reshape(g[0].as_ref().expect("one output"), &back)?,
                )])
            }),
        ))
    }

    /// `x` as f32 (a copy when stored as f16; gradients flow back as f32).
    pub fn f32_of(&self, x: &Tensor) -> Result<Tensor> {
        if x.dtype() == DType::F32 {
            return Ok(x.clone());
        }
        let out = self.empty(x.shape())?;
        let st = strides(x.shape());
        self.copy_strided(
            x,
            &out,
            Copy {
                shape: x.shape(),
                si: &st,
                off_in: 0,
                so: &st,
                off_out: 0,
            },
        )?;
        Ok(self.record1(
            "cast",
            &[x],
            out,
            Box::new(|_, g, _| Ok(vec![g[0].clone()])),
        ))
    }

    /// Axes reordered: output axis i is input axis `perm[i]`.
    pub fn permute(&self, x: &Tensor, perm: &[usize]) -> Result<Tensor> {
        let r = x.rank();
        let mut seen = vec![false; r];
        ensure!(perm.len() == r, "permutation {perm:?} for rank {r}");
        for &p in perm {
            ensure!(p < r && !seen[p], "{perm:?} is not a permutation");
            seen[p] = true;
        }
        let x = self.f32_of(x)?;
        let st = strides(x.shape());
        let shape: Vec<usize> = perm.iter().map(|&p| x.shape()[p]).collect();
        let si: Vec<usize> = perm.iter().map(|&p| st[p]).collect();
        let out = self.empty(&shape)?;
        self.copy_strided(
            &x,
            &out,
            Copy {
                shape: &shape,
                si: &si,
                off_in: 0,
                so: &strides(&shape),
                off_out: 0,
            },
        )?;
        let mut inv = vec![0; r];
        for (i, &p) in perm.iter().enumerate() {
            inv[p] = i;
        }
        Ok(self.record1(
            "permute",
            &[&x],
            out,
            Box::new(move |ctx, g, _| {
                Ok(vec![Some(
                    ctx.permute(g[0].as_ref().expect("one output"), &inv)?,
                )])
            }),
        ))
    }

    /// Swaps two axes.
    pub fn transpose(&self, x: &Tensor, a: isize, b: isize) -> Result<Tensor> {
        let (a, b) = (axis(a, x.rank())?, axis(b, x.rank())?);
        let mut perm: Vec<usize> = (0..x.rank()).collect();
        perm.swap(a, b);
        self.permute(x, &perm)
    }

    /// `len` entries of axis `dim` from `start`.
    pub fn narrow(&self, x: &Tensor, dim: isize, start: usize, len: usize) -> Result<Tensor> {
        let d = axis(dim, x.rank())?;
        ensure!(
            start + len <= x.shape()[d],
            "narrow {start}..{} of axis {d} of size {}",
            start + len,
            x.shape()[d]
        );
        let x = self.f32_of(x)?;
        let st = strides(x.shape());
        let mut shape = x.shape().to_vec();
        shape[d] = len;
        let out = self.empty(&shape)?;
        self.copy_strided(
            &x,
            &out,
            Copy {
                shape: &shape,
                si: &st,
                off_in: start * st[d],
                so: &strides(&shape),
                off_out: 0,
            },
        )?;
        let full = x.shape().to_vec();
        Ok(self.record1(
            "narrow",
            &[&x],
            out,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                let mut pads = vec![(0, 0); full.len()];
                pads[d] = (start, full[d] - start - len);
                Ok(vec![Some(ctx.pad(g, &pads)?)])
            }),
        ))
    }

    /// Zero padding: `pads[i]` = (before, after) for axis i (all axes).
    pub fn pad(&self, x: &Tensor, pads: &[(usize, usize)]) -> Result<Tensor> {
        ensure!(
            pads.len() == x.rank(),
            "{} pads for rank {}",
            pads.len(),
            x.rank()
        );
        let x = self.f32_of(x)?;
        let shape: Vec<usize> = x
            .shape()
            .iter()
            .zip(pads)
            .map(|(s, (b, a))| s + b + a)
            .collect();
        let out = self.zeros(&shape)?;
        let so = strides(&shape);
        let off: usize = pads.iter().zip(&so).map(|((b, _), s)| b * s).sum();
        self.copy_strided(
            &x,
            &out,
            Copy {
                shape: x.shape(),
                si: &strides(x.shape()),
                off_in: 0,
                so: &so,
                off_out: off,
            },
        )?;
        let pads = pads.to_vec();
        let inner = x.shape().to_vec();
        Ok(self.record1(
            "pad",
            &[&x],
            out,
            Box::new(move |ctx, g, _| {
                let mut g = g[0].clone().expect("one output");
                for (d, ((b, _), &len)) in pads.iter().zip(&inner).enumerate() {
                    if g.shape()[d] != len {
                        g = ctx.narrow(&g, d as isize, *b, len)?;
                    }
                }
                Ok(vec![Some(g)])
            }),
        ))
    }

    /// Tensors joined along axis `dim`; all other axes must agree.
    pub fn concat(&self, xs: &[&Tensor], dim: isize) -> Result<Tensor> {
        ensure!(!xs.is_empty(), "concat of no tensors");
        let d = axis(dim, xs[0].rank())?;
        let mut shape = xs[0].shape().to_vec();
        shape[d] = 0;
        for x in xs {
            let mut s = x.shape().to_vec();
            ensure!(
                s.len() == shape.len(),
                "concat of ranks {} and {}",
                s.len(),
                shape.len()
            );
            let len = s[d];
            s[d] = 0;
            ensure!(
                s == {
                    let mut t = shape.clone();
                    t[d] = 0;
                    t
                },
                "concat of shapes {:?} and {:?} along {d}",
                xs[0].shape(),
                x.shape()
            );
            shape[d] += len;
        }
        let out = self.empty(&shape)?;
        let so = strides(&shape);
        let xs: Vec<Tensor> = xs.iter().map(|x| self.f32_of(x)).collect::<Result<_>>()?;
        let mut start = 0;
        let mut lens = vec![];
        for x in &xs {
            self.copy_strided(
                x,
                &out,
                Copy {
                    shape: x.shape(),
                    si: &strides(x.shape()),
                    off_in: 0,
                    so: &so,
                    off_out: start * so[d],
                },
            )?;
            lens.push(x.shape()[d]);
            start += x.shape()[d];
        }
        let refs: Vec<&Tensor> = xs.iter().collect();
        Ok(self.record1(
            "concat",
            &refs,
            out,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                let mut start = 0;
                let mut gs = vec![];
                for &len in &lens {
                    gs.push(Some(ctx.narrow(g, d as isize, start, len)?));
                    start += len;
                }
                Ok(gs)
            }),
        ))
    }

    /// `x` broadcast (numpy rules) to `shape`, materialised.
    pub fn expand(&self, x: &Tensor, shape: &[usize]) -> Result<Tensor> {
        let b = crate::nn::tensor::broadcast_shape(x.shape(), shape)?;
        ensure!(b == shape, "cannot expand {:?} to {shape:?}", x.shape());
        if x.shape() == shape {
            return Ok(x.clone());
        }
        let x = self.f32_of(x)?;
        let out = self.empty(shape)?;
        self.copy_strided(
            &x,
            &out,
            Copy {
                shape,
                si: &broadcast_strides(x.shape(), shape),
                off_in: 0,
                so: &strides(shape),
                off_out: 0,
            },
        )?;
        let small = x.shape().to_vec();
        Ok(self.record1(
            "expand",
            &[&x],
            out,
            Box::new(move |ctx, g, _| {
                Ok(vec![Some(
                    ctx.sum_to(g[0].as_ref().expect("one output"), &small)?,
                )])
            }),
        ))
    }
}
