//! Adam (as torch.optim.Adam, which 3DGS uses with eps = 1e-15) over the Gaussian parameter
//! groups, on the GPU, plus 3DGS's exponential learning-rate schedule.

use crate::gpu::layout::host_struct;
use crate::gpu::{dispatch, specialise, Gpu};
use crate::render::raster::{GpuGrads, GpuSplats};
use crate::splat::{sh_coeffs, Splats, MAX_SH_DEGREE};
use wgpu::{BindingResource, Buffer};

const ADAM: &str = include_str!("../../shaders/train/adam.wgsl");

/// The WGSL source of the Adam kernel, for validation.
pub fn shader_source() -> (&'static str, &'static str) {
    ("train/adam", ADAM)
}

/// Every variant of the Adam kernel that a step can compile, for validation: the plain
/// groups' and the SH group's at each SH degree.
pub fn shader_sources() -> Vec<(String, String)> {
    let sh = (0..=MAX_SH_DEGREE).map(|d| sh_pattern(sh_coeffs(d) as u32));
    std::iter::once((1, 1))
        .chain(sh)
        .map(|(period, dc_len)| variant(period, dc_len))
        .collect()
}

/// Learning rate per parameter group (3DGS: the SH DC and the higher-order coefficients are
/// separate groups, the rest 20× smaller).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearningRates {
    pub means: f32,
    pub sh_dc: f32,
    pub sh_rest: f32,
    pub opacities: f32,
    pub log_scales: f32,
    pub quats: f32,
}

/// One buffer per parameter group, shaped like the parameters.
pub struct Moments {
    pub means: Buffer,
    pub log_scales: Buffer,
    pub quats: Buffer,
    pub opacities: Buffer,
    pub sh: Buffer,
}

impl Moments {
    /// Zero-filled moments for `n` Gaussians with `coeffs` SH coefficients per channel.
    pub fn zeros(gpu: &Gpu, label: &str, n: u32, coeffs: u32) -> Moments {
        let n = n as u64;
        Moments {
            means: gpu.buffer(&format!("{label}_means"), 12 * n),
            log_scales: gpu.buffer(&format!("{label}_log_scales"), 12 * n),
            quats: gpu.buffer(&format!("{label}_quats"), 16 * n),
            opacities: gpu.buffer(&format!("{label}_opacities"), 4 * n),
            sh: gpu.buffer(&format!("{label}_sh"), 12 * coeffs as u64 * n),
        }
    }

    fn upload(gpu: &Gpu, label: &str, s: &Splats) -> Moments {
        Moments {
            means: gpu.buffer_from(&format!("{label}_means"), &s.means),
            log_scales: gpu.buffer_from(&format!("{label}_log_scales"), &s.log_scales),
            quats: gpu.buffer_from(&format!("{label}_quats"), &s.quats),
            opacities: gpu.buffer_from(&format!("{label}_opacities"), &s.opacities),
            sh: gpu.buffer_from(&format!("{label}_sh"), &s.sh),
        }
    }

    fn download(&self, gpu: &Gpu, n: u32, sh_degree: u32) -> Splats {
        let n = n as usize;
        let k = crate::splat::sh_coeffs(sh_degree);
        Splats {
            means: gpu.read(&self.means, 3 * n),
            log_scales: gpu.read(&self.log_scales, 3 * n),
            quats: gpu.read(&self.quats, 4 * n),
            opacities: gpu.read(&self.opacities, n),
            sh: gpu.read(&self.sh, 3 * k * n),
            sh_degree,
        }
    }
}

/// Adam state for a [`GpuSplats`]: first and second moments per group and the step count
/// (shared by all groups: they always step together).
pub struct Adam {
    // f64 like torch's Python floats: 1 - β computed from an f32 β would be off by 1e-5.
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// First moments (torch's exp_avg).
    pub m: Moments,
    /// Second moments (torch's exp_avg_sq).
    pub v: Moments,
    pub step: u32,
    /// Number of Gaussians the moments are sized for.
    pub n: u32,
    pub sh_degree: u32,
}

/// Adam state on the CPU, for checkpoints; `m` and `v` are shaped like the parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamState {
    pub step: u32,
    pub m: Splats,
    pub v: Splats,
}

host_struct! {
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct AdamParams {
        step_a: f32,
        step_b: f32,
        beta1: f32,
        beta2: f32,
        one_minus_beta1: f32,
        one_minus_beta2: f32,
        eps: f32,
        bc2_sqrt: f32,
        len: u32,
        first: u32,
        phase: u32,
        period: u32,
        dc_len: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
    }
}

