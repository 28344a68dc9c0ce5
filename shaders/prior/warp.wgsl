// Forward depth warping (paper Eq. 12; see src/prior/warp.rs).
//
// warp_normalise: Σwz / alpha where alpha > alpha_min, else 0 (invalid).
// warp_clear:     the target z-buffer to EMPTY.
// warp_splat:     per source pixel with depth d > 0: X = d·K_s⁻¹[u+½, v+½, 1], X' = R X + t,
//                 projected into the target pixel that contains K_t X'/z'; the nearest depth
//                 wins through atomicMin on the depth's bits (positive IEEE floats order like
//                 their u32 patterns), so the result does not depend on scheduling.
// warp_resolve:   z-buffer to depth [H*W] and mask [H*W] (1 mapped, 0 not; depth 0 there).

struct WarpParams {
    // source width, height, target width, height
    dims: vec4<u32>,
    // fx, fy, cx, cy of the source
    src_k: vec4<f32>,
    // fx, fy, cx, cy of the target
    dst_k: vec4<f32>,
    // rows of [R | t], source camera to target camera
    rel: array<vec4<f32>, 3>,
    // near plane of the target, alpha_min (warp_normalise), unused, unused
    misc: vec4<f32>,
}

@group(0) @binding(0) var<storage, read> P: WarpParams;
// [Hs*Ws] source depth (≤ 0 or non-finite: no depth)
@group(0) @binding(1) var<storage, read> src_depth: array<f32>;
// [Ht*Wt] z-buffer of depth bit patterns
@group(0) @binding(2) var<storage, read_write> zbuf: array<atomic<u32>>;
// [Ht*Wt] warped depth
@group(0) @binding(3) var<storage, read_write> out_depth: array<f32>;
// [Ht*Wt] 1 where some source pixel landed
@group(0) @binding(4) var<storage, read_write> out_mask: array<f32>;
// [H*W] Σwz and [H*W*4] rgba for warp_normalise
@group(0) @binding(5) var<storage, read> raw_depth: array<f32>;
@group(0) @binding(6) var<storage, read> img: array<f32>;

const EMPTY: u32 = 0xffffffffu;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

fn finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

@compute @workgroup_size(256)
fn warp_normalise(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let p = linear_id(wid, nwg, lid);
    if (p >= P.dims.x * P.dims.y) { return; }
    let a = img[4u * p + 3u];
    var d = 0.0;
    if (a > P.misc.y) {
        d = raw_depth[p] / a;
    }
    out_depth[p] = d;
}

@compute @workgroup_size(256)
fn warp_clear(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let q = linear_id(wid, nwg, lid);
    if (q >= P.dims.z * P.dims.w) { return; }
    atomicStore(&zbuf[q], EMPTY);
}

@compute @workgroup_size(256)
fn warp_splat(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let p = linear_id(wid, nwg, lid);
    if (p >= P.dims.x * P.dims.y) { return; }
    let d = src_depth[p];
    if (!(d > 0.0) || !finite(d)) { return; }
    let u = f32(p % P.dims.x) + 0.5;
    let v = f32(p / P.dims.x) + 0.5;
    let x = vec4<f32>(d * (u - P.src_k.z) / P.src_k.x, d * (v - P.src_k.w) / P.src_k.y, d, 1.0);
    let xt = vec3<f32>(dot(P.rel[0], x), dot(P.rel[1], x), dot(P.rel[2], x));
    if (!(xt.z > P.misc.x) || !finite(xt.z)) { return; }
    let ut = floor(P.dst_k.x * xt.x / xt.z + P.dst_k.z);
    let vt = floor(P.dst_k.y * xt.y / xt.z + P.dst_k.w);
    // also rejects NaN
    if (!(ut >= 0.0 && vt >= 0.0 && ut < f32(P.dims.z) && vt < f32(P.dims.w))) { return; }
    let q = u32(vt) * P.dims.z + u32(ut);
    atomicMin(&zbuf[q], bitcast<u32>(xt.z));
}

@compute @workgroup_size(256)
fn warp_resolve(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let q = linear_id(wid, nwg, lid);
    if (q >= P.dims.z * P.dims.w) { return; }
    let bits = atomicLoad(&zbuf[q]);
    if (bits == EMPTY) {
        out_depth[q] = 0.0;
        out_mask[q] = 0.0;
    } else {
        out_depth[q] = bitcast<f32>(bits);
        out_mask[q] = 1.0;
    }
}
