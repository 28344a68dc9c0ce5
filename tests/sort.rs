//! GPU radix sort and exclusive scan against CPU references (runs on lavapipe without a GPU).

mod common;

use common::gpu;
use gsd::render::sort::{exclusive_scan, RadixSort, Scan};

/// xorshift64*: deterministic test data without a dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 32) as u32
    }
}

/// Random keys whose low `bits` bits take only `distinct` values (to force many ties), with
/// random high bits above `bits` that the sort must ignore.
fn keys(rng: &mut Rng, n: usize, bits: u32, distinct: u32) -> Vec<u32> {
    let mask = if bits == 32 {
        u32::MAX
    } else {
        (1 << bits) - 1
    };
    (0..n)
        .map(|_| {
            let low = (rng.next() % distinct) & mask;
            // Spread the few distinct values over the whole digit range.
            let low = low.wrapping_mul(0x9e37_79b9) & mask;
            (rng.next() & !mask) | low
        })
        .collect()
}

fn gpu_sort(sorter: &RadixSort, keys: &[u32], values: &[u32], bits: u32) -> (Vec<u32>, Vec<u32>) {
    let gpu = &gpu();
    let kb = gpu.buffer_from("keys", keys);
    let vb = gpu.buffer_from("values", values);
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    sorter.sort(gpu, &mut enc, &kb, &vb, keys.len() as u32, bits);
    gpu.queue.submit(Some(enc.finish()));
    (gpu.read(&kb, keys.len()), gpu.read(&vb, values.len()))
}

fn check_sort(sorter: &RadixSort, n: usize, bits: u32, distinct: u32, seed: u64) {
    let mut rng = Rng(seed);
    let k = keys(&mut rng, n, bits, distinct);
    let v: Vec<u32> = (0..n as u32).map(|i| i.wrapping_mul(7919)).collect();
    let (gk, gv) = gpu_sort(sorter, &k, &v, bits);
    let mask = if bits == 32 {
        u32::MAX
    } else {
        (1u32 << bits) - 1
    };
    let mut pairs: Vec<(u32, u32)> = k.into_iter().zip(v).collect();
    pairs.sort_by_key(|p| p.0 & mask);
    let (ck, cv): (Vec<u32>, Vec<u32>) = pairs.into_iter().unzip();
    let first_bad = ck.iter().zip(&gk).position(|(a, b)| a != b);
    assert!(
        first_bad.is_none(),
        "keys differ (n={n} bits={bits}) at {first_bad:?}"
    );
    let first_bad = cv.iter().zip(&gv).position(|(a, b)| a != b);
    assert!(
        first_bad.is_none(),
        "values differ, unstable? (n={n} bits={bits}) at {first_bad:?}"
    );
}

#[test]
fn sort_small_and_odd_sizes() {
    let sorter = RadixSort::new(&gpu());
    for &n in &[0usize, 1, 2, 7, 255, 256, 1000, 2048, 2049, 65537] {
        for &bits in &[1u32, 4, 13, 32] {
            check_sort(&sorter, n, bits, 50, n as u64 * 31 + bits as u64 + 1);
        }
    }
}

#[test]
fn sort_large_with_duplicates() {
    let sorter = RadixSort::new(&gpu());
    // Few distinct keys (heavy ties) and nearly unique keys; even and odd pass counts.
    check_sort(&sorter, 1_000_000, 13, 300, 7);
    check_sort(&sorter, 1_000_000, 32, u32::MAX, 8);
    check_sort(&sorter, 2_000_000, 20, 1000, 9);
}

#[test]
fn sort_block_size_does_not_change_results() {
    // (4, 8) is what GPUs get from `RadixSort::new`; the rest are extremes.
    for (digit_bits, items) in [(4u32, 1u32), (4, 8), (4, 255), (8, 1), (8, 100), (8, 2047)] {
        let sorter = RadixSort::with_shape(&gpu(), digit_bits, items);
        // One item per thread means tiny blocks and a huge histogram: keep n small there.
        let sizes: &[usize] = if items == 1 {
            &[300, 65537]
        } else {
            &[300, 65537, 200_000]
        };
        for &n in sizes {
            let seed = n as u64 + items as u64 * 7 + digit_bits as u64;
            check_sort(&sorter, n, 13, 40, seed);
            check_sort(&sorter, n, 32, u32::MAX, seed + 1);
            check_sort(&sorter, n, 8, 200, seed + 2);
        }
    }
}

