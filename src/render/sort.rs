//! GPU radix sort and prefix sum.
//!
//! Both are portable WGSL (workgroup memory and barriers only, no subgroups) and are recorded
//! into the caller's command encoder without any CPU synchronisation.
//!
//! * [`RadixSort`]: stable LSD radix sort of `(u32 key, u32 value)` pairs by the low `bits`
//!   bits of the key. Per digit: block histograms, one exclusive scan of them, stable scatter
//!   (3 to 5 dispatches). GPUs get 4-bit digits in 256-thread workgroups; CPU adapters (lavapipe)
//!   8-bit digits in 32-thread workgroups, which halves the passes there.
//! * [`Scan`] / [`exclusive_scan`]: exclusive prefix sum of `u32`s, reduce-then-scan over
//!   blocks of `256 * items` elements (4096 on GPUs, 16384 on CPU adapters), recursing on the
//!   block totals: 3 dispatches per level, two levels cover 16M (GPU) or 268M (CPU) elements.
//!
//! Buffers passed in must have `STORAGE | COPY_SRC | COPY_DST` usage (what
//! [`crate::gpu::Gpu::buffer`] gives) and be bindable whole: at most
//! `gpu.info.max_storage_binding` bytes.

use crate::gpu::Gpu;
use std::sync::Mutex;

/// Dispatch with the resources bound at bindings 0, 1, 2, … in order.
fn dispatch(
    gpu: &Gpu,
    enc: &mut wgpu::CommandEncoder,
    pipeline: &wgpu::ComputePipeline,
    resources: &[wgpu::BindingResource<'_>],
    groups: u32,
) {
    let numbered: Vec<(u32, wgpu::BindingResource<'_>)> = resources
        .iter()
        .cloned()
        .enumerate()
        .map(|(i, r)| (i as u32, r))
        .collect();
    crate::gpu::dispatch(gpu, enc, pipeline, &numbered, groups);
}

const SOURCE: &str = include_str!("../../shaders/render/sort.wgsl");
const SHADER: &str = "render/sort.wgsl";

/// Threads per workgroup (`WG` in the shader): scan and 4-bit sort kernels.
const WG: u32 = 256;
/// Threads per workgroup of the 8-bit sort kernels (`WG8`).
const WG8: u32 = 32;
/// Items per thread on CPU adapters: scan, and 8-bit sort. Measured on lavapipe (2 cores):
/// big blocks amortise the per-workgroup scans and barriers.
const CPU_SCAN_ITEMS: u32 = 64;
const CPU_SORT8_ITEMS: u32 = 512;
/// Items per thread on GPUs (not timed on one): scan, and 4-bit sort.
const GPU_SCAN_ITEMS: u32 = 16;
const GPU_SORT4_ITEMS: u32 = 8;

/// The `u32` parameters of one dispatch ([`Gpu::params`]).
fn params<const N: usize>(gpu: &Gpu, p: [u32; N]) -> wgpu::Buffer {
    gpu.params("sort params", &p)
}

/// Returns `slot`, replaced by a fresh buffer of `words` u32s if it is missing or smaller.
fn ensure<'a>(
    gpu: &Gpu,
    slot: &'a mut Option<wgpu::Buffer>,
    label: &str,
    words: u64,
) -> &'a wgpu::Buffer {
    let bytes = words.max(1) * 4;
    if slot.as_ref().is_none_or(|b| b.size() < bytes) {
        *slot = Some(gpu.buffer(label, bytes));
    }
    slot.as_ref().expect("just set")
}

/// Exclusive prefix sum with cached scratch buffers (one pair per recursion level).
///
/// Scratch is reused across calls, which is safe because every use fully rewrites it before
/// reading and commands execute in queue order.
#[derive(Default)]
pub struct Scan {
    /// Per level: block totals and their exclusive scan.
    levels: Mutex<Vec<(Option<wgpu::Buffer>, Option<wgpu::Buffer>)>>,
    /// Items per thread; `None` picks by adapter type at each call.
    items: Option<u32>,
}

