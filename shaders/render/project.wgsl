// Per-Gaussian projection (EWA splatting, 3DGS/gsplat conventions) and its backward.
// Inputs are bound per chunk of Gaussians (index i); per-Gaussian outputs are global (index g).

@group(0) @binding(0) var<storage, read> P: Params;
@group(0) @binding(1) var<storage, read> means: array<f32>;
@group(0) @binding(2) var<storage, read> log_scales: array<f32>;
@group(0) @binding(3) var<storage, read> quats: array<f32>;
@group(0) @binding(4) var<storage, read> opacities: array<f32>;
@group(0) @binding(5) var<storage, read> sh: array<f32>;
// 3 vec4 per Gaussian: (x, y, depth, opacity), (conic a, b, c, radius), (r, g, b, 0)
@group(0) @binding(6) var<storage, read_write> proj: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> tiles_hit: array<u32>;
@group(0) @binding(8) var<storage, read_write> depth_keys: array<u32>;
@group(0) @binding(9) var<storage, read_write> depth_vals: array<u32>;

// backward only
@group(0) @binding(10) var<storage, read> rank: array<u32>;
@group(0) @binding(11) var<storage, read> offsets: array<u32>;
// per-intersection partial sums, three vec4 each (rasterize.wgsl, NQV), split over four
// bindings (each ≤ the storage-binding limit; P.flags.w intersections per part)
@group(0) @binding(12) var<storage, read> isect_grads0: array<vec4<f32>>;
@group(0) @binding(21) var<storage, read> isect_grads1: array<vec4<f32>>;
@group(0) @binding(22) var<storage, read> isect_grads2: array<vec4<f32>>;
@group(0) @binding(23) var<storage, read> isect_grads3: array<vec4<f32>>;
// per block of SEG slots, the sums of its first and last run (rasterize.wgsl, sum_segments)
@group(0) @binding(25) var<storage, read> seg_head: array<vec4<f32>>;
@group(0) @binding(26) var<storage, read> seg_tail: array<vec4<f32>>;
@group(0) @binding(13) var<storage, read_write> v_means: array<f32>;
@group(0) @binding(14) var<storage, read_write> v_log_scales: array<f32>;
@group(0) @binding(15) var<storage, read_write> v_quats: array<f32>;
@group(0) @binding(16) var<storage, read_write> v_opacities: array<f32>;
@group(0) @binding(17) var<storage, read_write> v_sh: array<f32>;
// per Gaussian: Σ‖∂L/∂mean2d‖ (NDC units, as 3DGS), visible count, max radius (px)
@group(0) @binding(18) var<storage, read_write> stats: array<f32>;
@group(0) @binding(19) var<storage, read> proj_in: array<vec4<f32>>;
// per Gaussian ∂L/∂(mean2d.x, mean2d.y, conic a, b, c): for parity tests and diagnostics
@group(0) @binding(20) var<storage, read_write> v_proj2d: array<f32>;
// Optional per-Gaussian opacity multiplier (DropGaussian: 0 = dropped, 1/(1−p) = kept), read
// only when P.grid16.z != 0 (else a dummy is bound).
@group(0) @binding(24) var<storage, read> opacity_mult: array<f32>;

fn world_rot() -> mat3x3<f32> {
    // rows in the uniform; mat3x3 takes columns
    return transpose(mat3x3<f32>(P.rot0.xyz, P.rot1.xyz, P.rot2.xyz));
}

fn world_trans() -> vec3<f32> {
    return vec3<f32>(P.rot0.w, P.rot1.w, P.rot2.w);
}

