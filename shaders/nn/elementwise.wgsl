// Elementwise kernels: binary ops with numpy broadcasting, unary ops and their backward,
// and fill. Shapes are padded at the front to rank 8; a stride of 0 broadcasts an axis.

struct Params {
    shape: array<vec4<u32>, 2>,
    sa: array<vec4<u32>, 2>,
    sb: array<vec4<u32>, 2>,
    n: u32,
    op: u32,
    // 1: both operands contiguous with the output's shape (no index arithmetic)
    plain: u32,
    _pad: u32,
    s: vec4<f32>,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
// The same buffers as vec4s, for the *4 entry points (no entry point uses both views;
// buffers are whole multiples of 16 bytes, see nn::pool::size_class).
@group(0) @binding(1) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> out4: array<vec4<f32>>;

const WG: u32 = 256u;
// Consecutive elements per invocation: 1 on GPUs (neighbouring invocations touch
// neighbouring elements); more on CPU adapters (the host sets it), where the index
// arithmetic (divisions by storage values, scalarised per lane there) is then done once per
// run and the per-invocation cost is shared.
const RUN: u32 = 1u;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + lid;
}

// Element offsets into a and b of output element i.
fn offsets(i: u32) -> vec2<u32> {
    var rem = i;
    var o = vec2<u32>(0u, 0u);
    for (var d = 7i; d >= 0; d--) {
        let q = u32(d) / 4u;
        let r = u32(d) % 4u;
        let size = p.shape[q][r];
        if size > 1u {
            let c = rem % size;
            rem = rem / size;
            o += c * vec2<u32>(p.sa[q][r], p.sb[q][r]);
        }
    }
    return o;
}

fn binary(op: u32, x: f32, y: f32) -> f32 {
    switch op {
        case 0u: { return x + y; }
        case 1u: { return x - y; }
        case 2u: { return x * y; }
        case 3u: { return x / y; }
        case 4u: { return max(x, y); }
        default: { return min(x, y); }
    }
}

@compute @workgroup_size(256)
fn binary_op(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let i0 = linear_id(wid, nwg, lid) * RUN;
    if i0 >= p.n {
        return;
    }
    let end = min(i0 + RUN, p.n);
    if p.plain != 0u {
        for (var i = i0; i < end; i++) {
            out[i] = binary(p.op, a[i], b[i]);
        }
        return;
    }
    // along the innermost axis the offsets advance by its strides; past its end they are
    // recomputed
    let size0 = p.shape[1][3];
    let step = vec2<u32>(p.sa[1][3], p.sb[1][3]);
    var o = offsets(i0);
    var c0 = i0 % size0;
    for (var i = i0; i < end; i++) {
        out[i] = binary(p.op, a[o.x], b[o.y]);
        c0 += 1u;
        if c0 == size0 {
            c0 = 0u;
            o = offsets(i + 1u);
        } else {
            o += step;
        }
    }
}

fn binary4(op: u32, x: vec4<f32>, y: vec4<f32>) -> vec4<f32> {
    switch op {
        case 0u: { return x + y; }
        case 1u: { return x - y; }
        case 2u: { return x * y; }
        case 3u: { return x / y; }
        case 4u: { return max(x, y); }
        default: { return min(x, y); }
    }
}

// Four consecutive elements of an operand from element offset o: the vec4 there when the
// innermost stride s is 1 (o is then a multiple of 4), o's element four times when it is 0.
fn load_a4(o: u32, s: u32) -> vec4<f32> {
    if s == 1u {
        return a4[o >> 2u];
    }
    return vec4<f32>(a4[o >> 2u][o & 3u]);
}

fn load_b4(o: u32, s: u32) -> vec4<f32> {
    if s == 1u {
        return b4[o >> 2u];
    }
    return vec4<f32>(b4[o >> 2u][o & 3u]);
}

// binary_op four elements at a time (CPU adapters gather each load lane by lane, a vec4 for
// the price of a scalar): the innermost axis has a multiple of 4 elements and each operand
// strides it by 1 (other strides multiples of 4) or 0 (the host checks).
@compute @workgroup_size(256)
fn binary_op4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let v0 = linear_id(wid, nwg, lid) * RUN;
    let n4 = p.n >> 2u;
    if v0 >= n4 {
        return;
    }
    let end = min(v0 + RUN, n4);
    if p.plain != 0u {
        for (var v = v0; v < end; v++) {
            out4[v] = binary4(p.op, a4[v], b4[v]);
        }
        return;
    }
    let size0 = p.shape[1][3];
    let s = vec2<u32>(p.sa[1][3], p.sb[1][3]);
    var o = offsets(v0 * 4u);
    var c0 = (v0 * 4u) % size0;
    for (var v = v0; v < end; v++) {
        out4[v] = binary4(p.op, load_a4(o.x, s.x), load_b4(o.y, s.y));
        c0 += 4u;
        if c0 == size0 {
            c0 = 0u;
            o = offsets((v + 1u) * 4u);
        } else {
            o += 4u * s;
        }
    }
}

