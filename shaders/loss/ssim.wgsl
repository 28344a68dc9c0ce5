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
// [3 * H*W] channel * H*W + pixel: (∂S/∂E[x], ∂S/∂E[x²], ∂S/∂E[xy], 0) (one vec4 access
// instead of three scalar ones: on CPU adapters each access is a loop over the lanes)
@group(0) @binding(3) var<storage, read_write> partials: array<vec4<f32>>;
// [tiles] per-tile (Σ SSIM, Σ |x - y|)
@group(0) @binding(4) var<storage, read_write> tile_sums: array<vec2<f32>>;
// [H*W*4] ∂L/∂pred, 0 in the alpha slot
@group(0) @binding(5) var<storage, read_write> grad: array<f32>;
// [4] loss, L1, SSIM, 0
@group(0) @binding(6) var<storage, read_write> loss_out: array<f32>;
@group(0) @binding(7) var<storage, read> partials_in: array<vec4<f32>>;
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
// Outputs per invocation along a row (horizontal pass) or a column (vertical pass): each
// invocation keeps the L + 10 inputs of its run in registers instead of reading 11 per output
// from workgroup memory. L divides T; the text is specialised per adapter (src/loss/mod.rs:
// 16 on CPU adapters, where every workgroup-memory read is a per-lane gather; 1 elsewhere).
// Each output sums the same taps in the same order whatever L is.
const L: u32 = 1u;
// runs of L per row of T
const RUNS: u32 = 16u;
// invocations holding a partial sum after the vertical pass (T * RUNS), a power of two
const ACTIVE: u32 = 256u;
// invocations per workgroup of ssim_forward and ssim_backward: max(ACTIVE, 32) (the
// horizontal pass has 26 runs at L = 16); fewer idle lanes to switch at each barrier on CPU
// adapters
const WG: u32 = 256u;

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

// The blur helpers take their 11 inputs as array values indexed by constants only, so the
// runs below keep them in registers (a shift register per run).
struct HBlur {
    m: vec4<f32>,
    mxy: f32,
}

// Σ_k w_k·(x, y, x², y²)_k and Σ_k w_k·x_k·y_k, in tap order; xy[k] = (x_k, y_k).
fn hblur(xy: array<vec2<f32>, 11>) -> HBlur {
    var m = vec4<f32>(0.0);
    var mxy = 0.0;
    m += tap(0u) * vec4<f32>(xy[0].x, xy[0].y, xy[0].x * xy[0].x, xy[0].y * xy[0].y);
    mxy += tap(0u) * xy[0].x * xy[0].y;
    m += tap(1u) * vec4<f32>(xy[1].x, xy[1].y, xy[1].x * xy[1].x, xy[1].y * xy[1].y);
    mxy += tap(1u) * xy[1].x * xy[1].y;
    m += tap(2u) * vec4<f32>(xy[2].x, xy[2].y, xy[2].x * xy[2].x, xy[2].y * xy[2].y);
    mxy += tap(2u) * xy[2].x * xy[2].y;
    m += tap(3u) * vec4<f32>(xy[3].x, xy[3].y, xy[3].x * xy[3].x, xy[3].y * xy[3].y);
    mxy += tap(3u) * xy[3].x * xy[3].y;
    m += tap(4u) * vec4<f32>(xy[4].x, xy[4].y, xy[4].x * xy[4].x, xy[4].y * xy[4].y);
    mxy += tap(4u) * xy[4].x * xy[4].y;
    m += tap(5u) * vec4<f32>(xy[5].x, xy[5].y, xy[5].x * xy[5].x, xy[5].y * xy[5].y);
    mxy += tap(5u) * xy[5].x * xy[5].y;
    m += tap(6u) * vec4<f32>(xy[6].x, xy[6].y, xy[6].x * xy[6].x, xy[6].y * xy[6].y);
    mxy += tap(6u) * xy[6].x * xy[6].y;
    m += tap(7u) * vec4<f32>(xy[7].x, xy[7].y, xy[7].x * xy[7].x, xy[7].y * xy[7].y);
    mxy += tap(7u) * xy[7].x * xy[7].y;
    m += tap(8u) * vec4<f32>(xy[8].x, xy[8].y, xy[8].x * xy[8].x, xy[8].y * xy[8].y);
    mxy += tap(8u) * xy[8].x * xy[8].y;
    m += tap(9u) * vec4<f32>(xy[9].x, xy[9].y, xy[9].x * xy[9].x, xy[9].y * xy[9].y);
    mxy += tap(9u) * xy[9].x * xy[9].y;
    m += tap(10u) * vec4<f32>(xy[10].x, xy[10].y, xy[10].x * xy[10].x, xy[10].y * xy[10].y);
    mxy += tap(10u) * xy[10].x * xy[10].y;
    return HBlur(m, mxy);
}

