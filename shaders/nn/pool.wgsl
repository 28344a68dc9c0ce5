// 2-D max pooling of NCHW maps (window k, stride s, implicit -inf padding, floor mode) and
// its adjoint. The forward keeps the flat input index of each window's maximum (the first
// one in scan order on ties, as torch does); the backward gathers, per input element, the
// gradients of the outputs whose maximum it was, so no atomics are needed.

struct Params {
    // n·c, h, w, total work items
    dims: vec4<u32>,
    // oh, ow, kh, kw
    out: vec4<u32>,
    // stride y, x, padding y, x
    sp: vec4<u32>,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;
@group(0) @binding(3) var<storage, read_write> arg: array<u32>;

@compute @workgroup_size(256)
fn max_pool(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    if i >= p.dims.w {
        return;
    }
    let ox = i % p.out.y;
    let oy = (i / p.out.y) % p.out.x;
    let plane = i / (p.out.x * p.out.y);
    let base = plane * p.dims.y * p.dims.z;
    var best = 0.0;
    var at = 0xffffffffu;
    for (var ky = 0u; ky < p.out.z; ky++) {
        let iy = i32(oy * p.sp.x + ky) - i32(p.sp.z);
        if iy < 0 || iy >= i32(p.dims.y) {
            continue;
        }
        for (var kx = 0u; kx < p.out.w; kx++) {
            let ix = i32(ox * p.sp.y + kx) - i32(p.sp.w);
            if ix < 0 || ix >= i32(p.dims.z) {
                continue;
            }
            let j = base + u32(iy) * p.dims.z + u32(ix);
            let v = src[j];
            // as torch: a NaN is taken (so it propagates)
            if at == 0xffffffffu || v > best || v != v {
                best = v;
                at = j;
            }
        }
    }
    dst[i] = best;
    arg[i] = at;
}

// src = output gradient, arg = forward maxima, dst = input gradient.
@compute @workgroup_size(256)
fn max_pool_backward(@builtin(workgroup_id) wid: vec3<u32>,
                     @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    if i >= p.dims.w {
        return;
    }
    let x = i % p.dims.z;
    let y = (i / p.dims.z) % p.dims.y;
    let plane = i / (p.dims.y * p.dims.z);
    // outputs whose window holds (y, x): oy·s ≤ y + pad < oy·s + k
    let ty = y + p.sp.z;
    let tx = x + p.sp.w;
    let oy_hi = min(ty / p.sp.x, p.out.x - 1u);
    let ox_hi = min(tx / p.sp.y, p.out.y - 1u);
    var oy_lo = 0u;
    if ty + 1u > p.out.z {
        oy_lo = (ty + 1u - p.out.z + p.sp.x - 1u) / p.sp.x;
    }
    var ox_lo = 0u;
    if tx + 1u > p.out.w {
        ox_lo = (tx + 1u - p.out.w + p.sp.y - 1u) / p.sp.y;
    }
    var s = 0.0;
    for (var oy = oy_lo; oy <= oy_hi; oy++) {
        for (var ox = ox_lo; ox <= ox_hi; ox++) {
            let o = (plane * p.out.x + oy) * p.out.y + ox;
            if arg[o] == i {
                s += src[o];
            }
        }
    }
    dst[i] = s;
}
