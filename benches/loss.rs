//! Fused L1 + SSIM loss forward+backward timing: `cargo bench --bench loss`.
//! Prints one line per size: `loss size=WxH ms=<median of 15 runs after 3 warm-ups>`.

use gsd::gpu::Gpu;
use gsd::loss::{LossOutput, PhotometricLoss, DEFAULT_LAMBDA};
use std::time::Instant;

fn image(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1664525).wrapping_add(1013904223);
            (s >> 8) as f32 / (1u32 << 24) as f32
        })
        .collect()
}

fn bench(gpu: &Gpu, loss: &PhotometricLoss, w: u32, h: u32) {
    let px = (w * h) as usize;
    let pred = gpu.buffer_from("pred", &image(4 * px, 1));
    let target = gpu.buffer_from("target", &image(3 * px, 2));
    let out = LossOutput::new(gpu, w, h);
    let run = || {
        let t = Instant::now();
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        loss.forward_backward_into(gpu, &mut enc, &pred, &target, DEFAULT_LAMBDA, &out)
            .expect("loss");
        gpu.queue.submit(Some(enc.finish()));
        gpu.wait();
        t.elapsed().as_secs_f64() * 1e3
    };
    for _ in 0..3 {
        run();
    }
    let mut ms: Vec<f64> = (0..15).map(|_| run()).collect();
    ms.sort_by(f64::total_cmp);
    println!("loss size={w}x{h} ms={:.3}", ms[ms.len() / 2]);
}

fn main() {
    let gpu = Gpu::new(None).expect("a wgpu adapter");
    eprintln!("adapter: {}", gpu.info.name);
    let loss = PhotometricLoss::new(&gpu);
    for (w, h) in [(504, 378), (1008, 756)] {
        bench(&gpu, &loss, w, h);
    }
}