// Σ_k w_k·h_k and Σ_k w_k·hxy_k, in tap order.
fn vblur(h: array<vec4<f32>, 11>, hxy: array<f32, 11>) -> HBlur {
    var m = vec4<f32>(0.0);
    var mxy = 0.0;
    m += tap(0u) * h[0];
    mxy += tap(0u) * hxy[0];
    m += tap(1u) * h[1];
    mxy += tap(1u) * hxy[1];
    m += tap(2u) * h[2];
    mxy += tap(2u) * hxy[2];
    m += tap(3u) * h[3];
    mxy += tap(3u) * hxy[3];
    m += tap(4u) * h[4];
    mxy += tap(4u) * hxy[4];
    m += tap(5u) * h[5];
    mxy += tap(5u) * hxy[5];
    m += tap(6u) * h[6];
    mxy += tap(6u) * hxy[6];
    m += tap(7u) * h[7];
    mxy += tap(7u) * hxy[7];
    m += tap(8u) * h[8];
    mxy += tap(8u) * hxy[8];
    m += tap(9u) * h[9];
    mxy += tap(9u) * hxy[9];
    m += tap(10u) * h[10];
    mxy += tap(10u) * hxy[10];
    return HBlur(m, mxy);
}

// Σ_k w_k·p_k in tap order.
fn blur3(p: array<vec3<f32>, 11>) -> vec3<f32> {
    var m = vec3<f32>(0.0);
    m += tap(0u) * p[0];
    m += tap(1u) * p[1];
    m += tap(2u) * p[2];
    m += tap(3u) * p[3];
    m += tap(4u) * p[4];
    m += tap(5u) * p[5];
    m += tap(6u) * p[6];
    m += tap(7u) * p[7];
    m += tap(8u) * p[8];
    m += tap(9u) * p[9];
    m += tap(10u) * p[10];
    return m;
}

// (x, y) of the halo
var<workgroup> s_xy: array<vec2<f32>, HALO_PX>;
// horizontally blurred (x, y, x², y²) and xy
var<workgroup> s_h: array<vec4<f32>, ROWS_PX>;
var<workgroup> s_hxy: array<f32, ROWS_PX>;
var<workgroup> s_red: array<vec2<f32>, WG>;