impl Scan {
    pub fn new() -> Self {
        Self::default()
    }

    /// A scan whose workgroups handle `items` (>= 1) contiguous elements per thread, i.e.
    /// blocks of `256 * items`. Results do not depend on it; for tuning and tests.
    pub fn with_items_per_thread(items: u32) -> Self {
        assert!(items >= 1, "items per thread must be positive");
        Scan {
            items: Some(items),
            ..Self::default()
        }
    }

    /// Records `output[i] = input[0] + .. + input[i-1]` for `i` in `0..=n` (so `output[n]` is
    /// the total; sums wrap modulo 2^32). `output` needs `n + 1` entries; `input` and `output`
    /// must be different buffers.
    pub fn scan(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        input: &wgpu::Buffer,
        output: &wgpu::Buffer,
        n: u32,
    ) {
        let mut levels = self.levels.lock().unwrap();
        let level = Level::new(n, self.items.unwrap_or_else(|| scan_items(gpu)));
        record_scan(gpu, enc, &mut levels, 0, input, output, level);
    }
}

/// The size of one scan level: `n` elements in `nblocks` blocks of `WG * items`.
#[derive(Clone, Copy)]
struct Level {
    n: u32,
    nblocks: u32,
    items: u32,
}

impl Level {
    fn new(n: u32, items: u32) -> Self {
        Level {
            n,
            nblocks: n.div_ceil(WG * items),
            items,
        }
    }
}

/// Items per thread in the scan: long runs on CPU adapters (see [`default_shape`]).
fn scan_items(gpu: &Gpu) -> u32 {
    if is_cpu(gpu) {
        CPU_SCAN_ITEMS
    } else {
        GPU_SCAN_ITEMS
    }
}

fn record_scan(
    gpu: &Gpu,
    enc: &mut wgpu::CommandEncoder,
    levels: &mut Vec<(Option<wgpu::Buffer>, Option<wgpu::Buffer>)>,
    depth: usize,
    input: &wgpu::Buffer,
    output: &wgpu::Buffer,
    level: Level,
) {
    if level.n == 0 {
        enc.clear_buffer(output, 0, Some(4));
        return;
    }
    if level.nblocks == 1 {
        scan_block(gpu, enc, input, None, output, level);
        return;
    }
    if levels.len() <= depth {
        levels.resize_with(depth + 1, Default::default);
    }
    let nblocks = level.nblocks;
    let (partials, scanned) = {
        let (p, s) = &mut levels[depth];
        let p = ensure(gpu, p, "scan partials", nblocks as u64).clone();
        let s = ensure(gpu, s, "scan offsets", nblocks as u64 + 1).clone();
        (p, s)
    };
    let pipeline = gpu.pipeline(SHADER, SOURCE, "scan_reduce");
    let p = params(gpu, [level.n, nblocks, 0, level.items]);
    dispatch(
        gpu,
        enc,
        &pipeline,
        &[
            p.as_entire_binding(),
            input.as_entire_binding(),
            partials.as_entire_binding(),
        ],
        nblocks,
    );
    let next = Level::new(nblocks, level.items);
    record_scan(gpu, enc, levels, depth + 1, &partials, &scanned, next);
    scan_block(gpu, enc, input, Some(&scanned), output, level);
}

fn scan_block(
    gpu: &Gpu,
    enc: &mut wgpu::CommandEncoder,
    input: &wgpu::Buffer,
    offsets: Option<&wgpu::Buffer>,
    output: &wgpu::Buffer,
    level: Level,
) {
    let pipeline = gpu.pipeline(SHADER, SOURCE, "scan_block");
    let has_offsets = offsets.is_some() as u32;
    let p = params(gpu, [level.n, level.nblocks, has_offsets, level.items]);
    // Without offsets (a single block) the input is bound in their place, unread.
    let offsets = offsets.unwrap_or(input);
    dispatch(
        gpu,
        enc,
        &pipeline,
        &[
            p.as_entire_binding(),
            input.as_entire_binding(),
            offsets.as_entire_binding(),
            output.as_entire_binding(),
        ],
        level.nblocks,
    );
}

