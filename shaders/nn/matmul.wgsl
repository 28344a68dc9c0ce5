// Batched GEMM: C[b] = op(A[b]) · op(B[b]) (+ bias), op = optional transpose, f32 accumulate.
// A is M×K (stored K×M when TA), B is K×N (stored N×K when TB), C is M×N, all row-major.
// Each workgroup computes a BM×BN tile of C through workgroup memory, each invocation a
// TM×TN register block. The consts below are replaced by text for each specialisation
// (naga's SPIR-V writer cannot take `override` expressions); this file's values are one
// valid configuration. A_VEC / B_VEC: the stored row length of A / B is a multiple of 4,
// so 4 consecutive elements are one vec4 load; C_VEC: N is a multiple of 4.

alias BT = f32;
const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;
const TM: u32 = 4u;
const TN: u32 = 4u;
const WG: u32 = 256u;
const TA: bool = false;
const TB: bool = false;
const A_VEC: bool = true;
const B_VEC: bool = true;
const C_VEC: bool = true;

struct Params {
    m: u32,
    n: u32,
    k: u32,
    // bit 0: add bias[n]
    flags: u32,
    // batch sizes (outer, inner) and tile counts (m, n)
    batch: vec2<u32>,
    tiles: vec2<u32>,
    // element offsets per outer / inner batch index
    sa: vec2<u32>,
    sb: vec2<u32>,
    sc: vec2<u32>,
    _pad: vec2<u32>,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<BT>>;
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> c: array<vec4<f32>>;

var<workgroup> As: array<vec4<f32>, BM * BK / 4u>;
var<workgroup> Bs: array<vec4<f32>, BK * BN / 4u>;

// Stored A, row r, columns col..col+3 (zero outside), from element offset base.
fn a_row4(base: u32, r: u32, col: u32, rows: u32, cols: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    if r >= rows {
        return v;
    }
    let e0 = base + r * cols + col;
    if A_VEC {
        if col < cols {
            v = a[e0 >> 2u];
        }
        return v;
    }
    for (var j = 0u; j < 4u; j++) {
        if col + j < cols {
            let e = e0 + j;
            v[j] = a[e >> 2u][e & 3u];
        }
    }
    return v;
}

fn b_row4(base: u32, r: u32, col: u32, rows: u32, cols: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    if r >= rows {
        return v;
    }
    let e0 = base + r * cols + col;
    if B_VEC {
        if col < cols {
            v = vec4<f32>(b[e0 >> 2u]);
        }
        return v;
    }
    for (var j = 0u; j < 4u; j++) {
        if col + j < cols {
            let e = e0 + j;
            v[j] = f32(b[e >> 2u][e & 3u]);
        }
    }
    return v;
}

// As holds the A tile as [BM][BK/4] vec4s along k; Bs the B tile as [BK][BN/4] along n.
fn load_tiles(lid: u32, a_off: u32, b_off: u32, m0: u32, n0: u32, k0: u32) {
    for (var blk = lid; blk < (BM / 4u) * (BK / 4u); blk += WG) {
        let bm = blk / (BK / 4u);
        let bk = blk % (BK / 4u);
        let gm = m0 + bm * 4u;
        let gk = k0 + bk * 4u;
        if TA {
            let r0 = a_row4(a_off, gk, gm, p.k, p.m);
            let r1 = a_row4(a_off, gk + 1u, gm, p.k, p.m);
            let r2 = a_row4(a_off, gk + 2u, gm, p.k, p.m);
            let r3 = a_row4(a_off, gk + 3u, gm, p.k, p.m);
            for (var i = 0u; i < 4u; i++) {
                As[(bm * 4u + i) * (BK / 4u) + bk] = vec4<f32>(r0[i], r1[i], r2[i], r3[i]);
            }
        } else {
            for (var i = 0u; i < 4u; i++) {
                As[(bm * 4u + i) * (BK / 4u) + bk] = a_row4(a_off, gm + i, gk, p.m, p.k);
            }
        }
    }
    for (var blk = lid; blk < (BK / 4u) * (BN / 4u); blk += WG) {
        let bk = blk / (BN / 4u);
        let bn = blk % (BN / 4u);
        let gk = k0 + bk * 4u;
        let gn = n0 + bn * 4u;
        if TB {
            let r0 = b_row4(b_off, gn, gk, p.n, p.k);
            let r1 = b_row4(b_off, gn + 1u, gk, p.n, p.k);
            let r2 = b_row4(b_off, gn + 2u, gk, p.n, p.k);
            let r3 = b_row4(b_off, gn + 3u, gk, p.n, p.k);
            for (var i = 0u; i < 4u; i++) {
                Bs[(bk * 4u + i) * (BN / 4u) + bn] = vec4<f32>(r0[i], r1[i], r2[i], r3[i]);
            }
        } else {
            for (var i = 0u; i < 4u; i++) {
                Bs[(bk * 4u + i) * (BN / 4u) + bn] = b_row4(b_off, gk + i, gn, p.k, p.n);
            }
        }
    }
}

fn bias4(n: u32) -> vec4<f32> {
    if C_VEC {
        return bias[n >> 2u];
    }
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) {
        if n + j < p.n {
            v[j] = bias[(n + j) >> 2u][(n + j) & 3u];
        }
    }
    return v;
}

