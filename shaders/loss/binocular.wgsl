// Binocular consistency loss (Binocular3DGS): the render of a camera shifted by b along the
// train camera's x axis is warped back into the train view with the disparity f·b / D of the
// train view's rendered depth D, and compared (L1) with the train image. See
// src/loss/binocular.rs for the definition and the gradients.
//
// The shift is purely horizontal, so a pixel samples the shifted render on its own row: one
// invocation per row walks the row left to right and scatters the bilinear weights' gradients
// into that row only, in a fixed order (deterministic, no atomics).

struct Params {
    // width, height, 0, 0
    dims: vec4<u32>,
    // f·b (px · scene units), weight / (3·W·H), alpha_min, 0
    coef: vec4<f32>,
}

@group(0) @binding(0) var<storage, read> P: Params;
// train view: alpha-weighted depth Σwz [H*W] and RGBA [H*W*4] (alpha in channel 3)
@group(0) @binding(1) var<storage, read> depth_l: array<f32>;
@group(0) @binding(2) var<storage, read> img_l: array<f32>;
// render at the shifted camera [H*W*4]
@group(0) @binding(3) var<storage, read> img_r: array<f32>;
// the train image [H*W*4]
@group(0) @binding(4) var<storage, read> target_l: array<f32>;
// per-pixel loss [H*W], ∂L/∂depth_l [H*W], ∂L/∂img_l [H*W*4] (alpha only), ∂L/∂img_r [H*W*4]
@group(0) @binding(5) var<storage, read_write> loss_px: array<f32>;
@group(0) @binding(6) var<storage, read_write> grad_depth: array<f32>;
@group(0) @binding(7) var<storage, read_write> grad_img_l: array<f32>;
@group(0) @binding(8) var<storage, read_write> grad_img_r: array<f32>;

fn sgn(x: f32) -> f32 {
    return select(select(0.0, -1.0, x < 0.0), 1.0, x > 0.0);
}

@compute @workgroup_size(64)
fn binocular_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let w = P.dims.x;
    let y = gid.x;
    if (y >= P.dims.y) { return; }
    let row = y * w;
    for (var x = 0u; x < w; x++) {
        let q = 4u * (row + x);
        grad_img_r[q] = 0.0;
        grad_img_r[q + 1u] = 0.0;
        grad_img_r[q + 2u] = 0.0;
        grad_img_r[q + 3u] = 0.0;
    }
    let fb = P.coef.x;
    let k = P.coef.y;
    for (var x = 0u; x < w; x++) {
        let p = row + x;
        let a = img_l[4u * p + 3u];
        var lp = 0.0;
        var gd = 0.0;
        var ga = 0.0;
        // !(a > t) also rejects NaN
        if (a > P.coef.z) {
            let d = depth_l[p] / a;
            if (d > 1e-6) {
                // pixel centres map to pixel centres: x + 0.5 − f·b/D = xs + 0.5
                let xs = f32(x) - fb / d;
                let x0f = floor(xs);
                if (x0f >= 0.0 && x0f + 1.0 <= f32(w - 1u)) {
                    let t = xs - x0f;
                    let r0 = 4u * (row + u32(x0f));
                    let r1 = r0 + 4u;
                    var dxs = 0.0;
                    for (var c = 0u; c < 3u; c++) {
                        let v0 = img_r[r0 + c];
                        let v1 = img_r[r1 + c];
                        let diff = (1.0 - t) * v0 + t * v1 - target_l[4u * p + c];
                        lp += k * abs(diff);
                        let g = k * sgn(diff);
                        grad_img_r[r0 + c] += g * (1.0 - t);
                        grad_img_r[r1 + c] += g * t;
                        dxs += g * (v1 - v0);
                    }
                    // xs = x − f·b/D, D = depth / alpha
                    let v_d = dxs * fb / (d * d);
                    gd = v_d / a;
                    ga = -v_d * d / a;
                }
            }
        }
        loss_px[p] = lp;
        grad_depth[p] = gd;
        grad_img_l[4u * p] = 0.0;
        grad_img_l[4u * p + 1u] = 0.0;
        grad_img_l[4u * p + 2u] = 0.0;
        grad_img_l[4u * p + 3u] = ga;
    }
}
