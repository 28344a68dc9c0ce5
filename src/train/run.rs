//! A run folder: what `gsd train` reads and writes around the [`Trainer`] (the scene, split and
//! initial points of a run, config.json, run.json, log.jsonl, checkpoints, the monocular depth
//! copy, plot.svg; the lock the run holds, [`super::lock`]) and the loop that drives the
//! trainer through the schedule. Reading a run back is [`super::folder`].

use super::checkpoint::{self, RunInfo};
use super::config::TrainConfig;
use super::folder::{load_scene, split, write_json};
use super::lock::RunLock;
use super::log::{self, JsonlLog, LogRecord};
use super::progress::Progress;
use super::trainer::{every, Trainer};
use crate::gpu::Gpu;
use crate::prior::mono_depth::{self, MonoDepthSource};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What `gsd train` is asked to do.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub run: RunInfo,
    pub config: TrainConfig,
    pub out: PathBuf,
    /// Continue from the latest checkpoint in `out` (its config; `iters` may lengthen it).
    pub resume: bool,
    /// Start a new run from another run's checkpoint (its step, Gaussians, optimiser and
    /// random state) with this config ([`fork_from`]).
    pub fork: Option<PathBuf>,
    /// `--iters` as given: on resume the only config value taken from the command line.
    pub iters: Option<u32>,
    /// End at this step (writing a checkpoint) although the schedule is longer.
    pub stop_after: Option<u32>,
    /// No progress lines.
    pub quiet: bool,
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// The signal (SIGTERM, SIGINT) that stopped the run before `end`, after checkpointing.
    pub stopped_by: Option<&'static str>,
    pub step: u32,
    pub gaussians: u32,
    pub records: Vec<LogRecord>,
    pub checkpoint: PathBuf,
    pub steps_per_s: f64,
}

