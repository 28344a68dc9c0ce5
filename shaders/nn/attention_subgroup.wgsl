// Fused attention for adapters with subgroups of at least 8 lanes (same contract and
// bindings as attention.wgsl; the delta kernel stays there). Every query row of a workgroup
// reads every key, so instead of each lane loading each key (a per-lane gather on CPU
// adapters such as lavapipe), each lane of an aligned group of 8 loads one key of a block
// of 8 and subgroupShuffle hands it to the others. Workgroups do not straddle batches, so
// a group's lanes share their keys; lanes past the last query row run clamped and store
// nothing (they must stay for the shuffles).

const MAXV: u32 = 32u;

struct Params {
    batch: u32,
    lq: u32,
    lk: u32,
    d4: u32,
    dv4: u32,
    scale: f32,
    // workgroups per batch entry
    blocks: u32,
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

// Σ_t dot(mine_t of lane g + u, x_t) for the 8 lanes u of the group, where mine_t is each
// lane's own row of `k` (which = 0) or `v` (which = 1) at `row`.
fn scores8(x: ptr<function, array<vec4<f32>, MAXV>>, n4: u32, row: u32, which: u32, g: u32) -> array<f32, 8> {
    var s = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for (var t = 0u; t < n4; t++) {
        var mine: vec4<f32>;
        if which == 0u {
            mine = k[row * n4 + t];
        } else {
            mine = v[row * n4 + t];
        }
        let xt = (*x)[t];
        s[0] += dot(xt, subgroupShuffle(mine, g));
        s[1] += dot(xt, subgroupShuffle(mine, g + 1u));
        s[2] += dot(xt, subgroupShuffle(mine, g + 2u));
        s[3] += dot(xt, subgroupShuffle(mine, g + 3u));
        s[4] += dot(xt, subgroupShuffle(mine, g + 4u));
        s[5] += dot(xt, subgroupShuffle(mine, g + 5u));
        s[6] += dot(xt, subgroupShuffle(mine, g + 6u));
        s[7] += dot(xt, subgroupShuffle(mine, g + 7u));
    }
    return s;
}

// Σ_u w[u] · (lane g + u's vec4)
fn mix8(w: array<f32, 8>, mine: vec4<f32>, g: u32) -> vec4<f32> {
    var a = w[0] * subgroupShuffle(mine, g);
    a += w[1] * subgroupShuffle(mine, g + 1u);
    a += w[2] * subgroupShuffle(mine, g + 2u);
    a += w[3] * subgroupShuffle(mine, g + 3u);
    a += w[4] * subgroupShuffle(mine, g + 4u);
    a += w[5] * subgroupShuffle(mine, g + 5u);
    a += w[6] * subgroupShuffle(mine, g + 6u);
    a += w[7] * subgroupShuffle(mine, g + 7u);
    return a;
}

@compute @workgroup_size(64)
fn attention_forward_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                        @builtin(local_invocation_index) lid: u32,
                        @builtin(subgroup_invocation_id) lane: u32) {
    let w = wid.x + wid.y * nwg.x;
    let b = w / p.blocks;
    if b >= p.batch {
        return;
    }
    let i = (w % p.blocks) * 64u + lid;
    let valid = i < p.lq;
    let row = b * p.lq + min(i, p.lq - 1u);
    let r = lane & 7u;
    let g = lane & ~7u;
    var qi: array<vec4<f32>, MAXV>;
    for (var t = 0u; t < p.d4; t++) {
        qi[t] = q[row * p.d4 + t] * p.scale;
    }
    var acc: array<vec4<f32>, MAXV>;
    var m = -3.4e38;
    var l = 0.0;
    for (var j0 = 0u; j0 < p.lk; j0 += 8u) {
        // this lane's key of the block (clamped past the end, then masked)
        let kj = b * p.lk + min(j0 + r, p.lk - 1u);
        var s = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (var t = 0u; t < p.d4; t++) {
            let mine = k[kj * p.d4 + t];
            let qt = qi[t];
            s[0] += dot(qt, subgroupShuffle(mine, g));
            s[1] += dot(qt, subgroupShuffle(mine, g + 1u));
            s[2] += dot(qt, subgroupShuffle(mine, g + 2u));
            s[3] += dot(qt, subgroupShuffle(mine, g + 3u));
            s[4] += dot(qt, subgroupShuffle(mine, g + 4u));
            s[5] += dot(qt, subgroupShuffle(mine, g + 5u));
            s[6] += dot(qt, subgroupShuffle(mine, g + 6u));
            s[7] += dot(qt, subgroupShuffle(mine, g + 7u));
        }
        var mn = m;
        for (var u = 0u; u < 8u; u++) {
            s[u] = select(-3.4e38, s[u], j0 + u < p.lk);
            mn = max(mn, s[u]);
        }
        let corr = exp(m - mn);
        var e = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        var es = 0.0;
        for (var u = 0u; u < 8u; u++) {
            e[u] = select(0.0, exp(s[u] - mn), j0 + u < p.lk);
            es += e[u];
        }
        l = l * corr + es;
        m = mn;
        for (var t = 0u; t < p.dv4; t++) {
            let mine = v[kj * p.dv4 + t];
            var a = acc[t] * corr;
            a += e[0] * subgroupShuffle(mine, g);
            a += e[1] * subgroupShuffle(mine, g + 1u);
            a += e[2] * subgroupShuffle(mine, g + 2u);
            a += e[3] * subgroupShuffle(mine, g + 3u);
            a += e[4] * subgroupShuffle(mine, g + 4u);
            a += e[5] * subgroupShuffle(mine, g + 5u);
            a += e[6] * subgroupShuffle(mine, g + 6u);
            a += e[7] * subgroupShuffle(mine, g + 7u);
            acc[t] = a;
        }
    }
    if valid {
        let inv = 1.0 / l;
        for (var t = 0u; t < p.dv4; t++) {
            o[row * p.dv4 + t] = acc[t] * inv;
        }
        lse[row] = m + log(l);
    }
}

