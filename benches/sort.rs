//! Radix sort and scan timings: median of repeated runs after a warm-up, one line per case.
//! `cargo bench --bench sort` (GSD_ADAPTER picks the adapter).

use gsd::gpu::Gpu;
use gsd::render::sort::{RadixSort, Scan};
use std::time::Instant;

const RUNS: usize = 11;

fn random(n: usize, seed: u64) -> Vec<u32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 32) as u32
        })
        .collect()
}

/// Median and minimum wall time and mean process CPU time in ms of `record` + submit + wait,
/// after one untimed warm-up. The minimum and CPU time are there because a CPU adapter shares
/// its cores with whatever else runs on the machine.
fn time_ms(gpu: &Gpu, mut record: impl FnMut(&mut wgpu::CommandEncoder)) -> String {
    let mut times = Vec::with_capacity(RUNS);
    let mut cpu = 0.0;
    for i in 0..=RUNS {
        let t = Instant::now();
        let c = cpu_ms();
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        record(&mut enc);
        gpu.queue.submit(Some(enc.finish()));
        gpu.wait();
        if i > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
            cpu += cpu_ms() - c;
        }
    }
    times.sort_by(f64::total_cmp);
    format!(
        "ms={:.2} min_ms={:.2} cpu_ms={:.2}",
        times[RUNS / 2],
        times[0],
        cpu / RUNS as f64
    )
}

/// CPU time of all threads of this process in ms (for CPU adapters on a shared machine).
fn cpu_ms() -> f64 {
    let mut ns = 0u64;
    for t in std::fs::read_dir("/proc/self/task")
        .into_iter()
        .flatten()
        .flatten()
    {
        if let Ok(s) = std::fs::read_to_string(t.path().join("schedstat")) {
            ns += s
                .split_whitespace()
                .next()
                .and_then(|x| x.parse().ok())
                .unwrap_or(0);
        }
    }
    ns as f64 * 1e-6
}

fn main() {
    let gpu = Gpu::new(None).expect("open a GPU adapter");
    eprintln!("{}", gpu.info.name);
    // GSD_SORT_SHAPE=digit_bits:items (e.g. 4:64) overrides the adapter's default for tuning.
    let sorter = match std::env::var("GSD_SORT_SHAPE") {
        Ok(shape) => {
            let (d, i) = shape
                .split_once(':')
                .expect("GSD_SORT_SHAPE=digit_bits:items");
            let parse = |x: &str| x.parse().expect("GSD_SORT_SHAPE: integers");
            RadixSort::with_shape(&gpu, parse(d), parse(i))
        }
        Err(_) => RadixSort::new(&gpu),
    };
    let scan = Scan::new();
    for &n in &[100_000usize, 1_000_000, 4_000_000] {
        let keys = random(n, n as u64);
        let kb = gpu.buffer_from("keys", &keys);
        let vb = gpu.buffer_from("values", &keys);
        for &bits in &[16u32, 32] {
            // Sorting already-sorted data costs the same as random data for an LSD sort, so
            // the buffers need no refill between runs.
            let t = time_ms(&gpu, |enc| sorter.sort(&gpu, enc, &kb, &vb, n as u32, bits));
            println!("sort n={n} bits={bits} {t}");
        }
        let small: Vec<u32> = keys.iter().map(|k| k & 0xff).collect();
        let ib = gpu.buffer_from("scan in", &small);
        let ob = gpu.buffer("scan out", (n as u64 + 1) * 4);
        let t = time_ms(&gpu, |enc| scan.scan(&gpu, enc, &ib, &ob, n as u32));
        println!("scan n={n} {t}");
    }
}
