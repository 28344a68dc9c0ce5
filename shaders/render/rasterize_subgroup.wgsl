// Backward compositing with subgroup reductions (compiled only where the adapter supports
// subgroups with at least 4 lanes): each subgroup sums its pixels' ten partial sums per splat
// with subgroupAdd, then the ≤ 16 subgroup totals are added in a fixed order. Hardware
// subgroup reductions are deterministic on a given adapter, so gradients stay bit-reproducible,
// and batches of 32 splats need only three barriers.

const SB: u32 = 32u;
const MAX_SG: u32 = 16u; // 64 pixels / 4 lanes
var<workgroup> g_xyzo: array<vec4<f32>, SB>;
var<workgroup> g_conic: array<vec4<f32>, SB>;
var<workgroup> g_color: array<vec4<f32>, SB>;
var<workgroup> g_slot: array<u32, SB>;
var<workgroup> g_part: array<f32, 5120>; // SB * MAX_SG * NQ
var<workgroup> g_max_last: atomic<u32>;
var<workgroup> g_end: u32;

@compute @workgroup_size(64)
fn rasterize_backward_subgroup(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(subgroup_size) sg_size: u32,
) {
    if (linear_group(wid, nwg) >= P.dims.z * P.dims.w) { return; }
    let t = tile_info(wid, nwg, lid);
    if (lid == 0u) { atomicStore(&g_max_last, t.start); }
    workgroupBarrier();
    var px = load_pixel(t);
    atomicMax(&g_max_last, px.last);
    workgroupBarrier();
    if (lid == 0u) { g_end = atomicLoad(&g_max_last); }
    let eff_end = workgroupUniformLoad(&g_end);
    let sg = lid / sg_size;
    let n_sg = (NPIX + sg_size - 1u) / sg_size;

    let nb = (eff_end - t.start + SB - 1u) / SB;
    for (var bi = 0u; bi < nb; bi++) {
        let bs = t.start + (nb - 1u - bi) * SB;
        let cnt = min(SB, eff_end - bs);
        if (lid < cnt) {
            let slot = isect_vals[bs + lid];
            let g = isect_gauss[slot];
            g_slot[lid] = slot;
            g_xyzo[lid] = proj[3u * g];
            g_conic[lid] = proj[3u * g + 1u];
            g_color[lid] = proj[3u * g + 2u];
        }
        workgroupBarrier();
        for (var jj = 0u; jj < cnt; jj++) {
            let j = cnt - 1u - jj;
            let c = pixel_step(&px, bs + j, g_xyzo[j], g_conic[j].xyz, g_color[j].xyz);
            let a = subgroupAdd(c.a);
            let b = subgroupAdd(c.b);
            let cc = subgroupAdd(c.c);
            if (lane == 0u) {
                let o = (j * MAX_SG + sg) * NQ;
                g_part[o] = a.x;
                g_part[o + 1u] = a.y;
                g_part[o + 2u] = a.z;
                g_part[o + 3u] = a.w;
                g_part[o + 4u] = b.x;
                g_part[o + 5u] = b.y;
                g_part[o + 6u] = cc.x;
                g_part[o + 7u] = cc.y;
                g_part[o + 8u] = cc.z;
                g_part[o + 9u] = cc.w;
            }
        }
        workgroupBarrier();
        for (var e = lid; e < cnt * NQ; e += NPIX) {
            let j = e / NQ;
            let q = e % NQ;
            var sum = 0.0;
            for (var i = 0u; i < n_sg; i++) { sum += g_part[(j * MAX_SG + i) * NQ + q]; }
            isect_grads[NQ * g_slot[j] + q] = sum;
        }
        workgroupBarrier();
    }
}