// dq_i = scale · Σ_j p_ij (dout_i·v_j − delta_i) k_j, keys shared by shuffles.
@compute @workgroup_size(64)
fn attention_dq_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32,
                   @builtin(subgroup_invocation_id) lane: u32) {
    let w = wid.x + wid.y * nwg.x;
    let b = w / p.blocks;
    if b >= p.batch {
        return;
    }
    let i = (w % p.blocks) * 64u + lid;
    let row = b * p.lq + min(i, p.lq - 1u);
    let r = lane & 7u;
    let g = lane & ~7u;
    var qi: array<vec4<f32>, MAXV>;
    for (var t = 0u; t < p.d4; t++) {
        qi[t] = q[row * p.d4 + t] * p.scale;
    }
    var gi: array<vec4<f32>, MAXV>;
    for (var t = 0u; t < p.dv4; t++) {
        gi[t] = dout[row * p.dv4 + t];
    }
    let li = lse[row];
    let di = delta[row];
    var acc: array<vec4<f32>, MAXV>;
    for (var j0 = 0u; j0 < p.lk; j0 += 8u) {
        let kj = b * p.lk + min(j0 + r, p.lk - 1u);
        let s = scores8(&qi, p.d4, kj, 0u, g);
        let dp = scores8(&gi, p.dv4, kj, 1u, g);
        var ds = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (var u = 0u; u < 8u; u++) {
            ds[u] = select(0.0, exp(s[u] - li) * (dp[u] - di), j0 + u < p.lk);
        }
        for (var t = 0u; t < p.d4; t++) {
            acc[t] += mix8(ds, k[kj * p.d4 + t], g);
        }
    }
    if i < p.lq {
        for (var t = 0u; t < p.d4; t++) {
            dqk[row * p.d4 + t] = acc[t] * p.scale;
        }
    }
}