fn quat_to_rot(q: vec4<f32>) -> mat3x3<f32> {
    let w = q.x; let x = q.y; let y = q.z; let z = q.w;
    // columns of the rotation matrix of unit quaternion (w, x, y, z)
    return mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        vec3<f32>(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        vec3<f32>(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}

fn load_mean(i: u32) -> vec3<f32> {
    return vec3<f32>(means[3u * i], means[3u * i + 1u], means[3u * i + 2u]);
}

fn load_scale(i: u32) -> vec3<f32> {
    return exp(vec3<f32>(log_scales[3u * i], log_scales[3u * i + 1u], log_scales[3u * i + 2u]));
}

fn load_quat(i: u32) -> vec4<f32> {
    return vec4<f32>(quats[4u * i], quats[4u * i + 1u], quats[4u * i + 2u], quats[4u * i + 3u]);
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// The multiplier of chunk-local Gaussian i; exactly 1 without one, so plain renders are
// bit-identical to before.
fn opacity_scale(i: u32) -> f32 {
    if (P.grid16.z == 0u) { return 1.0; }
    return opacity_mult[i];
}

// Jacobian of the perspective projection at p with the 3DGS/gsplat clamp of x/z, y/z
// (keeps far off-screen Gaussians from getting huge footprints). Third row is zero.
struct Persp {
    J: mat3x3<f32>,
    tx: f32,
    ty: f32,
    clamped_x: bool,
    clamped_y: bool,
}

fn persp_jacobian(p: vec3<f32>) -> Persp {
    let fx = P.intr.x; let fy = P.intr.y;
    let lim_x = P.clip.w * 0.5 * f32(P.dims.x) / fx;
    let lim_y = P.clip.w * 0.5 * f32(P.dims.y) / fy;
    let rx = p.x / p.z; let ry = p.y / p.z;
    var out: Persp;
    out.tx = p.z * clamp(rx, -lim_x, lim_x);
    out.ty = p.z * clamp(ry, -lim_y, lim_y);
    out.clamped_x = rx < -lim_x || rx > lim_x;
    out.clamped_y = ry < -lim_y || ry > lim_y;
    let rz = 1.0 / p.z; let rz2 = rz * rz;
    out.J = mat3x3<f32>(
        vec3<f32>(fx * rz, 0.0, 0.0),
        vec3<f32>(0.0, fy * rz, 0.0),
        vec3<f32>(-fx * out.tx * rz2, -fy * out.ty * rz2, 0.0),
    );
    return out;
}

// Everything of the EWA projection of chunk-local Gaussian i that forward and backward share.
struct Projected {
    p: vec3<f32>,     // view-space mean
    q: vec4<f32>,     // unnormalised quaternion
    R: mat3x3<f32>,   // rotation of q/|q|
    s: vec3<f32>,     // scales
    M: mat3x3<f32>,   // R·diag(s)
    V: mat3x3<f32>,   // 3D covariance M·Mᵀ
    pj: Persp,
    cov2d: vec3<f32>, // (a, b, c) of J·W·V·Wᵀ·Jᵀ plus the low-pass on the diagonal
}

fn project_gaussian(i: u32) -> Projected {
    var o: Projected;
    let W = world_rot();
    o.p = W * load_mean(i) + world_trans();
    o.q = load_quat(i);
    o.R = quat_to_rot(o.q / length(o.q));
    o.s = load_scale(i);
    o.M = mat3x3<f32>(o.R[0] * o.s.x, o.R[1] * o.s.y, o.R[2] * o.s.z);
    o.V = o.M * transpose(o.M);
    o.pj = persp_jacobian(o.p);
    let T = o.pj.J * W;
    let cov = T * o.V * transpose(T);
    o.cov2d = vec3<f32>(cov[0][0] + P.clip.z, cov[1][0], cov[1][1] + P.clip.z);
    return o;
}

fn coeff(i: u32, k: u32) -> vec3<f32> {
    let base = (i * P.counts.w + k) * 3u;
    return vec3<f32>(sh[base], sh[base + 1u], sh[base + 2u]);
}

fn view_dir(mean: vec3<f32>) -> vec3<f32> {
    return mean - P.cam_center.xyz;
}

@compute @workgroup_size(256)
fn project_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_group(wid, nwg) * 256u + lid;
    if (i >= P.counts.x) { return; }
    let g = P.counts.y + i;
    tiles_hit[g] = 0u;
    depth_keys[g] = 0xffffffffu;
    depth_vals[g] = g;
    proj[3u * g] = vec4<f32>(0.0);
    proj[3u * g + 1u] = vec4<f32>(0.0);
    proj[3u * g + 2u] = vec4<f32>(0.0);

    let mean = load_mean(i);
    let pg = project_gaussian(i);
    let p = pg.p;
    if (!(p.z > P.clip.x && p.z < P.clip.y)) { return; }
    if (!(length(pg.q) > 0.0)) { return; }
    let a = pg.cov2d.x;
    let b = pg.cov2d.y;
    let c = pg.cov2d.z;
    let det = a * c - b * b;
    if (!(det > 0.0)) { return; }
    let conic = vec3<f32>(c, -b, a) / det;
    let mid = 0.5 * (a + c);
    let lambda = mid + sqrt(max(0.1, mid * mid - det));
    let radius = ceil(3.0 * sqrt(lambda));
    let xy = vec2<f32>(P.intr.x * p.x / p.z + P.intr.z, P.intr.y * p.y / p.z + P.intr.w);
    // Scaled after the sigmoid, so a kept Gaussian may exceed opacity 1: its alpha is clamped at
    // ALPHA_MAX like any other. A dropped one (×0) has an empty rectangle below: never drawn.
    let opac = sigmoid(opacities[i]) * opacity_scale(i);
    let rect = raster_rect(xy, radius, conic, opac);
    let area = (rect.z - rect.x) * (rect.w - rect.y);
    if (area == 0u) { return; }

    let d = normalize(view_dir(mean));
    let basis = sh_basis(P.counts.z, d);
    var color = vec3<f32>(0.0);
    let kmax = (P.counts.z + 1u) * (P.counts.z + 1u);
    for (var k = 0u; k < kmax; k++) {
        color += basis[k] * coeff(i, k);
    }
    color = max(color + vec3<f32>(0.5), vec3<f32>(0.0));

    tiles_hit[g] = area;
    depth_keys[g] = bitcast<u32>(p.z);
    proj[3u * g] = vec4<f32>(xy, p.z, opac);
    proj[3u * g + 1u] = vec4<f32>(conic, radius);
    proj[3u * g + 2u] = vec4<f32>(color, 0.0);
}

// ∂L/∂q for unnormalised q, from ∂L/∂R of R(q/|q|).
fn quat_vjp(q: vec4<f32>, vR: mat3x3<f32>) -> vec4<f32> {
    let n = length(q);
    let u = q / n;
    let w = u.x; let x = u.y; let y = u.z; let z = u.w;
    // vR[col][row]; r(i,j) is math entry (row i, col j)
    let r00 = vR[0][0]; let r01 = vR[1][0]; let r02 = vR[2][0];
    let r10 = vR[0][1]; let r11 = vR[1][1]; let r12 = vR[2][1];
    let r20 = vR[0][2]; let r21 = vR[1][2]; let r22 = vR[2][2];
    let vu = 2.0 * vec4<f32>(
        -z * r01 + y * r02 + z * r10 - x * r12 - y * r20 + x * r21,
        y * r01 + z * r02 + y * r10 - 2.0 * x * r11 - w * r12 + z * r20 + w * r21 - 2.0 * x * r22,
        -2.0 * y * r00 + x * r01 + w * r02 + x * r10 + z * r12 - w * r20 + z * r21 - 2.0 * y * r22,
        -2.0 * z * r00 - w * r01 + x * r02 + w * r10 - 2.0 * z * r11 + y * r12 + x * r20 + y * r21,
    );
    // through the normalisation u = q/|q|
    return (vu - dot(vu, u) * u) / n;
}

struct IsectGrad {
    a: vec4<f32>,
    b: vec4<f32>,
    c: vec2<f32>,
}

// The ten partial sums of intersection slot k (which of the four parts holds it: P.flags.w).
fn load_isect_grad(k: u32) -> IsectGrad {
    let o = NQV * (k % P.flags.w);
    var g: IsectGrad;
    switch k / P.flags.w {
        case 0u: { g = IsectGrad(isect_grads0[o], isect_grads0[o + 1u], isect_grads0[o + 2u].xy); }
        case 1u: { g = IsectGrad(isect_grads1[o], isect_grads1[o + 1u], isect_grads1[o + 2u].xy); }
        case 2u: { g = IsectGrad(isect_grads2[o], isect_grads2[o + 1u], isect_grads2[o + 2u].xy); }
        default: { g = IsectGrad(isect_grads3[o], isect_grads3[o + 1u], isect_grads3[o + 2u].xy); }
    }
    return g;
}

fn write_zero_grads(i: u32) {
    for (var c = 0u; c < 3u; c++) {
        v_means[3u * i + c] = 0.0;
        v_log_scales[3u * i + c] = 0.0;
    }
    for (var c = 0u; c < 4u; c++) { v_quats[4u * i + c] = 0.0; }
    v_opacities[i] = 0.0;
    let n = P.counts.w * 3u;
    for (var c = 0u; c < n; c++) { v_sh[i * n + c] = 0.0; }
    for (var c = 0u; c < 5u; c++) { v_proj2d[5u * i + c] = 0.0; }
}

@compute @workgroup_size(256)
fn project_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_group(wid, nwg) * 256u + lid;
    if (i >= P.counts.x) { return; }
    let g = P.counts.y + i;
    let pr0 = proj_in[3u * g];
    let pr1 = proj_in[3u * g + 1u];
    let pr2 = proj_in[3u * g + 2u];
    let radius = pr1.w;
    if (radius <= 0.0) {
        write_zero_grads(i);
        return;
    }

    // This Gaussian's summed per-intersection partial sums (sum_segments): stored at its first
    // slot when its segment lies in one block of SEG slots, else the tail of its first block
    // plus the heads of the following ones, in a fixed order (determinism).
    let r = rank[g];
    let s0 = offsets[r];
    let s1 = offsets[r + 1u];
    var sa = vec4<f32>(0.0);
    var sb = vec4<f32>(0.0);
    var sc = vec2<f32>(0.0);
    if (s1 > s0) {
        let b0 = s0 / SEG;
        let b1 = (s1 - 1u) / SEG;
        if (b0 == b1) {
            let p = load_isect_grad(s0);
            sa = p.a;
            sb = p.b;
            sc = p.c;
        } else {
            sa = seg_tail[NQV * b0];
            sb = seg_tail[NQV * b0 + 1u];
            sc = seg_tail[NQV * b0 + 2u].xy;
            for (var b = b0 + 1u; b <= b1; b++) {
                sa += seg_head[NQV * b];
                sb += seg_head[NQV * b + 1u];
                sc += seg_head[NQV * b + 2u].xy;
            }
        }
    }
    var acc: array<f32, 10>;
    acc[0] = sa.x; acc[1] = sa.y; acc[2] = sa.z; acc[3] = sa.w;
    acc[4] = sb.x; acc[5] = sb.y; acc[6] = sb.z; acc[7] = sb.w;
    acc[8] = sc.x; acc[9] = sc.y;
    let conic = pr1.xyz;
    let opac = pr0.w;
    // σ = ½a·dx² + b·dx·dy + ½c·dy², ∂L/∂σ = −o·s per pixel (s = vis·∂L/∂α)
    let v_conic = -opac * vec3<f32>(0.5 * acc[1], acc[2], 0.5 * acc[3]);
    let v_xy = -opac * vec2<f32>(conic.x * acc[4] + conic.y * acc[5], conic.y * acc[4] + conic.z * acc[5]);
    let v_color = vec3<f32>(acc[6], acc[7], acc[8]);
    let v_z = acc[9];
    // opac = m·σ(x): ∂opac/∂x = m·σ·(1 − σ) = opac·(1 − σ)
    var sig = opac;
    if (P.grid16.z != 0u) { sig = sigmoid(opacities[i]); }
    v_opacities[i] = acc[0] * opac * (1.0 - sig);
    v_proj2d[5u * i] = v_xy.x;
    v_proj2d[5u * i + 1u] = v_xy.y;
    v_proj2d[5u * i + 2u] = v_conic.x;
    v_proj2d[5u * i + 3u] = v_conic.y;
    v_proj2d[5u * i + 4u] = v_conic.z;

    // densification statistics: screen-space gradient in NDC units as 3DGS accumulates it
    let ndc = v_xy * 0.5 * vec2<f32>(f32(P.dims.x), f32(P.dims.y));
    stats[3u * g] += length(ndc);
    stats[3u * g + 1u] += 1.0;
    stats[3u * g + 2u] = max(stats[3u * g + 2u], radius);

    let mean = load_mean(i);
    let pg = project_gaussian(i);
    let W = world_rot();
    let p = pg.p;
    let q = pg.q;
    let R = pg.R;
    let s = pg.s;
    let M = pg.M;
    let V = pg.V;
    let pj = pg.pj;
    let T = pj.J * W;

    // conic = Σ⁻¹: ∂L/∂Σ = −X G X with G the symmetric gradient of the conic
    let X = mat2x2<f32>(conic.x, conic.y, conic.y, conic.z);
    let G = mat2x2<f32>(v_conic.x, 0.5 * v_conic.y, 0.5 * v_conic.y, v_conic.z);
    let vS = -1.0 * (X * G * X);
    let v_cov = mat3x3<f32>(
        vec3<f32>(vS[0][0], vS[0][1], 0.0),
        vec3<f32>(vS[1][0], vS[1][1], 0.0),
        vec3<f32>(0.0, 0.0, 0.0),
    );
    // cov = T V Tᵀ
    let v_V = transpose(T) * v_cov * T;
    let v_T = 2.0 * v_cov * T * V;
    let v_J = v_T * transpose(W);

    var v_p = vec3<f32>(0.0);
    let fx = P.intr.x; let fy = P.intr.y;
    let rz = 1.0 / p.z; let rz2 = rz * rz; let rz3 = rz2 * rz;
    // mean2d = f·p.xy/p.z + c
    v_p += vec3<f32>(fx * rz * v_xy.x, fy * rz * v_xy.y, -(fx * p.x * v_xy.x + fy * p.y * v_xy.y) * rz2);
    v_p.z += v_z;
    // J00 = fx/z, J11 = fy/z, J02 = −fx·tx/z², J12 = −fy·ty/z²; tx = x unless clamped (then ±lim·z)
    let vJ02 = v_J[2][0];
    let vJ12 = v_J[2][1];
    v_p.z += -fx * rz2 * v_J[0][0] - fy * rz2 * v_J[1][1];
    if (pj.clamped_x) {
        v_p.z += fx * pj.tx * rz3 * vJ02;
    } else {
        v_p.x += -fx * rz2 * vJ02;
        v_p.z += 2.0 * fx * pj.tx * rz3 * vJ02;
    }
    if (pj.clamped_y) {
        v_p.z += fy * pj.ty * rz3 * vJ12;
    } else {
        v_p.y += -fy * rz2 * vJ12;
        v_p.z += 2.0 * fy * pj.ty * rz3 * vJ12;
    }
    var v_mean = transpose(W) * v_p;

    // V = M Mᵀ, M = R·diag(s)
    let v_M = 2.0 * v_V * M;
    let v_s = vec3<f32>(dot(v_M[0], R[0]), dot(v_M[1], R[1]), dot(v_M[2], R[2]));
    let v_R = mat3x3<f32>(v_M[0] * s.x, v_M[1] * s.y, v_M[2] * s.z);
    let v_q = quat_vjp(q, v_R);

    // colour = max(Σ basis·sh + 0.5, 0)
    let dir = view_dir(mean);
    let dn = length(dir);
    let d = dir / dn;
    let basis = sh_basis(P.counts.z, d);
    let raw = pr2.xyz;
    let vc = select(vec3<f32>(0.0), v_color, raw > vec3<f32>(0.0));
    let kmax = (P.counts.z + 1u) * (P.counts.z + 1u);
    var w: array<f32, 16>;
    let n3 = P.counts.w * 3u;
    for (var k = 0u; k < kmax; k++) {
        let ck = coeff(i, k);
        w[k] = dot(vc, ck);
        v_sh[i * n3 + 3u * k] = basis[k] * vc.x;
        v_sh[i * n3 + 3u * k + 1u] = basis[k] * vc.y;
        v_sh[i * n3 + 3u * k + 2u] = basis[k] * vc.z;
    }
    // coefficients above the active degree get no gradient
    for (var e = 3u * kmax; e < n3; e++) { v_sh[i * n3 + e] = 0.0; }
    if (P.flags.x == 0u) {
        let v_d = sh_basis_vjp(P.counts.z, d, w);
        v_mean += (v_d - dot(v_d, d) * d) / dn;
    }

    for (var k = 0u; k < 3u; k++) {
        v_means[3u * i + k] = v_mean[k];
        v_log_scales[3u * i + k] = v_s[k] * s[k];
    }
    for (var k = 0u; k < 4u; k++) { v_quats[4u * i + k] = v_q[k]; }
}
