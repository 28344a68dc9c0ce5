// Prior-free regularisers of the training step (src/train/regularise.rs):
// - drop_mask: DropGaussian's per-Gaussian opacity multiplier (0 = dropped, 1/(1−p) = kept),
//   from a counter-based hash of (seed, step, index), so a resumed run draws the same masks;
// - opacity_decay: Binocular3DGS's opacity ← f·opacity, in logit space;
// - add_assign: dst += src (depth-loss gradient into the photometric one).

struct Reg {
    n: u32,
    seed_lo: u32,
    seed_hi: u32,
    step: u32,
    // drop probability and the kept Gaussians' multiplier 1/(1 − p)
    p: f32,
    keep: f32,
    // ln f and 1 − f of the decay factor f
    ln_f: f32,
    one_minus_f: f32,
}

@group(0) @binding(0) var<storage, read> R: Reg;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

fn pcg(v: u32) -> u32 {
    let state = v * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

// Uniform in [0, 1) on a 2^-24 grid (exact in f32, so the CPU mirror agrees bit for bit).
// The constant keeps this stream apart from densify.wgsl's split samples of the same seed.
fn drop_uniform(i: u32) -> f32 {
    var h = pcg(R.seed_hi ^ pcg(R.seed_lo ^ 0x44524f50u));
    h = pcg(h ^ R.step);
    h = pcg(h ^ i);
    return f32(h >> 8u) / 16777216.0;
}

@compute @workgroup_size(256)
fn drop_mask(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_id(wid, nwg, lid);
    if i >= R.n {
        return;
    }
    dst[i] = select(R.keep, 0.0, drop_uniform(i) < R.p);
}

// logit(f·sigmoid(x)) = x + ln f − ln(1 + (1 − f)·eˣ), rewritten for x > 0 as
// ln f − ln(e^−x + 1 − f) so that eˣ never overflows (→ logit(f) for large x).
@compute @workgroup_size(256)
fn opacity_decay(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_id(wid, nwg, lid);
    if i >= R.n {
        return;
    }
    let x = dst[i];
    if x > 0.0 {
        dst[i] = R.ln_f - log(exp(-x) + R.one_minus_f);
    } else {
        dst[i] = x + R.ln_f - log(1.0 + R.one_minus_f * exp(x));
    }
}

@compute @workgroup_size(256)
fn add_assign(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_id(wid, nwg, lid);
    if i >= R.n {
        return;
    }
    dst[i] = dst[i] + src[i];
}
