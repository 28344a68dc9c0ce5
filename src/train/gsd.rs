//! The GSD prior as a training objective (RealisticDreamer §3, Eq. 15): at every GSD step,
//! two train views v_j ≠ v_k, the n-frame trajectory between them rendered at the prior's
//! size ([`crate::prior::gsd_render`]), one guided SDS-DDIM update of those frames through the
//! SVD networks ([`crate::prior::gsd_step`]), and Eq. 15's L_depth of the rasterizer's own
//! trajectory depths against y^j's warped depth; both gradients go back through the
//! rasterizer into the step's Gaussian gradients, in the same Adam step as L_rgb.
//!
//! Randomness (the pair, the level t, y^j's noise augmentation) comes from a hash of
//! (seed, step, purpose), never from the trainer's stream, so turning GSD on shifts no other
//! draw and a resumed run is bit-identical. What depends only on train images (the pair's
//! conditioning, y^j's DPT depth) is cached.

use super::log::LogRecord;
use super::objective::{Objective, ObjectiveDef, Setup, StepCtx, StepInfo};
use crate::gpu::Gpu;
use crate::nn::{Ctx, Tensor};
use crate::prior::backend::{
    Backend, BackendKind, GsdNets, DINO_DEFAULT, DPT_DEFAULT, SVD_DEFAULT,
};
use crate::prior::gsd::GsdSettings;
use crate::prior::gsd_render::{
    prior_size_in, trajectory_cameras, GsdRender, TrajectoryDepthConfig, TrajectoryDepthLoss,
    TrajectoryRender,
};
use crate::prior::gsd_step::{self, GsdCondition, StepInputs};
use crate::prior::mono_depth::MonoMap;
use crate::prior::oracle::OracleConfig;
use crate::prior::pick_pair;
use crate::prior::video::{Trajectory, VideoSettings};
use crate::render::raster::GpuGrads;
use crate::rng::Rng;
use crate::scene::Scene;
use crate::splat::Splats;
use anyhow::{ensure, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The `gsd` section of the training config. The paper leaves most numbers open; each
/// default names the reading it is (README, "GSD defaults").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GsdConfig {
    /// The prior is on (the `*_gsd` presets; `gsd train --prior gsd`).
    pub enabled: bool,
    /// First step with GSD: 3000 (paper §4.1, of 10k steps for LLFF/DTU, 30k Mip-NeRF360).
    pub from_step: u32,
    /// Steps between GSD steps: 1 (every step, as the paper's loss is per step). Larger
    /// saves time but, with a GSD gradient more than √every × the rest of the loss's, slows
    /// all training ([`intermittent_prior_dominates`]; the run warns once).
    pub every: u32,
    /// "real" (the checkpoints below, from folders or the Hugging Face cache), "tiny"
    /// (seeded tiny random networks in memory, for tests and CI) or "oracle" (the oracle
    /// video prior of `oracle.reference` with the tiny DINO and DPT).
    pub backend: BackendKind,
    /// The SVD pipeline folder or Hub id.
    pub svd: String,
    /// The DINO of the semantic guidance (Eq. 10–11).
    pub dino: String,
    /// The DPT of the warped-depth guidance (Eq. 12–14) and of y^j's depth.
    pub dpt: String,
    /// Trajectory frames n: null = the UNet's `num_frames` (14 for img2vid).
    pub frames: Option<usize>,
    /// The 1-based frame of v_k (s of §3.4): null = the middle frame ⌈n/2⌉, so half the
    /// trajectory extrapolates past v_k; n is the "limited trajectory" ablation (Table 6).
    pub second_frame: Option<usize>,
    /// The prior's long image side in pixels, both sides then rounded to multiples of 64 (of
    /// the networks' own multiple, 4 for the tiny backend): 512 (LLFF 504×378 → 512×384; SVD
    /// was trained at 576×1024).
    pub long_side: u32,
    /// λ_depth of Eq. 15 for L_depth on the trajectory frames (1 − PCC against the warped
    /// depth): 0.05, the depth loss's weight on train views (FSGS).
    pub depth_weight: f32,
    /// Rendered alpha at or below which a pixel has no depth (alignment and L_depth).
    pub alpha_min: f32,
    /// Steps between preview GIFs in RUN/gsd_preview (0 = none): rendered trajectory and
    /// decoded x̂₀ side by side.
    pub preview_every: u32,
    /// The update itself: λ_GSD, ω(t), τ, K, t range, guidance terms and their switches.
    pub update: GsdSettings,
    /// How the video model runs: SVD's conditioning (CFG, fps, motion bucket, noise
    /// augmentation) and its encoder/decoder chunk sizes.
    pub video: VideoSettings,
    /// The oracle prior's reference and settings (backend "oracle").
    pub oracle: OracleConfig,
}

