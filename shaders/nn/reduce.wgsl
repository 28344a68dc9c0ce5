// Sums over a set of axes: out[o] = scale · Σ_r x[off(o) + off(r)], where o runs over the
// kept axes and r over the reduced ones (each padded to rank 8 with their input strides).

struct Params {
    keep: array<vec4<u32>, 2>,
    sk: array<vec4<u32>, 2>,
    red: array<vec4<u32>, 2>,
    sr: array<vec4<u32>, 2>,
    n_out: u32,
    n_red: u32,
    scale: f32,
    _pad: u32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

const WG: u32 = 64u;
var<workgroup> part: array<f32, WG>;

fn keep_offset(o: u32) -> u32 {
    var rem = o;
    var off = 0u;
    for (var d = 7i; d >= 0; d--) {
        let q = u32(d) / 4u;
        let r = u32(d) % 4u;
        let size = p.keep[q][r];
        if size > 1u {
            off += (rem % size) * p.sk[q][r];
            rem = rem / size;
        }
    }
    return off;
}

fn red_offset(i: u32) -> u32 {
    var rem = i;
    var off = 0u;
    for (var d = 7i; d >= 0; d--) {
        let q = u32(d) / 4u;
        let r = u32(d) % 4u;
        let size = p.red[q][r];
        if size > 1u {
            off += (rem % size) * p.sr[q][r];
            rem = rem / size;
        }
    }
    return off;
}

// One invocation per output: for many outputs with short reductions.
@compute @workgroup_size(64)
fn sum_serial(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let o = (wid.x + wid.y * nwg.x) * WG + lid;
    if o >= p.n_out {
        return;
    }
    let base = keep_offset(o);
    var s = 0.0;
    for (var i = 0u; i < p.n_red; i++) {
        s += x[base + red_offset(i)];
    }
    out[o] = s * p.scale;
}

// One workgroup per output: for long reductions (tree sum of 64 strided partial sums).
@compute @workgroup_size(64)
fn sum_group(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let o = wid.x + wid.y * nwg.x;
    if o >= p.n_out {
        return;
    }
    let base = keep_offset(o);
    var s = 0.0;
    for (var i = lid; i < p.n_red; i += WG) {
        s += x[base + red_offset(i)];
    }
    part[lid] = s;
    workgroupBarrier();
    for (var h = WG / 2u; h > 0u; h /= 2u) {
        if lid < h {
            part[lid] += part[lid + h];
        }
        workgroupBarrier();
    }
    if lid == 0u {
        out[o] = part[0] * p.scale;
    }
}
