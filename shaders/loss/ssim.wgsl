// Photometric training loss (1-λ)·L1 + λ·(1 - SSIM) and its gradient (see src/loss/mod.rs).
//
// SSIM is the 3DGS one: 11-tap Gaussian (σ 1.5) filtered with zero padding, same-size map,
// C1 = 0.01², C2 = 0.03², mean over the map and the three channels.
//
// ssim_forward: per 16×16 tile (with a 5-pixel halo in workgroup memory), per channel: the
//   horizontal then vertical blur of x, y, x², y², xy, the SSIM map, and the map's partials with
//   respect to the three moments of x that depend on it (E[x], E[x²], E[xy]); per-tile sums of
//   SSIM and |x - y| for the loss.
// ssim_backward: the same tiling, blurring the partials back (the window is symmetric, so the
//   transpose of the zero-padded filter is itself) into ∂L/∂pred.
// loss_reduce: one workgroup sums the per-tile sums in a fixed order (no float atomics).

struct LossParams {
    // width, height, tiles across, tiles in all
    dims: vec4<u32>,
    // lambda, 1 / (H·W·3), unused, unused
    coef: vec4<f32>,
    // the 11 normalised Gaussian taps (12th is 0)
    win: array<vec4<f32>, 3>,
}

@group(0) @binding(0) var<uniform> P: LossParams;
// [H*W*4] rendered rgb + alpha (alpha ignored)
@group(0) @binding(1) var<storage, read> pred: array<f32>;
// [H*W*3] target rgb
@group(0) @binding(2) var<storage, read> target_rgb: array<f32>;
// [9 * H*W] planar: (channel * 3 + k) * H*W + pixel, k = ∂S/∂E[x], ∂S/∂E[x²], ∂S/∂E[xy]
@group(0) @binding(3) var<storage, read_write> partials: array<f32>;
// [tiles] per-tile (Σ SSIM, Σ |x - y|)
@group(0) @binding(4) var<storage, read_write> tile_sums: array<vec2<f32>>;
// [H*W*4] ∂L/∂pred, 0 in the alpha slot
@group(0) @binding(5) var<storage, read_write> grad: array<f32>;
// [4] loss, L1, SSIM, 0
@group(0) @binding(6) var<storage, read_write> loss_out: array<f32>;
@group(0) @binding(7) var<storage, read> partials_in: array<f32>;
@group(0) @binding(8) var<storage, read> tile_sums_in: array<vec2<f32>>;

const T: u32 = 16u;
const R: u32 = 5u;
const TAPS: u32 = 11u;
// tile plus halo on each side
const S: u32 = 26u;
const HALO_PX: u32 = 676u;      // S * S
const ROWS_PX: u32 = 416u;      // S rows × T columns after the horizontal pass
const C1: f32 = 0.0001;
const C2: f32 = 0.0009;

fn tap(k: u32) -> f32 {
    return P.win[k / 4u][k % 4u];
}

fn linear_group(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// Image pixel of halo cell i of the tile at (ox, oy), or -1 when outside the image.
fn halo_pixel(i: u32, ox: u32, oy: u32) -> i32 {
    let gx = i32(ox + i % S) - i32(R);
    let gy = i32(oy + i / S) - i32(R);
    if (gx < 0 || gy < 0 || gx >= i32(P.dims.x) || gy >= i32(P.dims.y)) { return -1; }
    return gy * i32(P.dims.x) + gx;
}

var<workgroup> s_x: array<f32, HALO_PX>;
var<workgroup> s_y: array<f32, HALO_PX>;
// horizontally blurred (x, y, x², y²) and xy
var<workgroup> s_h: array<vec4<f32>, ROWS_PX>;
var<workgroup> s_hxy: array<f32, ROWS_PX>;
var<workgroup> s_red: array<vec2<f32>, 256>;

@compute @workgroup_size(16, 16)
fn ssim_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let tile = linear_group(wid, nwg);
    if (tile >= P.dims.w) { return; }
    let ox = (tile % P.dims.z) * T;
    let oy = (tile / P.dims.z) * T;
    let px = ox + lid3.x;
    let py = oy + lid3.y;
    let inside = px < P.dims.x && py < P.dims.y;
    let npx = P.dims.x * P.dims.y;
    let p = py * P.dims.x + px;
    var ssim_sum = 0.0;
    var l1_sum = 0.0;
    for (var c = 0u; c < 3u; c++) {
        // Zero padding: cells outside the image hold 0, so all five products are 0 there.
        for (var i = lid; i < HALO_PX; i += 256u) {
            let q = halo_pixel(i, ox, oy);
            var xv = 0.0;
            var yv = 0.0;
            if (q >= 0) {
                xv = pred[4u * u32(q) + c];
                yv = target_rgb[3u * u32(q) + c];
            }
            s_x[i] = xv;
            s_y[i] = yv;
        }
        workgroupBarrier();
        for (var i = lid; i < ROWS_PX; i += 256u) {
            let base = (i / T) * S + i % T;
            var m = vec4<f32>(0.0);
            var mxy = 0.0;
            for (var k = 0u; k < TAPS; k++) {
                let w = tap(k);
                let a = s_x[base + k];
                let b = s_y[base + k];
                m += w * vec4<f32>(a, b, a * a, b * b);
                mxy += w * a * b;
            }
            s_h[i] = m;
            s_hxy[i] = mxy;
        }
        workgroupBarrier();
        if (inside) {
            var m = vec4<f32>(0.0);
            var mxy = 0.0;
            for (var k = 0u; k < TAPS; k++) {
                let w = tap(k);
                let i = (lid3.y + k) * T + lid3.x;
                m += w * s_h[i];
                mxy += w * s_hxy[i];
            }
            let mx = m.x;
            let my = m.y;
            let a = 2.0 * mx * my + C1;
            let b = 2.0 * (mxy - mx * my) + C2;
            let cc = mx * mx + my * my + C1;
            let d = (m.z - mx * mx) + (m.w - my * my) + C2;
            let inv_cd = 1.0 / (cc * d);
            let s = a * b * inv_cd;
            ssim_sum += s;
            let centre = (lid3.y + R) * S + lid3.x + R;
            l1_sum += abs(s_x[centre] - s_y[centre]);
            // ∂S/∂E[x], ∂S/∂E[x²], ∂S/∂E[xy] with σx² = E[x²] - μx², σxy = E[xy] - μxμy.
            let d_mu = 2.0 * my * (b - a) * inv_cd + 2.0 * mx * s * (1.0 / d - 1.0 / cc);
            partials[(c * 3u) * npx + p] = d_mu;
            partials[(c * 3u + 1u) * npx + p] = -s / d;
            partials[(c * 3u + 2u) * npx + p] = 2.0 * a * inv_cd;
        }
        // The next channel overwrites the workgroup arrays.
        workgroupBarrier();
    }
    s_red[lid] = vec2<f32>(ssim_sum, l1_sum);
    workgroupBarrier();
    for (var step = 128u; step > 0u; step >>= 1u) {
        if (lid < step) { s_red[lid] += s_red[lid + step]; }
        workgroupBarrier();
    }
    if (lid == 0u) { tile_sums[tile] = s_red[0]; }
}

