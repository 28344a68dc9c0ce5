// Per-tile front-to-back compositing of the depth-sorted splats on 8×8-pixel tiles, and its
// backward (portable shared-memory reduction; rasterize_subgroup.wgsl has the faster one).

@group(0) @binding(0) var<storage, read> P: Params;
@group(0) @binding(1) var<storage, read> proj: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> isect_vals: array<u32>;
@group(0) @binding(3) var<storage, read> isect_gauss: array<u32>;
@group(0) @binding(4) var<storage, read> ranges: array<u32>;
// [H*W*4] rgb + alpha, [H*W] alpha-weighted camera z
@group(0) @binding(5) var<storage, read_write> out_img: array<f32>;
@group(0) @binding(6) var<storage, read_write> out_depth: array<f32>;
@group(0) @binding(7) var<storage, read_write> final_t: array<f32>;
// one past the sorted position of the last composited splat of each pixel
@group(0) @binding(8) var<storage, read_write> last: array<u32>;
// backward only
@group(0) @binding(9) var<storage, read> v_img: array<f32>;
@group(0) @binding(10) var<storage, read> v_depth: array<f32>;
// per-intersection partial sums, NQV vec4 each, split over four bindings (P.flags.w
// intersections per part)
@group(0) @binding(11) var<storage, read_write> isect_grads0: array<vec4<f32>>;
@group(0) @binding(14) var<storage, read_write> isect_grads1: array<vec4<f32>>;
@group(0) @binding(15) var<storage, read_write> isect_grads2: array<vec4<f32>>;
@group(0) @binding(16) var<storage, read_write> isect_grads3: array<vec4<f32>>;
// sum_segments only: per block of SEG slots, the sums of its first and of its last run
@group(0) @binding(17) var<storage, read_write> seg_head: array<vec4<f32>>;
@group(0) @binding(18) var<storage, read_write> seg_tail: array<vec4<f32>>;
@group(0) @binding(12) var<storage, read> final_t_in: array<f32>;
@group(0) @binding(13) var<storage, read> last_in: array<u32>;

const NPIX: u32 = 64u; // pixels (= threads) per tile
// Per-intersection partial sums: Σs, Σs·dx², Σs·dx·dy, Σs·dy², Σs·dx, Σs·dy, Σw·∂L/∂rgb (3),
// Σw·∂L/∂depth, with s = e^−σ·∂L/∂α (0 where α is clamped) and w = α·T. Everything the
// projection backward needs is linear in these, so per-tile sums simply add up per Gaussian.
const NQ: u32 = 10u;
// They are stored as NQV (common.wgsl) vec4 in that order, the last two lanes zero.

// (alpha, e^−σ) of splat (xy, conic, opacity) at pixel centre pc; alpha = 0 when skipped.
fn splat_alpha(xy: vec2<f32>, conic: vec3<f32>, opac: f32, pc: vec2<f32>) -> vec2<f32> {
    let d = xy - pc;
    let sigma = 0.5 * (conic.x * d.x * d.x + conic.z * d.y * d.y) + conic.y * d.x * d.y;
    let vis = exp(-sigma);
    let alpha = min(ALPHA_MAX, opac * vis);
    return vec2<f32>(select(alpha, 0.0, sigma < 0.0 || alpha < ALPHA_MIN), vis);
}

// Vector v (0..NQV) of intersection slot's partial sums.
fn write_grad(slot: u32, v: u32, x: vec4<f32>) {
    let o = NQV * (slot % P.flags.w) + v;
    switch slot / P.flags.w {
        case 0u: { isect_grads0[o] = x; }
        case 1u: { isect_grads1[o] = x; }
        case 2u: { isect_grads2[o] = x; }
        default: { isect_grads3[o] = x; }
    }
}

fn read_grad(slot: u32, v: u32) -> vec4<f32> {
    let o = NQV * (slot % P.flags.w) + v;
    switch slot / P.flags.w {
        case 0u: { return isect_grads0[o]; }
        case 1u: { return isect_grads1[o]; }
        case 2u: { return isect_grads2[o]; }
        default: { return isect_grads3[o]; }
    }
}

