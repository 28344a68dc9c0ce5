//! The optimisation step: one train view per step (shuffled without replacement per epoch),
//! render → the objectives' losses → backward → Adam, with 3DGS's SH schedule, densification
//! and opacity resets. Everything that influences later steps is in the checkpoint (or, for the
//! monocular depth maps, in the run folder), so a resumed run is bit-identical to a straight
//! one. The run folder and the loop over steps are [`super::run`]'s.
//!
//! The losses are [`Objective`]s ([`super::objective`]): the photometric loss always, then
//! those [`super::objective::OBJECTIVES`] lists (the depth correlation loss of paper
//! Eq. 13-14, Binocular3DGS's binocular consistency loss, the GSD prior). What acts on the
//! parameters themselves (DropGaussian on the training renders, Binocular3DGS's opacity decay,
//! densification and opacity resets) are [`Strategy`]s ([`super::strategy`]), called at fixed
//! points of the step. Both lists follow the config (see [`TrainConfig`]).

use super::adam::{exp_lr, Adam, LearningRates};
use super::checkpoint::{Checkpoint, RunInfo};
use super::config::TrainConfig;
use super::finite::FiniteGuard;
use super::log::LogRecord;
use super::objective::{self, BySize, MonoMap, Objective, Setup, StepCtx, StepInfo};
use super::objectives::Photometric;
use super::regularise::Regularisers;
use super::strategy::{self, HookCtx, Params, Strategy};
use crate::gpu::Gpu;
use crate::loss::depth::MonoDepth;
use crate::nn::abandon;
use crate::prior::mono_depth::MonoDepthMaps;
use crate::render::raster::{new_stats, GpuGrads, GpuSplats, Rasterizer};
use crate::render::RenderSettings;
use crate::rng::Rng;
use crate::scene::{self, Scene, Split};
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::time::Instant;
use wgpu::Buffer;

/// The training state and the objects that act on it.
pub struct Trainer<'g> {
    gpu: &'g Gpu,
    rast: Rasterizer,
    photometric: Photometric,
    /// The other objectives, in the order they act.
    objectives: Vec<Box<dyn Objective>>,
    /// What acts on the parameters, in the order it is called.
    strategies: Vec<Box<dyn Strategy>>,
    /// A zero `v_depth` for steps where no objective has a depth gradient.
    zero_depth: BySize<Buffer>,
    reg: Regularisers,
    finite: FiniteGuard,
    pub cfg: TrainConfig,
    pub scene: Scene,
    pub split: Split,
    /// 3DGS's camera extent of the train views (scales position lr and densification).
    pub extent: f32,
    targets: HashMap<usize, Buffer>,
    /// Monocular depth of the train views ([`Trainer::set_mono_depth`]).
    mono: HashMap<usize, MonoMap>,
    pub splats: GpuSplats,
    adam: Adam,
    grads: GpuGrads,
    stats: Buffer,
    /// Steps done.
    pub step: u32,
    rng: Rng,
    queue: Vec<usize>,
    profiler: Profiler,
    /// The densification statistics before the step in flight, kept while a step may be
    /// abandoned ([`crate::nn::abandon`]); `stats_kept` says this step's copy is in it.
    stats_before: Option<Buffer>,
    stats_kept: bool,
}

/// Milliseconds per phase summed over steps, when enabled (each phase waits for the GPU).
#[derive(Default)]
struct Profiler {
    acc: Option<Vec<(&'static str, f64)>>,
    last: Option<Instant>,
}

impl Profiler {
    /// Ends the phase that began at the previous mark.
    fn mark(&mut self, gpu: &Gpu, phase: &'static str) {
        let Some(acc) = self.acc.as_mut() else {
            return;
        };
        gpu.wait();
        let now = Instant::now();
        if let Some(t) = self.last {
            add_ms(acc, phase, (now - t).as_secs_f64() * 1e3);
        }
        self.last = Some(now);
    }
}

impl<'g> Trainer<'g> {
    /// A fresh run: initial Gaussians from the config's initial points.
    pub fn new(gpu: &'g Gpu, scene: Scene, split: Split, cfg: TrainConfig) -> Result<Self> {
        cfg.validate()?;
        let pts =
            crate::scene::points_for_init(&scene, &split, cfg.init, cfg.random_points, cfg.seed)?;
        anyhow::ensure!(
            !pts.positions.is_empty(),
            "no initial points for scene {}",
            scene.name
        );
        let init = scene::init_splats(&pts.positions, &pts.colors, cfg.sh_degree);
        let splats = GpuSplats::upload(gpu, &init)?;
        let adam = Adam::new(gpu, &splats);
        let stats = new_stats(gpu, splats.n);
        let rng = Rng::new(cfg.seed);
        Self::assemble(
            gpu,
            scene,
            split,
            cfg,
            splats,
            adam,
            stats,
            0,
            rng,
            Vec::new(),
        )
    }

