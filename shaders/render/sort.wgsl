// Portable stable LSD radix sort (4-bit or 8-bit digits) and exclusive prefix sum.
//
// No subgroup operations: only workgroup memory and barriers. Barriers are costly on CPU
// drivers (lavapipe runs a workgroup as one thread and switches between invocation batches at
// every barrier), so each thread processes a contiguous run of items serially and the
// workgroup-wide scans use a fixed three-barrier scheme (serial rows of CHUNK threads, then a
// serial scan of the row totals) instead of a log-step tree.
//
// The linear workgroup id is `wid.x + wid.y * nwg.x` because the host splits large dispatches
// into a 2-D grid. Workgroups beyond the last block still run (the grid may overshoot) and take
// part in the barriers, but their item ranges are empty and they write nothing.
//
// Keep WG and WG8 in sync with src/render/sort.rs. Items per thread are uniform parameters, so
// one compiled shader serves every block shape the host picks.

const WG: u32 = 256u;
// WG == CHUNK * CHUNK: the workgroup scans split the threads into CHUNK rows of CHUNK.
const CHUNK: u32 = 16u;
// The 16 digit counters of a thread are packed as 16-bit halves of 8 words. A sort block holds
// WG * items < 65536 items (the host keeps items <= 255), so no half overflows even in
// workgroup-wide sums.
const WORDS: u32 = 8u;