// Stores the sums of run [start, end) of one Gaussian's slots, which lies in block b of SEG
// slots: at slot start (the whole segment when it starts and ends in this block), and as the
// block's head (first run) and/or tail (last run), which project_backward adds up for
// segments that cross blocks.
fn store_run(b: u32, start: u32, end: u32, s: array<vec4<f32>, 3>) {
    for (var v = 0u; v < NQV; v++) {
        write_grad(start, v, s[v]);
        if (start == b * SEG) { seg_head[NQV * b + v] = s[v]; }
        if (end == min(b * SEG + SEG, P.flags.z)) { seg_tail[NQV * b + v] = s[v]; }
    }
}

// Sums each Gaussian's per-intersection partial sums (its slots are contiguous: one segment
// per Gaussian, in depth order) in fixed blocks of SEG slots, one block per thread, so the
// work per thread is the same however many tiles a Gaussian touches (one loop per Gaussian
// idled most SIMD lanes behind the few large splats). The order of the additions is fixed,
// so gradients stay bit-reproducible.
@compute @workgroup_size(64)
fn sum_segments(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let b = linear_group(wid, nwg) * 64u + lid;
    let m = P.flags.z;
    let s0 = b * SEG;
    if (s0 >= m) { return; }
    let s1 = min(s0 + SEG, m);
    var g = isect_gauss[s0];
    var start = s0;
    var s = array<vec4<f32>, 3>(read_grad(s0, 0u), read_grad(s0, 1u), read_grad(s0, 2u));
    for (var k = s0 + 1u; k < s1; k++) {
        let gk = isect_gauss[k];
        if (gk != g) {
            store_run(b, start, k, s);
            start = k;
            g = gk;
            s = array<vec4<f32>, 3>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
        }
        for (var v = 0u; v < NQV; v++) { s[v] += read_grad(k, v); }
    }
    store_run(b, start, s1, s);
}

struct TileInfo {
    tile: u32,
    px: u32,
    py: u32,
    inside: bool,
    start: u32,
    end: u32,
}