#[test]
fn sort_reuses_and_grows_scratch() {
    let sorter = RadixSort::new(&gpu());
    for (i, &n) in [1000usize, 70_000, 500, 300_000].iter().enumerate() {
        check_sort(&sorter, n, 24, 5000, 100 + i as u64);
    }
}

#[test]
fn sort_twice_in_one_encoder() {
    // Scratch is shared by both sorts recorded into the same command buffer.
    let gpu = &gpu();
    let sorter = RadixSort::new(gpu);
    let mut rng = Rng(42);
    let a = keys(&mut rng, 10_000, 16, 100);
    let b = keys(&mut rng, 30_000, 16, 100);
    let (ka, va) = (gpu.buffer_from("ka", &a), gpu.buffer_from("va", &a));
    let (kb, vb) = (gpu.buffer_from("kb", &b), gpu.buffer_from("vb", &b));
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    sorter.sort(gpu, &mut enc, &ka, &va, a.len() as u32, 16);
    sorter.sort(gpu, &mut enc, &kb, &vb, b.len() as u32, 16);
    gpu.queue.submit(Some(enc.finish()));
    for (src, buf) in [(a, ka), (b, kb)] {
        let mut want = src.clone();
        want.sort_by_key(|k| k & 0xffff);
        assert_eq!(gpu.read::<u32>(&buf, src.len()), want);
    }
}

fn check_scan(scan: Option<&Scan>, n: usize, seed: u64) {
    let gpu = &gpu();
    let mut rng = Rng(seed);
    // Values up to 1000 keep the totals for 3M elements below 2^32.
    let input: Vec<u32> = (0..n).map(|_| rng.next() % 1000).collect();
    let ib = gpu.buffer_from("scan in", &input);
    let ob = gpu.buffer("scan out", (n as u64 + 1) * 4);
    // Garbage in the output must be overwritten, including output[0] for n == 0.
    gpu.queue
        .write_buffer(&ob, 0, bytemuck::cast_slice(&vec![0xdead_beefu32; n + 1]));
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    match scan {
        Some(s) => s.scan(gpu, &mut enc, &ib, &ob, n as u32),
        None => exclusive_scan(gpu, &mut enc, &ib, &ob, n as u32),
    }
    gpu.queue.submit(Some(enc.finish()));
    let got: Vec<u32> = gpu.read(&ob, n + 1);
    let mut want = Vec::with_capacity(n + 1);
    let mut acc = 0u32;
    for &x in &input {
        want.push(acc);
        acc = acc.wrapping_add(x);
    }
    want.push(acc);
    let first_bad = want.iter().zip(&got).position(|(a, b)| a != b);
    assert!(first_bad.is_none(), "scan n={n} differs at {first_bad:?}");
}

#[test]
fn scan_matches_cpu() {
    for &n in &[
        0usize, 1, 2, 255, 1025, 4095, 4096, 4097, 100_001, 3_000_000,
    ] {
        check_scan(None, n, n as u64 + 3);
    }
}

#[test]
fn scan_block_size_does_not_change_results() {
    // 16 is what GPUs get; 1 (blocks of 256) makes 3M elements recurse three levels deep.
    for items in [1u32, 3, 16, 100] {
        let scan = Scan::with_items_per_thread(items);
        for &n in &[1usize, 256, 257, 65_536, 65_537, 3_000_000] {
            check_scan(Some(&scan), n, n as u64 * 5 + items as u64);
        }
    }
}

#[test]
fn scan_over_2d_grid() {
    // Blocks of 256: 17M elements need more than 65535 workgroups, so the dispatch is split
    // into a 2-D grid (lavapipe's per-dimension limit is 65535).
    let scan = Scan::with_items_per_thread(1);
    check_scan(Some(&scan), 17_000_000, 99);
}

#[test]
fn scan_struct_reuses_scratch() {
    let scan = Scan::new();
    // Beyond 4096^2 elements the scan recurses twice.
    for &n in &[5000usize, 17_000_000, 9000, 70_000] {
        check_scan(Some(&scan), n, n as u64 + 11);
    }
}