    /// Continues from a checkpoint (its config, not the caller's, drives the state).
    pub fn from_checkpoint(
        gpu: &'g Gpu,
        scene: Scene,
        split: Split,
        c: &Checkpoint,
    ) -> Result<Self> {
        c.config.validate()?;
        if let Some(&bad) = c.view_queue.iter().find(|v| !split.train.contains(v)) {
            bail!("checkpoint's view queue holds view {bad}, not a train view of this split");
        }
        let splats = GpuSplats::upload(gpu, &c.splats)?;
        let adam = Adam::upload(gpu, &c.adam, splats.n);
        let stats = gpu.buffer_from("densify_stats", &c.stats);
        let rng = Rng { state: c.rng_state };
        Self::assemble(
            gpu,
            scene,
            split,
            c.config.clone(),
            splats,
            adam,
            stats,
            c.step,
            rng,
            c.view_queue.clone(),
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        gpu: &'g Gpu,
        scene: Scene,
        split: Split,
        cfg: TrainConfig,
        splats: GpuSplats,
        adam: Adam,
        stats: Buffer,
        step: u32,
        rng: Rng,
        queue: Vec<usize>,
    ) -> Result<Self> {
        anyhow::ensure!(!split.train.is_empty(), "the split has no train views");
        let extent = (scene::camera_extent(&scene, &split.train) * cfg.extent_scale).max(1e-6);
        let targets = split
            .train
            .iter()
            .map(|&i| {
                let rgba = crate::loss::rgba_target(&scene.views[i].image);
                (i, gpu.buffer_from("target", &rgba))
            })
            .collect();
        let grads = GpuGrads::new(gpu, &splats);
        let mut adam = adam;
        adam.beta1 = cfg.lr.adam_beta1;
        adam.beta2 = cfg.lr.adam_beta2;
        adam.eps = cfg.lr.adam_eps;
        let objectives = objective::objectives(&Setup {
            gpu,
            scene: &scene,
            split: &split,
            cfg: &cfg,
        })?;
        Ok(Trainer {
            gpu,
            rast: Rasterizer::new(gpu),
            photometric: Photometric::new(gpu, cfg.ssim_lambda),
            objectives,
            strategies: strategy::strategies(&cfg),
            zero_depth: BySize::default(),
            reg: Regularisers::new(gpu),
            finite: FiniteGuard::new(gpu),
            cfg,
            scene,
            split,
            extent,
            targets,
            mono: HashMap::new(),
            splats,
            adam,
            grads,
            stats,
            step,
            rng,
            queue,
            profiler: Profiler::default(),
            stats_before: None,
            stats_kept: false,
        })
    }

    /// Times every phase of each step (rasterizer passes, loss, Adam, densification) by
    /// waiting for the GPU after each: for benchmarks, it serialises the work.
    pub fn enable_profiling(&mut self) {
        self.rast = Rasterizer::with_profiling(self.gpu);
        self.profiler.acc = Some(Vec::new());
        for o in self.objectives.iter_mut() {
            o.start_profile();
        }
    }

    /// (phase, total ms) since the last call, in first-seen order: the trainer's phases, then
    /// the rasterizer's passes and the objectives' own phases (both inside render_forward
    /// and render_backward; an objective's phases include the rasterizer passes it runs).
    /// Empty (and nothing starts timing) unless [`Trainer::enable_profiling`] was called.
    pub fn take_profile(&mut self) -> Vec<(&'static str, f64)> {
        let Some(acc) = self.profiler.acc.as_mut() else {
            return Vec::new();
        };
        let mut out = std::mem::take(acc);
        for (name, ms) in self.rast.take_profile() {
            add_ms(&mut out, name, ms);
        }
        for o in self.objectives.iter_mut() {
            for (name, ms) in o.take_profile() {
                add_ms(&mut out, name, ms);
            }
            // the objectives' timers stop when read: keep timing the next steps
            o.start_profile();
        }
        out
    }

    /// Tells the objectives where the run folder is (for files they write, e.g. previews).
    pub fn set_run_dir(&mut self, dir: &std::path::Path) {
        for o in self.objectives.iter_mut() {
            o.set_run_dir(dir);
        }
    }

    /// The device the trainer runs on.
    pub fn gpu(&self) -> &'g Gpu {
        self.gpu
    }

    pub fn gaussians(&self) -> u32 {
        self.splats.n
    }

