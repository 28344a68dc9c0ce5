// Element-wise Adam update (torch.optim.Adam, no weight decay, no amsgrad), in place.
// One dispatch per parameter group (or per binding-sized chunk of one).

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
    len: u32,
    period: u32,
    dc_len: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> P: AdamParams;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> exp_avg: array<f32>;
@group(0) @binding(4) var<storage, read_write> exp_avg_sq: array<f32>;

@compute @workgroup_size(256)
fn adam_step(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let e = (wid.x + wid.y * nwg.x) * 256u + lid;
    if e >= P.len {
        return;
    }
    let g = grad[e];
    // torch: exp_avg.lerp_(grad, 1 - beta1) (weight < 0.5 form)
    let m0 = exp_avg[e];
    let m = m0 + P.one_minus_beta1 * (g - m0);
    // torch: exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
    let v = exp_avg_sq[e] * P.beta2 + P.one_minus_beta2 * (g * g);
    exp_avg[e] = m;
    exp_avg_sq[e] = v;
    let denom = sqrt(v) / P.bc2_sqrt + P.eps;
    var step = P.step_b;
    if e % P.period < P.dc_len {
        step = P.step_a;
    }
    param[e] = param[e] - step * (m / denom);
}