impl Default for GsdConfig {
    fn default() -> Self {
        GsdConfig {
            enabled: false,
            from_step: 3000,
            every: 1,
            backend: BackendKind::Real,
            svd: SVD_DEFAULT.into(),
            dino: DINO_DEFAULT.into(),
            dpt: DPT_DEFAULT.into(),
            frames: None,
            second_frame: None,
            long_side: 512,
            depth_weight: 0.05,
            alpha_min: 0.5,
            preview_every: 500,
            update: GsdSettings::default(),
            video: VideoSettings::default(),
            oracle: OracleConfig::default(),
        }
    }
}

impl GsdConfig {
    /// Where the networks come from (the tiny backend is seeded by the run's seed); the
    /// oracle's reference Gaussians are read here.
    pub fn backend(&self, seed: u64) -> Result<Backend> {
        Ok(match self.backend {
            BackendKind::Tiny => Backend::Tiny { seed },
            BackendKind::Oracle => Backend::Oracle {
                seed,
                oracle: self.oracle.clone(),
                reference: Arc::new(oracle_reference(&self.oracle.reference)?),
            },
            BackendKind::Real => Backend::Real {
                svd: self.svd.clone(),
                dino: self.dino.clone(),
                dpt: self.dpt.clone(),
            },
        })
    }

    pub fn validate(&self) -> Result<()> {
        if !self.enabled {
            return Ok(());
        }
        ensure!(self.every >= 1, "gsd.every must be at least 1");
        ensure!(
            self.depth_weight.is_finite() && self.depth_weight >= 0.0,
            "gsd.depth_weight {} must be ≥ 0",
            self.depth_weight
        );
        if let Some(n) = self.frames {
            ensure!(n >= 2, "gsd.frames {n} must be at least 2");
        }
        if self.backend == BackendKind::Oracle {
            self.oracle.validate()?;
        }
        self.video.validate()?;
        self.update.validate().context("gsd.update")
    }

    /// Whether GSD acts at step `it`.
    pub fn active(&self, it: u32) -> bool {
        self.enabled && it >= self.from_step && (it - self.from_step).is_multiple_of(self.every)
    }

    /// Fails before any work when a network of the real backend is missing, naming it and
    /// where it was looked for.
    pub fn preflight(&self, seed: u64) -> Result<()> {
        if self.enabled {
            GsdNets::check(&self.backend(seed)?)?;
        }
        Ok(())
    }
}

/// The Gaussians the oracle's `reference` names (see [`OracleConfig::reference`]): the
/// synthetic scene's ground truth, a run folder's newest intact checkpoint, or a PLY.
pub fn oracle_reference(reference: &str) -> Result<Splats> {
    if crate::scene::is_synthetic_name(reference) {
        let seed = crate::scene::synthetic_seed(reference)?;
        return Ok(crate::scene::synthetic::ground_truth(seed));
    }
    let p = Path::new(reference);
    if p.is_dir() {
        let (ckpt, _) = super::checkpoint::latest_good(p)?.with_context(|| {
            format!(
                "the oracle's reference {}: no intact checkpoint in the run folder",
                p.display()
            )
        })?;
        return Ok(ckpt.splats);
    }
    if p.is_file() {
        return crate::splat::ply::read_ply(p)
            .with_context(|| format!("the oracle's reference {}", p.display()));
    }
    anyhow::bail!(
        "the oracle's reference {reference:?}: neither `synthetic[:SEED]`, a run folder nor a \
         PLY file"
    )
}

