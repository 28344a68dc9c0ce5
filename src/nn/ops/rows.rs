//! Last-axis row ops: softmax and normalisation, and the norms built on them.

use super::bits;
use crate::gpu::specialise;
use crate::nn::kernels::ROWS;
use crate::nn::tensor::Tensor;
use crate::nn::Ctx;
use anyhow::{ensure, Result};

/// rows.wgsl with workgroups of `wg` invocations whose reductions are subgroup operations:
/// right wherever `wg` is at most the adapter's smallest subgroup, which makes a workgroup
/// one subgroup, whole or partly filled (for [`Ctx::cpu_kernels`] adapters, whose
/// subgroups have at least 8 lanes).
pub(crate) fn rows_subgroup_source(wg: u32) -> String {
    specialise(
        ROWS,
        &[
            ("const WG", format!("{wg}u")),
            ("const SG", "true".to_string()),
        ],
    )
}

impl Ctx {
    /// Row kernel `entry`: on CPU adapters the one-subgroup-per-row variant, its workgroup
    /// the adapter's smallest subgroup (at most 64).
    fn rows_kernel(&self, entry: &str) -> wgpu::ComputePipeline {
        if self.cpu_kernels() {
            let wg = self.gpu.info.subgroup_min.min(64);
            return self.kernel(&format!("nn/rows_sg{wg}"), entry, || {
                rows_subgroup_source(wg)
            });
        }
        self.kernel("nn/rows", entry, || ROWS.to_string())
    }

    fn rows_of(x: &Tensor) -> Result<(usize, usize)> {
        ensure!(x.rank() >= 1, "row op on a scalar");
        let cols = x.shape()[x.rank() - 1];
        Ok((x.numel() / cols.max(1), cols))
    }

    /// Softmax over the last axis.
    pub fn softmax(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.f32_of(x)?;
        let (rows, cols) = Self::rows_of(&x)?;
        let y = self.empty(x.shape())?;
        let params = [rows as u32, cols as u32, 0, 0];
        let k = self.rows_kernel("softmax");
        self.dispatch(
            &k,
            &params,
            &[(1, x.buffer()), (3, y.buffer())],
            rows as u32,
        );
        let yd = y.detach();
        Ok(self.record1(
            "softmax",
            &[&x],
            y,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                let dx = ctx.empty(yd.shape())?;
                let k = ctx.rows_kernel("softmax_backward");
                ctx.dispatch(
                    &k,
                    &params,
                    &[(1, yd.buffer()), (2, g.buffer()), (3, dx.buffer())],
                    rows as u32,
                );
                Ok(vec![Some(dx)])
            }),
        ))
    }

    /// (x − mean) / sqrt(var + eps) over the last axis (population variance).
    pub fn normalize(&self, x: &Tensor, eps: f32) -> Result<Tensor> {
        let x = self.f32_of(x)?;
        let (rows, cols) = Self::rows_of(&x)?;
        let y = self.empty(x.shape())?;
        let rstd = self.empty(&[rows])?;
        let params = [rows as u32, cols as u32, bits(eps), 0];
        let k = self.rows_kernel("normalize");
        self.dispatch(
            &k,
            &params,
            &[(1, x.buffer()), (3, y.buffer()), (4, rstd.buffer())],
            rows as u32,
        );
        let yd = y.detach();
        Ok(self.record1(
            "normalize",
            &[&x],
            y,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                let dx = ctx.empty(yd.shape())?;
                let k = ctx.rows_kernel("normalize_backward");
                ctx.dispatch(
                    &k,
                    &params,
                    &[
                        (1, yd.buffer()),
                        (2, g.buffer()),
                        (3, dx.buffer()),
                        (4, rstd.buffer()),
                    ],
                    rows as u32,
                );
                Ok(vec![Some(dx)])
            }),
        ))
    }

    /// Layer norm over the last axis with optional affine weight and bias (shape `[C]`).
    pub fn layer_norm(
        &self,
        x: &Tensor,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f32,
    ) -> Result<Tensor> {
        self.op_phase("norm", || self.layer_norm_impl(x, weight, bias, eps))
    }

    fn layer_norm_impl(
        &self,
        x: &Tensor,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f32,
    ) -> Result<Tensor> {
        let c = x.shape().last().copied().unwrap_or(0);
        for t in [weight, bias].into_iter().flatten() {
            ensure!(
                t.shape() == [c],
                "layer_norm affine shape {:?} for {c} channels",
                t.shape()
            );
        }
        let y = self.normalize(x, eps)?;
        self.affine(y, weight, bias)
    }

    fn affine(&self, y: Tensor, w: Option<&Tensor>, b: Option<&Tensor>) -> Result<Tensor> {
        let y = match w {
            Some(w) => self.mul(&y, w)?,
            None => y,
        };
        match b {
            Some(b) => self.add(&y, b),
            None => Ok(y),
        }
    }

    /// Group norm of NC… input (statistics per sample and group of C/groups channels),
    /// with optional per-channel weight and bias (shape `[C]`).
    pub fn group_norm(
        &self,
        x: &Tensor,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f32,
    ) -> Result<Tensor> {
        self.op_phase("norm", || {
            self.group_norm_impl(x, groups, weight, bias, eps)
        })
    }

    fn group_norm_impl(
        &self,
        x: &Tensor,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f32,
    ) -> Result<Tensor> {
        ensure!(x.rank() >= 2, "group_norm input {:?}", x.shape());
        let (n, c) = (x.shape()[0], x.shape()[1]);
        ensure!(
            groups > 0 && c % groups == 0,
            "{c} channels in {groups} groups"
        );
        for t in [weight, bias].into_iter().flatten() {
            ensure!(
                t.shape() == [c],
                "group_norm affine shape {:?} for {c} channels",
                t.shape()
            );
        }
        let per = x.numel() / (n * groups).max(1);
        let xr = self.reshape(x, &[n * groups, per])?;
        let y = self.normalize(&xr, eps)?;
        let y = self.reshape(&y, x.shape())?;
        let mut cshape = vec![1; x.rank() - 1];
        cshape[0] = c;
        let w = weight.map(|w| self.reshape(w, &cshape)).transpose()?;
        let b = bias.map(|b| self.reshape(b, &cshape)).transpose()?;
        self.affine(y, w.as_ref(), b.as_ref())
    }
}