fn store4(e0: u32, n: u32, v: vec4<f32>) {
    if C_VEC {
        c[e0 >> 2u] = v;
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        if n + j < p.n {
            let e = e0 + j;
            c[e >> 2u][e & 3u] = v[j];
        }
    }
}

@compute @workgroup_size(WG)
fn matmul(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let w = wid.x + wid.y * nwg.x;
    let tn = w % p.tiles.y;
    let tm = (w / p.tiles.y) % p.tiles.x;
    let bt = w / (p.tiles.x * p.tiles.y);
    if bt >= p.batch.x * p.batch.y {
        return;
    }
    let b1 = bt / p.batch.y;
    let b2 = bt % p.batch.y;
    let a_off = b1 * p.sa.x + b2 * p.sa.y;
    let b_off = b1 * p.sb.x + b2 * p.sb.y;
    let c_off = b1 * p.sc.x + b2 * p.sc.y;
    let m0 = tm * BM;
    let n0 = tn * BN;
    let tx = lid % (BN / TN);
    let ty = lid / (BN / TN);

    var acc: array<vec4<f32>, TM * TN / 4u>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        load_tiles(lid, a_off, b_off, m0, n0, k0);
        workgroupBarrier();
        for (var kq = 0u; kq < BK / 4u; kq++) {
            var ar: array<vec4<f32>, TM>;
            for (var i = 0u; i < TM; i++) {
                ar[i] = As[(ty * TM + i) * (BK / 4u) + kq];
            }
            for (var kk = 0u; kk < 4u; kk++) {
                for (var j = 0u; j < TN / 4u; j++) {
                    let bv = Bs[(kq * 4u + kk) * (BN / 4u) + tx * (TN / 4u) + j];
                    for (var i = 0u; i < TM; i++) {
                        acc[i * (TN / 4u) + j] = fma(vec4<f32>(ar[i][kk]), bv, acc[i * (TN / 4u) + j]);
                    }
                }
            }
        }
        workgroupBarrier();
    }

    for (var i = 0u; i < TM; i++) {
        let gm = m0 + ty * TM + i;
        if gm >= p.m {
            break;
        }
        for (var j = 0u; j < TN / 4u; j++) {
            let gn = n0 + tx * TN + j * 4u;
            if gn >= p.n {
                break;
            }
            var v = acc[i * (TN / 4u) + j];
            if (p.flags & 1u) != 0u {
                v += bias4(gn);
            }
            store4(c_off + gm * p.n + gn, gn, v);
        }
    }
}
