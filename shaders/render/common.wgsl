// Shared by the render kernels: camera/render parameters and the SH basis.
// Prepended to project.wgsl, bin.wgsl and rasterize.wgsl at load time.

struct Params {
    // Rows of the world-to-camera rotation, translation in .w.
    rot0: vec4<f32>,
    rot1: vec4<f32>,
    rot2: vec4<f32>,
    // fx, fy, cx, cy
    intr: vec4<f32>,
    // camera centre (world), .w unused
    cam_center: vec4<f32>,
    // background rgb, .w unused
    background: vec4<f32>,
    // near, far, eps2d, fov clamp factor
    clip: vec4<f32>,
    // width, height, tiles_x, tiles_y
    dims: vec4<u32>,
    // gaussians in this chunk, chunk offset, active SH degree, stored coeffs per channel
    counts: vec4<u32>,
    // detach view dir, total gaussians, intersections, unused
    flags: vec4<u32>,
    // gsplat's 16-px tile grid (x, y) that defines which pixels a splat may touch; whether an
    // opacity multiplier is bound (project.wgsl); unused
    grid16: vec4<u32>,
}

// gsplat culls per 16×16 tile; we composite on 8×8 tiles (P.dims.zw) and keep gsplat's result
// exactly by intersecting its 16-px tile rectangle with an opacity-aware bounding box.
const TILE: u32 = 16u;
const RTILE: u32 = 8u;
// Intersection slots per thread of the per-Gaussian gradient sums (rasterize.wgsl,
// sum_segments; read back in project_backward; `SEG` in raster.rs).
const SEG: u32 = 32u;
// vec4 per intersection slot of those sums (ten floats, the last two lanes zero): a vector store
// or load is one access where ten scalars are ten (on CPU adapters each access is a loop over
// lanes). `ISECT_GRAD_BYTES` in raster.rs is NQV * 16.
const NQV: u32 = 3u;
const ALPHA_MAX: f32 = 0.99;
const ALPHA_MIN: f32 = 0.00392156862745098; // 1/255
const T_MIN: f32 = 1e-4;

const SH_C0: f32 = 0.28209479177387814;
const SH_C1: f32 = 0.4886025119029199;
const SH_C2_0: f32 = 1.0925484305920792;
const SH_C2_1: f32 = -1.0925484305920792;
const SH_C2_2: f32 = 0.31539156525252005;
const SH_C2_3: f32 = -1.0925484305920792;
const SH_C2_4: f32 = 0.5462742152960396;
const SH_C3_0: f32 = -0.5900435899266435;
const SH_C3_1: f32 = 2.890611442640554;
const SH_C3_2: f32 = -0.4570457994644658;
const SH_C3_3: f32 = 0.3731763325901154;
const SH_C3_4: f32 = -0.4570457994644658;
const SH_C3_5: f32 = 1.445305721320277;
const SH_C3_6: f32 = -0.5900435899266435;

// Real SH basis up to degree 3 at unit direction d; entries above the degree are zero.
fn sh_basis(degree: u32, d: vec3<f32>) -> array<f32, 16> {
    var b: array<f32, 16>;
    b[0] = SH_C0;
    if (degree < 1u) { return b; }
    let x = d.x; let y = d.y; let z = d.z;
    b[1] = -SH_C1 * y;
    b[2] = SH_C1 * z;
    b[3] = -SH_C1 * x;
    if (degree < 2u) { return b; }
    let xx = x * x; let yy = y * y; let zz = z * z;
    b[4] = SH_C2_0 * x * y;
    b[5] = SH_C2_1 * y * z;
    b[6] = SH_C2_2 * (2.0 * zz - xx - yy);
    b[7] = SH_C2_3 * x * z;
    b[8] = SH_C2_4 * (xx - yy);
    if (degree < 3u) { return b; }
    b[9] = SH_C3_0 * y * (3.0 * xx - yy);
    b[10] = SH_C3_1 * x * y * z;
    b[11] = SH_C3_2 * y * (4.0 * zz - xx - yy);
    b[12] = SH_C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
    b[13] = SH_C3_4 * x * (4.0 * zz - xx - yy);
    b[14] = SH_C3_5 * z * (xx - yy);
    b[15] = SH_C3_6 * x * (xx - 3.0 * yy);
    return b;
}

