//! Checkpoints: `ckpt_STEP.safetensors` holding every parameter, the Adam moments and the
//! densification statistics as f32 tensors, and the step, RNG state, view queue, run and config
//! as JSON metadata. Written to a temporary file and renamed, so a crash never leaves a
//! half-written checkpoint under the real name.

use super::adam::AdamState;
use super::config::TrainConfig;
use crate::splat::{sh_coeffs, Splats};
use anyhow::{bail, ensure, Context, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

const FORMAT: &str = "gsd-checkpoint-1";

/// What a run trains on (kept beside the config: eval, export and render need it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// Scene name or path as given to `--scene`.
    pub scene: String,
    /// `--views` as given ("3", "all").
    pub views: String,
}

/// The complete training state.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Steps done.
    pub step: u32,
    pub splats: Splats,
    pub adam: AdamState,
    /// \[N*3\] densification statistics ([`crate::render::raster::new_stats`]).
    pub stats: Vec<f32>,
    /// State of the run's RNG (view shuffle, random backgrounds).
    pub rng_state: u64,
    /// Train views left in the current epoch, next one last.
    pub view_queue: Vec<usize>,
    pub run: RunInfo,
    pub config: TrainConfig,
}

/// `DIR/ckpt_STEP.safetensors` (zero-padded so names sort by step).
pub fn checkpoint_path(dir: &Path, step: u32) -> PathBuf {
    dir.join(format!("ckpt_{step:06}.safetensors"))
}

/// The checkpoint with the highest step in `dir`, if any.
pub fn latest(dir: &Path) -> Result<Option<PathBuf>> {
    if !dir.is_dir() {
        return Ok(None);
    }
    let mut best: Option<(u32, PathBuf)> = None;
    for e in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let p = e?.path();
        let Some(name) = p.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let step = name
            .strip_prefix("ckpt_")
            .and_then(|s| s.strip_suffix(".safetensors"))
            .and_then(|s| s.parse::<u32>().ok());
        if let Some(s) = step {
            if best.as_ref().is_none_or(|(b, _)| s > *b) {
                best = Some((s, p));
            }
        }
    }
    Ok(best.map(|(_, p)| p))
}

fn f32_bytes(v: &[f32]) -> &[u8] {
    bytemuck::cast_slice(v)
}

/// The (name, values, row length) of each per-Gaussian array of `s`, prefixed.
fn arrays<'a>(prefix: &str, s: &'a Splats) -> Vec<(String, &'a [f32], usize)> {
    let k3 = 3 * sh_coeffs(s.sh_degree);
    vec![
        (format!("{prefix}means"), &s.means[..], 3),
        (format!("{prefix}log_scales"), &s.log_scales[..], 3),
        (format!("{prefix}quats"), &s.quats[..], 4),
        (format!("{prefix}opacities"), &s.opacities[..], 1),
        (format!("{prefix}sh"), &s.sh[..], k3),
    ]
}

/// Serialises a checkpoint to bytes.
pub fn to_bytes(c: &Checkpoint) -> Result<Vec<u8>> {
    let n = c.splats.len();
    let mut named: Vec<(String, &[f32], usize)> = arrays("", &c.splats);
    named.extend(arrays("adam.m.", &c.adam.m));
    named.extend(arrays("adam.v.", &c.adam.v));
    named.push(("densify_stats".into(), &c.stats[..], 3));
    let mut tensors = Vec::new();
    for (name, data, row) in &named {
        ensure!(
            data.len() == n * row,
            "checkpoint: {name} has {} values, expected {} for N={n}",
            data.len(),
            n * row
        );
        let shape = if *row == 1 { vec![n] } else { vec![n, *row] };
        let view = TensorView::new(Dtype::F32, shape, f32_bytes(data))
            .with_context(|| format!("checkpoint tensor {name}"))?;
        tensors.push((name.clone(), view));
    }
    let mut meta = HashMap::new();
    meta.insert("format".into(), FORMAT.into());
    meta.insert("step".into(), c.step.to_string());
    meta.insert("adam_step".into(), c.adam.step.to_string());
    meta.insert("sh_degree".into(), c.splats.sh_degree.to_string());
    meta.insert("rng_state".into(), c.rng_state.to_string());
    meta.insert("view_queue".into(), serde_json::to_string(&c.view_queue)?);
    meta.insert("run".into(), serde_json::to_string(&c.run)?);
    meta.insert("config".into(), serde_json::to_string(&c.config)?);
    Ok(safetensors::serialize(tensors, Some(meta))?)
}

