//! conv2d (NCHW) as im2col + batched GEMM; the im2col op's backward is col2im, so the
//! gradients with respect to input, weight and bias come from the ops it is built from.

use crate::nn::ctx::groups;
use crate::nn::kernels::CONV;
use crate::nn::tensor::Tensor;
use crate::nn::Ctx;
use anyhow::{ensure, Result};

/// Stride, padding and dilation (y, x) and the group count of a conv2d.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2d {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub dilation: (usize, usize),
    pub groups: usize,
}

impl Default for Conv2d {
    fn default() -> Self {
        Conv2d {
            stride: (1, 1),
            padding: (0, 0),
            dilation: (1, 1),
            groups: 1,
        }
    }
}

impl Conv2d {
    /// Output size along one axis.
    pub fn out_size(size: usize, k: usize, stride: usize, pad: usize, dil: usize) -> Option<usize> {
        let span = dil * k.checked_sub(1)? + 1;
        (size + 2 * pad)
            .checked_sub(span)
            .and_then(|v| v.checked_div(stride))
            .map(|v| v + 1)
    }
}

/// The conv kernels' parameter block: input shape [n, c, h, w], kernel, output size, and
/// `total` work items.
fn conv_params(
    s: &[usize],
    k: (usize, usize),
    o: (usize, usize),
    p: Conv2d,
    total: usize,
) -> [u32; 16] {
    let u = |v: usize| v as u32;
    [
        u(s[0]),
        u(s[1]),
        u(s[2]),
        u(s[3]),
        u(k.0),
        u(k.1),
        u(o.0),
        u(o.1),
        u(p.stride.0),
        u(p.stride.1),
        u(p.padding.0),
        u(p.padding.1),
        u(p.dilation.0),
        u(p.dilation.1),
        u(total),
        0,
    ]
}

/// How a column matrix is laid out (see [`Ctx::im2col_raw`]).
#[derive(Clone, Copy)]
enum Col {
    Channels,
    Pixels,
}

impl Ctx {
    /// y [N, C, H, W] + bias [C] per channel (y itself without a bias).
    fn add_channel_bias(&self, y: Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        match bias {
            Some(b) => self.add(&y, &self.reshape(b, &[b.numel(), 1, 1])?),
            None => Ok(y),
        }
    }

    /// The column matrix of x: channel-major [N, C·KH·KW, OH·OW] (`Channels`) or
    /// pixel-major [N·OH·OW, C·KH·KW] (`Pixels`, the rows of a groups = 1 conv's GEMM).
    fn im2col_raw(
        &self,
        layout: Col,
        x: &Tensor,
        k: (usize, usize),
        o: (usize, usize),
        p: Conv2d,
    ) -> Result<Tensor> {
        let s = x.shape();
        let (kk, px) = (s[1] * k.0 * k.1, o.0 * o.1);
        let (shape, entry, items) = match layout {
            // one invocation per output row run (n, c, ky, kx, oy)
            Col::Channels => (vec![s[0], kk, px], "im2col", s[0] * kk * o.0),
            // one invocation per (n, pixel, c)
            Col::Pixels => (vec![s[0] * px, kk], "im2col_px", s[0] * px * s[1]),
        };
        let col = self.empty(&shape)?;
        self.gpu
            .check_binding("conv2d im2col buffer", col.storage().size())?;
        let params = conv_params(x.shape(), k, o, p, items);
        let kern = self.kernel("nn/conv", entry, || CONV.to_string());
        self.dispatch(
            &kern,
            &params,
            &[(1, x.buffer()), (2, col.buffer())],
            groups(items, 64),
        );
        Ok(col)
    }

    /// The adjoint of [`Ctx::im2col_raw`] for the same layout.
    fn col2im_raw(
        &self,
        layout: Col,
        col: &Tensor,
        in_shape: &[usize],
        k: (usize, usize),
        o: (usize, usize),
        p: Conv2d,
    ) -> Result<Tensor> {
        let dx = self.empty(in_shape)?;
        let entry = match layout {
            Col::Channels => "col2im",
            Col::Pixels => "col2im_px",
        };
        let params = conv_params(in_shape, k, o, p, dx.numel());
        let kern = self.kernel("nn/conv", entry, || CONV.to_string());
        self.dispatch(
            &kern,
            &params,
            &[(1, col.buffer()), (2, dx.buffer())],
            groups(dx.numel(), 256),
        );
        Ok(dx)
    }