/// What a GSD step logs (log.jsonl `gsd`; the progress line shows t and ‖F_t − F_{t−τ}‖).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GsdLog {
    /// The pair (v_j, v_k) as view indices.
    pub pair: [usize; 2],
    pub t: usize,
    pub t_prev: usize,
    /// ‖F_t − F_{t−τ}‖₂ over the latent.
    pub diff_norm: f32,
    /// ‖ω(ε̂_t − ε̂_{t−τ})‖₂ (Eq. 6's part) and ‖the guidance part of ω(F_t − F_{t−τ})‖₂.
    #[serde(default)]
    pub sds_norm: f32,
    #[serde(default)]
    pub guidance_norm: f32,
    /// ‖∂/∂means‖₂ and ‖∂/∂SH‖₂ that λ_GSD·L_GSD (with Eq. 15's trajectory L_depth) puts on
    /// the Gaussians, and that the rest of the step's loss (L_rgb and the other objectives)
    /// puts on them.
    #[serde(default)]
    pub grad_means_gsd: f32,
    #[serde(default)]
    pub grad_means_rest: f32,
    #[serde(default)]
    pub grad_sh_gsd: f32,
    #[serde(default)]
    pub grad_sh_rest: f32,
    /// Σ η_i·D_i at x_t, and at x_{t−τ} where it is measured (the literal form).
    pub energy_t: f32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub energy_prev: Option<f32>,
    /// D_sem (Eq. 10–11) and D_depth (Eq. 13–14, summed over frames) at x_t, when on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub semantic: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_guidance: Option<f32>,
    /// Eq. 15's λ_depth·L_depth on the trajectory frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_loss: Option<f32>,
    /// Share of trajectory pixels inside the warp mask.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub masked_share: Option<f32>,
}

/// The last GSD step's outputs for [`Objective::record`].
struct Last {
    pair: (usize, usize),
    terms: gsd_step::GsdTerms,
    depth: Option<TrajectoryDepthLoss>,
    share: Option<Tensor>,
    /// The means and SH gradients before and after the GSD backward (taken and read at
    /// measured steps only).
    grads: Option<GradSnapshot>,
}

/// Copies of the step's means and SH gradient buffers before the GSD backward, and the
/// buffers themselves after it: what each part of the loss puts on the Gaussians.
struct GradSnapshot {
    means_before: wgpu::Buffer,
    sh_before: wgpu::Buffer,
    means_after: wgpu::Buffer,
    sh_after: wgpu::Buffer,
    means_len: usize,
    sh_len: usize,
}

impl GradSnapshot {
    fn copy(gpu: &Gpu, g: &GpuGrads, tag: &str) -> (wgpu::Buffer, wgpu::Buffer) {
        let m = gpu.buffer(&format!("gsd_means_{tag}"), g.means.size());
        let s = gpu.buffer(&format!("gsd_sh_{tag}"), g.sh.size());
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&g.means, 0, &m, 0, g.means.size());
        enc.copy_buffer_to_buffer(&g.sh, 0, &s, 0, g.sh.size());
        gpu.queue.submit(Some(enc.finish()));
        (m, s)
    }

    /// (‖after − before‖, ‖before‖) of one buffer pair.
    fn norms(gpu: &Gpu, before: &wgpu::Buffer, after: &wgpu::Buffer, n: usize) -> (f32, f32) {
        let (b, a): (Vec<f32>, Vec<f32>) = (gpu.read(before, n), gpu.read(after, n));
        let rest = b.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
        let gsd = a
            .iter()
            .zip(&b)
            .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        (gsd as f32, rest as f32)
    }
}

// Purposes of the hashed random streams.
const PAIR: u64 = 0x6773_645f_7061_6972;
const AUG: u64 = 0x6773_645f_6175_6700;
const ORACLE: u64 = 0x6773_645f_6f72_6163;

/// The GSD objective (module docs).
pub struct Gsd {
    cfg: GsdConfig,
    ctx: Ctx,
    nets: GsdNets,
    render: GsdRender,
    size: (u32, u32),
    frames: usize,
    second: usize,
    train: Vec<usize>,
    conds: HashMap<(usize, usize), GsdCondition>,
    monos: HashMap<usize, MonoMap>,
    pair: (usize, usize),
    t: usize,
    traj: Option<TrajectoryRender>,
    /// What the last GSD step left for the log (read back only at measured steps).
    last: Option<Last>,
    /// The intermittent-prior warning was given (once per run).
    warned: std::cell::Cell<bool>,
    preview_dir: Option<PathBuf>,
}

