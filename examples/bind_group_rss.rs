//! Diagnostic: process memory while a loop creates and drops (a) storage buffers, (b) bind
//! groups (each with a fresh storage and parameter buffer), (c) dispatches with one fixed bind
//! group, and (d) renders of the synthetic scene's ground truth; every round ends with a
//! submit and a wait. On Mesa lavapipe (22.3, wgpu 30.0.2) all four stay flat. (d) grew by
//! ~0.3 MB per render (85 -> 417 MiB over 1000) while the kernels read their parameters from
//! uniform buffers; valgrind's massif put that memory inside the driver, allocated with NIR's
//! ralloc on lavapipe's queue thread. Lavapipe specialises a kernel on the values of uniforms
//! that decide branches or loop bounds and keeps the variants; with the parameters in storage
//! buffers ([`gsd::gpu::Gpu::params`]) the same renders go 84 -> 104 MiB. (Without a submit,
//! `queue.write_buffer` staging memory piles up until the next submit, which once made (b)
//! look like the culprit.)
//! Run: `cargo run --release --example bind_group_rss [buffers|bind_groups|dispatch|render]`.

use gsd::gpu::Gpu;
use gsd::render::raster::{GpuSplats, Rasterizer};
use gsd::render::RenderSettings;

const PROBE: &str = "@group(0) @binding(0) var<uniform> u: vec4<u32>;
@group(0) @binding(1) var<storage, read_write> b: array<f32>;
@compute @workgroup_size(64) fn main(@builtin(global_invocation_id) g: vec3<u32>) {
    if g.x < u.x { b[g.x] = 1.0; }
}
";

fn rss_mib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmRSS"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(0)
        / 1024
}

fn main() -> anyhow::Result<()> {
    let mode = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "bind_groups".into());
    let gpu = Gpu::new(None)?;
    let probe = gpu.pipeline("probe", PROBE, "main");
    let splats = GpuSplats::upload(&gpu, &gsd::scene::synthetic::ground_truth(0))?;
    let cam = gsd::scene::synthetic::cameras()[0];
    let rast = Rasterizer::new(&gpu);
    let fixed_b = gpu.buffer("x", 80_000);
    let fixed_u = gpu.params("u", &[0u32; 4]);
    let start = rss_mib();
    let rounds = 1000;
    for i in 1..=rounds {
        match mode.as_str() {
            "buffers" => {
                for _ in 0..50 {
                    drop(gpu.buffer("x", 80_000));
                }
            }
            "bind_groups" => {
                for _ in 0..50 {
                    let b = gpu.buffer("x", 80_000);
                    let u = gpu.params("u", &[0u32; 4]);
                    drop(gpu.bind(
                        &probe,
                        &[(0, u.as_entire_binding()), (1, b.as_entire_binding())],
                    ));
                }
            }
            "dispatch" => {
                let mut enc = gpu.device.create_command_encoder(&Default::default());
                for _ in 0..50 {
                    let res = [
                        (0, fixed_u.as_entire_binding()),
                        (1, fixed_b.as_entire_binding()),
                    ];
                    gsd::gpu::dispatch(&gpu, &mut enc, &probe, &res, 4);
                }
                gpu.queue.submit([enc.finish()]);
            }
            "render" => drop(rast.forward(&gpu, &splats, &cam, &RenderSettings::default())?),
            m => anyhow::bail!("unknown mode {m:?} (buffers, bind_groups, dispatch, render)"),
        }
        // staging memory of write_buffer is released only after a submit
        gpu.queue.submit([]);
        gpu.wait();
        if i % 250 == 0 {
            eprintln!("{mode} round {i}: RSS {} MiB", rss_mib());
        }
    }
    println!(
        "{mode}: RSS {start} -> {} MiB over {rounds} rounds",
        rss_mib()
    );
    Ok(())
}
