//! Fused scaled-dot-product attention (shaders/nn/attention.wgsl).

use super::bits;
use crate::nn::ctx::groups;
use crate::nn::kernels::{ATTENTION, ATTENTION_SG};
use crate::nn::tensor::Tensor;
use crate::nn::Ctx;
use anyhow::{ensure, Result};

/// Largest head size of the fused kernel (`4·MAXV` in attention.wgsl).
pub const MAX_HEAD: usize = 128;

impl Ctx {
    fn attention_kernel(&self, entry: &str) -> wgpu::ComputePipeline {
        self.kernel("nn/attention", entry, || ATTENTION.to_string())
    }

    /// The kernel, params and workgroup count of pass `entry`: on CPU adapters its subgroup
    /// variant (`entry_sg`, workgroups of 64 rows of one batch entry, which share each load
    /// among 8 lanes: a load costs a per-lane gather there), else the plain kernel over
    /// `rows` rows in workgroups of 64.
    fn attention_pass(
        &self,
        entry: &str,
        params: [u32; 8],
        batch: usize,
        rows: usize,
    ) -> (wgpu::ComputePipeline, [u32; 8], u32) {
        if !self.cpu_kernels() {
            return (
                self.attention_kernel(entry),
                params,
                groups(batch * rows, 64),
            );
        }
        let blocks = rows.div_ceil(64);
        let mut p = params;
        p[6] = blocks as u32;
        let k = self.kernel("nn/attention_subgroup", &format!("{entry}_sg"), || {
            ATTENTION_SG.to_string()
        });
        (k, p, (batch * blocks) as u32)
    }

    /// softmax(q·kᵀ·scale)·v, fused: q [..., Lq, D], k [..., Lk, D], v [..., Lk, Dv] with
    /// the same leading axes, D and Dv multiples of 4 up to 128. Memory is linear in the
    /// sequence lengths; the backward recomputes the probabilities.
    pub fn sdpa(&self, q: &Tensor, k: &Tensor, v: &Tensor, scale: f32) -> Result<Tensor> {
        self.op_phase("attention", || self.sdpa_impl(q, k, v, scale))
    }

    fn sdpa_impl(&self, q: &Tensor, k: &Tensor, v: &Tensor, scale: f32) -> Result<Tensor> {
        let r = q.rank();
        ensure!(
            r >= 2 && k.rank() == r && v.rank() == r,
            "sdpa of {:?}, {:?}, {:?}",
            q.shape(),
            k.shape(),
            v.shape()
        );
        let lead = &q.shape()[..r - 2];
        let (lq, d) = (q.shape()[r - 2], q.shape()[r - 1]);
        let (lk, dk) = (k.shape()[r - 2], k.shape()[r - 1]);
        let (lv, dv) = (v.shape()[r - 2], v.shape()[r - 1]);
        ensure!(
            &k.shape()[..r - 2] == lead && &v.shape()[..r - 2] == lead && dk == d && lv == lk,
            "sdpa shapes {:?}, {:?}, {:?} do not fit",
            q.shape(),
            k.shape(),
            v.shape()
        );
        ensure!(
            d % 4 == 0 && dv % 4 == 0 && d <= MAX_HEAD && dv <= MAX_HEAD && d > 0 && dv > 0,
            "sdpa head sizes {d}, {dv}: multiples of 4 up to {MAX_HEAD} (use attention())"
        );
        ensure!(lk > 0, "sdpa with no keys");
        let (q, k, v) = (self.f32_of(q)?, self.f32_of(k)?, self.f32_of(v)?);
        let batch: usize = lead.iter().product();
        let mut oshape = lead.to_vec();
        oshape.extend([lq, dv]);
        let o = self.empty(&oshape)?;
        let lse = self.empty(&[batch * lq])?;
        let params = [
            batch as u32,
            lq as u32,
            lk as u32,
            (d / 4) as u32,
            (dv / 4) as u32,
            bits(scale),
            0,
            0,
        ];
        let rows_q = groups(batch * lq, 64);
        let (kern, fparams, wgs) = self.attention_pass("attention_forward", params, batch, lq);
        self.dispatch(
            &kern,
            &fparams,
            &[
                (1, q.buffer()),
                (2, k.buffer()),
                (3, v.buffer()),
                (4, o.buffer()),
                (5, lse.buffer()),
            ],
            wgs,
        );
        let (qd, kd, vd, od) = (q.detach(), k.detach(), v.detach(), o.detach());
        Ok(self.record1(
            "sdpa",
            &[&q, &k, &v],
            o,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                let delta = ctx.empty(&[batch * lq])?;
                let kern = ctx.attention_kernel("attention_delta");
                ctx.dispatch(
                    &kern,
                    &params,
                    &[(4, od.buffer()), (6, g.buffer()), (7, delta.buffer())],
                    rows_q,
                );
                let dq = ctx.empty(qd.shape())?;
                let dk = ctx.empty(kd.shape())?;
                let dvt = ctx.empty(vd.shape())?;
                let (dq_kern, dq_params, dq_groups) =
                    ctx.attention_pass("attention_dq", params, batch, lq);
                ctx.dispatch(
                    &dq_kern,
                    &dq_params,
                    &[
                        (1, qd.buffer()),
                        (2, kd.buffer()),
                        (3, vd.buffer()),
                        (5, lse.buffer()),
                        (6, g.buffer()),
                        (7, delta.buffer()),
                        (8, dq.buffer()),
                    ],
                    dq_groups,
                );
                let (dkv_kern, dkv_params, dkv_groups) =
                    ctx.attention_pass("attention_dkv", params, batch, lk);
                ctx.dispatch(
                    &dkv_kern,
                    &dkv_params,
                    &[
                        (1, qd.buffer()),
                        (2, kd.buffer()),
                        (3, vd.buffer()),
                        (5, lse.buffer()),
                        (6, g.buffer()),
                        (7, delta.buffer()),
                        (8, dk.buffer()),
                        (9, dvt.buffer()),
                    ],
                    dkv_groups,
                );
                Ok(vec![Some(dq), Some(dk), Some(dvt)])
            }),
        ))
    }
}
