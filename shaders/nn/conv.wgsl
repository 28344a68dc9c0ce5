// im2col and its adjoint col2im for NCHW conv2d. col is [N][C·KH·KW][OH·OW] with rows
// ordered (c, ky, kx), so the rows of group g are one contiguous block.

struct Params {
    // n, c, h, w
    input: vec4<u32>,
    // kh, kw, oh, ow
    kernel: vec4<u32>,
    // stride y, x, padding y, x
    sp: vec4<u32>,
    // dilation y, x, total work items, _
    dil: vec4<u32>,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

// One invocation per (n, row (c, ky, kx), oy): a run of OW outputs, so that the index
// arithmetic (integer divisions by uniforms, which CPU adapters scalarise) is per run.
@compute @workgroup_size(64)
fn im2col(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid;
    if i >= p.dil.z {
        return;
    }
    let kk = p.kernel.x * p.kernel.y;
    let oy = i % p.kernel.z;
    let row = (i / p.kernel.z) % (p.input.y * kk);
    let n = i / (p.kernel.z * p.input.y * kk);
    let c = row / kk;
    let ky = (row % kk) / p.kernel.y;
    let kx = row % p.kernel.y;
    let iy = i32(oy * p.sp.x + ky * p.dil.x) - i32(p.sp.z);
    let out = ((n * p.input.y * kk + row) * p.kernel.z + oy) * p.kernel.w;
    let y_ok = iy >= 0 && iy < i32(p.input.z);
    let src_row = ((n * p.input.y + c) * p.input.z + u32(max(iy, 0))) * p.input.w;
    var ix = i32(kx * p.dil.y) - i32(p.sp.w);
    for (var ox = 0u; ox < p.kernel.w; ox++) {
        var v = 0.0;
        if y_ok && ix >= 0 && ix < i32(p.input.w) {
            v = src[src_row + u32(ix)];
        }
        dst[out + ox] = v;
        ix += i32(p.sp.y);
    }
}

// dx[n, c, y, x] = Σ over taps (ky, kx) that read (y, x) of dcol[n, (c, ky, kx), (oy, ox)]
// (`px_major` false) or of dcol[(n, oy, ox), (c, ky, kx)] (true, the adjoint of im2col_px).
fn col2im_at(i: u32, px_major: bool) -> f32 {
    let x = i % p.input.w;
    let y = (i / p.input.w) % p.input.z;
    let c = (i / (p.input.w * p.input.z)) % p.input.y;
    let n = i / (p.input.w * p.input.z * p.input.y);
    let l = p.kernel.z * p.kernel.w;
    let kk = p.kernel.x * p.kernel.y;
    var s = 0.0;
    for (var ky = 0u; ky < p.kernel.x; ky++) {
        let ty = i32(y + p.sp.z) - i32(ky * p.dil.x);
        if ty < 0 || ty % i32(p.sp.x) != 0 {
            continue;
        }
        let oy = u32(ty) / p.sp.x;
        if oy >= p.kernel.z {
            continue;
        }
        for (var kx = 0u; kx < p.kernel.y; kx++) {
            let tx = i32(x + p.sp.w) - i32(kx * p.dil.y);
            if tx < 0 || tx % i32(p.sp.y) != 0 {
                continue;
            }
            let ox = u32(tx) / p.sp.y;
            if ox >= p.kernel.w {
                continue;
            }
            let tap = c * kk + ky * p.kernel.y + kx;
            let px = oy * p.kernel.w + ox;
            if px_major {
                s += src[(n * l + px) * p.input.y * kk + tap];
            } else {
                s += src[(n * p.input.y * kk + tap) * l + px];
            }
        }
    }
    return s;
}

@compute @workgroup_size(256)
fn col2im(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    if i >= p.dil.z {
        return;
    }
    dst[i] = col2im_at(i, false);
}

// Pixel-major im2col for groups = 1: col is [N·OH·OW][C·KH·KW], one row per output pixel
// with columns ordered (c, ky, kx) as the weight [OC, C, KH, KW] is, so conv2d is the GEMM
// col · Wᵀ with the weight as the right-hand operand (f16 weights stay f16, and the pixel
// count, usually the larger side, is the row count). One invocation per (n, pixel, c) writes
// its KH·KW contiguous taps.
@compute @workgroup_size(64)
fn im2col_px(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid;
    if i >= p.dil.z {
        return;
    }
    let c = i % p.input.y;
    let px = i / p.input.y;
    let ox = px % p.kernel.w;
    let oy = (px / p.kernel.w) % p.kernel.z;
    let n = px / (p.kernel.w * p.kernel.z);
    var out = i * p.kernel.x * p.kernel.y;
    let plane = (n * p.input.y + c) * p.input.z;
    for (var ky = 0u; ky < p.kernel.x; ky++) {
        let iy = i32(oy * p.sp.x + ky * p.dil.x) - i32(p.sp.z);
        let y_ok = iy >= 0 && iy < i32(p.input.z);
        let src_row = (plane + u32(max(iy, 0))) * p.input.w;
        for (var kx = 0u; kx < p.kernel.y; kx++) {
            let ix = i32(ox * p.sp.y + kx * p.dil.y) - i32(p.sp.w);
            var v = 0.0;
            if y_ok && ix >= 0 && ix < i32(p.input.w) {
                v = src[src_row + u32(ix)];
            }
            dst[out] = v;
            out += 1u;
        }
    }
}

@compute @workgroup_size(256)
fn col2im_px(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    if i >= p.dil.z {
        return;
    }
    dst[i] = col2im_at(i, true);
}
