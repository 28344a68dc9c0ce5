//! `gsd eval --run DIR` on the run folder's side: which checkpoint and views are scored, the
//! folder held against a run training there, and where the renders and `metrics.json` go.
//! The scoring itself is [`crate::eval::metrics`].

use super::checkpoint;
use super::folder::{load_scene, read_run, read_run_splats, split, write_json};
use super::lock::RunLock;
use crate::eval::metrics::{score_views, Metrics, ViewScoring};
use crate::eval::LpipsScorer;
use crate::gpu::Gpu;
use crate::render::raster::GpuSplats;
use crate::render::RenderSettings;
use crate::scene::SceneFormat;
use anyhow::{ensure, Context, Result};
use std::path::{Path, PathBuf};

/// Evaluates the run in `dir`; renders go to `dir/eval/`, metrics to `dir/metrics.json`.
pub fn evaluate_run(gpu: &Gpu, dir: &Path) -> Result<Metrics> {
    evaluate_run_with(gpu, dir, None, &EvalTarget::default())
}

/// Which checkpoint and which views `gsd eval` evaluates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EvalTarget {
    /// The checkpoint of this step; `None` = the latest.
    pub step: Option<u32>,
    /// The split's train views instead of its test views: how well the model fits what it
    /// was trained on (a test/train gap is overfitting; a low train PSNR is a fitting problem).
    pub train_views: bool,
}

impl EvalTarget {
    /// `eval[_train][_STEP]/` and `metrics[_train][_STEP].json` in `dir`: the latest
    /// checkpoint's test-view results are `eval/` and `metrics.json`.
    pub fn paths(&self, dir: &Path) -> (PathBuf, PathBuf) {
        let mut tag = String::new();
        if self.train_views {
            tag.push_str("_train");
        }
        if let Some(s) = self.step {
            tag.push_str(&format!("_{s:06}"));
        }
        (
            dir.join(format!("eval{tag}")),
            dir.join(format!("metrics{tag}.json")),
        )
    }
}

/// [`evaluate_run`], with LPIPS per image when `lpips` is given, of the checkpoint and views
/// `target` names (output paths: [`EvalTarget::paths`]).
pub fn evaluate_run_with(
    gpu: &Gpu,
    dir: &Path,
    lpips: Option<&LpipsScorer>,
    target: &EvalTarget,
) -> Result<Metrics> {
    evaluate_run_masked(gpu, dir, lpips, target, None)
}

/// [`evaluate_run_with`], the views scored with the object masks of `masks` when given
/// ([`ViewScoring::masks`]).
pub fn evaluate_run_masked(
    gpu: &Gpu,
    dir: &Path,
    lpips: Option<&LpipsScorer>,
    target: &EvalTarget,
    masks: Option<&Path>,
) -> Result<Metrics> {
    let (run, cfg) = read_run(dir)?;
    // it writes eval/ and metrics.json into the run folder: not while a run trains there
    let _lock = RunLock::acquire(dir)?;
    let (ckpt, ckpt_path) = match target.step {
        None => read_run_splats(dir)?,
        Some(s) => {
            let p = checkpoint::checkpoint_path(dir, s);
            ensure!(
                p.is_file(),
                "{}: no checkpoint of step {s} ({} is missing)",
                dir.display(),
                p.display()
            );
            (checkpoint::load(&p)?, p)
        }
    };
    let scene = load_scene(gpu, &run, &cfg)?;
    let split = split(&scene, &run)?;
    let (views, which) = match target.train_views {
        true => (&split.train, "train"),
        false => (&split.test, "test"),
    };
    ensure!(
        !views.is_empty(),
        "scene {} has no {which} views",
        scene.name
    );
    let gs = GpuSplats::upload(gpu, &ckpt.splats)
        .with_context(|| format!("uploading {}", ckpt_path.display()))?;
    let every = cfg.sh_increase_every.max(1);
    let settings = RenderSettings {
        sh_degree: (ckpt.step / every).min(cfg.sh_degree),
        background: cfg.background,
        ..Default::default()
    };
    let synthetic_seed = match scene.format {
        SceneFormat::Synthetic => Some(crate::scene::synthetic_seed(&run.scene)?),
        _ => None,
    };
    let (out_dir, metrics_path) = target.paths(dir);
    let scoring = ViewScoring {
        scene: &scene,
        views,
        settings: &settings,
        lpips,
        masks,
        synthetic_seed,
        out_dir: &out_dir,
    };
    let (images, masked) = score_views(gpu, &gs, &scoring)?;
    let lpips_net = lpips.map(|l| l.net().name().to_string());
    let metrics = Metrics {
        method: cfg.method.clone(),
        dataset: cfg.dataset.clone(),
        scene: scene.name.clone(),
        views: run.views.clone(),
        step: ckpt.step,
        gaussians: ckpt.splats.len() as u32,
        train_views: target.train_views,
        ..Metrics::of_images(images, masked, lpips_net)
    };
    write_json(&metrics_path, &metrics)?;
    Ok(metrics)
}