/// Records an exclusive prefix sum of `n` u32s: `output[i] = sum(input[..i])` for `i` in
/// `0..=n`, so `output` needs `n + 1` entries and `output[n]` is the total.
///
/// Allocates its scratch per call; keep a [`Scan`] to reuse it.
pub fn exclusive_scan(
    gpu: &Gpu,
    enc: &mut wgpu::CommandEncoder,
    input: &wgpu::Buffer,
    output: &wgpu::Buffer,
    n: u32,
) {
    Scan::new().scan(gpu, enc, input, output, n);
}

/// Block shape for `RadixSort::new`. CPU adapters (lavapipe) run a workgroup as one thread:
/// they get 8-bit digits (half the passes) with small, long-running workgroups, which would
/// starve a GPU. GPUs get 4-bit digits, 256 threads and short per-thread runs (the runs are
/// read uncoalesced). Timed on lavapipe only.
fn default_shape(gpu: &Gpu) -> (u32, u32) {
    if is_cpu(gpu) {
        (8, CPU_SORT8_ITEMS)
    } else {
        (4, GPU_SORT4_ITEMS)
    }
}

fn is_cpu(gpu: &Gpu) -> bool {
    gpu.info.device_type == "Cpu"
}

/// Ping-pong partners for the keys and values, the block histograms and their scan.
#[derive(Default)]
struct SortScratch {
    keys: Option<wgpu::Buffer>,
    values: Option<wgpu::Buffer>,
    hist: Option<wgpu::Buffer>,
    prefix: Option<wgpu::Buffer>,
    offsets: Option<wgpu::Buffer>,
}

/// Stable LSD radix sort of `(u32, u32)` key/value pairs. Scratch buffers grow on demand and
/// are kept between calls.
pub struct RadixSort {
    scratch: Mutex<SortScratch>,
    scan: Scan,
    digit_bits: u32,
    items: u32,
}

impl RadixSort {
    /// A sorter with the digit width and block size suited to the adapter; compiles the
    /// kernels up front so the first `sort` does not stall on shader compilation.
    pub fn new(gpu: &Gpu) -> Self {
        let (digit_bits, items) = default_shape(gpu);
        Self::with_shape(gpu, digit_bits, items)
    }

    /// A sorter with `digit_bits`-bit digits (4: 256-thread workgroups, items in 1..=255;
    /// 8: 32-thread workgroups, items in 1..=2047) and `items` contiguous pairs per thread.
    /// Results do not depend on the shape; for tuning and tests.
    pub fn with_shape(gpu: &Gpu, digit_bits: u32, items: u32) -> Self {
        // Packed 16-bit counters: a block must hold fewer than 65536 items.
        let max_items = match digit_bits {
            4 => 255,
            8 => 2047,
            _ => panic!("digit_bits must be 4 or 8, not {digit_bits}"),
        };
        assert!(
            (1..=max_items).contains(&items),
            "items per thread {items} not in 1..={max_items}"
        );
        let s = RadixSort {
            scratch: Mutex::new(SortScratch::default()),
            scan: Scan::new(),
            digit_bits,
            items,
        };
        for entry in [
            s.entry("hist"),
            s.entry("scatter"),
            "scan_reduce",
            "scan_block",
        ] {
            gpu.pipeline(SHADER, SOURCE, entry);
        }
        s
    }

