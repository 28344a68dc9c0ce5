// Element-wise Adam update (torch.optim.Adam, no weight decay, no amsgrad), in place.
// One dispatch per parameter group (or per binding-sized chunk of one) of `adam_step4` over the
// whole vec4s, plus one of `adam_step` over the last len % 4 elements when there are any.
//
// PERIOD and DC_LEN are replaced in the text for each group (src/train/adam.rs): constant
// modulo compiles to a multiply and shifts, where a modulo by a uniform is an integer division
// per element (scalarised on CPU adapters such as lavapipe). The values below are the plain
// groups' (one rate for every element).
const PERIOD: u32 = 1u;
const DC_LEN: u32 = 1u;

struct AdamParams {
    // lr / (1 - beta1^t) for the first `dc_len` elements of every `period`, else `step_b`:
    // lets the SH group use one rate for the DC coefficient and another for the rest.
    step_a: f32,
    step_b: f32,
    beta1: f32,
    beta2: f32,
    one_minus_beta1: f32,
    one_minus_beta2: f32,
    eps: f32,
    // sqrt(1 - beta2^t)
    bc2_sqrt: f32,
    // adam_step4: vec4s bound; adam_step: elements bound
    len: u32,
    // adam_step only: the first element to update, and the position of element 0 of the
    // binding in the group's DC/rest pattern (it uses the uniform PERIOD and DC_LEN below)
    first: u32,
    phase: u32,
    period: u32,
    dc_len: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<storage, read> P: AdamParams;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> exp_avg: array<f32>;
@group(0) @binding(4) var<storage, read_write> exp_avg_sq: array<f32>;

@group(0) @binding(5) var<storage, read_write> param4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> grad4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> exp_avg4: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read_write> exp_avg_sq4: array<vec4<f32>>;

// Four consecutive elements per invocation; the binding starts on a multiple of PERIOD.
@compute @workgroup_size(256)
fn adam_step4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    if i >= P.len {
        return;
    }
    let g = grad4[i];
    // torch: exp_avg.lerp_(grad, 1 - beta1) (weight < 0.5 form)
    let m0 = exp_avg4[i];
    let m = m0 + P.one_minus_beta1 * (g - m0);
    // torch: exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
    let v = exp_avg_sq4[i] * P.beta2 + P.one_minus_beta2 * (g * g);
    exp_avg4[i] = m;
    exp_avg_sq4[i] = v;
    let denom = sqrt(v) / P.bc2_sqrt + P.eps;
    let e = vec4<u32>(4u * i) + vec4<u32>(0u, 1u, 2u, 3u);
    let step = select(vec4<f32>(P.step_b), vec4<f32>(P.step_a), e % PERIOD < vec4<u32>(DC_LEN));
    param4[i] = param4[i] - step * (m / denom);
}

// One element per invocation, elements [first, len) of the binding (the tail of a group).
@compute @workgroup_size(64)
fn adam_step(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let e = P.first + (wid.x + wid.y * nwg.x) * 64u + lid;
    if e >= P.len {
        return;
    }
    let g = grad[e];
    let m0 = exp_avg[e];
    let m = m0 + P.one_minus_beta1 * (g - m0);
    let v = exp_avg_sq[e] * P.beta2 + P.one_minus_beta2 * (g * g);
    exp_avg[e] = m;
    exp_avg_sq[e] = v;
    let denom = sqrt(v) / P.bc2_sqrt + P.eps;
    var step = P.step_b;
    if (e + P.phase) % P.period < P.dc_len {
        step = P.step_a;
    }
    param[e] = param[e] - step * (m / denom);
}
