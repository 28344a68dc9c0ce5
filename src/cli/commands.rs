//! The `train`, `export`, `eval`, `info --scene` and `render --run` commands.

use super::{EvalArgs, ExportArgs, InfoArgs, Prior, RenderArgs, TrainArgs};
use crate::eval;
use crate::gpu::Gpu;
use crate::prior::backend::BackendKind;
use crate::render::path;
use crate::render::raster::{GpuSplats, Rasterizer};
use crate::render::{Camera, RenderSettings};
use crate::scene::{self, SceneFormat};
use crate::train::checkpoint::RunInfo;
use crate::train::config::{TrainConfig, PRESETS};
use crate::train::evaluate;
use crate::train::folder;
use crate::train::run::{self, TrainOptions};
use crate::train::signals;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The preset of the dataset a scene belongs to (detected from its files).
fn dataset_preset(scene: &str) -> Result<&'static str> {
    if scene::is_synthetic_name(scene) {
        return Ok("synthetic");
    }
    let dir = scene::resolve_scene_dir(scene)?;
    Ok(match scene::detect_format(&dir)? {
        SceneFormat::Llff => "llff",
        SceneFormat::Colmap => "mip360",
        SceneFormat::Dtu => "dtu",
        SceneFormat::Blender => "blender",
        SceneFormat::Synthetic => "synthetic",
    })
}

/// λ_depth when `--mono-depth` gives maps and the config leaves the depth loss off (FSGS's
/// weight for its Pearson depth term).
pub const MONO_DEPTH_WEIGHT: f32 = 0.05;

/// The preset `gsd train --prior` selects for a dataset: `DATASET_fewshot` for none (the
/// dataset's own preset where there is no few-shot one, e.g. blender).
pub fn prior_preset(dataset: &str, prior: Prior) -> Result<String> {
    let with = |suffix: &str| {
        let name = format!("{dataset}_{suffix}");
        PRESETS.iter().any(|(n, _)| *n == name).then_some(name)
    };
    match prior {
        Prior::Gsd => with("gsd").with_context(|| {
            format!(
                "--prior gsd: no GSD preset for dataset {dataset:?} (there are llff_gsd, \
                 dtu_gsd, mip360_gsd, synthetic_gsd); give --config with gsd.enabled = true"
            )
        }),
        Prior::None => Ok(with("fewshot").unwrap_or_else(|| dataset.to_string())),
    }
}