/// Trains (or resumes) a run into `opts.out`: config.json, run.json, log.jsonl, checkpoints,
/// plot.svg.
pub fn train(gpu: &Gpu, opts: &TrainOptions) -> Result<TrainReport> {
    let out = &opts.out;
    if !opts.resume {
        // a missing network fails here, before the run folder exists
        opts.config.validate()?;
        opts.config.gsd.preflight(opts.config.seed)?;
    } else if !out.is_dir() {
        bail!(
            "--resume: {} does not exist (no run to continue)",
            out.display()
        );
    }
    let created = create_missing_dirs(out)?;
    // held until this function returns: no other process writes the folder meanwhile
    let lock = match RunLock::acquire(out) {
        Ok(l) => l,
        Err(e) => {
            // the folder may hold another process's run by now: only empty folders go
            for d in created.iter().rev() {
                let _ = std::fs::remove_dir(d);
            }
            return Err(e);
        }
    };
    let (run, mut trainer, mut jsonl) = match begin(gpu, opts) {
        Ok(b) => b,
        Err(e) => {
            // refused before its first step: leave nothing this run made (the lock keeps
            // others out of what it removes)
            if created.last() == Some(out) {
                let _ = std::fs::remove_dir_all(out);
            }
            lock.release(created.is_empty());
            for d in created.iter().rev() {
                let _ = std::fs::remove_dir(d);
            }
            return Err(e);
        }
    };
    let log_path = out.join("log.jsonl");
    let end = opts
        .stop_after
        .unwrap_or(trainer.cfg.iters)
        .min(trainer.cfg.iters);
    if !opts.quiet {
        eprintln!(
            "training {} ({}, {} train views) from step {} to {} of {}: {} Gaussians, extent {:.3}",
            trainer.scene.name,
            trainer.split.label,
            trainer.split.train.len(),
            trainer.step,
            end,
            trainer.cfg.iters,
            trainer.gaussians(),
            trainer.extent
        );
    }
    let progress = Progress::new(opts.quiet, trainer.step, trainer.cfg.iters);
    let start = Instant::now();
    let first = trainer.step;
    let mut records = Vec::new();
    let mut last_ckpt = None;
    let mut stopped_by = None;
    let mut abandoned = None;
    // a signal gives up the step in flight at its next network phase boundary
    let armed = crate::nn::abandon::abandon_when(super::signals::stop_requested);
    while trainer.step < end {
        if let Some(signal) = super::signals::stop_requested() {
            stopped_by = Some(signal);
            break;
        }
        let it = trainer.step + 1;
        let cfg = &trainer.cfg;
        let test_now = every(it, cfg.test_every) && !trainer.split.test.is_empty();
        let log_now = every(it, cfg.log_every) || it == end || test_now;
        let progress_now =
            !matches!(progress, Progress::Quiet) && (every(it, cfg.progress_every) || it == end);
        let stepped = match trainer.step_and_test(log_now || progress_now, test_now) {
            Err(e) => match crate::nn::abandon::abandoned(&e) {
                Some(a) => {
                    // the trainer is back at the state before this step
                    stopped_by = Some(a.reason);
                    abandoned = Some((it, a.clone()));
                    break;
                }
                None => return Err(e),
            },
            Ok(r) => r,
        };
        if let Some(mut r) = stepped {
            r.elapsed_s = start.elapsed().as_secs_f64();
            if let (Some(p), Some(s)) = (r.test_psnr, r.test_ssim) {
                progress.note(&format!(
                    "test views at step {it}: PSNR {p:.3} SSIM {s:.4} ({} Gaussians)",
                    r.gaussians
                ));
            }
            if log_now {
                jsonl.write(&r)?;
                records.push(r.clone());
            }
            if progress_now {
                let sps = (it - first) as f64 / r.elapsed_s.max(1e-9);
                progress.record(&r, sps);
            }
        } else {
            progress.tick(it);
        }
        for note in trainer.take_notes() {
            progress.note(&note);
        }
        if every(it, trainer.cfg.checkpoint_every) || it == end {
            last_ckpt = Some(save_checkpoint(&trainer, &run, out)?);
        }
    }
    drop(armed);
    let checkpoint = match last_ckpt {
        Some(p) if stopped_by.is_none() => p,
        _ => {
            // Stopped by a signal, or nothing left to do: leave a checkpoint of this state.
            let path = checkpoint::checkpoint_path(out, trainer.step);
            let t = Instant::now();
            if !path.exists() {
                save_checkpoint(&trainer, &run, out)?;
            }
            if let Some((it, a)) = &abandoned {
                progress.note(&format!(
                    "{}: step {it} abandoned at the {} of phase {}; checkpoint of step {} ({} \
                     Gaussians) written {:.2} s after that boundary",
                    a.reason,
                    if a.at_start { "start" } else { "end" },
                    a.phase,
                    trainer.step,
                    trainer.gaussians(),
                    a.at.elapsed().as_secs_f64()
                ));
            } else if let Some(signal) = stopped_by {
                progress.note(&format!(
                    "{signal}: checkpoint of step {} ({} Gaussians) written in {:.2} s",
                    trainer.step,
                    trainer.gaussians(),
                    t.elapsed().as_secs_f64()
                ));
            }
            path
        }
    };
    progress.finish();
    let all = log::read_log(&log_path).unwrap_or_default();
    let title = format!(
        "{} — {} ({})",
        trainer.cfg.method, trainer.scene.name, trainer.split.label
    );
    std::fs::write(out.join("plot.svg"), log::plot_svg(&all, &title))
        .with_context(|| format!("writing {}", out.join("plot.svg").display()))?;
    let secs = start.elapsed().as_secs_f64();
    Ok(TrainReport {
        stopped_by,
        step: trainer.step,
        gaussians: trainer.gaussians(),
        records,
        checkpoint,
        steps_per_s: (trainer.step - first) as f64 / secs.max(1e-9),
    })
}