@compute @workgroup_size(WG)
fn ssim_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let tile = linear_group(wid, nwg);
    if (tile >= P.dims.w) { return; }
    let ox = (tile % P.dims.z) * T;
    let oy = (tile / P.dims.z) * T;
    let npx = P.dims.x * P.dims.y;
    var ssim_sum = 0.0;
    var l1_sum = 0.0;
    for (var c = 0u; c < 3u; c++) {
        // Zero padding: cells outside the image hold 0, so all five products are 0 there.
        for (var i = lid; i < HALO_PX; i += WG) {
            let q = halo_pixel(i, ox, oy);
            var xv = 0.0;
            var yv = 0.0;
            if (q >= 0) {
                xv = pred[4u * u32(q) + c];
                yv = target_rgb[3u * u32(q) + c];
            }
            s_xy[i] = vec2<f32>(xv, yv);
        }
        workgroupBarrier();
        // run i: halo row i / RUNS, output columns (i % RUNS) * L ..+ L
        for (var i = lid; i < S * RUNS; i += WG) {
            let row = i / RUNS;
            let col0 = (i % RUNS) * L;
            let base = row * S + col0;
            // xys[k]: halo column col0 + o + k of this row
            var xys = array<vec2<f32>, 11>(vec2<f32>(0.0), s_xy[base + 0u], s_xy[base + 1u], s_xy[base + 2u], s_xy[base + 3u], s_xy[base + 4u], s_xy[base + 5u], s_xy[base + 6u], s_xy[base + 7u], s_xy[base + 8u], s_xy[base + 9u]);
            for (var o = 0u; o < L; o++) {
                xys = array<vec2<f32>, 11>(xys[1], xys[2], xys[3], xys[4], xys[5], xys[6], xys[7], xys[8], xys[9], xys[10], s_xy[base + o + 10u]);
                let r = hblur(xys);
                s_h[row * T + col0 + o] = r.m;
                s_hxy[row * T + col0 + o] = r.mxy;
            }
        }
        workgroupBarrier();
        // run lid: output column lid % T, rows (lid / T) * L ..+ L
        if (lid < ACTIVE) {
            let cx = lid % T;
            let cy0 = (lid / T) * L;
            // hs[k], hxy[k]: rows cy0 + o + k of this column
            var hs = array<vec4<f32>, 11>(vec4<f32>(0.0), s_h[(cy0 + 0u) * T + cx], s_h[(cy0 + 1u) * T + cx], s_h[(cy0 + 2u) * T + cx], s_h[(cy0 + 3u) * T + cx], s_h[(cy0 + 4u) * T + cx], s_h[(cy0 + 5u) * T + cx], s_h[(cy0 + 6u) * T + cx], s_h[(cy0 + 7u) * T + cx], s_h[(cy0 + 8u) * T + cx], s_h[(cy0 + 9u) * T + cx]);
            var hxy = array<f32, 11>(0.0, s_hxy[(cy0 + 0u) * T + cx], s_hxy[(cy0 + 1u) * T + cx], s_hxy[(cy0 + 2u) * T + cx], s_hxy[(cy0 + 3u) * T + cx], s_hxy[(cy0 + 4u) * T + cx], s_hxy[(cy0 + 5u) * T + cx], s_hxy[(cy0 + 6u) * T + cx], s_hxy[(cy0 + 7u) * T + cx], s_hxy[(cy0 + 8u) * T + cx], s_hxy[(cy0 + 9u) * T + cx]);
            for (var o = 0u; o < L; o++) {
            let cy = cy0 + o;
            hs = array<vec4<f32>, 11>(hs[1], hs[2], hs[3], hs[4], hs[5], hs[6], hs[7], hs[8], hs[9], hs[10], s_h[(cy + 10u) * T + cx]);
            hxy = array<f32, 11>(hxy[1], hxy[2], hxy[3], hxy[4], hxy[5], hxy[6], hxy[7], hxy[8], hxy[9], hxy[10], s_hxy[(cy + 10u) * T + cx]);
            let px = ox + cx;
            let py = oy + cy;
            if (px >= P.dims.x || py >= P.dims.y) { continue; }
            let p = py * P.dims.x + px;
            let r = vblur(hs, hxy);
            let m = r.m;
            let mxy = r.mxy;
            let mx = m.x;
            let my = m.y;
            let a = 2.0 * mx * my + C1;
            let b = 2.0 * (mxy - mx * my) + C2;
            let cc = mx * mx + my * my + C1;
            let d = (m.z - mx * mx) + (m.w - my * my) + C2;
            let inv_cd = 1.0 / (cc * d);
            let s = a * b * inv_cd;
            ssim_sum += s;
            let centre = (cy + R) * S + cx + R;
            let xy = s_xy[centre];
            l1_sum += abs(xy.x - xy.y);
            // ∂S/∂E[x], ∂S/∂E[x²], ∂S/∂E[xy] with σx² = E[x²] - μx², σxy = E[xy] - μxμy.
            let d_mu = 2.0 * my * (b - a) * inv_cd + 2.0 * mx * s * (1.0 / d - 1.0 / cc);
            partials[c * npx + p] = vec4<f32>(d_mu, -s / d, 2.0 * a * inv_cd, 0.0);
            }
        }
        // The next channel overwrites the workgroup arrays.
        workgroupBarrier();
    }
    s_red[lid] = vec2<f32>(ssim_sum, l1_sum);
    workgroupBarrier();
    for (var step = ACTIVE / 2u; step > 0u; step >>= 1u) {
        if (lid < step) { s_red[lid] += s_red[lid + step]; }
        workgroupBarrier();
    }
    if (lid == 0u) { tile_sums[tile] = s_red[0]; }
}

