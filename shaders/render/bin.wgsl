// Tile binning: per-Gaussian tile counts in depth order, emission of (tile, slot) keys and the
// per-tile ranges of the sorted intersection list.

@group(0) @binding(0) var<storage, read> P: Params;
@group(0) @binding(1) var<storage, read> tiles_hit: array<u32>;
// Gaussian ids sorted by depth
@group(0) @binding(2) var<storage, read> depth_vals: array<u32>;
@group(0) @binding(3) var<storage, read_write> counts_sorted: array<u32>;
@group(0) @binding(4) var<storage, read_write> rank: array<u32>;
@group(0) @binding(5) var<storage, read> proj: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> offsets: array<u32>;
@group(0) @binding(7) var<storage, read_write> isect_keys: array<u32>;
@group(0) @binding(8) var<storage, read_write> isect_vals: array<u32>;
@group(0) @binding(9) var<storage, read_write> isect_gauss: array<u32>;
@group(0) @binding(10) var<storage, read> sorted_keys: array<u32>;
@group(0) @binding(11) var<storage, read_write> ranges: array<u32>;

@compute @workgroup_size(256)
fn gather_counts(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_group(wid, nwg) * 256u + lid;
    if (i >= P.flags.y) { return; }
    let g = depth_vals[i];
    counts_sorted[i] = tiles_hit[g];
    rank[g] = i;
}

// Intersections of the Gaussian at depth rank i go to slots offsets[i]..offsets[i+1]; the
// slot index travels through the tile sort as the value, so backward partial gradients land in
// the slot and each Gaussian sums its own contiguous range.
@compute @workgroup_size(256)
fn emit_intersections(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_group(wid, nwg) * 256u + lid;
    if (i >= P.flags.y) { return; }
    let g = depth_vals[i];
    if (tiles_hit[g] == 0u) { return; }
    let pr0 = proj[3u * g];
    let pr1 = proj[3u * g + 1u];
    let rect = raster_rect(pr0.xy, pr1.w, pr1.xyz, pr0.w);
    var k = offsets[i];
    for (var ty = rect.y; ty < rect.w; ty++) {
        for (var tx = rect.x; tx < rect.z; tx++) {
            isect_keys[k] = ty * P.dims.z + tx;
            isect_vals[k] = k;
            isect_gauss[k] = g;
            k++;
        }
    }
}

@compute @workgroup_size(256)
fn tile_ranges(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let k = linear_group(wid, nwg) * 256u + lid;
    let m = P.flags.z;
    if (k >= m) { return; }
    let t = sorted_keys[k];
    if (k == 0u || sorted_keys[k - 1u] != t) { ranges[2u * t] = k; }
    if (k + 1u == m || sorted_keys[k + 1u] != t) { ranges[2u * t + 1u] = k + 1u; }
}
