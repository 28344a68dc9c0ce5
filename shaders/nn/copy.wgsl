// Strided copy: dst[off_out + Σ c_d·so_d] = src[off_in + Σ c_d·si_d] over an 8-D index
// space (shape padded at the front with 1). Permute, slice, concat and pad are all this.
// SRC becomes f16 (by text) for the f16 → f32 cast.

alias SRC = f32;
// Consecutive elements per invocation (see RUN in elementwise.wgsl).
const RUN: u32 = 1u;

struct Params {
    shape: array<vec4<u32>, 2>,
    si: array<vec4<u32>, 2>,
    so: array<vec4<u32>, 2>,
    n: u32,
    off_in: u32,
    off_out: u32,
    _pad: u32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> src: array<SRC>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

// Offsets into src and dst of element i of the index space.
fn offsets(i: u32) -> vec2<u32> {
    var rem = i;
    var o = vec2<u32>(p.off_in, p.off_out);
    for (var d = 7i; d >= 0; d--) {
        let q = u32(d) / 4u;
        let r = u32(d) % 4u;
        let size = p.shape[q][r];
        if size > 1u {
            let cd = rem % size;
            rem = rem / size;
            o += cd * vec2<u32>(p.si[q][r], p.so[q][r]);
        }
    }
    return o;
}

@compute @workgroup_size(256)
fn copy(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i0 = ((wid.x + wid.y * nwg.x) * 256u + lid) * RUN;
    if i0 >= p.n {
        return;
    }
    let end = min(i0 + RUN, p.n);
    let size0 = p.shape[1][3];
    let step = vec2<u32>(p.si[1][3], p.so[1][3]);
    var o = offsets(i0);
    var c0 = i0 % size0;
    for (var i = i0; i < end; i++) {
        dst[o.y] = f32(src[o.x]);
        c0 += 1u;
        if c0 == size0 {
            c0 = 0u;
            o = offsets(i + 1u);
        } else {
            o += step;
        }
    }
}