/// A run accepted, up to its first step: the trainer (new, or from the newest intact
/// checkpoint), the monocular depth maps, config.json, run.json and the open log.
fn begin<'g>(gpu: &'g Gpu, opts: &TrainOptions) -> Result<(RunInfo, Trainer<'g>, JsonlLog)> {
    let out = &opts.out;
    if !opts.resume {
        if let Some(p) = checkpoint::latest(out)? {
            bail!(
                "{} already holds a run ({}): pass --resume to continue it, or another --out",
                out.display(),
                p.display()
            );
        }
    }
    checkpoint::remove_stale_temp_files(out);
    let resume_from = if opts.resume {
        let (c, _) = checkpoint::latest_good(out)?
            .with_context(|| format!("--resume: no ckpt_*.safetensors in {}", out.display()))?;
        Some(c)
    } else if let Some(f) = &opts.fork {
        Some(fork_from(f, opts)?)
    } else {
        None
    };
    let (run, mut trainer) = match resume_from {
        Some(mut c) => {
            // The schedule length may be given again on the command line; all else is the run's.
            if let Some(k) = opts.iters {
                c.config.iters = k;
            }
            c.config
                .validate()
                .context("--resume: the run's config with --iters")?;
            let scene = load_scene(gpu, &c.run, &c.config)?;
            let split = split(&scene, &c.run)?;
            let t = Trainer::from_checkpoint(gpu, scene, split, &c)?;
            (c.run.clone(), t)
        }
        None => {
            let scene = load_scene(gpu, &opts.run, &opts.config)?;
            let split = split(&scene, &opts.run)?;
            (
                opts.run.clone(),
                Trainer::new(gpu, scene, split, opts.config.clone())?,
            )
        }
    };
    attach_mono_depth(&mut trainer, out, opts.resume)?;
    trainer.set_run_dir(out);
    write_json(&out.join("config.json"), &effective_config(&trainer.cfg))?;
    write_json(&out.join("run.json"), &run)?;
    let mut jsonl = JsonlLog::open(&out.join("log.jsonl"), Some(trainer.step))?;
    if let Some(f) = &opts.fork {
        copy_log_until(f, trainer.step, &mut jsonl)?;
    }
    Ok((run, trainer, jsonl))
}

/// `--fork CKPT`: the checkpoint's state under `opts`' config and run, as if this run had
/// trained to its step. That is the same as training straight through only when the two
/// configs act alike up to that step (e.g. a `_gsd` preset forked from its `_fewshot` run
/// at a step before the prior's `from_step`, from which on it acts); scene, views and seed must match, and the keys whose
/// values differ are printed.
fn fork_from(path: &Path, opts: &TrainOptions) -> Result<checkpoint::Checkpoint> {
    let mut c = checkpoint::load(path).with_context(|| format!("--fork {}", path.display()))?;
    let (was, now) = (&c.run, &opts.run);
    if (&was.scene, &was.views) != (&now.scene, &now.views) || c.config.seed != opts.config.seed {
        bail!(
            "--fork {}: trained on scene {:?}, views {:?}, seed {}; this run asks for {:?}, \
             {:?}, seed {}",
            path.display(),
            was.scene,
            was.views,
            c.config.seed,
            now.scene,
            now.views,
            opts.config.seed
        );
    }
    if c.step >= opts.config.iters {
        bail!(
            "--fork {}: its step {} is not before the end of this run's schedule ({})",
            path.display(),
            c.step,
            opts.config.iters
        );
    }
    let changed = changed_keys(&c.config, &opts.config);
    if !opts.quiet && !changed.is_empty() {
        eprintln!(
            "--fork {} at step {}: the config differs in {}",
            path.display(),
            c.step,
            changed.join(", ")
        );
    }
    c.config = opts.config.clone();
    Ok(c)
}

/// The top-level config keys whose values differ between `a` and `b`.
fn changed_keys(a: &TrainConfig, b: &TrainConfig) -> Vec<String> {
    let (a, b) = (serde_json::to_value(a), serde_json::to_value(b));
    match (a, b) {
        (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) => a
            .iter()
            .filter(|(k, v)| b.get(*k) != Some(v))
            .map(|(k, _)| k.clone())
            .collect(),
        _ => Vec::new(),
    }
}