/// The config of `gsd train`: preset (by --prior) or file, `--mono-depth`, then the
/// single-value flags.
pub fn train_config(a: &TrainArgs) -> Result<TrainConfig> {
    let name = match &a.config {
        Some(c) => c.clone(),
        None => prior_preset(dataset_preset(&a.scene)?, a.prior)?,
    };
    let mut cfg = TrainConfig::preset(&name)?;
    if a.prior == Prior::Gsd {
        cfg.gsd.enabled = true;
    }
    if let Some(b) = a.backend {
        cfg.gsd.backend = b;
    }
    if let Some(r) = &a.oracle {
        cfg.gsd.backend = BackendKind::Oracle;
        cfg.gsd.oracle.reference = r.clone();
    }
    for (slot, v) in [
        (&mut cfg.gsd.svd, &a.svd),
        (&mut cfg.gsd.dino, &a.dino),
        (&mut cfg.gsd.dpt, &a.dpt),
    ] {
        if let Some(v) = v {
            *slot = v.clone();
        }
    }
    if let Some(dir) = &a.mono_depth {
        use_mono_depth(&mut cfg, dir, &name);
    }
    for s in &a.set {
        cfg.set(s)?;
    }
    if let Some(k) = a.iters {
        cfg.iters = k;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    cfg.validate().with_context(|| format!("config {name}"))?;
    Ok(cfg)
}

/// Records the maps' folder and turns the depth loss on where the config has it off.
fn use_mono_depth(cfg: &mut TrainConfig, dir: &Path, config_name: &str) {
    let spec = dir.display().to_string();
    // `dpt` / `dpt:MODEL` unless a folder of that name exists
    cfg.depth.maps = Some(match crate::prior::mono_depth::dpt_model(&spec) {
        Some(_) if !dir.is_dir() => spec,
        _ => std::fs::canonicalize(dir)
            .unwrap_or_else(|_| dir.to_path_buf())
            .display()
            .to_string(),
    });
    if cfg.depth.weight == 0.0 {
        cfg.depth.weight = MONO_DEPTH_WEIGHT;
        cfg.method = format!("{} + depth correlation", cfg.method);
        eprintln!(
            "note: --mono-depth: config {config_name} has depth.weight 0; using \
             {MONO_DEPTH_WEIGHT} (set depth.weight to change it)"
        );
    }
}

/// `runs/SCENE_Nv` for `--prior none`, `runs/SCENE_Nv_PRIOR` otherwise (so a run with the
/// prior does not land in, and get refused by, the folder of the same scene without it).
pub fn default_run_dir(a: &TrainArgs) -> PathBuf {
    use clap::ValueEnum;
    let name = Path::new(&a.scene)
        .file_name()
        .map(|n| n.to_string_lossy().replace(':', "_"))
        .unwrap_or_else(|| "scene".into());
    let prior = match a.prior {
        Prior::None => String::new(),
        p => p
            .to_possible_value()
            .map(|v| format!("_{}", v.get_name()))
            .unwrap_or_default(),
    };
    PathBuf::from("runs").join(format!("{name}_{}v{prior}", a.views))
}

pub fn train(adapter: Option<&str>, a: &TrainArgs) -> Result<()> {
    let _: scene::ViewCount = a.views.parse()?;
    let config = train_config(a)?;
    let out = a.out.clone().unwrap_or_else(|| default_run_dir(a));
    let gpu = Gpu::new(adapter)?;
    if !a.quiet {
        eprintln!("adapter: {} ({})", gpu.info.name, gpu.info.backend);
    }
    signals::install().context("installing the SIGTERM/SIGINT handlers")?;
    if a.resume && a.mono_depth.is_some() {
        eprintln!(
            "note: --resume continues with the run's own copy of its maps (RUN/mono_depth); \
             --mono-depth is ignored"
        );
    }
    let opts = TrainOptions {
        run: RunInfo {
            scene: a.scene.clone(),
            views: a.views.clone(),
        },
        config,
        out: out.clone(),
        resume: a.resume,
        fork: a.fork.clone(),
        iters: a.iters,
        stop_after: a.stop_after,
        quiet: a.quiet,
    };
    let r = run::train(&gpu, &opts)?;
    if let Some(signal) = r.stopped_by {
        return Err(signals::Preempted {
            signal,
            step: r.step,
            checkpoint: r.checkpoint,
        }
        .into());
    }
    let last = r.records.last();
    println!(
        "run {}: step {} gaussians {} loss {} train PSNR {} ({:.1} steps/s), checkpoint {}",
        out.display(),
        r.step,
        r.gaussians,
        last.map_or("n/a".into(), |l| format!("{:.4}", l.loss)),
        last.map_or("n/a".into(), |l| format!("{:.2}", l.psnr)),
        r.steps_per_s,
        r.checkpoint.display()
    );
    Ok(())
}

pub fn export(a: &ExportArgs) -> Result<()> {
    let (ckpt, path) = folder::read_run_splats(&a.run)?;
    crate::splat::ply::write_ply(&a.ply, &ckpt.splats)?;
    println!(
        "exported {} Gaussians (step {}, {}) to {}",
        ckpt.splats.len(),
        ckpt.step,
        path.display(),
        a.ply.display()
    );
    Ok(())
}

pub fn eval(adapter: Option<&str>, a: &EvalArgs) -> Result<()> {
    if let Some(jobs) = &a.table {
        return eval_table(adapter, a, jobs);
    }
    if a.json.is_some() {
        bail!("gsd eval --json writes the table of --table JOBS; give --table");
    }
    let mut dirs: Vec<PathBuf> = a.run.iter().cloned().collect();
    dirs.extend(a.runs.iter().cloned());
    if dirs.is_empty() {
        bail!("gsd eval: give --run DIR or one or more run folders");
    }
    if a.train_views && dirs.len() > 1 {
        bail!("gsd eval --train-views evaluates one run (--run DIR), not a table");
    }
    if a.masks.is_some() && dirs.len() > 1 {
        bail!("gsd eval --masks DIR holds one scene's masks: evaluate one run (--run DIR)");
    }
    if let Some(m) = &a.masks {
        if !m.is_dir() {
            bail!("gsd eval --masks {}: no such folder", m.display());
        }
    }
    let target = evaluate::EvalTarget {
        step: a.step,
        train_views: a.train_views,
    };
    let mut gpu: Option<Arc<Gpu>> = None;
    let mut lpips = None;
    let mut all = Vec::new();
    for d in &dirs {
        let reuse =
            dirs.len() > 1 && !a.force && a.step.is_none() && d.join("metrics.json").exists();
        let old = if reuse {
            Some(eval::read_metrics(d)?)
        } else {
            None
        };
        // a stored result without LPIPS is redone when weights are given now
        let m = match old {
            Some(m) if m.lpips.is_some() || a.lpips_weights.is_none() => m,
            _ => {
                let g = match &gpu {
                    Some(g) => g.clone(),
                    None => gpu.insert(Arc::new(Gpu::new(adapter)?)).clone(),
                };
                if let (Some(w), None) = (&a.lpips_weights, &lpips) {
                    lpips = Some(eval::LpipsScorer::new(g.clone(), a.lpips.into(), w)?);
                }
                let m = evaluate::evaluate_run_masked(
                    &g,
                    d,
                    lpips.as_ref(),
                    &target,
                    a.masks.as_deref(),
                )?;
                println!("{}:", d.display());
                println!("{}", eval::metrics::summary(&m));
                m
            }
        };
        all.push(m);
    }
    if dirs.len() > 1 {
        println!("{}", eval::markdown_table(&all));
        if all.iter().any(|m| m.lpips.is_none()) {
            println!("{}", eval::LPIPS_NOTE);
        }
    }
    Ok(())
}

/// `gsd eval --table JOBS [--json FILE]`.
fn eval_table(adapter: Option<&str>, a: &EvalArgs, jobs: &Path) -> Result<()> {
    use eval::job_table::{self, Outcome};
    let net: crate::nets::LpipsNet = a.lpips.into();
    let mut gpu: Option<Arc<Gpu>> = None;
    let mut lpips = None;
    let mut results = Vec::new();
    for job in job_table::read_jobs(jobs)? {
        let mut outcome = job_table::job_outcome(&job);
        let rescore = match (&a.lpips_weights, &outcome) {
            (Some(_), Outcome::Done(m)) => m.lpips_net.as_deref() != Some(net.name()),
            _ => false,
        };
        if let (true, Some(w)) = (rescore, &a.lpips_weights) {
            let g = match &gpu {
                Some(g) => g.clone(),
                None => gpu.insert(Arc::new(Gpu::new(adapter)?)).clone(),
            };
            if lpips.is_none() {
                lpips = Some(eval::LpipsScorer::new(g.clone(), net, w)?);
            }
            let target = evaluate::EvalTarget::default();
            outcome = match evaluate::evaluate_run_with(&g, &job.run, lpips.as_ref(), &target) {
                Ok(m) => Outcome::Done(Box::new(m)),
                Err(e) => Outcome::Missing(format!("evaluating with LPIPS failed: {e:#}")),
            };
        }
        results.push((job, outcome));
    }
    let tables = job_table::build_tables(&results);
    print!("{}", job_table::markdown(&tables));
    if let Some(p) = &a.json {
        let doc = job_table::TablesJson {
            jobs,
            tables: &tables,
        };
        folder::write_json(p, &doc)?;
    }
    Ok(())
}

pub fn info_scene(_adapter: Option<&str>, scene_name: &str, a: &InfoArgs) -> Result<()> {
    let views: scene::ViewCount = a.views.parse()?;
    let preset = match &a.config {
        Some(c) => c.clone(),
        None => dataset_preset(scene_name)?.to_string(),
    };
    let cfg = TrainConfig::preset(&preset)?;
    let opts = scene::LoadOptions {
        resolution: cfg.resolution,
        background: cfg.background,
        format: None,
    };
    let scene = scene::load_scene(scene_name, &opts)?;
    let split = scene::make_split(&scene, views)?;
    let points = scene::points_for_init(&scene, &split, cfg.init, cfg.random_points, cfg.seed)?;
    print!("{}", scene::describe(&scene, &split, &points));
    println!(
        "config: {preset} (init {}, resolution {}, background {:?})",
        cfg.init,
        cfg.resolution
            .map_or("format default".to_string(), |r| format!("1/{r}")),
        cfg.background
    );
    Ok(())
}

/// `gsd render --run DIR --path spiral|trajectory`: PNG frames and an animation.
pub fn render_path(adapter: Option<&str>, a: &RenderArgs) -> Result<()> {
    let dir = a.run.as_ref().expect("caller checks --run");
    let (run, cfg) = folder::read_run(dir)?;
    let (ckpt, _) = folder::read_run_splats(dir)?;
    let gpu = Gpu::new(adapter)?;
    let scene = folder::load_scene(&gpu, &run, &cfg)?;
    let split = folder::split(&scene, &run)?;
    let cams: Vec<Camera> = scene.views.iter().map(|v| v.camera).collect();
    let frames = match a.path.as_str() {
        "spiral" => {
            let bounds = scene::depth_bounds(&scene, &(0..scene.views.len()).collect::<Vec<_>>());
            let extent = scene::camera_extent(&scene, &[]);
            path::spiral(&cams, a.frames, bounds, (4.0 * extent).max(1.0))
        }
        "trajectory" => path::trajectory(&cams, a.frames),
        other => bail!("--path {other:?}: expected spiral, trajectory or views"),
    };
    anyhow::ensure!(!frames.is_empty(), "no frames to render (--frames 0?)");
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| dir.join(format!("path_{}", a.path)));
    let settings = run_settings(a, &cfg, &ckpt);
    let rast = Rasterizer::new(&gpu);
    let gs = GpuSplats::upload(&gpu, &ckpt.splats)?;
    let mut images = Vec::new();
    for (i, cam) in frames.iter().enumerate() {
        let frame = rast.forward(&gpu, &gs, cam, &settings)?;
        let px = (cam.width * cam.height) as usize;
        let img: Vec<f32> = gpu.read(&frame.img, 4 * px);
        let p = out.join(format!("frame_{i:04}.png"));
        crate::render::image::save_rgb(&p, &img, cam.width, cam.height, 4)?;
        images.push(img);
    }
    let (w, h) = (frames[0].width, frames[0].height);
    let anim = write_animation(&out, &images, w, h)?;
    eprintln!(
        "rendered {} frames of the {} path ({} train views) to {}; {}",
        frames.len(),
        a.path,
        split.train.len(),
        out.display(),
        anim
    );
    Ok(())
}