struct SortParams {
    n: u32,
    nblocks: u32,
    shift: u32,
    mask: u32,
    // Items per thread; a workgroup sorts a block of WG * items.
    items: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

struct ScanParams {
    n: u32,
    nblocks: u32,
    // 1 when `scan_offsets` holds the exclusive scan of the per-block totals.
    has_offsets: u32,
    // Items per thread; a workgroup scans a block of WG * items.
    items: u32,
}

// ---- bindings (each entry point uses a contiguous range starting at 0) ----

@group(0) @binding(0) var<storage, read> sp: SortParams;
@group(0) @binding(1) var<storage, read> keys_in: array<u32>;
// sort_hist
@group(0) @binding(2) var<storage, read_write> hist_out: array<u32>;
@group(0) @binding(3) var<storage, read_write> prefix_out: array<u32>;
// sort_scatter
@group(0) @binding(2) var<storage, read> digit_offsets: array<u32>;
@group(0) @binding(3) var<storage, read> prefix_in: array<u32>;
@group(0) @binding(4) var<storage, read> vals_in: array<u32>;
@group(0) @binding(5) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(6) var<storage, read_write> vals_out: array<u32>;

@group(0) @binding(0) var<storage, read> cp: ScanParams;
@group(0) @binding(1) var<storage, read> scan_in: array<u32>;
// scan_reduce
@group(0) @binding(2) var<storage, read_write> scan_partials: array<u32>;
// scan_block
@group(0) @binding(2) var<storage, read> scan_offsets: array<u32>;
@group(0) @binding(3) var<storage, read_write> scan_out: array<u32>;

var<workgroup> sh_rows: array<array<u32, WG>, WORDS>;
var<workgroup> sh_chunk: array<array<u32, CHUNK>, WORDS>;
var<workgroup> sh_total: array<u32, WORDS>;
var<workgroup> sh_base: array<u32, 16>;

fn block_id(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// ---- workgroup scans ----

// Exclusive scan over the workgroup's threads of each packed counter word; the workgroup
// totals are left in sh_total. Three barriers regardless of WG.
fn wg_scan_words(lid: u32, c: Counters) -> Counters {
    for (var w = 0u; w < 4u; w++) {
        sh_rows[w][lid] = c.lo[w];
        sh_rows[w + 4u][lid] = c.hi[w];
    }
    workgroupBarrier();
    if lid < WORDS * CHUNK {
        let w = lid / CHUNK;
        let row = lid % CHUNK;
        var acc = 0u;
        for (var i = 0u; i < CHUNK; i++) {
            let j = row * CHUNK + i;
            let v = sh_rows[w][j];
            sh_rows[w][j] = acc;
            acc += v;
        }
        sh_chunk[w][row] = acc;
    }
    workgroupBarrier();
    if lid < WORDS {
        var acc = 0u;
        for (var i = 0u; i < CHUNK; i++) {
            let v = sh_chunk[lid][i];
            sh_chunk[lid][i] = acc;
            acc += v;
        }
        sh_total[lid] = acc;
    }
    workgroupBarrier();
    var r: Counters;
    let row = lid / CHUNK;
    for (var w = 0u; w < 4u; w++) {
        r.lo[w] = sh_rows[w][lid] + sh_chunk[w][row];
        r.hi[w] = sh_rows[w + 4u][lid] + sh_chunk[w + 4u][row];
    }
    return r;
}

// The same scheme for a single word per thread; the total is left in sh_total[0].
fn wg_scan_one(lid: u32, v: u32) -> u32 {
    sh_rows[0][lid] = v;
    workgroupBarrier();
    if lid < CHUNK {
        var acc = 0u;
        for (var i = 0u; i < CHUNK; i++) {
            let j = lid * CHUNK + i;
            let x = sh_rows[0][j];
            sh_rows[0][j] = acc;
            acc += x;
        }
        sh_chunk[0][lid] = acc;
    }
    workgroupBarrier();
    if lid == 0u {
        var acc = 0u;
        for (var i = 0u; i < CHUNK; i++) {
            let x = sh_chunk[0][i];
            sh_chunk[0][i] = acc;
            acc += x;
        }
        sh_total[0] = acc;
    }
    workgroupBarrier();
    return sh_rows[0][lid] + sh_chunk[0][lid / CHUNK];
}

// ---- radix sort, 4-bit digits (GPUs) ----

fn digit_of(key: u32) -> u32 {
    return (key >> sp.shift) & sp.mask;
}

// 16 digit counters packed as 16-bit halves of 8 words, words 0..3 in `lo` and 4..7 in `hi`.
// Updated and read with vector selects instead of a dynamically indexed private array, which
// compilers tend to move out of registers (it measured slightly faster on lavapipe).
struct Counters {
    lo: vec4<u32>,
    hi: vec4<u32>,
}

const LO_WORDS = vec4<u32>(0u, 1u, 2u, 3u);
const HI_WORDS = vec4<u32>(4u, 5u, 6u, 7u);

fn counters_add(c: ptr<function, Counters>, d: u32) {
    let w = vec4<u32>(d >> 1u);
    let inc = vec4<u32>(1u << ((d & 1u) * 16u));
    (*c).lo += select(vec4<u32>(0u), inc, w == LO_WORDS);
    (*c).hi += select(vec4<u32>(0u), inc, w == HI_WORDS);
}

fn counters_get(c: Counters, d: u32) -> u32 {
    let w = vec4<u32>(d >> 1u);
    let word = dot(select(vec4<u32>(0u), c.lo, w == LO_WORDS), vec4<u32>(1u))
        + dot(select(vec4<u32>(0u), c.hi, w == HI_WORDS), vec4<u32>(1u));
    return (word >> ((d & 1u) * 16u)) & 0xffffu;
}

// Per-thread digit counts of keys_in[start..end].
fn thread_counts(start: u32, end: u32) -> Counters {
    var c = Counters(vec4<u32>(0u), vec4<u32>(0u));
    for (var i = start; i < end; i++) {
        counters_add(&c, digit_of(keys_in[i]));
    }
    return c;
}

fn thread_range(block: u32, lid: u32) -> vec2<u32> {
    let start = min((block * WG + lid) * sp.items, sp.n);
    return vec2<u32>(start, min(start + sp.items, sp.n));
}

// Where a thread's packed word w lives in the per-thread prefix array: word-major within a
// block so that neighbouring threads touch neighbouring words.
fn prefix_index(block: u32, w: u32, lid: u32) -> u32 {
    return (block * WORDS + w) * WG + lid;
}

// Per-block digit histogram, digit-major (hist_out[digit * nblocks + block]) so that one
// exclusive scan of the whole array yields every block's global output offset per digit.
// Also stores each thread's exclusive in-block prefix counts, so that the scatter needs
// neither a second counting sweep over the keys nor a workgroup scan.
@compute @workgroup_size(256)
fn sort_hist(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let block = block_id(wid, nwg);
    let r = thread_range(block, lid);
    let pre = wg_scan_words(lid, thread_counts(r.x, r.y));
    if block >= sp.nblocks {
        return;
    }
    for (var w = 0u; w < 4u; w++) {
        prefix_out[prefix_index(block, w, lid)] = pre.lo[w];
        prefix_out[prefix_index(block, w + 4u, lid)] = pre.hi[w];
    }
    if lid < 16u {
        hist_out[lid * sp.nblocks + block] = (sh_total[lid >> 1u] >> ((lid & 1u) * 16u)) & 0xffffu;
    }
}

// Stable scatter: an item's destination is its block's offset for its digit, plus the count of
// that digit in earlier threads of the block, plus earlier items of the same thread.
@compute @workgroup_size(256)
fn sort_scatter(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let block = block_id(wid, nwg);
    let valid = block < sp.nblocks;
    if lid < 16u && valid {
        sh_base[lid] = digit_offsets[lid * sp.nblocks + block];
    }
    workgroupBarrier();
    if !valid {
        return;
    }
    var pre: Counters;
    for (var w = 0u; w < 4u; w++) {
        pre.lo[w] = prefix_in[prefix_index(block, w, lid)];
        pre.hi[w] = prefix_in[prefix_index(block, w + 4u, lid)];
    }
    let r = thread_range(block, lid);
    for (var i = r.x; i < r.y; i++) {
        let k = keys_in[i];
        let d = digit_of(k);
        let dst = sh_base[d] + counters_get(pre, d);
        counters_add(&pre, d);
        keys_out[dst] = k;
        vals_out[dst] = vals_in[i];
    }
}

// ---- radix sort, 8-bit digits (CPU adapters) ----
//
// Halves the passes of the 4-bit sort. 256 counters per thread do not fit in registers, so
// each thread owns a column of packed 16-bit counters in workgroup memory; that caps the
// workgroup at WG8 threads, which suits CPU drivers (one thread per workgroup) but would
// leave a GPU mostly idle. Blocks are WG8 * items < 65536 (host keeps items <= 2047).

const WG8: u32 = 32u;
const WORDS8: u32 = 128u;

// Same bindings as the 4-bit kernels.

// sh8[w][t]: thread t's counters for digits 2w (low half) and 2w + 1 (high half).
var<workgroup> sh8: array<array<u32, WG8>, WORDS8>;
var<workgroup> sh8_total: array<u32, WORDS8>;
var<workgroup> sh8_base: array<u32, 256>;

fn thread_range8(block: u32, lid: u32) -> vec2<u32> {
    let start = min((block * WG8 + lid) * sp.items, sp.n);
    return vec2<u32>(start, min(start + sp.items, sp.n));
}

// Leaves each thread's exclusive in-block digit prefix in its column of sh8 and the block's
// digit totals in sh8_total. Two barriers.
fn block8_prefix(block: u32, lid: u32) {
    // A thread only touches its own column until the barrier.
    for (var w = 0u; w < WORDS8; w++) {
        sh8[w][lid] = 0u;
    }
    let r = thread_range8(block, lid);
    for (var i = r.x; i < r.y; i++) {
        let d = digit_of(keys_in[i]);
        sh8[d >> 1u][lid] += 1u << ((d & 1u) * 16u);
    }
    workgroupBarrier();
    for (var k = 0u; k < WORDS8 / WG8; k++) {
        let w = k * WG8 + lid;
        var acc = 0u;
        for (var t = 0u; t < WG8; t++) {
            let v = sh8[w][t];
            sh8[w][t] = acc;
            acc += v;
        }
        sh8_total[w] = acc;
    }
    workgroupBarrier();
}

fn prefix8_index(block: u32, w: u32, lid: u32) -> u32 {
    return (block * WORDS8 + w) * WG8 + lid;
}

// Block histograms as in sort_hist, and each thread's prefix column (1 byte per item at 512
// items per thread) so that the scatter does not count again.
@compute @workgroup_size(32)
fn sort8_hist(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let block = block_id(wid, nwg);
    block8_prefix(block, lid);
    if block >= sp.nblocks {
        return;
    }
    for (var w = 0u; w < WORDS8; w++) {
        prefix_out[prefix8_index(block, w, lid)] = sh8[w][lid];
    }
    for (var j = 0u; j < 256u / WG8; j++) {
        let d = lid * (256u / WG8) + j;
        hist_out[d * sp.nblocks + block] = (sh8_total[d >> 1u] >> ((d & 1u) * 16u)) & 0xffffu;
    }
}

@compute @workgroup_size(32)
fn sort8_scatter(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let block = block_id(wid, nwg);
    let valid = block < sp.nblocks;
    if valid {
        for (var j = 0u; j < 256u / WG8; j++) {
            let d = lid * (256u / WG8) + j;
            sh8_base[d] = digit_offsets[d * sp.nblocks + block];
        }
        // Only this thread reads its column, so it needs no barrier.
        for (var w = 0u; w < WORDS8; w++) {
            sh8[w][lid] = prefix_in[prefix8_index(block, w, lid)];
        }
    }
    workgroupBarrier();
    if !valid {
        return;
    }
    let r = thread_range8(block, lid);
    for (var i = r.x; i < r.y; i++) {
        let k = keys_in[i];
        let d = digit_of(k);
        let w = d >> 1u;
        let s = (d & 1u) * 16u;
        let p = sh8[w][lid];
        sh8[w][lid] = p + (1u << s);
        let dst = sh8_base[d] + ((p >> s) & 0xffffu);
        keys_out[dst] = k;
        vals_out[dst] = vals_in[i];
    }
}

// ---- exclusive scan ----

fn scan_range(block: u32, lid: u32) -> vec2<u32> {
    let start = min((block * WG + lid) * cp.items, cp.n);
    return vec2<u32>(start, min(start + cp.items, cp.n));
}

fn serial_sum(r: vec2<u32>) -> u32 {
    var s = 0u;
    for (var i = r.x; i < r.y; i++) {
        s += scan_in[i];
    }
    return s;
}

// Total of each block of scan_in.
@compute @workgroup_size(256)
fn scan_reduce(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let block = block_id(wid, nwg);
    _ = wg_scan_one(lid, serial_sum(scan_range(block, lid)));
    if lid == 0u && block < cp.nblocks {
        scan_partials[block] = sh_total[0];
    }
}

// Exclusive scan of each block, offset by the scanned block totals; the last block also writes
// the grand total to scan_out[n].
@compute @workgroup_size(256)
fn scan_block(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let block = block_id(wid, nwg);
    let r = scan_range(block, lid);
    var base = 0u;
    if cp.has_offsets != 0u && block < cp.nblocks {
        base = scan_offsets[block];
    }
    var acc = base + wg_scan_one(lid, serial_sum(r));
    for (var i = r.x; i < r.y; i++) {
        let v = scan_in[i];
        scan_out[i] = acc;
        acc += v;
    }
    if lid == 0u && block + 1u == cp.nblocks {
        scan_out[cp.n] = base + sh_total[0];
    }
}
