// Per-tile front-to-back compositing of the depth-sorted splats, and its backward.

@group(0) @binding(0) var<uniform> P: Params;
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
@group(0) @binding(11) var<storage, read_write> isect_grads: array<f32>;
@group(0) @binding(12) var<storage, read> final_t_in: array<f32>;
@group(0) @binding(13) var<storage, read> last_in: array<u32>;

// (alpha, e^-σ) of splat (xy, conic, opacity) at pixel centre pc; alpha = 0 when skipped.
fn splat_alpha(xy: vec2<f32>, conic: vec3<f32>, opac: f32, pc: vec2<f32>) -> vec2<f32> {
    let d = xy - pc;
    let sigma = 0.5 * (conic.x * d.x * d.x + conic.z * d.y * d.y) + conic.y * d.x * d.y;
    let vis = exp(-sigma);
    let alpha = min(ALPHA_MAX, opac * vis);
    return vec2<f32>(select(alpha, 0.0, sigma < 0.0 || alpha < ALPHA_MIN), vis);
}

const BATCH: u32 = 256u;
var<workgroup> s_xyzo: array<vec4<f32>, BATCH>;
var<workgroup> s_conic: array<vec4<f32>, BATCH>;
var<workgroup> s_color: array<vec4<f32>, BATCH>;
var<workgroup> s_done: atomic<u32>;
var<workgroup> s_flag: u32;

