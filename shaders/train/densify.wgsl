// Adaptive density control (3DGS, Kerbl et al. 2023, gaussian_model.py): per-Gaussian
// clone/split/prune decision, expansion of the exclusive scan of output counts into an
// output → (source, role) map, and gathers of every parameter and Adam-moment array.

struct Cfg {
    grad_threshold: f32,
    // percent_dense · scene extent: clone at or below, split above
    dense_limit: f32,
    min_opacity: f32,
    max_screen: f32,
    // 0.1 · scene extent
    big_world: f32,
    // ln(split_scale_divisor)
    log_div: f32,
    n: u32,
    samples: u32,
    seed_lo: u32,
    seed_hi: u32,
    use_screen: u32,
    // gathers: values per Gaussian, whether the array is an Adam moment, number of elements
    stride: u32,
    moment: u32,
    len: u32,
    // reset_opacity: logit of the largest opacity kept
    max_logit: f32,
    // gathers run per chunk of parents (bindings are size-limited): the chunk's first parent,
    // its first output Gaussian, and where that output starts in the bound output range
    in_first: u32,
    out_first: u32,
    shift: u32,
    // split children's opacity 1 - sqrt(1 - a) (revised densification) instead of a
    revised_opacity: u32,
    _pad1: u32,
    _pad2: u32,
}

// Decisions (actions[i]); the output count of each is in counts[i] (0 when pruned).
const KEEP: u32 = 0u;
const CLONE: u32 = 1u;
const SPLIT: u32 = 2u;

// Roles of output Gaussians: ORIGINAL keeps its Adam moments; every new Gaussian (clone copy,
// split child CHILD + s) starts with zero moments, as 3DGS's cat_tensors_to_optimizer.
const ORIGINAL: u32 = 0u;
const COPY: u32 = 1u;
const CHILD: u32 = 2u;

@group(0) @binding(0) var<storage, read> C: Cfg;
// per Gaussian: Σ‖∂L/∂mean2d‖, times visible, max 2D radius (px)
@group(0) @binding(1) var<storage, read> stats: array<f32>;
@group(0) @binding(2) var<storage, read> log_scales: array<f32>;
@group(0) @binding(3) var<storage, read> opacities_in: array<f32>;
@group(0) @binding(4) var<storage, read_write> counts: array<u32>;
@group(0) @binding(5) var<storage, read_write> actions: array<u32>;
// cloned, split, pruned
@group(0) @binding(6) var<storage, read_write> totals: array<atomic<u32>, 3>;
@group(0) @binding(7) var<storage, read> offsets: array<u32>;
@group(0) @binding(8) var<storage, read_write> src_of: array<u32>;
@group(0) @binding(9) var<storage, read_write> role_of: array<u32>;
@group(0) @binding(10) var<storage, read> gin: array<f32>;
@group(0) @binding(11) var<storage, read_write> gout: array<f32>;
@group(0) @binding(12) var<storage, read> quats: array<f32>;
@group(0) @binding(13) var<storage, read_write> opacities: array<f32>;

var<workgroup> wg_totals: array<atomic<u32>, 3>;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

fn max_log_scale(i: u32) -> f32 {
    return max(log_scales[3u * i], max(log_scales[3u * i + 1u], log_scales[3u * i + 2u]));
}

struct Decision {
    action: u32,
    // outputs before pruning (keep 1, clone 2, split `samples`) and after
    nominal: u32,
    count: u32,
}

fn decide_one(i: u32) -> Decision {
    let cnt = stats[3u * i + 1u];
    // 3DGS: grads = accum / denom with NaN (never visible) set to 0
    var avg = 0.0;
    if cnt > 0.0 {
        avg = stats[3u * i] / cnt;
    }
    let radius = stats[3u * i + 2u];
    let max_scale = exp(max_log_scale(i));
    let hot = avg >= C.grad_threshold;
    // prune (applied after densification, to originals and new Gaussians alike): opacities are
    // inherited, so a low-opacity parent loses all its outputs
    let faint = 1.0 / (1.0 + exp(-opacities_in[i])) < C.min_opacity;
    let screen = C.use_screen != 0u;
    var d: Decision;
    if hot && max_scale <= C.dense_limit {
        // densify_and_clone: the copy has the parent's parameters, so also its radius
        d.action = CLONE;
        d.nominal = 2u;
        let big = screen && (radius > C.max_screen || max_scale > C.big_world);
        d.count = select(2u, 0u, faint || big);
    } else if hot {
        // densify_and_split: children replace the parent; they have no measured 2D radius
        // yet (3DGS zeroes max_radii2D for every Gaussian in densification_postfix)
        d.action = SPLIT;
        d.nominal = C.samples;
        let child_scale = exp(max_log_scale(i) - C.log_div);
        let big = screen && child_scale > C.big_world;
        d.count = select(C.samples, 0u, faint || big);
    } else {
        d.action = KEEP;
        d.nominal = 1u;
        let big = screen && (radius > C.max_screen || max_scale > C.big_world);
        d.count = select(1u, 0u, faint || big);
    }
    return d;
}

@compute @workgroup_size(256)
fn decide(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_id(wid, nwg, lid);
    if lid < 3u {
        atomicStore(&wg_totals[lid], 0u);
    }
    workgroupBarrier();
    if i < C.n {
        let d = decide_one(i);
        counts[i] = d.count;
        actions[i] = d.action;
        // integer sums: order-independent, so deterministic
        if d.action == CLONE {
            atomicAdd(&wg_totals[0], 1u);
        }
        if d.action == SPLIT {
            atomicAdd(&wg_totals[1], 1u);
        }
        if d.nominal != d.count {
            atomicAdd(&wg_totals[2], d.nominal - d.count);
        }
    }
    workgroupBarrier();
    if lid < 3u {
        let t = atomicLoad(&wg_totals[lid]);
        if t != 0u {
            atomicAdd(&totals[lid], t);
        }
    }
}