    /// The adjoint of im2col: sums columns back onto an image of `in_shape`.
    fn col2im(
        &self,
        col: &Tensor,
        in_shape: &[usize],
        k: (usize, usize),
        o: (usize, usize),
        p: Conv2d,
    ) -> Result<Tensor> {
        let dx = self.col2im_raw(Col::Channels, col, in_shape, k, o, p)?;
        Ok(self.record1(
            "col2im",
            &[col],
            dx,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                Ok(vec![Some(ctx.im2col_raw(Col::Channels, g, k, o, p)?)])
            }),
        ))
    }

    /// Transposed 2-D convolution (the adjoint of conv2d with the same parameters):
    /// x `[N, Cin, H, W]`, weight `[Cin, Cout/groups, KH, KW]`, bias `[Cout]`; output size
    /// (H − 1)·stride − 2·padding + dilation·(K − 1) + output_padding + 1 per axis.
    pub fn conv_transpose2d(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2d,
        output_padding: (usize, usize),
    ) -> Result<Tensor> {
        ensure!(
            x.rank() == 4 && weight.rank() == 4,
            "conv_transpose2d of {:?} with weight {:?}",
            x.shape(),
            weight.shape()
        );
        let (n, cin, h, w) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
        let (wc, cog, kh, kw) = (
            weight.shape()[0],
            weight.shape()[1],
            weight.shape()[2],
            weight.shape()[3],
        );
        let g = p.groups;
        ensure!(
            g > 0 && wc == cin && cin % g == 0,
            "conv_transpose2d: {cin} input channels, weight {:?}, groups {g}",
            weight.shape()
        );
        ensure!(
            p.stride.0 > 0 && p.stride.1 > 0 && p.dilation.0 > 0 && p.dilation.1 > 0,
            "conv_transpose2d stride and dilation must be positive"
        );
        ensure!(
            output_padding.0 < p.stride.0.max(p.dilation.0)
                && output_padding.1 < p.stride.1.max(p.dilation.1),
            "output_padding {output_padding:?} must be below stride or dilation"
        );
        ensure!(
            h > 0 && w > 0 && kh > 0 && kw > 0,
            "conv_transpose2d of an empty input or kernel"
        );
        let size = |i: usize, k: usize, s: usize, pad: usize, d: usize, op: usize| {
            ((i - 1) * s + d * (k - 1) + op + 1).checked_sub(2 * pad)
        };
        let oh = size(
            h,
            kh,
            p.stride.0,
            p.padding.0,
            p.dilation.0,
            output_padding.0,
        );
        let ow = size(
            w,
            kw,
            p.stride.1,
            p.padding.1,
            p.dilation.1,
            output_padding.1,
        );
        let (Some(oh), Some(ow)) = (oh, ow) else {
            anyhow::bail!("conv_transpose2d padding {:?} too large", p.padding);
        };
        let cout = cog * g;
        if let Some(b) = bias {
            ensure!(
                b.shape() == [cout],
                "conv_transpose2d bias {:?} for {cout} channels",
                b.shape()
            );
        }
        let x = self.f32_of(x)?;
        let xr = self.reshape(&x, &[n, g, cin / g, h * w])?;
        let wm = self.reshape(weight, &[g, cin / g, cog * kh * kw])?;
        let col = self.matmul_t(&wm, &xr, true, false)?;
        let col = self.reshape(&col, &[n, cout * kh * kw, h * w])?;
        let y = self.col2im(&col, &[n, cout, oh, ow], (kh, kw), (h, w), p)?;
        self.add_channel_bias(y, bias)
    }

    /// 2-D convolution: x `[N, C, H, W]`, weight `[OC, C/groups, KH, KW]`, bias `[OC]`.
    pub fn conv2d(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2d,
    ) -> Result<Tensor> {
        self.op_phase("conv", || self.conv2d_impl(x, weight, bias, p))
    }

    fn conv2d_impl(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2d,
    ) -> Result<Tensor> {
        ensure!(
            x.rank() == 4 && weight.rank() == 4,
            "conv2d of {:?} with weight {:?}",
            x.shape(),
            weight.shape()
        );
        let (n, c, h, w) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
        let (oc, cg, kh, kw) = (
            weight.shape()[0],
            weight.shape()[1],
            weight.shape()[2],
            weight.shape()[3],
        );
        let g = p.groups;
        ensure!(
            g > 0 && c % g == 0 && oc % g == 0 && cg == c / g,
            "conv2d: {c} input / {oc} output channels, weight {:?}, groups {g}",
            weight.shape()
        );
        ensure!(
            p.stride.0 > 0 && p.stride.1 > 0 && p.dilation.0 > 0 && p.dilation.1 > 0,
            "conv2d stride and dilation must be positive"
        );
        let oh = Conv2d::out_size(h, kh, p.stride.0, p.padding.0, p.dilation.0);
        let ow = Conv2d::out_size(w, kw, p.stride.1, p.padding.1, p.dilation.1);
        let (Some(oh), Some(ow)) = (oh, ow) else {
            anyhow::bail!("conv2d kernel {kh}×{kw} larger than padded input {h}×{w}");
        };
        if let Some(b) = bias {
            ensure!(
                b.shape() == [oc],
                "conv2d bias {:?} for {oc} channels",
                b.shape()
            );
        }
        let col_bytes = (n * c * kh * kw * oh * ow * 4) as u64;
        if col_bytes > self.conv_col_bytes {
            return self.conv2d_chunked(x, weight, bias, p, (oh, ow));
        }
        self.conv2d_gemm(x, weight, bias, p, (oh, ow))
    }

    /// A conv whose im2col buffer would exceed [`CtxOptions::conv_col_bytes`]
    /// (e.g. LPIPS-VGG or the DPT head at photo size): per sample, then in bands of output
    /// rows. Bands read an explicitly padded input, since a band needs padding on one side only.
    ///
    /// [`CtxOptions::conv_col_bytes`]: crate::nn::CtxOptions::conv_col_bytes
    fn conv2d_chunked(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2d,
        (oh, ow): (usize, usize),
    ) -> Result<Tensor> {
        let n = x.shape()[0];
        if n > 1 {
            let ys = (0..n)
                .map(|i| self.conv2d(&self.narrow(x, 0, i, 1)?, weight, bias, p))
                .collect::<Result<Vec<_>>>()?;
            return self.concat(&ys.iter().collect::<Vec<_>>(), 0);
        }
        let (c, kh, kw) = (x.shape()[1], weight.shape()[2], weight.shape()[3]);
        let row_bytes = (c * kh * kw * ow * 4) as u64;
        // a single output row over budget still runs (im2col checks the binding limit)
        let band = ((self.conv_col_bytes / row_bytes) as usize).clamp(1, oh);
        let pad_y = p.padding.0;
        let xp = if pad_y > 0 {
            self.pad(x, &[(0, 0), (0, 0), (pad_y, pad_y), (0, 0)])?
        } else {
            x.clone()
        };
        let span = p.dilation.0 * (kh - 1) + 1;
        let pb = Conv2d {
            padding: (0, p.padding.1),
            ..p
        };
        let mut ys = Vec::with_capacity(oh.div_ceil(band));
        for y0 in (0..oh).step_by(band) {
            let rows = band.min(oh - y0);
            let xb = self.narrow(&xp, 2, y0 * p.stride.0, (rows - 1) * p.stride.0 + span)?;
            ys.push(self.conv2d_gemm(&xb, weight, bias, pb, (rows, ow))?);
        }
        self.concat(&ys.iter().collect::<Vec<_>>(), 2)
    }

    /// conv2d as one im2col + GEMM (arguments already checked).
    fn conv2d_gemm(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2d,
        o: (usize, usize),
    ) -> Result<Tensor> {
        if p.groups == 1 {
            return self.conv2d_px(x, weight, bias, p, o);
        }
        self.conv2d_grouped(x, weight, bias, p, o)
    }

    /// A groups = 1 conv as the GEMM col · Wᵀ + bias over the pixel-major column matrix:
    /// the weight is the right-hand operand, read as stored (f16 stays f16), and the rows
    /// are all N·OH·OW output pixels, so the deep levels' few pixels per sample still fill
    /// the GEMM's row tiles. The [N·OH·OW, OC] product is then permuted to NCHW.
    fn conv2d_px(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2d,
        (oh, ow): (usize, usize),
    ) -> Result<Tensor> {
        let n = x.shape()[0];
        let (oc, c, kh, kw) = (
            weight.shape()[0],
            weight.shape()[1],
            weight.shape()[2],
            weight.shape()[3],
        );
        let x = self.f32_of(x)?;
        let bias = bias.map(|b| self.f32_of(b)).transpose()?;
        let (k, o, kk, cols) = ((kh, kw), (oh, ow), c * kh * kw, oh * ow);
        let w2 = self.reshape(weight, &[oc, kk])?;
        let y = {
            let _ng = self.no_grad();
            let col = self.im2col_raw(Col::Pixels, &x, k, o, p)?;
            let y2 = self.gemm(&col, &w2, false, true, bias.as_ref())?;
            drop(col);
            let y2 = self.reshape(&y2, &[n, cols, oc])?;
            self.reshape(&self.permute(&y2, &[0, 2, 1])?, &[n, oc, oh, ow])?
        };
        // One node whose backward recomputes the column matrix from x instead of keeping it
        // (k·k times the input: most of a conv network's training memory otherwise).
        let (gx, gw) = (x.requires_grad(), w2.requires_grad());
        let gb = bias.as_ref().is_some_and(|b| b.requires_grad());
        let (xd, wd) = (x.detach(), w2.detach());
        let mut inputs = vec![&x, &w2];
        if let Some(b) = &bias {
            inputs.push(b);
        }
        Ok(self.record1(
            "conv2d",
            &inputs,
            y,
            Box::new(move |ctx, gr, _| {
                let gy = gr[0].as_ref().expect("one output");
                let gy = ctx.reshape(gy, &[n, oc, cols])?;
                let gy2 = ctx.reshape(&ctx.permute(&gy, &[0, 2, 1])?, &[n * cols, oc])?;
                let dw = match gw {
                    true => {
                        let col = ctx.im2col_raw(Col::Pixels, &xd, k, o, p)?;
                        Some(ctx.gemm(&gy2, &col, true, false, None)?)
                    }
                    false => None,
                };
                let dx = match gx {
                    true => {
                        let dcol = ctx.gemm(&gy2, &wd, false, false, None)?;
                        Some(ctx.col2im_raw(Col::Pixels, &dcol, xd.shape(), k, o, p)?)
                    }
                    false => None,
                };
                let db = match gb {
                    true => Some(ctx.sum(&gy2, &[0], false)?),
                    false => None,
                };
                Ok(vec![dx, dw, db])
            }),
        ))
    }

    /// A grouped conv: per group, W_g · col_g over the channel-major column matrix.
    fn conv2d_grouped(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2d,
        (oh, ow): (usize, usize),
    ) -> Result<Tensor> {
        let (n, c) = (x.shape()[0], x.shape()[1]);
        let (oc, cg, kh, kw) = (
            weight.shape()[0],
            weight.shape()[1],
            weight.shape()[2],
            weight.shape()[3],
        );
        let g = p.groups;
        debug_assert_eq!(cg * g, c);
        let x = self.f32_of(x)?;
        let (k, o, kk, cols) = ((kh, kw), (oh, ow), cg * kh * kw, oh * ow);
        let wm = self.reshape(weight, &[g, oc / g, kk])?;
        let y = {
            let _ng = self.no_grad();
            let col = self.reshape(
                &self.im2col_raw(Col::Channels, &x, k, o, p)?,
                &[n, g, kk, cols],
            )?;
            self.reshape(&self.matmul(&wm, &col)?, &[n, oc, oh, ow])?
        };
        // One node whose backward recomputes the im2col matrix from x instead of keeping it
        // (k·k times the input: most of a conv network's training memory otherwise). Its
        // backward runs the kernels the composed im2col → matmul → reshape graph ran, in the
        // same order.
        let (gx, gw) = (x.requires_grad(), wm.requires_grad());
        let (xd, wd) = (x.detach(), wm.detach());
        let y = self.record1(
            "conv2d",
            &[&x, &wm],
            y,
            Box::new(move |ctx, gr, _| {
                let gy = gr[0].as_ref().expect("one output");
                let gy = ctx.reshape(gy, &[n, g, oc / g, cols])?;
                let col = ctx.reshape(
                    &ctx.im2col_raw(Col::Channels, &xd, k, o, p)?,
                    &[n, g, kk, cols],
                )?;
                let dw = match gw {
                    true => Some(ctx.sum_to(&ctx.matmul_t(&gy, &col, false, true)?, wd.shape())?),
                    false => None,
                };
                drop(col);
                let dx = match gx {
                    true => {
                        let dcol =
                            ctx.sum_to(&ctx.matmul_t(&wd, &gy, true, false)?, &[n, g, kk, cols])?;
                        let dcol = ctx.reshape(&dcol, &[n, c * kh * kw, cols])?;
                        Some(ctx.col2im_raw(Col::Channels, &dcol, xd.shape(), k, o, p)?)
                    }
                    false => None,
                };
                Ok(vec![dx, dw])
            }),
        );
        self.add_channel_bias(y, bias)
    }
}
