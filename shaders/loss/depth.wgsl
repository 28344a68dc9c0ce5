// Depth correlation loss L = w·(1 - PCC(d, m)) over valid pixels (paper Eq. 13-14; FSGS,
// SparseGS) and its gradient (see src/loss/depth.rs).
//
// d is the rendered depth: Σwz / alpha ("normalised", valid where alpha > alpha_min) or the raw
// alpha-weighted Σwz. m is the monocular map as given or its reciprocal. PCC uses centred
// moments (two passes) so that f32 does not lose the variance to cancellation.
//
// depth_sums:    per workgroup of 256 pixels: (n, Σd, Σm).
// depth_means:   one workgroup sums those in a fixed order: n, μd, μm.
// depth_moments: per workgroup: (Σ(d-μd)², Σ(m-μm)², Σ(d-μd)(m-μm)).
// depth_finish:  one workgroup: the loss, PCC and the gradient's coefficients.
// depth_grad:    per pixel: ∂L/∂depth_raw and ∂L/∂alpha.
// No atomics anywhere, so the result does not depend on scheduling.

struct DepthParams {
    // width, height, workgroups of 256 pixels, flags (1: normalised, 2: 1/mono, 4: mask, 8: -mono)
    dims: vec4<u32>,
    // alpha_min, weight, smallest mono value inverted, unused
    coef: vec4<f32>,
}

@group(0) @binding(0) var<storage, read> P: DepthParams;
// [H*W] Σ wᵢzᵢ
@group(0) @binding(1) var<storage, read> depth_raw: array<f32>;
// [H*W*4] rgb + alpha
@group(0) @binding(2) var<storage, read> img: array<f32>;
// [H*W] monocular depth or inverse depth
@group(0) @binding(3) var<storage, read> mono: array<f32>;
// [H*W] > 0.5 where the pixel counts (read only with flag 4)
@group(0) @binding(4) var<storage, read> mask: array<f32>;
// [workgroups] partial sums
@group(0) @binding(5) var<storage, read_write> partials: array<vec4<f32>>;
// [0] (n, μd, μm, 0), [1] (1/√Vd, 1/√Vm, PCC, 1 if defined)
@group(0) @binding(6) var<storage, read_write> stats: array<vec4<f32>>;
// [H*W] ∂L/∂depth_raw
@group(0) @binding(7) var<storage, read_write> grad_depth: array<f32>;
// [H*W*4] ∂L/∂img: 0 in rgb, ∂L/∂alpha in channel 3
@group(0) @binding(8) var<storage, read_write> grad_img: array<f32>;
// [4] loss, PCC, valid pixels, 0
@group(0) @binding(9) var<storage, read_write> loss_out: array<f32>;

const WG: u32 = 256u;
const NORMALISED: u32 = 1u;
const INVERSE: u32 = 2u;
const MASKED: u32 = 4u;
const NEGATED: u32 = 8u;

var<workgroup> s_red: array<vec4<f32>, WG>;

struct Sample {
    valid: bool,
    d: f32,
    m: f32,
    alpha: f32,
}