@compute @workgroup_size(16, 16)
fn rasterize_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let tile = linear_group(wid, nwg);
    if (tile >= P.dims.z * P.dims.w) { return; }
    let px = (tile % P.dims.z) * TILE + lid3.x;
    let py = (tile / P.dims.z) * TILE + lid3.y;
    let inside = px < P.dims.x && py < P.dims.y;
    let pc = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
    let start = ranges[2u * tile];
    let end = max(ranges[2u * tile + 1u], start);

    if (lid == 0u) { atomicStore(&s_done, 0u); }
    workgroupBarrier();
    var done = !inside;
    if (done) { atomicAdd(&s_done, 1u); }

    var T = 1.0;
    var rgb = vec3<f32>(0.0);
    var z = 0.0;
    var last_k = start;
    let nb = (end - start + BATCH - 1u) / BATCH;
    for (var b = 0u; b < nb; b++) {
        if (lid == 0u) { s_flag = atomicLoad(&s_done); }
        if (workgroupUniformLoad(&s_flag) == 256u) { break; }
        let bs = start + b * BATCH;
        let k = bs + lid;
        if (k < end) {
            let g = isect_gauss[isect_vals[k]];
            s_xyzo[lid] = proj[3u * g];
            s_conic[lid] = proj[3u * g + 1u];
            s_color[lid] = proj[3u * g + 2u];
        }
        workgroupBarrier();
        let cnt = min(BATCH, end - bs);
        if (!done) {
            // Branch-free inner loop: on SIMD-style implementations (lavapipe) divergent
            // continue/break inside this loop cost more than the arithmetic they skip.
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
    if (inside) {
        let pix = py * P.dims.x + px;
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

// Backward: 64 threads per tile, 4 pixels each (rows y, y+4, y+8, y+12). Splats are taken
// back to front in batches of BW; per (splat, thread) the ten sums below are accumulated over the
// thread's pixels, then reduced over the 64 threads in a fixed order and written to the splat's
// intersection slot. Fixed-order reduction makes gradients bit-reproducible (no float atomics).
// Sums per splat: Σs, Σs·dx², Σs·dx·dy, Σs·dy², Σs·dx, Σs·dy, Σw·∂L/∂rgb (3), Σw·∂L/∂depth,
// with s = e^-σ·∂L/∂α (0 where α is clamped) and w = α·T.
const BW: u32 = 8u;
const NQ: u32 = 10u;
const NT: u32 = 64u;
var<workgroup> b_xyzo: array<vec4<f32>, BW>;
var<workgroup> b_conic: array<vec4<f32>, BW>;
var<workgroup> b_color: array<vec4<f32>, BW>;
var<workgroup> b_slot: array<u32, BW>;
var<workgroup> b_part: array<f32, 5120>; // BW * NQ * NT
var<workgroup> b_max_last: atomic<u32>;
var<workgroup> b_end: u32;

@compute @workgroup_size(16, 4)
fn rasterize_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let tile = linear_group(wid, nwg);
    if (tile >= P.dims.z * P.dims.w) { return; }
    let start = ranges[2u * tile];
    let end = max(ranges[2u * tile + 1u], start);
    let px = (tile % P.dims.z) * TILE + lid3.x;
    let py0 = (tile / P.dims.z) * TILE + lid3.y;
    let bg = vec4<f32>(P.background.xyz, 0.0);

    if (lid == 0u) { atomicStore(&b_max_last, start); }
    workgroupBarrier();

    // per pixel: T, S (what is composited behind, incl. background: rgb, alpha, depth), upstream
    var T: array<f32, 4>;
    var S: array<vec4<f32>, 4>;
    var Sz: array<f32, 4>;
    var vrgba: array<vec4<f32>, 4>;
    var vz: array<f32, 4>;
    var lastp: array<u32, 4>;
    for (var m = 0u; m < 4u; m++) {
        let py = py0 + 4u * m;
        lastp[m] = start;
        if (px < P.dims.x && py < P.dims.y) {
            let pix = py * P.dims.x + px;
            T[m] = final_t_in[pix];
            lastp[m] = last_in[pix];
            S[m] = T[m] * bg;
            Sz[m] = 0.0;
            vrgba[m] = vec4<f32>(v_img[4u * pix], v_img[4u * pix + 1u], v_img[4u * pix + 2u], v_img[4u * pix + 3u]);
            vz[m] = v_depth[pix];
            atomicMax(&b_max_last, lastp[m]);
        }
    }
    workgroupBarrier();
    if (lid == 0u) { b_end = atomicLoad(&b_max_last); }
    let eff_end = workgroupUniformLoad(&b_end);

    let nb = (eff_end - start + BW - 1u) / BW;
    for (var bi = 0u; bi < nb; bi++) {
        let bs = start + (nb - 1u - bi) * BW;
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

        var acc: array<f32, 80>; // BW * NQ
        for (var m = 0u; m < 4u; m++) {
            let pc = vec2<f32>(f32(px) + 0.5, f32(py0 + 4u * m) + 0.5);
            for (var jj = 0u; jj < cnt; jj++) {
                let j = cnt - 1u - jj;
                if (bs + j >= lastp[m]) { continue; }
                let xyzo = b_xyzo[j];
                let conic = b_conic[j].xyz;
                let av = splat_alpha(xyzo.xy, conic, xyzo.w, pc);
                let alpha = av.x;
                if (alpha == 0.0) { continue; }
                let ra = 1.0 / (1.0 - alpha);
                T[m] = T[m] * ra;
                let w = alpha * T[m];
                let c = vec4<f32>(b_color[j].xyz, 1.0);
                // ∂L/∂α over rgb, alpha (colour 1, background 0) and depth (colour z, background 0)
                let v_alpha = dot(vrgba[m], c * T[m] - S[m] * ra) + vz[m] * (xyzo.z * T[m] - Sz[m] * ra);
                S[m] += w * c;
                Sz[m] += w * xyzo.z;
                var s = av.y * v_alpha;
                if (xyzo.w * av.y > ALPHA_MAX) { s = 0.0; }
                let d = xyzo.xy - pc;
                let o = j * NQ;
                acc[o] += s;
                acc[o + 1u] += s * d.x * d.x;
                acc[o + 2u] += s * d.x * d.y;
                acc[o + 3u] += s * d.y * d.y;
                acc[o + 4u] += s * d.x;
                acc[o + 5u] += s * d.y;
                acc[o + 6u] += w * vrgba[m].x;
                acc[o + 7u] += w * vrgba[m].y;
                acc[o + 8u] += w * vrgba[m].z;
                acc[o + 9u] += w * vz[m];
            }
        }
        for (var e = 0u; e < BW * NQ; e++) { b_part[e * NT + lid] = acc[e]; }
        workgroupBarrier();
        for (var e = lid; e < cnt * NQ; e += NT) {
            var sum = 0.0;
            for (var t = 0u; t < NT; t++) { sum += b_part[e * NT + t]; }
            isect_grads[NQ * b_slot[e / NQ] + e % NQ] = sum;
        }
        workgroupBarrier();
    }
}