impl Gsd {
    /// Loads the networks (the real ones from their folders) on the trainer's device.
    pub fn new(
        gpu: &Gpu,
        scene: &Scene,
        train: &[usize],
        cfg: &GsdConfig,
        seed: u64,
    ) -> Result<Gsd> {
        cfg.validate()?;
        ensure!(
            train.len() >= 2,
            "the GSD prior needs two train views (the split has {})",
            train.len()
        );
        let ctx = Ctx::new(Arc::new(gpu.share()));
        let mut nets =
            GsdNets::load(&ctx, &cfg.backend(seed)?).context("the GSD prior's networks")?;
        nets.video_settings = cfg.video.clone();
        let frames = cfg.frames.unwrap_or_else(|| nets.frames());
        let second = cfg.second_frame.unwrap_or(frames.div_ceil(2)).max(2);
        ensure!(
            second <= frames,
            "gsd.second_frame {second} is beyond the {frames} trajectory frames"
        );
        let cam = &scene.views[train[0]].camera;
        let m = nets.resolution_multiple() as u32;
        let size = prior_size_in(cam.width, cam.height, cfg.long_side, m);
        Ok(Gsd {
            cfg: cfg.clone(),
            ctx,
            nets,
            render: GsdRender::new(gpu),
            size,
            frames,
            second,
            train: train.to_vec(),
            conds: HashMap::new(),
            monos: HashMap::new(),
            pair: (0, 0),
            t: 0,
            traj: None,
            last: None,
            warned: Default::default(),
            preview_dir: None,
        })
    }

    fn warn_if_intermittent_dominates(&self, gsd: f32, rest: f32) {
        let (every, ratio) = (self.cfg.every, gsd / rest.max(1e-30));
        if !self.warned.get() && intermittent_prior_dominates(ratio, every) {
            self.warned.set(true);
            eprintln!(
                "warning: the GSD gradient on the means is {ratio:.1}× the rest of the loss's \
                 and GSD acts every {every} steps: Adam's second moments follow the larger one, \
                 so the steps between GSD steps shrink about {:.1}×; lower \
                 gsd.update.weight (below {:.1e}) or set gsd.every=1",
                (1.0 + ratio * ratio / every as f32).sqrt(),
                self.cfg.update.weight * (every as f64).sqrt() / ratio as f64
            );
        }
    }

    /// Previews go to `dir/gsd_preview`.
    pub fn set_run_dir(&mut self, dir: &Path) {
        self.preview_dir = Some(dir.join("gsd_preview"));
    }

    /// A train image at the prior size as [1, 3, H, W] in [0, 1].
    fn picture(&self, scene: &Scene, v: usize) -> Result<Tensor> {
        let view = &scene.views[v];
        let (sw, sh) = (view.camera.width, view.camera.height);
        let (w, h) = self.size;
        let mut planes = Vec::with_capacity(3 * (w * h) as usize);
        for c in 0..3 {
            let plane: Vec<f32> = view.image.iter().skip(c).step_by(3).copied().collect();
            planes.extend(crate::prior::mono_depth::resize_bilinear(
                &plane, sw, sh, w, h,
            ));
        }
        self.ctx
            .from_slice(&planes, &[1, 3, h as usize, w as usize])
    }

    /// The pair's conditioning (cached).
    fn condition(&mut self, scene: &Scene, seed: u64) -> Result<()> {
        let (j, k) = self.pair;
        if self.conds.contains_key(&(j, k)) {
            return Ok(());
        }
        let _off = self.ctx.no_grad();
        let (y_j, y_k) = (self.picture(scene, j)?, self.picture(scene, k)?);
        let mut rng = stream(seed, (j * 65_536 + k) as u64, AUG);
        let n: Vec<f32> = (0..y_j.numel()).map(|_| rng.normal()).collect();
        let aug = self.ctx.from_slice(&n, y_j.shape())?;
        let c = gsd_step::condition(&self.ctx, &self.nets, &self.cfg.update, &y_j, &y_k, &aug)?;
        self.conds.insert((j, k), c);
        Ok(())
    }