@compute @workgroup_size(256)
fn expand(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_id(wid, nwg, lid);
    if i >= C.n {
        return;
    }
    let base = offsets[i];
    let action = actions[i];
    for (var j = 0u; j < counts[i]; j++) {
        src_of[base + j] = i;
        var role = ORIGINAL;
        if action == CLONE {
            role = select(ORIGINAL, COPY, j == 1u);
        } else if action == SPLIT {
            role = CHILD + j;
        }
        role_of[base + j] = role;
    }
}

// out[o, c] = in[src(o), c]; moments of new Gaussians are zero. Indices into gin are relative
// to the chunk's first parent, into gout to its first output.
@compute @workgroup_size(256)
fn gather(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let e = linear_id(wid, nwg, lid);
    if e >= C.len {
        return;
    }
    let ge = C.out_first * C.stride + e;
    let o = ge / C.stride;
    let c = ge - o * C.stride;
    var value = gin[(src_of[o] - C.in_first) * C.stride + c];
    if C.moment != 0u && role_of[o] != ORIGINAL {
        value = 0.0;
    }
    gout[C.shift + e] = value;
}

// Opacity logits; with C.revised_opacity split children get logit(1 - sqrt(1 - sigmoid(x))),
// so that two children stacked along a ray composite to the parent's opacity.
@compute @workgroup_size(256)
fn gather_opacities(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let ol = linear_id(wid, nwg, lid);
    if ol >= C.len {
        return;
    }
    let o = C.out_first + ol;
    var x = gin[src_of[o] - C.in_first];
    if C.revised_opacity != 0u && role_of[o] >= CHILD {
        // 1 - sqrt(1 - a) = 1 - sqrt(e^-x / (1 + e^-x)); logit(b) = log(b / (1 - b))
        let a = 1.0 / (1.0 + exp(-x));
        let keep = sqrt(max(1.0 - a, 0.0));
        let b = clamp(1.0 - keep, 1e-7, 1.0 - 1e-7);
        x = log(b / (1.0 - b));
    }
    gout[C.shift + ol] = x;
}

// Split children: log(scale / divisor), 3DGS's scaling_inverse_activation(scale / (0.8·N)).
@compute @workgroup_size(256)
fn gather_log_scales(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let e = linear_id(wid, nwg, lid);
    if e >= C.len {
        return;
    }
    let ge = C.out_first * 3u + e;
    let o = ge / 3u;
    let c = ge - o * 3u;
    var value = gin[(src_of[o] - C.in_first) * 3u + c];
    if role_of[o] >= CHILD {
        value = value - C.log_div;
    }
    gout[C.shift + e] = value;
}

fn pcg(v: u32) -> u32 {
    let state = v * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

// Counter-based uniform in (0, 1] from (seed, parent, sample, k): no state, so the result
// does not depend on thread scheduling.
fn uniform01(parent: u32, sample: u32, k: u32) -> f32 {
    var h = pcg(C.seed_hi ^ pcg(C.seed_lo));
    h = pcg(h ^ parent);
    h = pcg(h ^ (sample * 4u + k));
    return (f32(h >> 8u) + 1.0) / 16777216.0;
}

// Three standard normals (Box–Muller on two pairs of uniforms).
fn normal3(parent: u32, sample: u32) -> vec3<f32> {
    let tau = 6.283185307179586;
    let r0 = sqrt(-2.0 * log(uniform01(parent, sample, 0u)));
    let a0 = tau * uniform01(parent, sample, 1u);
    let r1 = sqrt(-2.0 * log(uniform01(parent, sample, 2u)));
    let a1 = tau * uniform01(parent, sample, 3u);
    return vec3<f32>(r0 * cos(a0), r0 * sin(a0), r1 * cos(a1));
}

// 3DGS build_rotation: rotation matrix of the normalised quaternion (w, x, y, z).
fn rotation(p: u32) -> mat3x3<f32> {
    // p: index in the bound chunk
    let q = normalize(vec4<f32>(quats[4u * p], quats[4u * p + 1u], quats[4u * p + 2u], quats[4u * p + 3u]));
    let w = q.x; let x = q.y; let y = q.z; let z = q.w;
    return mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        vec3<f32>(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        vec3<f32>(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}

// Split children: mean + R · (scale ⊙ z), z ~ N(0, I), as 3DGS's torch.normal(0, stds) + bmm.
@compute @workgroup_size(256)
fn gather_means(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let ol = linear_id(wid, nwg, lid);
    if ol >= C.len {
        return;
    }
    let o = C.out_first + ol;
    // global parent index for the random stream (independent of chunking), local for reads
    let p = src_of[o];
    let pl = p - C.in_first;
    var mean = vec3<f32>(gin[3u * pl], gin[3u * pl + 1u], gin[3u * pl + 2u]);
    let role = role_of[o];
    if role >= CHILD {
        let scale = exp(vec3<f32>(log_scales[3u * pl], log_scales[3u * pl + 1u], log_scales[3u * pl + 2u]));
        mean = mean + rotation(pl) * (scale * normal3(p, role - CHILD));
    }
    let base = C.shift + 3u * ol;
    gout[base] = mean.x;
    gout[base + 1u] = mean.y;
    gout[base + 2u] = mean.z;
}

// 3DGS reset_opacity: opacity = min(opacity, max) (here in logit space: sigmoid is monotone).
@compute @workgroup_size(256)
fn reset_opacity(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_id(wid, nwg, lid);
    if i >= C.n {
        return;
    }
    opacities[i] = min(opacities[i], C.max_logit);
}
