// Fused scaled-dot-product attention, flash style: o = softmax(q·kᵀ·scale)·v computed with
// an online softmax, one invocation per query row, so memory is linear in the sequence
// lengths (no Lq×Lk scores). The backward recomputes the probabilities from the saved
// per-row log-sum-exp: dq per query row, dk and dv per key row (no atomics).
// Rows are vec4s: head sizes are multiples of 4, at most 4·MAXV.

const MAXV: u32 = 32u;

struct Params {
    batch: u32,
    lq: u32,
    lk: u32,
    // head size of q/k and of v, in vec4s
    d4: u32,
    dv4: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> v: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> o: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> lse: array<f32>;
@group(0) @binding(6) var<storage, read> dout: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> delta: array<f32>;
@group(0) @binding(8) var<storage, read_write> dqk: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> dv: array<vec4<f32>>;

fn row_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid;
}

fn score(qi: ptr<function, array<vec4<f32>, MAXV>>, kj: u32) -> f32 {
    var s = 0.0;
    for (var t = 0u; t < p.d4; t++) {
        s += dot((*qi)[t], k[kj * p.d4 + t]);
    }
    return s * p.scale;
}

@compute @workgroup_size(64)
fn attention_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_index) lid: u32) {
    let row = row_id(wid, nwg, lid);
    if row >= p.batch * p.lq {
        return;
    }
    let b = row / p.lq;
    var qi: array<vec4<f32>, MAXV>;
    for (var t = 0u; t < p.d4; t++) {
        qi[t] = q[row * p.d4 + t];
    }
    var acc: array<vec4<f32>, MAXV>;
    var m = -3.4e38;
    var l = 0.0;
    for (var j = 0u; j < p.lk; j++) {
        let kj = b * p.lk + j;
        let s = score(&qi, kj);
        let mn = max(m, s);
        let corr = exp(m - mn);
        let e = exp(s - mn);
        l = l * corr + e;
        for (var t = 0u; t < p.dv4; t++) {
            acc[t] = acc[t] * corr + e * v[kj * p.dv4 + t];
        }
        m = mn;
    }
    let inv = 1.0 / l;
    for (var t = 0u; t < p.dv4; t++) {
        o[row * p.dv4 + t] = acc[t] * inv;
    }
    lse[row] = m + log(l);
}

// delta_i = Σ dout_i ⊙ o_i
@compute @workgroup_size(64)
fn attention_delta(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let row = row_id(wid, nwg, lid);
    if row >= p.batch * p.lq {
        return;
    }
    var s = 0.0;
    for (var t = 0u; t < p.dv4; t++) {
        s += dot(dout[row * p.dv4 + t], o[row * p.dv4 + t]);
    }
    delta[row] = s;
}

// dq_i = scale · Σ_j p_ij (dout_i·v_j − delta_i) k_j
@compute @workgroup_size(64)
fn attention_dq(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let row = row_id(wid, nwg, lid);
    if row >= p.batch * p.lq {
        return;
    }
    let b = row / p.lq;
    var qi: array<vec4<f32>, MAXV>;
    for (var t = 0u; t < p.d4; t++) {
        qi[t] = q[row * p.d4 + t];
    }
    var acc: array<vec4<f32>, MAXV>;
    let li = lse[row];
    let di = delta[row];
    for (var j = 0u; j < p.lk; j++) {
        let kj = b * p.lk + j;
        let pij = exp(score(&qi, kj) - li);
        var dp = 0.0;
        for (var t = 0u; t < p.dv4; t++) {
            dp += dot(dout[row * p.dv4 + t], v[kj * p.dv4 + t]);
        }
        let ds = pij * (dp - di);
        for (var t = 0u; t < p.d4; t++) {
            acc[t] += ds * k[kj * p.d4 + t];
        }
    }
    for (var t = 0u; t < p.d4; t++) {
        dqk[row * p.d4 + t] = acc[t] * p.scale;
    }
}

// per key row j: dv_j = Σ_i p_ij dout_i, dk_j = scale · Σ_i p_ij (dout_i·v_j − delta_i) q_i
@compute @workgroup_size(64)
fn attention_dkv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let kj = row_id(wid, nwg, lid);
    if kj >= p.batch * p.lk {
        return;
    }
    let b = kj / p.lk;
    var kk: array<vec4<f32>, MAXV>;
    for (var t = 0u; t < p.d4; t++) {
        kk[t] = k[kj * p.d4 + t];
    }
    var vj: array<vec4<f32>, MAXV>;
    for (var t = 0u; t < p.dv4; t++) {
        vj[t] = v[kj * p.dv4 + t];
    }
    var ak: array<vec4<f32>, MAXV>;
    var av: array<vec4<f32>, MAXV>;
    for (var i = 0u; i < p.lq; i++) {
        let qi = b * p.lq + i;
        var s = 0.0;
        for (var t = 0u; t < p.d4; t++) {
            s += dot(q[qi * p.d4 + t], kk[t]);
        }
        let pij = exp(s * p.scale - lse[qi]);
        var dp = 0.0;
        for (var t = 0u; t < p.dv4; t++) {
            let g = dout[qi * p.dv4 + t];
            dp += dot(g, vj[t]);
            av[t] += pij * g;
        }
        let ds = pij * (dp - delta[qi]);
        for (var t = 0u; t < p.d4; t++) {
            ak[t] += ds * q[qi * p.d4 + t];
        }
    }
    for (var t = 0u; t < p.d4; t++) {
        dqk[kj * p.d4 + t] = ak[t] * p.scale;
    }
    for (var t = 0u; t < p.dv4; t++) {
        dv[kj * p.dv4 + t] = av[t];
    }
}
