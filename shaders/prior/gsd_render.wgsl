// The render half of the GSD prior (see src/prior/gsd_render.rs).
//
// align_fit:   one workgroup: least-squares scale and shift taking the monocular map m to the
//              rendered normalised depth d (or to 1/d when the map is inverse depth) over the
//              pixels where m ≠ 0 and both are finite with d > 0; two passes (means, then
//              centred moments), fixed-order reductions, so the fit is deterministic.
//              fit = [scale, shift, pixels, ok] (ok 0 with < 2 pixels or a constant map).
// align_apply: the aligned metric depth of every pixel, 0 (no depth) where m = 0, the fit
//              failed, or the fit gives no positive finite depth.
// (Frames move between the rasterizer's RGBA buffers and tensors through src/nn/bridge.rs.)

struct Params {
    // pixels (or elements); inverse (1: m is inverse depth); 0; 0
    dims: vec4<u32>,
}

@group(0) @binding(0) var<storage, read> P: Params;
@group(0) @binding(1) var<storage, read> mono: array<f32>;
@group(0) @binding(2) var<storage, read> depth: array<f32>;
@group(0) @binding(3) var<storage, read_write> fit: array<f32>;
@group(0) @binding(4) var<storage, read_write> aligned: array<f32>;

const WG: u32 = 256u;

var<workgroup> red: array<vec4<f32>, 256>;

fn finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + lid;
}

// (1, m, y) of a usable pixel, else 0.
fn sample(p: u32) -> vec3<f32> {
    let m = mono[p];
    let d = depth[p];
    if (m == 0.0 || !finite(m) || !finite(d) || !(d > 0.0)) {
        return vec3<f32>(0.0);
    }
    var y = d;
    if (P.dims.y == 1u) {
        y = 1.0 / d;
    }
    return vec3<f32>(1.0, m, y);
}

fn reduce(lid: u32, v: vec4<f32>) -> vec4<f32> {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        if (lid < s) {
            red[lid] = red[lid] + red[lid + s];
        }
        workgroupBarrier();
    }
    let out = red[0];
    workgroupBarrier();
    return out;
}

@compute @workgroup_size(256)
fn align_fit(@builtin(local_invocation_index) lid: u32) {
    let n = P.dims.x;
    var acc = vec4<f32>(0.0);
    for (var p = lid; p < n; p = p + WG) {
        acc = acc + vec4<f32>(sample(p), 0.0);
    }
    let sums = reduce(lid, acc);
    let count = sums.x;
    let mx = sums.y / max(count, 1.0);
    let my = sums.z / max(count, 1.0);
    var mom = vec4<f32>(0.0);
    for (var p = lid; p < n; p = p + WG) {
        let s = sample(p);
        if (s.x > 0.0) {
            let dm = s.y - mx;
            mom = mom + vec4<f32>(dm * dm, dm * (s.z - my), 0.0, 0.0);
        }
    }
    let m2 = reduce(lid, mom);
    if (lid == 0u) {
        let ok = count >= 2.0 && m2.x > 0.0;
        var scale = 0.0;
        var shift = 0.0;
        if (ok) {
            scale = m2.y / m2.x;
            shift = my - scale * mx;
        }
        fit[0] = scale;
        fit[1] = shift;
        fit[2] = count;
        fit[3] = select(0.0, 1.0, ok);
    }
}

@compute @workgroup_size(256)
fn align_apply(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let p = linear_id(wid, nwg, lid);
    if (p >= P.dims.x) { return; }
    let m = mono[p];
    var d = 0.0;
    if (fit[3] > 0.5 && m != 0.0 && finite(m)) {
        let y = fit[0] * m + fit[1];
        var z = y;
        if (P.dims.y == 1u) {
            z = 1.0 / y;
        }
        if (z > 0.0 && finite(z)) {
            d = z;
        }
    }
    aligned[p] = d;
}
