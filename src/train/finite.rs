//! The divergence guard: after each optimiser step, one pass over the loss, every gradient and
//! every parameter on the GPU (`shaders/train/finite.wgsl`) records the first non-finite
//! element of each tensor; the trainer reads back those few words and stops the run at the
//! first step with one, naming the tensor. Nothing of a diverged step reaches a checkpoint.
//! One pass over buffers the step touches anyway and a readback of a few words, so it stays
//! on in every run (benches/train.rs with GSD_BENCH_CKPT measures its share of a step).

use crate::gpu::layout::host_struct;
use crate::gpu::{dispatch, Gpu};
use crate::render::raster::{GpuGrads, GpuSplats};
use wgpu::Buffer;

const WGSL: &str = include_str!("../../shaders/train/finite.wgsl");
const SHADER: &str = "train/finite";

/// The tensors checked, in the order a divergence is reported: a bad loss makes bad gradients,
/// which make bad parameters, so the first bad one in this order is the closest to the cause.
pub const TENSORS: [&str; 11] = [
    "loss",
    "gradient of means",
    "gradient of log_scales",
    "gradient of quats",
    "gradient of opacities",
    "gradient of sh",
    "means",
    "log_scales",
    "quats",
    "opacities",
    "sh",
];

host_struct! {
    #[repr(C)]
    #[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct Check {
        n: u32,
        base: u32,
        slot: u32,
        _pad: u32,
    }
}

/// A tensor with a non-finite element: its name (one of [`TENSORS`]) and the first bad index.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NonFinite {
    pub tensor: &'static str,
    pub index: u32,
}

pub struct FiniteGuard {
    pipeline: wgpu::ComputePipeline,
    /// `[TENSORS.len()]` u32: first bad index per tensor, u32::MAX = none.
    first_bad: Buffer,
}

impl FiniteGuard {
    pub fn new(gpu: &Gpu) -> FiniteGuard {
        FiniteGuard {
            pipeline: gpu.pipeline(SHADER, WGSL, "first_nonfinite"),
            first_bad: gpu.buffer_from("first_nonfinite", &[u32::MAX; TENSORS.len()]),
        }
    }

    /// Records the checks of `tensors` (slot, buffer, element count) into `enc`.
    pub fn record(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        tensors: &[(usize, &Buffer, u64)],
    ) {
        // chunks that fit the storage-binding limit, starting on 256-byte boundaries
        let limit = gpu.info.max_storage_binding.min(gpu.info.max_buffer_size) / 4;
        let chunk = (limit / 64).max(1) * 64;
        for &(slot, buffer, len) in tensors {
            let mut start = 0u64;
            while start < len {
                let n = chunk.min(len - start);
                let p = Check {
                    n: n as u32,
                    base: start as u32,
                    slot: slot as u32,
                    _pad: 0,
                };
                let params = gpu.params("finite", &p);
                let part = wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer,
                    offset: 4 * start,
                    size: std::num::NonZeroU64::new(4 * n),
                });
                let bindings = [
                    (0, params.as_entire_binding()),
                    (1, part),
                    (2, self.first_bad.as_entire_binding()),
                ];
                dispatch(
                    gpu,
                    enc,
                    &self.pipeline,
                    &bindings,
                    (n as u32).div_ceil(256),
                );
                start += n;
            }
        }
    }

    /// Records the checks of the step's loss (`[3]`: total, L1, SSIM), gradients and
    /// parameters.
    pub fn record_step(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        loss: &Buffer,
        grads: &GpuGrads,
        splats: &GpuSplats,
    ) {
        let n = splats.n as u64;
        let k = 3 * splats.coeffs() as u64;
        let rows = [3, 3, 4, 1, k];
        let g = [
            &grads.means,
            &grads.log_scales,
            &grads.quats,
            &grads.opacities,
            &grads.sh,
        ];
        let p = [
            &splats.means,
            &splats.log_scales,
            &splats.quats,
            &splats.opacities,
            &splats.sh,
        ];
        let mut t: Vec<(usize, &Buffer, u64)> = vec![(0, loss, 3)];
        t.extend((0..5).map(|i| (1 + i, g[i], rows[i] * n)));
        t.extend((0..5).map(|i| (6 + i, p[i], rows[i] * n)));
        self.record(gpu, enc, &t);
    }

    /// The first tensor (in [`TENSORS`] order) with a non-finite element since the guard was
    /// made (blocking: waits for the recorded checks).
    pub fn first_bad(&self, gpu: &Gpu) -> Option<NonFinite> {
        let v: Vec<u32> = gpu.read(&self.first_bad, TENSORS.len());
        v.iter().position(|&i| i != u32::MAX).map(|slot| NonFinite {
            tensor: TENSORS[slot],
            index: v[slot],
        })
    }
}

/// The WGSL source of the guard, for validation.
pub fn shader_source() -> (&'static str, &'static str) {
    (SHADER, WGSL)
}