fn linear_group(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

fn finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn has(flag: u32) -> bool {
    return (P.dims.w & flag) != 0u;
}

fn sample(p: u32) -> Sample {
    var s = Sample(false, 0.0, 0.0, 1.0);
    if (p >= P.dims.x * P.dims.y) { return s; }
    if (has(MASKED) && !(mask[p] > 0.5)) { return s; }
    s.d = depth_raw[p];
    if (has(NORMALISED)) {
        s.alpha = img[4u * p + 3u];
        if (!(s.alpha > P.coef.x)) { return s; }
        s.d = s.d / s.alpha;
    }
    s.m = mono[p];
    if (has(INVERSE)) {
        if (!(s.m > P.coef.z)) { return s; }
        s.m = 1.0 / s.m;
    }
    if (has(NEGATED)) {
        s.m = -s.m;
    }
    s.valid = finite(s.d) && finite(s.m);
    return s;
}

// Tree sum of s_red (every invocation of the workgroup must call it); the total is in s_red[0].
fn reduce_workgroup(lid: u32, v: vec4<f32>) {
    s_red[lid] = v;
    workgroupBarrier();
    for (var step = WG / 2u; step > 0u; step >>= 1u) {
        if (lid < step) {
            s_red[lid] += s_red[lid + step];
        }
        workgroupBarrier();
    }
}

// Sum of partials in a fixed order: a strided pass per invocation, then the tree.
fn reduce_partials(lid: u32) {
    var acc = vec4<f32>(0.0);
    for (var i = lid; i < P.dims.z; i += WG) {
        acc += partials[i];
    }
    reduce_workgroup(lid, acc);
}

@compute @workgroup_size(256)
fn depth_sums(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let g = linear_group(wid, nwg);
    if (g >= P.dims.z) { return; }
    let s = sample(g * WG + lid);
    var v = vec4<f32>(0.0);
    if (s.valid) {
        v = vec4<f32>(1.0, s.d, s.m, 0.0);
    }
    reduce_workgroup(lid, v);
    if (lid == 0u) {
        partials[g] = s_red[0];
    }
}

@compute @workgroup_size(256)
fn depth_means(@builtin(local_invocation_index) lid: u32) {
    reduce_partials(lid);
    if (lid == 0u) {
        let t = s_red[0];
        let n = max(t.x, 1.0);
        stats[0] = vec4<f32>(t.x, t.y / n, t.z / n, 0.0);
    }
}

@compute @workgroup_size(256)
fn depth_moments(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let g = linear_group(wid, nwg);
    if (g >= P.dims.z) { return; }
    let s = sample(g * WG + lid);
    var v = vec4<f32>(0.0);
    if (s.valid) {
        let dd = s.d - stats[0].y;
        let dm = s.m - stats[0].z;
        v = vec4<f32>(dd * dd, dm * dm, dd * dm, 0.0);
    }
    reduce_workgroup(lid, v);
    if (lid == 0u) {
        partials[g] = s_red[0];
    }
}

@compute @workgroup_size(256)
fn depth_finish(@builtin(local_invocation_index) lid: u32) {
    reduce_partials(lid);
    if (lid == 0u) {
        let t = s_red[0];
        let n = stats[0].x;
        // PCC is undefined for fewer than two pixels or a constant map: no loss, no gradient.
        var coefs = vec4<f32>(0.0);
        var pcc = 0.0;
        var loss = 0.0;
        if (n >= 2.0 && t.x > 0.0 && t.y > 0.0) {
            let ivd = inverseSqrt(t.x);
            let ivm = inverseSqrt(t.y);
            pcc = t.z * ivd * ivm;
            loss = P.coef.y * (1.0 - pcc);
            coefs = vec4<f32>(ivd, ivm, pcc, 1.0);
        }
        stats[1] = coefs;
        loss_out[0] = loss;
        loss_out[1] = pcc;
        loss_out[2] = n;
        loss_out[3] = 0.0;
    }
}

@compute @workgroup_size(256)
fn depth_grad(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let p = linear_group(wid, nwg) * WG + lid;
    if (p >= P.dims.x * P.dims.y) { return; }
    let s = sample(p);
    let c = stats[1];
    var g_raw = 0.0;
    var g_alpha = 0.0;
    if (s.valid && c.w > 0.0) {
        // ∂PCC/∂dₚ = (1/√Vd)·((mₚ-μm)/√Vm - PCC·(dₚ-μd)/√Vd); the mean terms cancel.
        let dpcc = c.x * ((s.m - stats[0].z) * c.y - c.z * (s.d - stats[0].y) * c.x);
        let g_d = -P.coef.y * dpcc;
        if (has(NORMALISED)) {
            // d = raw / alpha
            g_raw = g_d / s.alpha;
            g_alpha = -g_d * s.d / s.alpha;
        } else {
            g_raw = g_d;
        }
    }
    grad_depth[p] = g_raw;
    grad_img[4u * p] = 0.0;
    grad_img[4u * p + 1u] = 0.0;
    grad_img[4u * p + 2u] = 0.0;
    grad_img[4u * p + 3u] = g_alpha;
}