/// The cache name and source of the kernel with a group's DC/rest pattern as constants.
fn variant(period: u32, dc_len: u32) -> (String, String) {
    let src = specialise(
        ADAM,
        &[
            ("const PERIOD", format!("{period}u")),
            ("const DC_LEN", format!("{dc_len}u")),
        ],
    );
    (format!("train/adam_p{period}_d{dc_len}"), src)
}

/// The SH group's (period, DC length) with `coeffs` coefficients per channel: the three DC
/// values of each Gaussian use their own learning rate.
fn sh_pattern(coeffs: u32) -> (u32, u32) {
    (3 * coeffs, 3)
}

/// One parameter group as the kernel sees it.
struct Group<'a> {
    param: &'a Buffer,
    grad: &'a Buffer,
    m: &'a Buffer,
    v: &'a Buffer,
    len: u64,
    lr_a: f32,
    lr_b: f32,
    /// The first `dc_len` elements of every `period` use `lr_a`, the others `lr_b`.
    period: u32,
    dc_len: u32,
}

impl Adam {
    /// Zero moments, β = (0.9, 0.999), ε = 1e-15 (3DGS).
    pub fn new(gpu: &Gpu, splats: &GpuSplats) -> Adam {
        Adam {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
            m: Moments::zeros(gpu, "adam_m", splats.n, splats.coeffs()),
            v: Moments::zeros(gpu, "adam_v", splats.n, splats.coeffs()),
            step: 0,
            n: splats.n,
            sh_degree: splats.sh_degree,
        }
    }

    /// One Adam step of every group: `params -= lr/(1-β₁ᵗ) · m / (√v/√(1-β₂ᵗ) + ε)`.
    pub fn step(
        &mut self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        splats: &GpuSplats,
        grads: &GpuGrads,
        lr: &LearningRates,
    ) {
        assert_eq!(splats.n, self.n, "Adam state sized for another splat count");
        self.step += 1;
        for g in self.groups(splats, grads, lr) {
            self.dispatch_group(gpu, enc, &g);
        }
    }

