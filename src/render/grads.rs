//! Summing per-Gaussian gradient buffers on the device (shaders/render/grads.wgsl): the GSD
//! prior's per-frame gradients and the trainer's per-objective ones both add into the step's.

use super::raster::{new_stats, Frame, GpuGrads, GpuSplats, Rasterizer};
use crate::gpu::layout::host_struct;
use crate::gpu::{dispatch, Gpu};
use wgpu::{BindingResource, Buffer};

const WGSL: &str = include_str!("../../shaders/render/grads.wgsl");

host_struct! {
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct Params {
        n: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
    }
}

/// Records `dst[..len] += src[..len]` (f32) in chunks that each fit one storage binding and
/// start on the device's offset alignment: the SH gradients of a large model exceed one
/// binding.
pub fn add_assign_chunked(
    gpu: &Gpu,
    enc: &mut wgpu::CommandEncoder,
    dst: &Buffer,
    src: &Buffer,
    len: u64,
) {
    let pipeline = gpu.pipeline("render/grads", WGSL, "add_assign");
    let align = (gpu.device.limits().min_storage_buffer_offset_alignment as u64 / 4).max(1);
    let limit = gpu.info.max_storage_binding.min(gpu.info.max_buffer_size) / 4;
    let per = (limit / align * align).clamp(align, 1 << 30);
    let mut off = 0;
    while off < len {
        let n = per.min(len - off);
        let params = gpu.params(
            "grads add",
            &Params {
                n: n as u32,
                _pad0: 0,
                _pad1: 0,
                _pad2: 0,
            },
        );
        dispatch(
            gpu,
            enc,
            &pipeline,
            &[
                (0, params.as_entire_binding()),
                (1, region(dst, off, n)),
                (2, region(src, off, n)),
            ],
            n.div_ceil(256) as u32,
        );
        off += n;
    }
}

/// Elements [first, first + n) of an f32 buffer as a binding.
fn region(buf: &Buffer, first: u64, n: u64) -> BindingResource<'_> {
    BindingResource::Buffer(wgpu::BufferBinding {
        buffer: buf,
        offset: 4 * first,
        size: std::num::NonZeroU64::new(4 * n),
    })
}

impl GpuGrads {
    /// `self += src` for every per-Gaussian parameter's gradient (the 2-D `proj2d` one is
    /// per view and left alone), submitted at once.
    pub fn add_from(&self, gpu: &Gpu, src: &GpuGrads, splats: &GpuSplats) {
        let (n, k) = (splats.n as u64, 3 * splats.coeffs() as u64);
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        for (d, s, len) in [
            (&self.means, &src.means, 3 * n),
            (&self.log_scales, &src.log_scales, 3 * n),
            (&self.quats, &src.quats, 4 * n),
            (&self.opacities, &src.opacities, n),
            (&self.sh, &src.sh, k * n),
        ] {
            add_assign_chunked(gpu, &mut enc, d, s, len);
        }
        gpu.queue.submit(Some(enc.finish()));
    }
}

/// Parameter gradients of renders beyond the train view (a shifted view, trajectory frames):
/// each such frame's backward writes these scratch buffers, which are then added into the
/// step's gradients, and its own statistics buffer keeps the frame out of 3DGS's
/// densification statistics. Sized for one model; [`ScratchGrads::for_splats`] remakes it
/// when densification or the SH degree changed the sizes.
pub struct ScratchGrads {
    grads: GpuGrads,
    stats: Buffer,
    n: u32,
    coeffs: u32,
}

impl ScratchGrads {
    /// The buffers in `slot`, made anew when the model's size changed.
    pub fn for_splats<'a>(
        slot: &'a mut Option<ScratchGrads>,
        gpu: &Gpu,
        splats: &GpuSplats,
    ) -> &'a ScratchGrads {
        if slot
            .as_ref()
            .is_none_or(|s| s.n != splats.n || s.coeffs != splats.coeffs())
        {
            *slot = Some(ScratchGrads {
                grads: GpuGrads::new(gpu, splats),
                stats: new_stats(gpu, splats.n),
                n: splats.n,
                coeffs: splats.coeffs(),
            });
        }
        slot.as_ref().expect("just made")
    }

    /// `into += ∂/∂params` of `frame`'s image and depth gradients `v_img`, `v_depth`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_into(
        &self,
        gpu: &Gpu,
        rast: &Rasterizer,
        splats: &GpuSplats,
        frame: &Frame,
        v_img: &Buffer,
        v_depth: &Buffer,
        into: &GpuGrads,
    ) {
        rast.backward(gpu, splats, frame, v_img, v_depth, &self.grads, &self.stats);
        into.add_from(gpu, &self.grads, splats);
    }
}