// Gradient of Σ_k w_k·basis_k(d) with respect to the (unnormalised-independent) components of d.
fn sh_basis_vjp(degree: u32, d: vec3<f32>, w: array<f32, 16>) -> vec3<f32> {
    var g = vec3<f32>(0.0);
    if (degree < 1u) { return g; }
    let x = d.x; let y = d.y; let z = d.z;
    g += SH_C1 * vec3<f32>(-w[3], -w[1], w[2]);
    if (degree < 2u) { return g; }
    let xx = x * x; let yy = y * y; let zz = z * z;
    g += SH_C2_0 * w[4] * vec3<f32>(y, x, 0.0);
    g += SH_C2_1 * w[5] * vec3<f32>(0.0, z, y);
    g += SH_C2_2 * w[6] * vec3<f32>(-2.0 * x, -2.0 * y, 4.0 * z);
    g += SH_C2_3 * w[7] * vec3<f32>(z, 0.0, x);
    g += SH_C2_4 * w[8] * vec3<f32>(2.0 * x, -2.0 * y, 0.0);
    if (degree < 3u) { return g; }
    g += SH_C3_0 * w[9] * vec3<f32>(6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0);
    g += SH_C3_1 * w[10] * vec3<f32>(y * z, x * z, x * y);
    g += SH_C3_2 * w[11] * vec3<f32>(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z);
    g += SH_C3_3 * w[12] * vec3<f32>(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy);
    g += SH_C3_4 * w[13] * vec3<f32>(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z);
    g += SH_C3_5 * w[14] * vec3<f32>(2.0 * x * z, -2.0 * y * z, xx - yy);
    g += SH_C3_6 * w[15] * vec3<f32>(3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0);
    return g;
}

// 8-px tile rectangle [min, max) of the splat at xy (gsplat radius r, conic, opacity o).
// gsplat's 16-px rectangle (trunc as gsplat) ∩ the box of pixel centres where α = o·e^(−σ) can
// reach 1/255 (σ ≤ ln(255·o); with a small margin, so nothing that gsplat composites is lost).
fn raster_rect(xy: vec2<f32>, r: f32, conic: vec3<f32>, opac: f32) -> vec4<u32> {
    let g16 = vec2<f32>(f32(P.grid16.x), f32(P.grid16.y));
    let lo16 = clamp(trunc((xy - vec2<f32>(r)) / f32(TILE)), vec2<f32>(0.0), g16);
    let hi16 = clamp(trunc((xy + vec2<f32>(r)) / f32(TILE) + vec2<f32>(1.0)), vec2<f32>(0.0), g16);
    let g8 = vec2<f32>(f32(P.dims.z), f32(P.dims.w));
    let smax = log(255.0 * opac) * 1.001 + 1e-3;
    if (!(smax > 0.0)) { return vec4<u32>(0u); }
    let det = conic.x * conic.z - conic.y * conic.y;
    // axis extents of {d : ½dᵀΣ⁻¹d ≤ smax} with Σ = conic⁻¹
    let ext = sqrt(2.0 * smax * max(vec2<f32>(conic.z, conic.x) / det, vec2<f32>(0.0))) * 1.001 + vec2<f32>(0.01);
    let lo8 = clamp(floor((xy - ext - vec2<f32>(0.5)) / f32(RTILE)), vec2<f32>(0.0), g8);
    let hi8 = clamp(floor((xy + ext - vec2<f32>(0.5)) / f32(RTILE)) + vec2<f32>(1.0), vec2<f32>(0.0), g8);
    let lo = max(lo8, 2.0 * lo16);
    let hi = min(hi8, 2.0 * hi16);
    if (any(hi <= lo)) { return vec4<u32>(0u); }
    return vec4<u32>(vec2<u32>(lo), vec2<u32>(hi));
}

// Linear id of a workgroup in a (possibly 2-D split) dispatch.
fn linear_group(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}