/// Writes `c` to `path` via a temporary file in the same folder and a rename.
pub fn save(path: &Path, c: &Checkpoint) -> Result<()> {
    let bytes = to_bytes(c)?;
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    std::fs::write(&tmp, &bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// Reads a checkpoint; every error names the file.
pub fn load(path: &Path) -> Result<Checkpoint> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    from_bytes(&bytes).with_context(|| format!("checkpoint {} is unusable", path.display()))
}

pub fn from_bytes(bytes: &[u8]) -> Result<Checkpoint> {
    let (_, header) = SafeTensors::read_metadata(bytes)
        .map_err(|e| anyhow::anyhow!("not a safetensors file (truncated or corrupt?): {e}"))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let get = |k: &str| -> Result<&String> {
        meta.get(k)
            .with_context(|| format!("metadata has no {k:?} (not a gsd checkpoint?)"))
    };
    let format = get("format")?;
    ensure!(
        format == FORMAT,
        "format {format:?}, expected {FORMAT:?} (a checkpoint of another version?)"
    );
    let num = |k: &str| -> Result<u64> {
        get(k)?
            .parse::<u64>()
            .with_context(|| format!("metadata {k:?} is not a number"))
    };
    let step = num("step")? as u32;
    let adam_step = num("adam_step")? as u32;
    let sh_degree = num("sh_degree")? as u32;
    ensure!(sh_degree <= 3, "sh_degree {sh_degree} > 3");
    let rng_state = num("rng_state")?;
    let view_queue: Vec<usize> =
        serde_json::from_str(get("view_queue")?).context("metadata \"view_queue\"")?;
    let run: RunInfo = serde_json::from_str(get("run")?).context("metadata \"run\"")?;
    let config = TrainConfig::from_json(get("config")?).context("metadata \"config\"")?;

    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| anyhow::anyhow!("tensor data is corrupt: {e}"))?;
    let n = st
        .tensor("opacities")
        .map_err(|e| anyhow::anyhow!("tensor \"opacities\": {e}"))?
        .shape()
        .first()
        .copied()
        .unwrap_or(0);
    let read = |name: &str, row: usize| -> Result<Vec<f32>> {
        let t = st
            .tensor(name)
            .map_err(|e| anyhow::anyhow!("tensor {name:?}: {e}"))?;
        ensure!(
            t.dtype() == Dtype::F32,
            "tensor {name:?} is {:?}, not F32",
            t.dtype()
        );
        let want: Vec<usize> = if row == 1 { vec![n] } else { vec![n, row] };
        ensure!(
            t.shape() == want,
            "tensor {name:?} has shape {:?}, expected {want:?}",
            t.shape()
        );
        let data = t.data();
        Ok(data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    };
    let k3 = 3 * sh_coeffs(sh_degree);
    let splats_of = |prefix: &str| -> Result<Splats> {
        Ok(Splats {
            means: read(&format!("{prefix}means"), 3)?,
            log_scales: read(&format!("{prefix}log_scales"), 3)?,
            quats: read(&format!("{prefix}quats"), 4)?,
            opacities: read(&format!("{prefix}opacities"), 1)?,
            sh: read(&format!("{prefix}sh"), k3)?,
            sh_degree,
        })
    };
    let splats = splats_of("")?;
    let adam = AdamState {
        step: adam_step,
        m: splats_of("adam.m.")?,
        v: splats_of("adam.v.")?,
    };
    let stats = read("densify_stats", 3)?;
    if let Some(&bad) = view_queue.iter().find(|&&v| v > 1 << 20) {
        bail!("view queue holds an impossible view index {bad}");
    }
    Ok(Checkpoint {
        step,
        splats,
        adam,
        stats,
        rng_state,
        view_queue,
        run,
        config,
    })
}
