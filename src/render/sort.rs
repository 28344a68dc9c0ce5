//! TEMPORARY CPU stand-in for the GPU radix sort (replaced by the GPU implementation).
use crate::gpu::Gpu;
use wgpu::Buffer;

pub struct RadixSort;

impl RadixSort {
    pub fn new(_gpu: &Gpu) -> Self {
        RadixSort
    }

    fn flush(gpu: &Gpu, enc: &mut wgpu::CommandEncoder) {
        let e = std::mem::replace(enc, gpu.device.create_command_encoder(&Default::default()));
        gpu.queue.submit(Some(e.finish()));
    }

    pub fn sort(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        keys: &Buffer,
        values: &Buffer,
        n: u32,
        bits: u32,
    ) {
        Self::flush(gpu, enc);
        let k: Vec<u32> = gpu.read(keys, n as usize);
        let v: Vec<u32> = gpu.read(values, n as usize);
        let mask = if bits >= 32 {
            u32::MAX
        } else {
            (1 << bits) - 1
        };
        let mut idx: Vec<usize> = (0..n as usize).collect();
        idx.sort_by_key(|&i| k[i] & mask);
        let k2: Vec<u32> = idx.iter().map(|&i| k[i]).collect();
        let v2: Vec<u32> = idx.iter().map(|&i| v[i]).collect();
        if n > 0 {
            gpu.queue.write_buffer(keys, 0, bytemuck::cast_slice(&k2));
            gpu.queue.write_buffer(values, 0, bytemuck::cast_slice(&v2));
        }
    }

    pub fn exclusive_scan(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        input: &Buffer,
        output: &Buffer,
        n: u32,
    ) {
        Self::flush(gpu, enc);
        let x: Vec<u32> = gpu.read(input, n as usize);
        let mut out = Vec::with_capacity(n as usize + 1);
        let mut acc = 0u32;
        for v in x {
            out.push(acc);
            acc += v;
        }
        out.push(acc);
        gpu.queue
            .write_buffer(output, 0, bytemuck::cast_slice(&out));
    }
}