/// `gsd render --run DIR --path views`: every camera of the scene (train and test, dataset
/// order) at the run's resolution, as STEM.png and STEM.npy (normalised depth Σwz/alpha,
/// float32 H×W, 0 where alpha < 0.5: the format `gsd train --mono-depth` reads).
pub fn render_views(adapter: Option<&str>, a: &RenderArgs) -> Result<()> {
    let dir = a.run.as_ref().expect("caller checks --run");
    let (run, cfg) = folder::read_run(dir)?;
    let (ckpt, _) = folder::read_run_splats(dir)?;
    let gpu = Gpu::new(adapter)?;
    let scene = folder::load_scene(&gpu, &run, &cfg)?;
    let out = a.out.clone().unwrap_or_else(|| dir.join("path_views"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let settings = run_settings(a, &cfg, &ckpt);
    let rast = Rasterizer::new(&gpu);
    let gs = GpuSplats::upload(&gpu, &ckpt.splats)?;
    let mut used = std::collections::HashSet::new();
    for v in &scene.views {
        let cam = &v.camera;
        // Blender's train and test folders reuse names (r_0.png): the later one gets its subset
        // (train views come first, so the names --mono-depth looks for stay plain)
        let mut stem = crate::prior::mono_depth::stem_of(&v.name);
        if !used.insert(stem.clone()) {
            stem = format!("{stem}_{}", format!("{:?}", v.subset).to_lowercase());
            used.insert(stem.clone());
        }
        let frame = rast.forward(&gpu, &gs, cam, &settings)?;
        let px = (cam.width * cam.height) as usize;
        let img: Vec<f32> = gpu.read(&frame.img, 4 * px);
        let depth: Vec<f32> = gpu.read(&frame.depth, px);
        crate::render::image::save_rgb(
            &out.join(format!("{stem}.png")),
            &img,
            cam.width,
            cam.height,
            4,
        )?;
        let z: Vec<f32> = depth
            .iter()
            .zip(img.chunks_exact(4))
            .map(|(&d, p)| if p[3] >= 0.5 { d / p[3] } else { 0.0 })
            .collect();
        let shape = [cam.height as usize, cam.width as usize];
        crate::scene::npy::save_npy_f32(&out.join(format!("{stem}.npy")), &shape, &z)?;
    }
    eprintln!(
        "rendered {} views to {} (STEM.png, STEM.npy = depth; as --mono-depth maps, pass \
             --set depth.mono=as_given: they are depths, not disparities)",
        scene.views.len(),
        out.display()
    );
    Ok(())
}

/// Render settings of a run's model: its background and the SH degree active at its step.
fn run_settings(
    a: &RenderArgs,
    cfg: &TrainConfig,
    ckpt: &crate::train::checkpoint::Checkpoint,
) -> RenderSettings {
    let every = cfg.sh_increase_every.max(1);
    RenderSettings {
        sh_degree: a
            .sh_degree
            .unwrap_or((ckpt.step / every).min(cfg.sh_degree))
            .min(ckpt.splats.sh_degree),
        background: cfg.background,
        ..Default::default()
    }
}

/// MP4 through ffmpeg when it is on PATH, else an animated GIF. Returns what was written.
fn write_animation(dir: &Path, images: &[Vec<f32>], w: u32, h: u32) -> Result<String> {
    write_video(dir, images, w, h, &dir.join("path.mp4"), 30)
}

/// `frames/frame_%04d.png` (already written; `images` the same frames as RGBA) as the MP4
/// `mp4` at `fps` through ffmpeg when it is on PATH, else as an animated GIF beside it.
/// Returns what was written.
pub(crate) fn write_video(
    frames: &Path,
    images: &[Vec<f32>],
    w: u32,
    h: u32,
    mp4: &Path,
    fps: u32,
) -> Result<String> {
    let ffmpeg = std::process::Command::new("ffmpeg")
        .args(["-y", "-loglevel", "error", "-framerate"])
        .arg(fps.max(1).to_string())
        .arg("-i")
        .arg(frames.join("frame_%04d.png"))
        .args([
            "-pix_fmt",
            "yuv420p",
            "-vf",
            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
        ])
        .arg(mp4)
        .status();
    if matches!(ffmpeg, Ok(s) if s.success()) {
        return Ok(format!("video {}", mp4.display()));
    }
    let gif = mp4.with_extension("gif");
    crate::render::animation::write_gif(&gif, images, w, h, fps)?;
    Ok(format!(
        "animation {} (ffmpeg not found for MP4)",
        gif.display()
    ))
}