// partials of one channel (E[x], E[x²], E[xy]) over the halo, then blurred horizontally
var<workgroup> s_p: array<vec3<f32>, HALO_PX>;
var<workgroup> s_ph: array<vec3<f32>, ROWS_PX>;

@compute @workgroup_size(WG)
fn ssim_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let tile = linear_group(wid, nwg);
    if (tile >= P.dims.w) { return; }
    let ox = (tile % P.dims.z) * T;
    let oy = (tile / P.dims.z) * T;
    let npx = P.dims.x * P.dims.y;
    let lambda = P.coef.x;
    let inv_n = P.coef.y;
    for (var c = 0u; c < 3u; c++) {
        // Partials are 0 outside the image: the map is same-size, so those pixels don't exist.
        for (var i = lid; i < HALO_PX; i += WG) {
            let q = halo_pixel(i, ox, oy);
            var v = vec3<f32>(0.0);
            if (q >= 0) {
                v = partials_in[c * npx + u32(q)].xyz;
            }
            s_p[i] = v;
        }
        workgroupBarrier();
        for (var i = lid; i < S * RUNS; i += WG) {
            let row = i / RUNS;
            let col0 = (i % RUNS) * L;
            let base = row * S + col0;
            var ps = array<vec3<f32>, 11>(vec3<f32>(0.0), s_p[base + 0u], s_p[base + 1u], s_p[base + 2u], s_p[base + 3u], s_p[base + 4u], s_p[base + 5u], s_p[base + 6u], s_p[base + 7u], s_p[base + 8u], s_p[base + 9u]);
            for (var o = 0u; o < L; o++) {
                ps = array<vec3<f32>, 11>(ps[1], ps[2], ps[3], ps[4], ps[5], ps[6], ps[7], ps[8], ps[9], ps[10], s_p[base + o + 10u]);
                s_ph[row * T + col0 + o] = blur3(ps);
            }
        }
        workgroupBarrier();
        if (lid < ACTIVE) {
            let cx = lid % T;
            let cy0 = (lid / T) * L;
            var hs = array<vec3<f32>, 11>(vec3<f32>(0.0), s_ph[(cy0 + 0u) * T + cx], s_ph[(cy0 + 1u) * T + cx], s_ph[(cy0 + 2u) * T + cx], s_ph[(cy0 + 3u) * T + cx], s_ph[(cy0 + 4u) * T + cx], s_ph[(cy0 + 5u) * T + cx], s_ph[(cy0 + 6u) * T + cx], s_ph[(cy0 + 7u) * T + cx], s_ph[(cy0 + 8u) * T + cx], s_ph[(cy0 + 9u) * T + cx]);
            for (var o = 0u; o < L; o++) {
            hs = array<vec3<f32>, 11>(hs[1], hs[2], hs[3], hs[4], hs[5], hs[6], hs[7], hs[8], hs[9], hs[10], s_ph[(cy0 + o + 10u) * T + cx]);
            let px = ox + cx;
            let py = oy + cy0 + o;
            if (px >= P.dims.x || py >= P.dims.y) { continue; }
            let p = py * P.dims.x + px;
            let g = blur3(hs);
            let x = pred[4u * p + c];
            let y = target_rgb[3u * p + c];
            let d_ssim = g.x + 2.0 * x * g.y + y * g.z;
            // sign(0) = 0, as torch's |x| backward.
            let d_l1 = sign(x - y);
            grad[4u * p + c] = ((1.0 - lambda) * d_l1 - lambda * d_ssim) * inv_n;
            if (c == 2u) { grad[4u * p + 3u] = 0.0; }
            }
        }
        workgroupBarrier();
    }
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