// Workgroups are 1-D (subgroup builtins require it): thread lid is pixel (lid % 8, lid / 8).
fn tile_info(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> TileInfo {
    var t: TileInfo;
    t.tile = linear_group(wid, nwg);
    t.px = (t.tile % P.dims.z) * RTILE + lid % RTILE;
    t.py = (t.tile / P.dims.z) * RTILE + lid / RTILE;
    t.inside = t.px < P.dims.x && t.py < P.dims.y;
    t.start = ranges[2u * t.tile];
    t.end = max(ranges[2u * t.tile + 1u], t.start);
    return t;
}

// Centre of pixel lid of the tile, without tile_info's reads of the tile's range (on CPU
// adapters every storage read is a loop over the lanes; this runs per splat).
fn pixel_centre(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> vec2<f32> {
    let tile = linear_group(wid, nwg);
    let px = (tile % P.dims.z) * RTILE + lid % RTILE;
    let py = (tile / P.dims.z) * RTILE + lid / RTILE;
    return vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
}

var<workgroup> s_xyzo: array<vec4<f32>, NPIX>;
var<workgroup> s_conic: array<vec4<f32>, NPIX>;
var<workgroup> s_color: array<vec4<f32>, NPIX>;
var<workgroup> s_done: atomic<u32>;
var<workgroup> s_flag: u32;

@compute @workgroup_size(64)
fn rasterize_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    if (linear_group(wid, nwg) >= P.dims.z * P.dims.w) { return; }
    let t = tile_info(wid, nwg, lid);
    let pc = vec2<f32>(f32(t.px) + 0.5, f32(t.py) + 0.5);

    if (lid == 0u) { atomicStore(&s_done, 0u); }
    workgroupBarrier();
    var done = !t.inside;
    if (done) { atomicAdd(&s_done, 1u); }

    var T = 1.0;
    var rgb = vec3<f32>(0.0);
    var z = 0.0;
    var last_k = t.start;
    let nb = (t.end - t.start + NPIX - 1u) / NPIX;
    for (var b = 0u; b < nb; b++) {
        if (lid == 0u) { s_flag = atomicLoad(&s_done); }
        if (workgroupUniformLoad(&s_flag) == NPIX) { break; }
        let bs = t.start + b * NPIX;
        if (bs + lid < t.end) {
            let g = isect_gauss[isect_vals[bs + lid]];
            s_xyzo[lid] = proj[3u * g];
            s_conic[lid] = proj[3u * g + 1u];
            s_color[lid] = proj[3u * g + 2u];
        }
        workgroupBarrier();
        let cnt = min(NPIX, t.end - bs);
        if (!done) {
            // Branch-free: on SIMD-style implementations (lavapipe) divergent continue/break
            // in this loop cost more than the arithmetic they would skip.
            for (var j = 0u; j < cnt; j++) {
                let xyzo = s_xyzo[j];
                let alpha = splat_alpha(xyzo.xy, s_conic[j].xyz, xyzo.w, pc).x;
                let next_t = T * (1.0 - alpha);
                let stop = next_t <= T_MIN && !done;
                let live = alpha > 0.0 && !done && !stop;
                let w = select(0.0, alpha * T, live);
                rgb += w * s_color[j].xyz;
                z += w * xyzo.z;
                T = select(T, next_t, live);
                last_k = select(last_k, bs + j + 1u, live);
                done = done || stop;
            }
            if (done) { atomicAdd(&s_done, 1u); }
        }
    }
    if (t.inside) {
        let pix = t.py * P.dims.x + t.px;
        let bg = P.background.xyz;
        out_img[4u * pix] = rgb.x + T * bg.x;
        out_img[4u * pix + 1u] = rgb.y + T * bg.y;
        out_img[4u * pix + 2u] = rgb.z + T * bg.z;
        out_img[4u * pix + 3u] = 1.0 - T;
        out_depth[pix] = z;
        final_t[pix] = T;
        last[pix] = last_k;
    }
}

// Backward state of one pixel, walked back to front: transmittance T, the upstream gradients,
// and R = v·S + vz·Sz, where S is what is composited behind (rgb + alpha, with the background)
// and Sz the depth behind. ∂L/∂α only ever needs S and Sz through these dot products with the
// constant upstream gradients, so one scalar replaces five (fewer registers: on SIMD-on-CPU
// adapters the pixel states of a thread otherwise spill).
struct Pixel {
    pc: vec2<f32>,
    T: f32,
    R: f32,
    v: vec4<f32>,
    vz: f32,
    last: u32,
}

fn load_pixel(t: TileInfo) -> Pixel {
    var p: Pixel;
    p.pc = vec2<f32>(f32(t.px) + 0.5, f32(t.py) + 0.5);
    p.last = t.start;
    if (t.inside) {
        let pix = t.py * P.dims.x + t.px;
        p.T = final_t_in[pix];
        p.last = last_in[pix];
        p.v = vec4<f32>(v_img[4u * pix], v_img[4u * pix + 1u], v_img[4u * pix + 2u], v_img[4u * pix + 3u]);
        p.vz = v_depth[pix];
        // S starts as the background seen through all splats (alpha and depth 0 there)
        p.R = p.T * dot(p.v.xyz, P.background.xyz);
    }
    return p;
}

// The ten partial sums of one (pixel, splat) pair, updating the pixel's state; zero when the
// splat was not composited at this pixel (sorted position k at or past the pixel's last).
struct Contrib {
    a: vec4<f32>, // s, s·dx², s·dx·dy, s·dy²
    b: vec2<f32>, // s·dx, s·dy
    c: vec4<f32>, // w·∂L/∂rgb, w·∂L/∂depth
}

fn pixel_step(p: ptr<function, Pixel>, k: u32, xyzo: vec4<f32>, conic: vec3<f32>, color: vec3<f32>) -> Contrib {
    var out: Contrib;
    let av = splat_alpha(xyzo.xy, conic, xyzo.w, (*p).pc);
    // Branch-free (see the forward); with alpha = 0 every update below is an exact no-op.
    let alpha = select(0.0, av.x, k < (*p).last);
    let ra = 1.0 / (1.0 - alpha);
    let T = (*p).T * ra;
    let w = alpha * T;
    // ∂L/∂α over rgb, alpha (colour 1, background 0) and depth (colour z, background 0):
    // v·(c·T − S/(1−α)) + vz·(z·T − Sz/(1−α)) = g·T − R/(1−α) with g = v·c + vz·z
    let g = dot((*p).v.xyz, color) + (*p).v.w + (*p).vz * xyzo.z;
    let v_alpha = g * T - (*p).R * ra;
    (*p).T = T;
    (*p).R += w * g;
    let s = select(av.y * v_alpha, 0.0, xyzo.w * av.y > ALPHA_MAX || alpha == 0.0);
    let d = xyzo.xy - (*p).pc;
    out.a = s * vec4<f32>(1.0, d.x * d.x, d.x * d.y, d.y * d.y);
    out.b = s * d;
    out.c = w * vec4<f32>((*p).v.xyz, (*p).vz);
    return out;
}

// Portable backward: per batch of BW splats, each thread writes its pixel's ten sums per splat
// to workgroup memory, then they are summed over the 64 pixels in a fixed order (no float
// atomics, so gradients are bit-reproducible).
const BW: u32 = 8u;
var<workgroup> b_xyzo: array<vec4<f32>, BW>;
var<workgroup> b_conic: array<vec4<f32>, BW>;
var<workgroup> b_color: array<vec4<f32>, BW>;
var<workgroup> b_slot: array<u32, BW>;
var<workgroup> b_part: array<f32, 5120>; // BW * NQ * NPIX
var<workgroup> b_max_last: atomic<u32>;
var<workgroup> b_end: u32;

@compute @workgroup_size(64)
fn rasterize_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    if (linear_group(wid, nwg) >= P.dims.z * P.dims.w) { return; }
    let t = tile_info(wid, nwg, lid);
    if (lid == 0u) { atomicStore(&b_max_last, t.start); }
    workgroupBarrier();
    var px = load_pixel(t);
    atomicMax(&b_max_last, px.last);
    workgroupBarrier();
    if (lid == 0u) { b_end = atomicLoad(&b_max_last); }
    let eff_end = workgroupUniformLoad(&b_end);

    let nb = (eff_end - t.start + BW - 1u) / BW;
    for (var bi = 0u; bi < nb; bi++) {
        let bs = t.start + (nb - 1u - bi) * BW;
        let cnt = min(BW, eff_end - bs);
        if (lid < cnt) {
            let slot = isect_vals[bs + lid];
            let g = isect_gauss[slot];
            b_slot[lid] = slot;
            b_xyzo[lid] = proj[3u * g];
            b_conic[lid] = proj[3u * g + 1u];
            b_color[lid] = proj[3u * g + 2u];
        }
        workgroupBarrier();
        for (var jj = 0u; jj < cnt; jj++) {
            let j = cnt - 1u - jj;
            let c = pixel_step(&px, bs + j, b_xyzo[j], b_conic[j].xyz, b_color[j].xyz);
            let o = j * NQ * NPIX + lid;
            b_part[o] = c.a.x;
            b_part[o + NPIX] = c.a.y;
            b_part[o + 2u * NPIX] = c.a.z;
            b_part[o + 3u * NPIX] = c.a.w;
            b_part[o + 4u * NPIX] = c.b.x;
            b_part[o + 5u * NPIX] = c.b.y;
            b_part[o + 6u * NPIX] = c.c.x;
            b_part[o + 7u * NPIX] = c.c.y;
            b_part[o + 8u * NPIX] = c.c.z;
            b_part[o + 9u * NPIX] = c.c.w;
        }
        workgroupBarrier();
        for (var e = lid; e < cnt * NQV; e += NPIX) {
            let j = e / NQV;
            let v = e % NQV;
            var sum = vec4<f32>(0.0);
            for (var c = 0u; c < 4u; c++) {
                let q = 4u * v + c;
                if (q < NQ) {
                    var x = 0.0;
                    for (var i = 0u; i < NPIX; i++) { x += b_part[(j * NQ + q) * NPIX + i]; }
                    sum[c] = x;
                }
            }
            write_grad(b_slot[j], v, sum);
        }
        workgroupBarrier();
    }
}