    fn groups<'a>(
        &'a self,
        s: &'a GpuSplats,
        g: &'a GpuGrads,
        lr: &LearningRates,
    ) -> Vec<Group<'a>> {
        let n = s.n as u64;
        let (k3, dc_len) = sh_pattern(s.coeffs());
        let plain = |param, grad, m, v, len, lr: f32| Group {
            param,
            grad,
            m,
            v,
            len,
            lr_a: lr,
            lr_b: lr,
            period: 1,
            dc_len: 1,
        };
        vec![
            plain(
                &s.means,
                &g.means,
                &self.m.means,
                &self.v.means,
                3 * n,
                lr.means,
            ),
            plain(
                &s.log_scales,
                &g.log_scales,
                &self.m.log_scales,
                &self.v.log_scales,
                3 * n,
                lr.log_scales,
            ),
            plain(
                &s.quats,
                &g.quats,
                &self.m.quats,
                &self.v.quats,
                4 * n,
                lr.quats,
            ),
            plain(
                &s.opacities,
                &g.opacities,
                &self.m.opacities,
                &self.v.opacities,
                n,
                lr.opacities,
            ),
            Group {
                param: &s.sh,
                grad: &g.sh,
                m: &self.m.sh,
                v: &self.v.sh,
                len: k3 as u64 * n,
                lr_a: lr.sh_dc,
                lr_b: lr.sh_rest,
                period: k3,
                dc_len,
            },
        ]
    }

    /// Dispatches one group in chunks that fit the storage-binding limit; chunks start on a
    /// multiple of the group's period so the DC/rest pattern stays aligned. Each chunk is one
    /// dispatch of four elements per invocation and, for the last len % 4 elements, one of one.
    fn dispatch_group(&self, gpu: &Gpu, enc: &mut wgpu::CommandEncoder, g: &Group) {
        let (name, src) = variant(g.period, g.dc_len);
        let vec4 = gpu.pipeline(&name, &src, "adam_step4");
        let tail = gpu.pipeline(&name, &src, "adam_step");
        let t = self.step as f64;
        let bc1 = 1.0 - self.beta1.powf(t);
        let bc2 = 1.0 - self.beta2.powf(t);
        let params = |len: u64, first: u64, phase: u64| AdamParams {
            step_a: (g.lr_a as f64 / bc1) as f32,
            step_b: (g.lr_b as f64 / bc1) as f32,
            beta1: self.beta1 as f32,
            beta2: self.beta2 as f32,
            one_minus_beta1: (1.0 - self.beta1) as f32,
            one_minus_beta2: (1.0 - self.beta2) as f32,
            eps: self.eps as f32,
            bc2_sqrt: bc2.sqrt() as f32,
            len: len as u32,
            first: first as u32,
            phase: phase as u32,
            period: g.period,
            dc_len: g.dc_len,
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        };
        // 64 elements = 256 bytes keeps binding offsets aligned.
        let unit = 64 * g.period as u64;
        let limit = gpu.info.max_storage_binding.min(gpu.info.max_buffer_size) / 4;
        let chunk = (limit / unit).max(1) * unit;
        let mut start = 0;
        while start < g.len {
            let len = chunk.min(g.len - start);
            let whole = len / 4 * 4;
            if whole > 0 {
                let u = gpu.params("adam_params", &params(whole / 4, 0, 0));
                dispatch(
                    gpu,
                    enc,
                    &vec4,
                    &[
                        (0, u.as_entire_binding()),
                        (5, range(g.param, start, whole)),
                        (6, range(g.grad, start, whole)),
                        (7, range(g.m, start, whole)),
                        (8, range(g.v, start, whole)),
                    ],
                    (whole / 4).div_ceil(256) as u32,
                );
            }
            if whole < len {
                // bind from the aligned element at or below the tail
                let first = start + whole;
                let base = first / 64 * 64;
                let n = start + len - base;
                let u = gpu.params(
                    "adam_params",
                    &params(n, first - base, (base - start) % g.period as u64),
                );
                dispatch(
                    gpu,
                    enc,
                    &tail,
                    &[
                        (0, u.as_entire_binding()),
                        (1, range(g.param, base, n)),
                        (2, range(g.grad, base, n)),
                        (3, range(g.m, base, n)),
                        (4, range(g.v, base, n)),
                    ],
                    1,
                );
            }
            start += len;
        }
    }

    /// Copies the state to the CPU (checkpoints).
    pub fn download(&self, gpu: &Gpu) -> AdamState {
        AdamState {
            step: self.step,
            m: self.m.download(gpu, self.n, self.sh_degree),
            v: self.v.download(gpu, self.n, self.sh_degree),
        }
    }

    /// Restores a downloaded state for `n` Gaussians (β and ε at their 3DGS defaults).
    pub fn upload(gpu: &Gpu, state: &AdamState, n: u32) -> Adam {
        assert_eq!(
            state.m.len(),
            n as usize,
            "Adam state for another splat count"
        );
        assert_eq!(
            state.v.len(),
            n as usize,
            "Adam state for another splat count"
        );
        Adam {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
            m: Moments::upload(gpu, "adam_m", &state.m),
            v: Moments::upload(gpu, "adam_v", &state.v),
            step: state.step,
            n,
            sh_degree: state.m.sh_degree,
        }
    }
}

/// Elements [start, start+len) of an f32 buffer.
fn range(buf: &Buffer, start: u64, len: u64) -> BindingResource<'_> {
    BindingResource::Buffer(wgpu::BufferBinding {
        buffer: buf,
        offset: 4 * start,
        size: std::num::NonZeroU64::new(4 * len.max(1)),
    })
}

