//! What a run folder holds and how to read it: run.json and config.json, the scene and split
//! they name, the newest checkpoint's Gaussians, and JSON written whole (temp file + rename).
//! `gsd train` writes runs through [`super::run`]; `gsd eval`, `gsd render` and friends read
//! them here.

use super::checkpoint::{self, Checkpoint, RunInfo};
use super::config::TrainConfig;
use crate::gpu::Gpu;
use crate::scene::{self, LoadOptions, Scene, Split, ViewCount};
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// Loads the scene of a run with the config's resolution and background.
pub fn load_scene(gpu: &Gpu, run: &RunInfo, cfg: &TrainConfig) -> Result<Scene> {
    if scene::is_synthetic_name(&run.scene) {
        return scene::synthetic::build_at(
            gpu,
            scene::synthetic_seed(&run.scene)?,
            cfg.resolution.unwrap_or(1),
        );
    }
    let opts = LoadOptions {
        resolution: cfg.resolution,
        background: cfg.background,
        format: None,
    };
    scene::load_scene(&run.scene, &opts)
}

/// The split of a run (`--views`).
pub fn split(scene: &Scene, run: &RunInfo) -> Result<Split> {
    let views: ViewCount = run.views.parse()?;
    scene::make_split(scene, views)
}

/// Writes `value` as pretty JSON to `path` through a temp file, so a reader never sees half.
pub fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// The run folder's run.json and config.json.
pub fn read_run(dir: &Path) -> Result<(RunInfo, TrainConfig)> {
    let run_path = dir.join("run.json");
    let text = std::fs::read_to_string(&run_path).with_context(|| {
        format!(
            "{}: not a run folder (no run.json; train one with gsd train --out)",
            dir.display()
        )
    })?;
    let run: RunInfo =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", run_path.display()))?;
    let cfg = TrainConfig::from_file(&dir.join("config.json"))?;
    Ok((run, cfg))
}

/// The trained Gaussians of a run: its latest checkpoint's parameters.
pub fn read_run_splats(dir: &Path) -> Result<(Checkpoint, PathBuf)> {
    let p = checkpoint::latest(dir)?
        .with_context(|| format!("{}: no ckpt_*.safetensors", dir.display()))?;
    Ok((checkpoint::load(&p)?, p))
}
