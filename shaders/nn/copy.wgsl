// Strided copy: dst[off_out + Σ c_d·so_d] = src[off_in + Σ c_d·si_d] over an 8-D index
// space (shape padded at the front with 1). Permute, slice, concat and pad are all this.
// SRC becomes f16 (by text) for the f16 → f32 cast.

alias SRC = f32;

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

@compute @workgroup_size(256)
fn copy(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    if i >= p.n {
        return;
    }
    var rem = i;
    var oi = p.off_in;
    var oo = p.off_out;
    for (var d = 7i; d >= 0; d--) {
        let q = u32(d) / 4u;
        let r = u32(d) % 4u;
        let size = p.shape[q][r];
        if size > 1u {
            let cd = rem % size;
            rem = rem / size;
            oi += cd * p.si[q][r];
            oo += cd * p.so[q][r];
        }
    }
    dst[oo] = f32(src[oi]);
}