    fn entry(&self, kernel: &str) -> &'static str {
        match (self.digit_bits, kernel) {
            (4, "hist") => "sort_hist",
            (4, _) => "sort_scatter",
            (_, "hist") => "sort8_hist",
            _ => "sort8_scatter",
        }
    }

    /// Threads per workgroup of the sort kernels.
    fn wg(&self) -> u32 {
        if self.digit_bits == 4 {
            WG
        } else {
            WG8
        }
    }

    /// Records a stable sort of the first `n` pairs of `keys`/`values` by `key & (2^bits - 1)`;
    /// equal (masked) keys keep their input order and the keys are written back unmasked.
    /// The result is left in `keys`/`values`. `bits` is clamped to 1..=32 and costs
    /// `ceil(bits / digit_bits)` passes; with an odd count the result is copied back from
    /// scratch. Scratch: 8 bytes per pair, plus per-thread prefix counts (32 bytes per thread
    /// with 4-bit digits, 512 with 8-bit: 4 and 1 bytes per pair with the default shapes) and
    /// small histograms.
    pub fn sort(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        keys: &wgpu::Buffer,
        values: &wgpu::Buffer,
        n: u32,
        bits: u32,
    ) {
        if n <= 1 {
            return;
        }
        let bits = bits.clamp(1, 32);
        let nblocks = n.div_ceil(self.wg() * self.items);
        let hist_len = nblocks << self.digit_bits;
        // Per-thread packed prefix counts, kept from hist to scatter: 2^digit_bits / 2 words.
        let prefix_len = nblocks as u64 * (self.wg() << (self.digit_bits - 1)) as u64;
        let (k2, v2, hist, prefix, offsets) = {
            let mut s = self.scratch.lock().unwrap();
            (
                ensure(gpu, &mut s.keys, "sort keys", n as u64).clone(),
                ensure(gpu, &mut s.values, "sort values", n as u64).clone(),
                ensure(gpu, &mut s.hist, "sort hist", hist_len as u64).clone(),
                ensure(gpu, &mut s.prefix, "sort prefix", prefix_len).clone(),
                ensure(gpu, &mut s.offsets, "sort offsets", hist_len as u64 + 1).clone(),
            )
        };
        let passes = bits.div_ceil(self.digit_bits);
        for pass in 0..passes {
            let shift = pass * self.digit_bits;
            let width = (bits - shift).min(self.digit_bits);
            let mask = (1 << width) - 1;
            let p = params(gpu, [n, nblocks, shift, mask, self.items, 0, 0, 0]);
            let (src, dst) = if pass % 2 == 0 {
                ((keys, values), (&k2, &v2))
            } else {
                ((&k2, &v2), (keys, values))
            };
            self.histogram(gpu, enc, &p, src.0, (&hist, &prefix), nblocks);
            self.scan.scan(gpu, enc, &hist, &offsets, hist_len);
            self.scatter(gpu, enc, &p, src, (&offsets, &prefix), dst, nblocks);
        }
        if passes % 2 == 1 {
            let bytes = n as u64 * 4;
            enc.copy_buffer_to_buffer(&k2, 0, keys, 0, bytes);
            enc.copy_buffer_to_buffer(&v2, 0, values, 0, bytes);
        }
    }

    fn histogram(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        p: &wgpu::Buffer,
        keys: &wgpu::Buffer,
        (hist, prefix): (&wgpu::Buffer, &wgpu::Buffer),
        nblocks: u32,
    ) {
        let pipeline = gpu.pipeline(SHADER, SOURCE, self.entry("hist"));
        let bind = [
            p.as_entire_binding(),
            keys.as_entire_binding(),
            hist.as_entire_binding(),
            prefix.as_entire_binding(),
        ];
        dispatch(gpu, enc, &pipeline, &bind, nblocks);
    }

    #[allow(clippy::too_many_arguments)]
    fn scatter(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        p: &wgpu::Buffer,
        src: (&wgpu::Buffer, &wgpu::Buffer),
        (offsets, prefix): (&wgpu::Buffer, &wgpu::Buffer),
        dst: (&wgpu::Buffer, &wgpu::Buffer),
        nblocks: u32,
    ) {
        let pipeline = gpu.pipeline(SHADER, SOURCE, self.entry("scatter"));
        let bind = [
            p.as_entire_binding(),
            src.0.as_entire_binding(),
            offsets.as_entire_binding(),
            prefix.as_entire_binding(),
            src.1.as_entire_binding(),
            dst.0.as_entire_binding(),
            dst.1.as_entire_binding(),
        ];
        dispatch(gpu, enc, &pipeline, &bind, nblocks);
    }
}