    /// y^j's DPT depth at the prior size (cached).
    fn mono(&mut self, gpu: &Gpu, scene: &Scene) -> Result<()> {
        let j = self.pair.0;
        if self.monos.contains_key(&j) {
            return Ok(());
        }
        let _off = self.ctx.no_grad();
        let (w, h) = self.size;
        // the pair's conditioning has it when depth guidance is on
        let cached = self.conds.get(&self.pair).and_then(|c| c.depth_j.as_ref());
        let host = match cached {
            Some(d) => self.ctx.to_vec(d),
            None => {
                let y = self.picture(scene, j)?;
                let d = gsd_step::dpt_depth(&self.ctx, &self.nets, &y, h as usize, w as usize)?;
                self.ctx.to_vec(&d)
            }
        };
        // DPT predicts relative inverse depth
        let m = MonoMap::resized(gpu, &host, (w, h), (w, h), true)?;
        self.monos.insert(j, m);
        Ok(())
    }

    fn depth_config(&self) -> TrajectoryDepthConfig {
        TrajectoryDepthConfig {
            alpha_min: self.cfg.alpha_min,
            weight: self.cfg.depth_weight,
        }
    }

    fn preview_now(&self, it: u32) -> bool {
        self.preview_dir.is_some()
            && self.cfg.preview_every > 0
            && it.is_multiple_of(self.cfg.preview_every)
    }

    /// Writes the trajectory (left) and the decoded x̂₀ (right) as one GIF.
    fn write_preview(
        &self,
        it: u32,
        traj: &TrajectoryRender,
        frames: &Tensor,
        x0: &Tensor,
    ) -> Result<()> {
        let dir = self.preview_dir.as_ref().expect("checked by preview_now");
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let (w, h) = (traj.width as usize, traj.height as usize);
        let (a, b) = (self.ctx.to_vec(frames), self.ctx.to_vec(x0));
        let images: Vec<Vec<f32>> = (0..traj.frames.len())
            .map(|f| side_by_side(&a, &b, f, w, h))
            .collect();
        let path = dir.join(format!("step_{it:06}.gif"));
        crate::render::animation::write_gif(&path, &images, 2 * w as u32, h as u32, 7)
    }
}

/// Frame `f` of two [F,3,H,W] stacks side by side as one RGBA image 2W×H.
/// Whether a prior that acts every `every` steps with gradients `ratio`× the rest of the
/// loss's would set Adam's step size. Adam's second moment averages the squared gradient over
/// steps, so one step in `every` with `ratio`× the gradient makes it ≈ 1 + ratio²/every times
/// the photometric one's, and every other step shrinks by its square root. Measured on the
/// synthetic scene (2 views, random init, 300 steps, a prior whose target is the train views
/// themselves): λ 1e-2 every step fits the train views to 22.7 dB (22.4 without the prior),
/// every 10 steps to 17.5 dB.
pub fn intermittent_prior_dominates(ratio: f32, every: u32) -> bool {
    every > 1 && ratio * ratio > every as f32
}

fn side_by_side(a: &[f32], b: &[f32], f: usize, w: usize, h: usize) -> Vec<f32> {
    let plane = w * h;
    let mut out = Vec::with_capacity(8 * plane);
    for y in 0..h {
        for (src, x) in [(a, 0..w), (b, 0..w)] {
            for x in x {
                let p = f * 3 * plane + y * w + x;
                out.extend([src[p], src[p + plane], src[p + 2 * plane], 1.0]);
            }
        }
    }
    out
}