/// The lines of the forked run's own log up to `step`, so the new log tells the whole story.
fn copy_log_until(ckpt: &Path, step: u32, jsonl: &mut JsonlLog) -> Result<()> {
    let Some(log_path) = ckpt.parent().map(|d| d.join("log.jsonl")) else {
        return Ok(());
    };
    if !log_path.is_file() {
        return Ok(());
    }
    for r in log::read_log(&log_path)?.iter().filter(|r| r.step <= step) {
        jsonl.write(r)?;
    }
    Ok(())
}

/// Creates `dir` and its missing parents; returns those it created, outermost first.
fn create_missing_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut missing: Vec<PathBuf> = dir
        .ancestors()
        .take_while(|d| !d.as_os_str().is_empty() && !d.exists())
        .map(Path::to_path_buf)
        .collect();
    missing.reverse();
    let mut created = Vec::new();
    for d in missing {
        match std::fs::create_dir(&d) {
            Ok(()) => created.push(d),
            // made by another process meanwhile: not ours to remove
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && d.is_dir() => {}
            Err(e) => return Err(e).with_context(|| format!("creating {}", d.display())),
        }
    }
    Ok(created)
}

/// Writes the trainer's state as `out/ckpt_STEP.safetensors`, then deletes the checkpoints
/// beyond `checkpoint_keep` (never the final one).
fn save_checkpoint(trainer: &Trainer, run: &RunInfo, out: &Path) -> Result<PathBuf> {
    let path = checkpoint::checkpoint_path(out, trainer.step);
    checkpoint::save(&path, &trainer.checkpoint(run))?;
    checkpoint::prune(out, trainer.cfg.checkpoint_keep, trainer.cfg.iters)?;
    Ok(path)
}

/// Loads the run's monocular depth maps: a new run converts `depth.maps` (`--mono-depth`) into
/// RUN/mono_depth, a resumed one reads that copy.
pub fn attach_mono_depth(trainer: &mut Trainer, out: &Path, resumed: bool) -> Result<()> {
    let cache = out.join(mono_depth::CACHE_DIR);
    let d = &trainer.cfg.depth;
    if d.maps.is_none() && d.weight == 0.0 {
        return Ok(());
    }
    let source = match &d.maps {
        _ if resumed && cache.is_dir() => MonoDepthSource::Cached,
        Some(spec) if !resumed => match mono_depth::dpt_model(spec) {
            Some(model) => {
                let (model, size) = (model.to_string(), d.dpt_size);
                eprintln!("estimating monocular depth of the train views with DPT ({model})");
                let maps = mono_depth::estimate_with_dpt(
                    trainer.gpu(),
                    &model,
                    size,
                    out,
                    &trainer.scene,
                    &trainer.split.train,
                )
                .context("monocular depth maps")?;
                return trainer.set_mono_depth(&maps);
            }
            None => MonoDepthSource::Dir(PathBuf::from(spec)),
        },
        _ => {
            anyhow::ensure!(
                d.weight == 0.0,
                "depth.weight is {} but the run has no monocular depth maps (none in {}); give \
                 them to a new run with --mono-depth DIR or --mono-depth dpt[:MODEL]",
                d.weight,
                cache.display()
            );
            return Ok(());
        }
    };
    let maps = mono_depth::load(&source, out, &trainer.scene, &trainer.split.train)
        .context("monocular depth maps")?;
    trainer.set_mono_depth(&maps)
}

/// The config as it acts: `densify.until` and the sections' own defaults that depend on the
/// schedule (`drop.ramp_until`) resolved.
fn effective_config(cfg: &TrainConfig) -> TrainConfig {
    let mut c = cfg.clone();
    c.densify.until = Some(cfg.densify_until());
    c.sections.resolve(cfg.iters);
    c
}
