//! The bridge between raw device buffers (the rasterizer's images, depths and their
//! gradient buffers) and [`Tensor`]s of the same device, with no trip through the host.
//!
//! A rendered image is `[H*W*4]` RGBA in one buffer ([`crate::render::Frame::img`]); the
//! networks want `[3, H, W]`. [`Ctx::tensor_from_buffer`] copies a buffer region into a
//! tensor (a leaf that can track gradients); [`Ctx::rgb_from_rgba`] is the differentiable
//! layout change; [`Ctx::add_into_buffer`] adds a tensor (typically the gradient of that
//! leaf) into a buffer region, e.g. the `v_img` the rasterizer backward reads. Regions are
//! given by byte offsets, so one large buffer may hold a stack of frames bigger than a
//! storage binding: only each region must fit one.

use super::{Ctx, Tensor};
use anyhow::{ensure, Result};

impl Ctx {
    /// A copy of `shape`'s worth of f32 values of `buf` from byte `offset` (a multiple of
    /// 4), recorded after the work already submitted or recorded on this device.
    pub fn tensor_from_buffer(
        &self,
        buf: &wgpu::Buffer,
        offset: u64,
        shape: &[usize],
    ) -> Result<Tensor> {
        let t = self.empty(shape)?;
        let bytes = 4 * t.numel() as u64;
        check_region(buf, offset, bytes)?;
        if bytes > 0 {
            self.with_encoder(|e| e.copy_buffer_to_buffer(buf, offset, t.buffer(), 0, bytes));
        }
        Ok(t)
    }

    /// Equal regions of several buffers (one per rendered frame, each `shape`'s worth of f32
    /// from its byte offset) stacked along a new first axis: `[regions.len(), shape...]`.
    pub fn tensor_from_buffers(
        &self,
        regions: &[(&wgpu::Buffer, u64)],
        shape: &[usize],
    ) -> Result<Tensor> {
        let mut full = vec![regions.len()];
        full.extend_from_slice(shape);
        let t = self.empty(&full)?;
        let bytes = 4 * shape.iter().product::<usize>() as u64;
        for (buf, offset) in regions {
            check_region(buf, *offset, bytes)?;
        }
        if bytes > 0 {
            self.with_encoder(|e| {
                for (i, (buf, offset)) in regions.iter().enumerate() {
                    e.copy_buffer_to_buffer(buf, *offset, t.buffer(), i as u64 * bytes, bytes);
                }
            });
        }
        Ok(t)
    }

    /// `buf[offset..] += t` (f32, `t.numel()` values), submitted before this returns, so
    /// that work the caller submits afterwards (the rasterizer backward) sees the sum.
    pub fn add_into_buffer(&self, t: &Tensor, buf: &wgpu::Buffer, offset: u64) -> Result<()> {
        let t = self.f32_of(t)?;
        let current = self.tensor_from_buffer(buf, offset, t.shape())?;
        let sum = self.add(&current, &t)?;
        let bytes = 4 * sum.numel() as u64;
        if bytes > 0 {
            self.with_encoder(|e| e.copy_buffer_to_buffer(sum.buffer(), 0, buf, offset, bytes));
        }
        self.flush();
        Ok(())
    }

    /// `[..., H, W, 4]` RGBA → `[..., 3, H, W]` RGB (alpha dropped), differentiable.
    pub fn rgb_from_rgba(&self, rgba: &Tensor) -> Result<Tensor> {
        let r = rgba.rank();
        ensure!(
            r >= 3 && rgba.shape()[r - 1] == 4,
            "rgb_from_rgba wants [..., H, W, 4], got {:?}",
            rgba.shape()
        );
        let rgb = self.narrow(rgba, -1, 0, 3)?;
        let mut perm: Vec<usize> = (0..r - 3).collect();
        perm.extend([r - 1, r - 3, r - 2]);
        self.permute(&rgb, &perm)
    }

    /// The adjoint of [`Ctx::rgb_from_rgba`]: `[..., 3, H, W]` → `[..., H, W, 4]` with alpha
    /// 0, so that a gradient of the RGB planes adds into an RGBA image gradient
    /// ([`Ctx::add_into_buffer`]).
    pub fn rgba_from_rgb(&self, rgb: &Tensor) -> Result<Tensor> {
        let r = rgb.rank();
        ensure!(
            r >= 3 && rgb.shape()[r - 3] == 3,
            "rgba_from_rgb wants [..., 3, H, W], got {:?}",
            rgb.shape()
        );
        let mut perm: Vec<usize> = (0..r - 3).collect();
        perm.extend([r - 2, r - 1, r - 3]);
        let hwc = self.permute(rgb, &perm)?;
        let mut pads = vec![(0, 0); r];
        pads[r - 1] = (0, 1);
        self.pad(&hwc, &pads)
    }
}

fn check_region(buf: &wgpu::Buffer, offset: u64, bytes: u64) -> Result<()> {
    ensure!(
        offset.is_multiple_of(4),
        "buffer offset {offset} is not a multiple of 4 bytes"
    );
    ensure!(
        offset
            .checked_add(bytes)
            .is_some_and(|end| end <= buf.size()),
        "region of {bytes} bytes at offset {offset} runs past the end of a {}-byte buffer",
        buf.size()
    );
    Ok(())
}