/// 3DGS's `get_expon_lr_func` without delay: log-linear interpolation from `lr_init` at step 0
/// to `lr_final` at `total` (clamped beyond); 0 when both rates are 0.
pub fn exp_lr(step: u32, total: u32, lr_init: f32, lr_final: f32) -> f32 {
    if lr_init == 0.0 && lr_final == 0.0 {
        return 0.0;
    }
    let t = if total == 0 {
        1.0
    } else {
        (step as f64 / total as f64).clamp(0.0, 1.0)
    };
    let (a, b) = (lr_init as f64, lr_final as f64);
    (a.ln() * (1.0 - t) + b.ln() * t).exp() as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::splat::sh_coeffs;

    fn random_splats(rng: &mut Rng, n: usize, sh_degree: u32) -> Splats {
        let k = sh_coeffs(sh_degree);
        let mut v = |len: usize| (0..len).map(|_| rng.normal()).collect::<Vec<f32>>();
        Splats {
            means: v(3 * n),
            log_scales: v(3 * n),
            quats: v(4 * n),
            opacities: v(n),
            sh: v(3 * k * n),
            sh_degree,
        }
    }

    /// (initial parameters, gradients, GPU parameters, GPU m, GPU v, learning rate per element)
    type Case<'a> = (
        &'a [f32],
        &'a [f32],
        &'a [f32],
        &'a [f32],
        &'a [f32],
        Box<dyn Fn(usize) -> f32>,
    );

    /// Group lengths that are not multiples of 4 (the scalar tail after the vec4 dispatch),
    /// with and without chunking, against the kernel's arithmetic in f32 on the CPU.
    #[test]
    fn tails_and_chunks_match_f32_reference() {
        const LR: LearningRates = LearningRates {
            means: 1.6e-4,
            sh_dc: 2.5e-3,
            sh_rest: 1.25e-4,
            opacities: 0.05,
            log_scales: 5e-3,
            quats: 1e-3,
        };
        for (n, deg, small) in [
            (7, 2, false),
            (1, 0, false),
            (2001, 2, true),
            (333, 3, true),
        ] {
            let mut gpu = Gpu::new(None).expect("a wgpu adapter");
            if small {
                gpu.info.max_storage_binding = 1 << 16;
            }
            let mut rng = Rng::new(n as u64 + deg as u64);
            let s = random_splats(&mut rng, n, deg);
            let g = random_splats(&mut rng, n, deg);
            let gs = GpuSplats::upload(&gpu, &s).unwrap();
            let grads = GpuGrads::new(&gpu, &gs);
            for (buf, data) in [
                (&grads.means, &g.means),
                (&grads.log_scales, &g.log_scales),
                (&grads.quats, &g.quats),
                (&grads.opacities, &g.opacities),
                (&grads.sh, &g.sh),
            ] {
                gpu.queue.write_buffer(buf, 0, bytemuck::cast_slice(data));
            }
            let mut adam = Adam::new(&gpu, &gs);
            let steps = 3;
            let mut enc = gpu.device.create_command_encoder(&Default::default());
            for _ in 0..steps {
                adam.step(&gpu, &mut enc, &gs, &grads, &LR);
            }
            gpu.queue.submit(Some(enc.finish()));
            let got = gs.download(&gpu);
            let state = adam.download(&gpu);

            let k3 = 3 * sh_coeffs(deg);
            let groups: [Case; 5] = [
                (
                    &s.means,
                    &g.means,
                    &got.means,
                    &state.m.means,
                    &state.v.means,
                    Box::new(|_| LR.means),
                ),
                (
                    &s.log_scales,
                    &g.log_scales,
                    &got.log_scales,
                    &state.m.log_scales,
                    &state.v.log_scales,
                    Box::new(|_| LR.log_scales),
                ),
                (
                    &s.quats,
                    &g.quats,
                    &got.quats,
                    &state.m.quats,
                    &state.v.quats,
                    Box::new(|_| LR.quats),
                ),
                (
                    &s.opacities,
                    &g.opacities,
                    &got.opacities,
                    &state.m.opacities,
                    &state.v.opacities,
                    Box::new(|_| LR.opacities),
                ),
                (
                    &s.sh,
                    &g.sh,
                    &got.sh,
                    &state.m.sh,
                    &state.v.sh,
                    Box::new(move |i| if i % k3 < 3 { LR.sh_dc } else { LR.sh_rest }),
                ),
            ];
            for (gi, (p0, gr, p_gpu, m_gpu, v_gpu, lr)) in groups.iter().enumerate() {
                for i in 0..p0.len() {
                    let (mut p, mut m, mut v) = (p0[i], 0f32, 0f32);
                    for t in 1..=steps {
                        let bc1 = 1.0 - 0.9f64.powf(t as f64);
                        let bc2 = 1.0 - 0.999f64.powf(t as f64);
                        let gv = gr[i];
                        m += (1.0 - 0.9f64) as f32 * (gv - m);
                        v = v * 0.999f32 + (1.0 - 0.999f64) as f32 * (gv * gv);
                        let denom = v.sqrt() / bc2.sqrt() as f32 + 1e-15f32;
                        p -= (lr(i) as f64 / bc1) as f32 * (m / denom);
                    }
                    let close = |a: f32, b: f32| (a - b).abs() <= 1e-6 * b.abs().max(1e-3);
                    assert!(
                        close(p_gpu[i], p) && close(m_gpu[i], m) && close(v_gpu[i], v),
                        "n={n} deg={deg} group {gi} element {i}: gpu ({}, {}, {}) cpu ({p}, {m}, {v})",
                        p_gpu[i], m_gpu[i], v_gpu[i]
                    );
                }
            }
        }
    }
}