/// A random stream for (seed, step, purpose), independent of every other.
fn stream(seed: u64, step: u64, purpose: u64) -> Rng {
    let mut r = Rng::new(seed ^ purpose);
    let a = r.next_u64();
    Rng::new(a ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// Its registration: its settings are the config's own `gsd` field (the command line's
/// `--prior`, `--backend` and `--oracle` set it).
pub const OBJECTIVE: ObjectiveDef = ObjectiveDef {
    make,
    section: None,
};

/// In the run when `gsd.enabled` (its networks load here).
pub fn make(s: &Setup) -> Result<Option<Box<dyn Objective>>> {
    if !s.cfg.gsd.enabled {
        return Ok(None);
    }
    let g = Gsd::new(s.gpu, s.scene, &s.split.train, &s.cfg.gsd, s.cfg.seed)?;
    Ok(Some(Box::new(g)))
}

impl Objective for Gsd {
    fn name(&self) -> &'static str {
        "gsd"
    }

    fn start_profile(&mut self) {
        self.ctx.start_profile();
    }

    fn take_profile(&mut self) -> Vec<(&'static str, f64)> {
        let phases = self.ctx.take_profile();
        phases.iter().map(|p| (p.name, p.ms)).collect()
    }

    fn prepare(&mut self, info: &StepInfo, _rng: &mut Rng) -> Result<bool> {
        let on = self.cfg.active(info.it);
        if on {
            let mut rng = stream(info.seed, info.it as u64, PAIR);
            self.pair = pick_pair(&self.train, &mut rng);
            self.t = self.cfg.update.sample_t(&mut rng);
        }
        Ok(on)
    }

    fn render(&mut self, cx: &StepCtx) -> Result<()> {
        let (j, k) = self.pair;
        let cams = trajectory_cameras(
            &cx.scene.views[j].camera,
            &cx.scene.views[k].camera,
            self.frames,
            self.second,
            self.size,
        )?;
        let traj = self.ctx.phase("trajectory_render", || {
            self.render
                .render(cx.gpu, cx.rast, cx.splats, &cams, cx.settings)
        })?;
        self.traj = Some(traj);
        Ok(())
    }

    fn backward(&mut self, cx: &StepCtx, grads: &GpuGrads) -> Result<()> {
        let gpu = cx.gpu;
        let before = cx
            .measured
            .then(|| GradSnapshot::copy(gpu, grads, "before"));
        self.condition(cx.scene, cx.seed)?;
        let depth_on = self.cfg.update.depth_guidance || self.cfg.depth_weight > 0.0;
        if depth_on {
            self.mono(gpu, cx.scene)?;
        }
        let traj = self.traj.take().expect("rendered before the backward");
        let frames = self.ctx.phase("frames_tensor", || {
            self.render.frames_tensor(&self.ctx, &traj)
        })?;
        let dcfg = self.depth_config();
        let targets = match depth_on {
            true => Some(self.render.warped_targets(
                gpu,
                &self.ctx,
                &traj,
                &self.monos[&self.pair.0],
                &dcfg,
            )?),
            false => None,
        };
        let preview = self.preview_now(cx.it);
        let out = self.ctx.phase("gsd_step", || {
            gsd_step::gsd_step(
                &self.ctx,
                &self.nets,
                &self.cfg.update,
                &StepInputs {
                    frames: &frames,
                    cond: &self.conds[&self.pair],
                    s: self.second - 1,
                    warped: targets
                        .as_ref()
                        .filter(|_| self.cfg.update.depth_guidance)
                        .map(|t| (&t.depth, &t.mask)),
                    t: self.t,
                    start_noise: None,
                    trajectory: Some(Trajectory {
                        cams: &traj.cams,
                        settings: cx.settings,
                        seed: stream(cx.seed, cx.it as u64, ORACLE).next_u64(),
                    }),
                    preview,
                },
            )
        })?;
        let depth: Option<TrajectoryDepthLoss> = match (&targets, self.cfg.depth_weight > 0.0) {
            (Some(t), true) => Some(self.render.depth_loss(gpu, &traj, t, &dcfg)?),
            _ => None,
        };
        self.ctx.phase("trajectory_backward", || {
            self.render.backward(
                gpu,
                &self.ctx,
                cx.rast,
                cx.splats,
                &traj,
                Some(&out.grad_frames),
                depth.as_ref(),
                grads,
            )
        })?;
        if let (true, Some(x0)) = (preview, out.x0_frames.as_ref()) {
            self.write_preview(cx.it, &traj, &frames, x0)?;
        }
        let snapshot = before.map(|(means_before, sh_before)| {
            let (means_after, sh_after) = GradSnapshot::copy(gpu, grads, "after");
            GradSnapshot {
                means_before,
                sh_before,
                means_after,
                sh_after,
                means_len: 3 * cx.splats.n as usize,
                sh_len: 3 * cx.splats.coeffs() as usize * cx.splats.n as usize,
            }
        });
        self.last = Some(Last {
            pair: self.pair,
            terms: out.terms,
            depth,
            share: targets.map(|t| t.share),
            grads: snapshot,
        });
        Ok(())
    }

    fn record(&self, gpu: &Gpu, r: &mut LogRecord) {
        let Some(l) = &self.last else {
            return;
        };
        let depth_loss = l.depth.as_ref().map(|d| d.read(gpu));
        r.loss += depth_loss.unwrap_or(0.0);
        let t = &l.terms;
        let ((grad_means_gsd, grad_means_rest), (grad_sh_gsd, grad_sh_rest)) = match &l.grads {
            Some(g) => (
                GradSnapshot::norms(gpu, &g.means_before, &g.means_after, g.means_len),
                GradSnapshot::norms(gpu, &g.sh_before, &g.sh_after, g.sh_len),
            ),
            None => ((0.0, 0.0), (0.0, 0.0)),
        };
        self.warn_if_intermittent_dominates(grad_means_gsd, grad_means_rest);
        r.gsd = Some(GsdLog {
            pair: [l.pair.0, l.pair.1],
            t: t.t,
            t_prev: t.t_prev,
            diff_norm: t.diff_norm,
            sds_norm: t.sds_norm,
            guidance_norm: t.guidance_norm,
            grad_means_gsd,
            grad_means_rest,
            grad_sh_gsd,
            grad_sh_rest,
            energy_t: t.energy_t,
            energy_prev: t.energy_prev,
            semantic: t.semantic,
            depth_guidance: t.depth,
            depth_loss,
            masked_share: l.share.as_ref().and_then(|s| self.ctx.scalar(s).ok()),
        });
    }

    fn set_run_dir(&mut self, dir: &Path) {
        Gsd::set_run_dir(self, dir);
    }
}

#[cfg(test)]
mod tests {
    use super::intermittent_prior_dominates;

    /// Adam (β 0.9, 0.999) on one coordinate: a photometric gradient 1 every step and a prior
    /// gradient of size `r` (random sign, so momentum carries none of it on average) every
    /// `k`-th step. Returns how much smaller the photometric part of a step is than without
    /// the prior, over the steps between prior steps (all steps for k = 1), after a warm-up.
    fn photometric_shrink(r: f64, k: usize) -> f64 {
        let (b1, b2) = (0.9f64, 0.999f64);
        let (mut m_photo, mut v, mut v_alone) = (0.0, 0.0, 0.0);
        let (mut with, mut without, mut n) = (0.0, 0.0, 0);
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        for step in 1..=20_000usize {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            let prior = if step % k == 0 {
                r * if seed & 1 == 0 { 1.0 } else { -1.0 }
            } else {
                0.0
            };
            let g = 1.0 + prior;
            m_photo = b1 * m_photo + (1.0 - b1);
            v = b2 * v + (1.0 - b2) * g * g;
            v_alone = b2 * v_alone + (1.0 - b2);
            if step > 10_000 && (k == 1 || step % k != 0) {
                with += m_photo / v.sqrt();
                without += m_photo / v_alone.sqrt();
                n += 1;
            }
        }
        assert!(n > 0);
        without / with
    }

    /// The warning's threshold and its printed factor against a simulated Adam: the factor is
    /// √(1 + r²/k) and the warning fires where it exceeds √2 (the prior's share of Adam's
    /// second moment outweighs the photometric one's).
    #[test]
    fn the_intermittent_prior_warning_matches_adams_shrink() {
        for (r, k) in [
            (0.5, 1),
            (1.0, 2),
            (2.0, 2),
            (2.5, 10),
            (3.0, 4),
            (20.0, 10),
            (1.0, 10),
        ] {
            let shrink = photometric_shrink(r, k);
            let predicted = (1.0 + r * r / k as f64).sqrt();
            assert!(
                (shrink / predicted - 1.0).abs() < 0.05,
                "r {r} every {k}: Adam shrinks {shrink:.3}, the warning says {predicted:.3}"
            );
            if k > 1 {
                assert_eq!(
                    intermittent_prior_dominates(r as f32, k as u32),
                    shrink > 2f64.sqrt() * 1.001,
                    "r {r} every {k}: shrink {shrink:.3}"
                );
            }
        }
        // every step is the paper's loss, never warned about
        assert!(!intermittent_prior_dominates(30.0, 1));
    }
}