// partials of one channel (E[x], E[x²], E[xy]) over the halo, then blurred horizontally
var<workgroup> s_p: array<vec3<f32>, HALO_PX>;
var<workgroup> s_ph: array<vec3<f32>, ROWS_PX>;

@compute @workgroup_size(16, 16)
fn ssim_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let tile = linear_group(wid, nwg);
    if (tile >= P.dims.w) { return; }
    let ox = (tile % P.dims.z) * T;
    let oy = (tile / P.dims.z) * T;
    let px = ox + lid3.x;
    let py = oy + lid3.y;
    let inside = px < P.dims.x && py < P.dims.y;
    let npx = P.dims.x * P.dims.y;
    let p = py * P.dims.x + px;
    let lambda = P.coef.x;
    let inv_n = P.coef.y;
    for (var c = 0u; c < 3u; c++) {
        // Partials are 0 outside the image: the map is same-size, so those pixels don't exist.
        for (var i = lid; i < HALO_PX; i += 256u) {
            let q = halo_pixel(i, ox, oy);
            var v = vec3<f32>(0.0);
            if (q >= 0) {
                let j = c * 3u * npx + u32(q);
                v = vec3<f32>(partials_in[j], partials_in[j + npx], partials_in[j + 2u * npx]);
            }
            s_p[i] = v;
        }
        workgroupBarrier();
        for (var i = lid; i < ROWS_PX; i += 256u) {
            let base = (i / T) * S + i % T;
            var m = vec3<f32>(0.0);
            for (var k = 0u; k < TAPS; k++) { m += tap(k) * s_p[base + k]; }
            s_ph[i] = m;
        }
        workgroupBarrier();
        if (inside) {
            var g = vec3<f32>(0.0);
            for (var k = 0u; k < TAPS; k++) {
                let i = (lid3.y + k) * T + lid3.x;
                g += tap(k) * s_ph[i];
            }
            let x = pred[4u * p + c];
            let y = target_rgb[3u * p + c];
            let d_ssim = g.x + 2.0 * x * g.y + y * g.z;
            // sign(0) = 0, as torch's |x| backward.
            let d_l1 = sign(x - y);
            grad[4u * p + c] = ((1.0 - lambda) * d_l1 - lambda * d_ssim) * inv_n;
        }
        workgroupBarrier();
    }
    if (inside) { grad[4u * p + 3u] = 0.0; }
}

var<workgroup> s_sum: array<vec2<f32>, 256>;

@compute @workgroup_size(256)
fn loss_reduce(@builtin(local_invocation_index) lid: u32) {
    var acc = vec2<f32>(0.0);
    for (var i = lid; i < P.dims.w; i += 256u) { acc += tile_sums_in[i]; }
    s_sum[lid] = acc;
    workgroupBarrier();
    for (var step = 128u; step > 0u; step >>= 1u) {
        if (lid < step) { s_sum[lid] += s_sum[lid + step]; }
        workgroupBarrier();
    }
    if (lid == 0u) {
        let lambda = P.coef.x;
        let ssim = s_sum[0].x * P.coef.y;
        let l1 = s_sum[0].y * P.coef.y;
        loss_out[0] = (1.0 - lambda) * l1 + lambda * (1.0 - ssim);
        loss_out[1] = l1;
        loss_out[2] = ssim;
        loss_out[3] = 0.0;
    }
}