    /// Gives the depth loss its monocular maps: one `[H*W]` map per train view.
    pub fn set_mono_depth(&mut self, maps: &MonoDepthMaps) -> Result<()> {
        for &v in &self.split.train {
            let view = &self.scene.views[v];
            let map = maps
                .get(&v)
                .with_context(|| format!("no monocular depth map for train view {}", view.name))?;
            let px = view.camera.width as usize * view.camera.height as usize;
            anyhow::ensure!(
                map.len() == px,
                "monocular depth map of {} has {} values for a {}x{} image",
                view.name,
                map.len(),
                view.camera.width,
                view.camera.height
            );
            let size = (view.camera.width, view.camera.height);
            let inverse = self.cfg.depth.mono != MonoDepth::AsGiven;
            let m = MonoMap::upload(self.gpu, map, size, inverse)
                .with_context(|| format!("train view {}", view.name))?;
            self.mono.insert(v, m);
        }
        Ok(())
    }

    /// The names of the objectives after the photometric loss, in the order they act.
    pub fn objective_names(&self) -> Vec<&'static str> {
        self.objectives.iter().map(|o| o.name()).collect()
    }

    /// The names of the strategies, in the order they are called.
    pub fn strategy_names(&self) -> Vec<&'static str> {
        self.strategies.iter().map(|s| s.name()).collect()
    }

    /// Adds a strategy after the config's own (for experiments and tests; a run's own
    /// strategies come from [`strategy::STRATEGIES`], so a resumed run has them again).
    pub fn add_strategy(&mut self, s: Box<dyn Strategy>) {
        self.strategies.push(s);
    }

    /// The strategies' lines for the progress output since the last call.
    pub fn take_notes(&mut self) -> Vec<String> {
        self.strategies
            .iter_mut()
            .filter_map(|s| s.take_note())
            .collect()
    }

    /// Calls `hook` on every strategy in order, with the state it may change.
    fn each_strategy(
        &mut self,
        it: u32,
        mut hook: impl FnMut(&mut dyn Strategy, &HookCtx, &mut Params) -> Result<()>,
    ) -> Result<()> {
        let cx = HookCtx {
            gpu: self.gpu,
            kernels: &self.reg,
            it,
            extent: self.extent,
        };
        let mut p = Params {
            splats: &mut self.splats,
            adam: &mut self.adam,
            stats: &mut self.stats,
            grads: &mut self.grads,
        };
        for s in self.strategies.iter_mut() {
            hook(s.as_mut(), &cx, &mut p)?;
        }
        Ok(())
    }

    /// The next train view: pops the epoch's queue, refilled by a seeded shuffle.
    fn next_view(&mut self) -> usize {
        if self.queue.is_empty() {
            self.queue = self.split.train.clone();
            self.rng.shuffle(&mut self.queue);
        }
        self.queue.pop().expect("queue refilled above")
    }

    /// 3DGS: the active SH degree goes up by one every `sh_increase_every` steps.
    fn sh_degree(&self, it: u32) -> u32 {
        let every = self.cfg.sh_increase_every.max(1);
        (it / every).min(self.cfg.sh_degree)
    }

    /// Mean PSNR and SSIM of the current model over the split's test views, rendered as
    /// `gsd eval` renders them (no DropGaussian, the configured background).
    pub fn test_metrics(&self) -> Result<(f64, f64)> {
        self.test_metrics_at(self.step)
    }

    /// [`Trainer::test_metrics`] with the SH degree of step `it`.
    fn test_metrics_at(&self, it: u32) -> Result<(f64, f64)> {
        let settings = RenderSettings {
            sh_degree: self.sh_degree(it),
            background: self.cfg.background,
            ..Default::default()
        };
        crate::eval::score::test_psnr_ssim(
            self.gpu,
            &self.rast,
            &self.splats,
            &self.scene,
            &self.split.test,
            &settings,
        )
    }

    fn learning_rates(&self, it: u32) -> LearningRates {
        let l = &self.cfg.lr;
        LearningRates {
            means: exp_lr(
                it,
                self.cfg.iters,
                l.means_init * self.extent,
                l.means_final * self.extent,
            ),
            sh_dc: l.sh_dc,
            sh_rest: l.sh_rest,
            opacities: l.opacities,
            log_scales: l.log_scales,
            quats: l.quats,
        }
    }

    /// One optimisation step. With `measure`, reads back the loss and the render to return a
    /// log record (a GPU sync; not every step).
    pub fn step(&mut self, measure: bool) -> Result<Option<LogRecord>> {
        self.step_and_test(measure, false)
    }

    /// [`Trainer::step`]; with `test` the record also holds the test views' PSNR/SSIM, measured
    /// after the optimiser step and before this step's densification, as 3DGS's
    /// training_report does: right after a split round the children have not settled yet
    /// (test PSNR falls by 10+ dB for a few dozen steps on the synthetic scene), which says
    /// nothing about the model being trained.
    ///
    /// While an [`abandon`] check is armed, a network phase of the step may give it up: the
    /// step then fails with [`abandon::Abandoned`] and leaves the state as it was before it
    /// (parameters, Adam, statistics, RNG, view queue), so a checkpoint of it resumes into
    /// the same step. Nothing is abandoned once the parameters start to change.
    pub fn step_and_test(&mut self, measure: bool, test: bool) -> Result<Option<LogRecord>> {
        if !abandon::armed() {
            return self.step_once(measure, test);
        }
        let (rng, queue) = (self.rng, self.queue.clone());
        self.stats_kept = false;
        let r = self.step_once(measure, test);
        if let Err(e) = &r {
            if abandon::abandoned(e).is_some() {
                self.rng = rng;
                self.queue = queue;
                self.restore_stats();
            }
        }
        r
    }

    /// Keeps a copy of the densification statistics, to undo this step's share.
    fn keep_stats(&mut self) {
        let bytes = self.stats.size();
        let spare = match self.stats_before.take() {
            Some(b) if b.size() == bytes => b,
            _ => self.gpu.buffer("densify_stats_before", bytes),
        };
        let mut enc = self.gpu.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&self.stats, 0, &spare, 0, bytes);
        self.gpu.queue.submit(Some(enc.finish()));
        self.stats_before = Some(spare);
        self.stats_kept = true;
    }

    /// Puts back the statistics [`Trainer::keep_stats`] kept this step.
    fn restore_stats(&mut self) {
        let Some(kept) = self.stats_before.as_ref().filter(|_| self.stats_kept) else {
            return;
        };
        let mut enc = self.gpu.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(kept, 0, &self.stats, 0, self.stats.size());
        self.gpu.queue.submit(Some(enc.finish()));
        self.stats_kept = false;
    }

    fn step_once(&mut self, measure: bool, test: bool) -> Result<Option<LogRecord>> {
        let measure = measure || test;
        let it = self.step + 1;
        let view = self.next_view();
        let background = if self.cfg.random_background {
            [self.rng.uniform(), self.rng.uniform(), self.rng.uniform()]
        } else {
            self.cfg.background
        };
        let sh_degree = self.sh_degree(it);
        let lr = self.learning_rates(it);
        let settings = RenderSettings {
            sh_degree,
            background,
            ..Default::default()
        };
        let cam = self.scene.views[view].camera;
        let info = StepInfo {
            it,
            view,
            extent: self.extent,
            seed: self.cfg.seed,
            mono: &self.mono,
            scene: &self.scene,
        };
        let mut on = Vec::with_capacity(self.objectives.len());
        for o in self.objectives.iter_mut() {
            on.push(o.prepare(&info, &mut self.rng)?);
        }
        if on.contains(&true) && abandon::armed() {
            // an objective's networks may give the step up after the rasterizer's backward
            // has added to the statistics
            self.keep_stats();
        }
        self.profiler.mark(self.gpu, "other");
        let gpu = self.gpu;
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        self.each_strategy(it, |s, cx, p| s.before_render(cx, &mut enc, p))?;
        gpu.queue.submit(Some(enc.finish()));
        let mult = self.strategies.iter().find_map(|s| s.opacity_mult());
        let frame =
            self.rast
                .forward_with_opacity_mult(gpu, &self.splats, &cam, &settings, mult)?;
        let cx = StepCtx {
            gpu,
            rast: &self.rast,
            reg: &self.reg,
            splats: &self.splats,
            scene: &self.scene,
            split: &self.split,
            it,
            measured: measure,
            seed: self.cfg.seed,
            extent: self.extent,
            view,
            cam: &cam,
            target: &self.targets[&view],
            settings: &settings,
            opacity_mult: mult,
            frame: &frame,
            mono: &self.mono,
            targets: &self.targets,
        };
        let active: Vec<usize> = (0..on.len()).filter(|&i| on[i]).collect();
        for &i in &active {
            self.objectives[i].render(&cx)?;
        }
        self.profiler.mark(gpu, "render_forward");
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        let mut img_grads = self.photometric.forward_backward(&cx, &mut enc)?;
        for &i in &active {
            self.objectives[i].loss(&cx, &mut enc, &mut img_grads)?;
        }
        gpu.queue.submit(Some(enc.finish()));
        self.profiler.mark(gpu, "loss");
        let px = cam.width as u64 * cam.height as u64;
        let zero = self
            .zero_depth
            .get_or_make(cam.width, cam.height, || gpu.buffer("zero_v_depth", 4 * px));
        let v_depth = img_grads.v_depth.as_ref().unwrap_or(zero);
        self.rast.backward(
            gpu,
            &self.splats,
            &frame,
            &img_grads.v_img,
            v_depth,
            &self.grads,
            &self.stats,
        );
        for &i in &active {
            self.objectives[i].backward(&cx, &self.grads)?;
        }
        self.profiler.mark(gpu, "render_backward");
        // from here on the step changes the state: it finishes
        let _whole = abandon::suspend();
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        self.adam
            .step(gpu, &mut enc, &self.splats, &self.grads, &lr);
        self.each_strategy(it, |s, cx, p| {
            s.after_optimiser(cx, &mut enc, p);
            Ok(())
        })?;
        gpu.queue.submit(Some(enc.finish()));
        self.profiler.mark(self.gpu, "adam");
        let loss = self.photometric.loss_buffer();
        check_finite(gpu, &self.finite, it, loss, &self.grads, &self.splats)?;
        self.profiler.mark(self.gpu, "finite_check");
        let mut record = if measure {
            let mut r = self.measure(it, view, &frame.img, &lr)?;
            for s in &self.strategies {
                s.record(&mut r);
            }
            for &i in &active {
                self.objectives[i].record(gpu, &mut r);
            }
            Some(r)
        } else {
            None
        };
        if let (true, Some(r)) = (test, record.as_mut()) {
            let (p, s) = self.test_metrics_at(it)?;
            (r.test_psnr, r.test_ssim) = (Some(p), Some(s));
        }
        self.profiler.mark(self.gpu, "measure");
        self.each_strategy(it, |s, cx, p| s.after_step(cx, p))?;
        self.profiler.mark(self.gpu, "densify");
        self.step = it;
        Ok(record)
    }

    /// The log record of the photometric loss and the train view's render.
    fn measure(&self, it: u32, view: usize, img: &Buffer, lr: &LearningRates) -> Result<LogRecord> {
        let v = self.photometric.read(self.gpu);
        let cam = &self.scene.views[view].camera;
        let px = (cam.width * cam.height) as usize;
        let rgba: Vec<f32> = self.gpu.read(img, 4 * px);
        let rgb: Vec<f32> = rgba
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect();
        let psnr = crate::loss::psnr(&rgb, &self.scene.views[view].image) as f32;
        Ok(LogRecord {
            step: it,
            loss: v.loss,
            l1: v.l1,
            ssim: v.ssim,
            psnr,
            gaussians: self.splats.n,
            sh_degree: self.sh_degree(it),
            lr_means: lr.means,
            ..Default::default()
        })
    }

    /// The whole state as a checkpoint.
    pub fn checkpoint(&self, run: &RunInfo) -> Checkpoint {
        Checkpoint {
            step: self.step,
            splats: self.splats.download(self.gpu),
            adam: self.adam.download(self.gpu),
            stats: self.gpu.read(&self.stats, 3 * self.splats.n as usize),
            rng_state: self.rng.state,
            view_queue: self.queue.clone(),
            run: run.clone(),
            config: self.cfg.clone(),
        }
    }
}

/// The divergence guard: fails at step `it` if the loss, a gradient or a parameter holds
/// an infinity or a NaN, naming the first such tensor (the run stops before anything of
/// this step is logged or checkpointed).
fn check_finite(
    gpu: &Gpu,
    guard: &FiniteGuard,
    it: u32,
    loss: &Buffer,
    grads: &GpuGrads,
    splats: &GpuSplats,
) -> Result<()> {
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    guard.record_step(gpu, &mut enc, loss, grads, splats);
    gpu.queue.submit(Some(enc.finish()));
    match guard.first_bad(gpu) {
        None => Ok(()),
        Some(b) => bail!(
            "training diverged at step {it}: the {} holds a non-finite value (element {}); \
             stopped without checkpointing this step; the checkpoints before it are \
             intact (lower the learning rates)",
            b.tensor,
            b.index
        ),
    }
}

fn add_ms(acc: &mut Vec<(&'static str, f64)>, name: &'static str, ms: f64) {
    match acc.iter_mut().find(|(n, _)| *n == name) {
        Some(e) => e.1 += ms,
        None => acc.push((name, ms)),
    }
}

pub(super) fn every(it: u32, n: u32) -> bool {
    n > 0 && it.is_multiple_of(n)
}