// erf with |error| < 1.2e-7 over all of f32 (two minimax pieces; the outer one goes
// through exp), far better than Abramowitz-Stegun 7.1.26 (1.5e-7 relative of 1 - erf).
fn erf_f32(x: f32) -> f32 {
    let t = abs(x);
    let s = x * x;
    if t > 0.927734375 {
        var r = fma(-1.72853470e-5, t, 3.83197126e-4);
        let u = fma(-3.88396438e-3, t, 2.42546219e-2);
        r = fma(r, s, u);
        r = fma(r, t, -1.06777877e-1);
        r = fma(r, t, -6.34846687e-1);
        r = fma(r, t, -1.28717512e-1);
        r = fma(r, t, -t);
        return select(-1.0, 1.0, x >= 0.0) * (1.0 - exp(r));
    }
    var r = -5.96761703e-4;
    r = fma(r, s, 4.99119423e-3);
    r = fma(r, s, -2.67681349e-2);
    r = fma(r, s, 1.12819925e-1);
    r = fma(r, s, -3.76125336e-1);
    r = fma(r, s, 1.28379166e-1);
    return fma(r, x, x);
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// tanh through exp(-2|x|), which cannot overflow (some drivers' tanh is NaN for large x).
fn tanh_safe(x: f32) -> f32 {
    let e = exp(-2.0 * abs(x));
    return select(-1.0, 1.0, x >= 0.0) * (1.0 - e) / (1.0 + e);
}

const SQRT_HALF: f32 = 0.70710678118654752;
const INV_SQRT_2PI: f32 = 0.39894228040143268;
const SQRT_2_OVER_PI: f32 = 0.79788456080286536;
const GELU_C: f32 = 0.044715;

fn unary(op: u32, x: f32) -> f32 {
    switch op {
        case 0u: { return x; }
        case 1u: { return max(x, 0.0); }
        case 2u: { return 0.5 * x * (1.0 + erf_f32(x * SQRT_HALF)); }
        case 3u: { return 0.5 * x * (1.0 + tanh_safe(SQRT_2_OVER_PI * (x + GELU_C * x * x * x))); }
        case 4u: { return x * sigmoid(1.702 * x); }
        case 5u: { return x * sigmoid(x); }
        case 6u: { return sigmoid(x); }
        case 7u: { return tanh_safe(x); }
        case 8u: { return exp(x); }
        case 9u: { return log(x); }
        case 10u: { return sqrt(x); }
        case 11u: { return fma(p.s.x, x, p.s.y); }
        case 12u: { return x * x; }
        case 13u: { return pow(x, p.s.x); }
        case 14u: { return abs(x); }
        case 15u: { return 1.0 / x; }
        default: { return inverseSqrt(x); }
    }
}

// d unary(x) / dx
fn unary_grad(op: u32, x: f32) -> f32 {
    switch op {
        case 0u: { return 1.0; }
        case 1u: { return select(0.0, 1.0, x > 0.0); }
        case 2u: {
            return 0.5 * (1.0 + erf_f32(x * SQRT_HALF)) + x * INV_SQRT_2PI * exp(-0.5 * x * x);
        }
        case 3u: {
            let th = tanh_safe(SQRT_2_OVER_PI * (x + GELU_C * x * x * x));
            let du = SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_C * x * x);
            return 0.5 * (1.0 + th) + 0.5 * x * (1.0 - th * th) * du;
        }
        case 4u: {
            let sg = sigmoid(1.702 * x);
            return sg + 1.702 * x * sg * (1.0 - sg);
        }
        case 5u: {
            let sg = sigmoid(x);
            return sg * (1.0 + x * (1.0 - sg));
        }
        case 6u: {
            let sg = sigmoid(x);
            return sg * (1.0 - sg);
        }
        case 7u: {
            let th = tanh_safe(x);
            return 1.0 - th * th;
        }
        case 8u: { return exp(x); }
        case 9u: { return 1.0 / x; }
        case 10u: { return 0.5 / sqrt(x); }
        case 11u: { return p.s.x; }
        case 12u: { return 2.0 * x; }
        case 13u: { return p.s.x * pow(x, p.s.x - 1.0); }
        case 14u: { return sign(x); }
        case 15u: { return -1.0 / (x * x); }
        default: { return -0.5 * inverseSqrt(x) / x; }
    }
}

@compute @workgroup_size(256)
fn unary_op(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let i0 = linear_id(wid, nwg, lid) * RUN;
    for (var i = i0; i < min(i0 + RUN, p.n); i++) {
        out[i] = unary(p.op, a[i]);
    }
}

// out = b * unary'(a): a is the op's input, b the gradient of its output.
@compute @workgroup_size(256)
fn unary_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_index) lid: u32) {
    let i0 = linear_id(wid, nwg, lid) * RUN;
    for (var i = i0; i < min(i0 + RUN, p.n); i++) {
        out[i] = b[i] * unary_grad(p.op, a[i]);
    }
}

fn unary4(op: u32, x: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(unary(op, x.x), unary(op, x.y), unary(op, x.z), unary(op, x.w));
}

fn unary_grad4(op: u32, x: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(
        unary_grad(op, x.x), unary_grad(op, x.y), unary_grad(op, x.z), unary_grad(op, x.w)
    );
}

// unary_op and unary_backward four elements at a time (n a multiple of 4).
@compute @workgroup_size(256)
fn unary_op4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let v0 = linear_id(wid, nwg, lid) * RUN;
    for (var v = v0; v < min(v0 + RUN, p.n >> 2u); v++) {
        out4[v] = unary4(p.op, a4[v]);
    }
}

@compute @workgroup_size(256)
fn unary_backward4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let v0 = linear_id(wid, nwg, lid) * RUN;
    for (var v = v0; v < min(v0 + RUN, p.n >> 2u); v++) {
        out4[v] = b4[v] * unary_grad4(p.op, a4[v]);
    }
}

@compute @workgroup_size(256)
fn fill(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i0 = linear_id(wid, nwg, lid) * RUN;
    for (var i = i0; i < min(i0 + RUN, p.n); i++) {
        out[i] = p.s.x;
    }
}