// per key row j: dv_j = Σ_i p_ij dout_i, dk_j = scale · Σ_i p_ij (dout_i·v_j − delta_i) q_i,
// query rows (and their lse, delta) shared by shuffles.
@compute @workgroup_size(64)
fn attention_dkv_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_index) lid: u32,
                    @builtin(subgroup_invocation_id) lane: u32) {
    let w = wid.x + wid.y * nwg.x;
    let b = w / p.blocks;
    if b >= p.batch {
        return;
    }
    let j = (w % p.blocks) * 64u + lid;
    let kj = b * p.lk + min(j, p.lk - 1u);
    let r = lane & 7u;
    let g = lane & ~7u;
    var kk: array<vec4<f32>, MAXV>;
    for (var t = 0u; t < p.d4; t++) {
        kk[t] = k[kj * p.d4 + t] * p.scale;
    }
    var vj: array<vec4<f32>, MAXV>;
    for (var t = 0u; t < p.dv4; t++) {
        vj[t] = v[kj * p.dv4 + t];
    }
    var ak: array<vec4<f32>, MAXV>;
    var av: array<vec4<f32>, MAXV>;
    for (var i0 = 0u; i0 < p.lq; i0 += 8u) {
        let qi = b * p.lq + min(i0 + r, p.lq - 1u);
        var s = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (var t = 0u; t < p.d4; t++) {
            let mine = q[qi * p.d4 + t];
            let x = kk[t];
            s[0] += dot(x, subgroupShuffle(mine, g));
            s[1] += dot(x, subgroupShuffle(mine, g + 1u));
            s[2] += dot(x, subgroupShuffle(mine, g + 2u));
            s[3] += dot(x, subgroupShuffle(mine, g + 3u));
            s[4] += dot(x, subgroupShuffle(mine, g + 4u));
            s[5] += dot(x, subgroupShuffle(mine, g + 5u));
            s[6] += dot(x, subgroupShuffle(mine, g + 6u));
            s[7] += dot(x, subgroupShuffle(mine, g + 7u));
        }
        var dp = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (var t = 0u; t < p.dv4; t++) {
            let mine = dout[qi * p.dv4 + t];
            let x = vj[t];
            dp[0] += dot(x, subgroupShuffle(mine, g));
            dp[1] += dot(x, subgroupShuffle(mine, g + 1u));
            dp[2] += dot(x, subgroupShuffle(mine, g + 2u));
            dp[3] += dot(x, subgroupShuffle(mine, g + 3u));
            dp[4] += dot(x, subgroupShuffle(mine, g + 4u));
            dp[5] += dot(x, subgroupShuffle(mine, g + 5u));
            dp[6] += dot(x, subgroupShuffle(mine, g + 6u));
            dp[7] += dot(x, subgroupShuffle(mine, g + 7u));
        }
        let l_mine = lse[qi];
        let d_mine = delta[qi];
        var pr = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        var ds = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (var u = 0u; u < 8u; u++) {
            let pu = select(0.0, exp(s[u] - subgroupShuffle(l_mine, g + u)), i0 + u < p.lq);
            pr[u] = pu;
            ds[u] = pu * (dp[u] - subgroupShuffle(d_mine, g + u));
        }
        for (var t = 0u; t < p.dv4; t++) {
            av[t] += mix8(pr, dout[qi * p.dv4 + t], g);
        }
        for (var t = 0u; t < p.d4; t++) {
            ak[t] += mix8(ds, q[qi * p.d4 + t], g);
        }
    }
    if j < p.lk {
        for (var t = 0u; t < p.d4; t++) {
            dqk[kj * p.d4 + t] = ak[t] * p.scale;
        }
        for (var t = 0u; t < p.dv4; t++) {
            dv[kj * p.dv4 + t] = av[t];
        }
    }
}
