//! Checkpoints: `ckpt_STEP.safetensors` holding every parameter, the Adam moments and the
//! densification statistics as f32 tensors, and the step, RNG state, view queue, run and config
//! as JSON metadata, with an FNV-1a 64 checksum over the metadata and the tensor data. Written
//! to a temporary file, synced and renamed, so a crash or a full disk never leaves a
//! half-written checkpoint under the real name; [`latest_good`] skips damaged ones.

use super::adam::AdamState;
use super::config::TrainConfig;
use crate::splat::{sh_coeffs, Splats};
use anyhow::{bail, ensure, Context, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Version 2 added the checksum; version 1 files still load (unverified, with a note).
const FORMAT: &str = "gsd-checkpoint-2";
const FORMAT_V1: &str = "gsd-checkpoint-1";
const CHECKSUM_KEY: &str = "checksum";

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

/// The checkpoints in `dir` as (step, path), highest step first (none if `dir` is missing).
pub fn list(dir: &Path) -> Result<Vec<(u32, PathBuf)>> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut found = Vec::new();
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
            found.push((s, p));
        }
    }
    found.sort_by_key(|e| std::cmp::Reverse(e.0));
    Ok(found)
}

/// The checkpoint with the highest step in `dir`, if any.
pub fn latest(dir: &Path) -> Result<Option<PathBuf>> {
    Ok(list(dir)?.into_iter().next().map(|(_, p)| p))
}

/// The newest checkpoint in `dir` that loads and verifies, with a warning on stderr for each
/// newer one that does not (a run killed mid-write, a damaged disk). Errors when there are
/// checkpoints but none is usable, naming each file and what is wrong with it.
pub fn latest_good(dir: &Path) -> Result<Option<(Checkpoint, PathBuf)>> {
    let all = list(dir)?;
    let mut bad = Vec::new();
    for (_, p) in all {
        match load(&p) {
            Ok(c) => {
                if !bad.is_empty() {
                    eprintln!(
                        "warning: resuming from {}, the newest good checkpoint",
                        p.display()
                    );
                }
                return Ok(Some((c, p)));
            }
            Err(e) => {
                eprintln!("warning: skipping a damaged checkpoint: {e:#}");
                bad.push(format!("{e:#}"));
            }
        }
    }
    if bad.is_empty() {
        Ok(None)
    } else {
        bail!(
            "no usable checkpoint in {}: {}",
            dir.display(),
            bad.join("; ")
        )
    }
}

/// Deletes all but the newest `keep` checkpoints before step `final_step` (which is always
/// kept, as is anything newer); `keep` 0 keeps all. Called after a checkpoint was written, so
/// the newest good state is never deleted.
pub fn prune(dir: &Path, keep: u32, final_step: u32) -> Result<()> {
    if keep == 0 {
        return Ok(());
    }
    let older = list(dir)?.into_iter().filter(|(s, _)| *s < final_step);
    for (_, p) in older.skip(keep as usize) {
        std::fs::remove_file(&p)
            .with_context(|| format!("deleting the old checkpoint {}", p.display()))?;
    }
    Ok(())
}

/// Removes temporary files that a run killed while writing a checkpoint left in `dir`.
pub fn remove_stale_temp_files(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if name.starts_with(".ckpt_") && name.contains(".safetensors.tmp") {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// FNV-1a, 64-bit (Fowler, Noll, Vo): cheap and fully specified, enough to detect truncation
/// and damaged bytes (not tampering).
pub fn fnv1a64(state: u64, bytes: &[u8]) -> u64 {
    bytes.iter().fold(state, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

pub const FNV1A64_INIT: u64 = 0xcbf2_9ce4_8422_2325;

/// The checksum of a checkpoint: its metadata (sorted by key, the checksum itself left out)
/// then its tensor data section.
fn checksum(meta: &HashMap<String, String>, data: &[u8]) -> String {
    let mut keys: Vec<&String> = meta.keys().filter(|k| *k != CHECKSUM_KEY).collect();
    keys.sort();
    let mut h = FNV1A64_INIT;
    for k in keys {
        h = fnv1a64(h, k.as_bytes());
        h = fnv1a64(h, &[0]);
        h = fnv1a64(h, meta[k].as_bytes());
        h = fnv1a64(h, &[0]);
    }
    format!("fnv1a64:{:016x}", fnv1a64(h, data))
}

/// The tensor data section of a safetensors file (after the 8-byte length and the header).
fn data_section(bytes: &[u8]) -> Result<&[u8]> {
    let (n, _) = SafeTensors::read_metadata(bytes)
        .map_err(|e| anyhow::anyhow!("not a safetensors file (truncated or corrupt?): {e}"))?;
    Ok(&bytes[8 + n..])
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
        if let Some(i) = data.iter().position(|x| !x.is_finite()) {
            bail!(
                "checkpoint: {name} holds a non-finite value ({} at row {}); refusing to write it",
                data[i],
                i / row
            );
        }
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
    // the checksum goes into the header, so hash the data section as it will be laid out
    let unsummed = safetensors::serialize(tensors.clone(), Some(meta.clone()))?;
    meta.insert(
        CHECKSUM_KEY.into(),
        checksum(&meta, data_section(&unsummed)?),
    );
    canonical_header(safetensors::serialize(tensors, Some(meta))?)
}

/// The file with its JSON header's keys sorted: safetensors writes the metadata map in hash
/// order, which differs between processes, so two runs that end in the same state would
/// write different bytes.
fn canonical_header(mut bytes: Vec<u8>) -> Result<Vec<u8>> {
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n])
        .context("checkpoint: the safetensors header is not JSON")?;
    // serde_json's maps are sorted by key
    let sorted = serde_json::to_vec(&header)?;
    ensure!(
        sorted.len() <= n,
        "checkpoint: header grew when sorted ({} > {n} bytes)",
        sorted.len()
    );
    bytes[8..8 + sorted.len()].copy_from_slice(&sorted);
    bytes[8 + sorted.len()..8 + n].fill(b' ');
    Ok(bytes)
}

/// Writes `c` to `path` via a temporary file in the same folder, synced, then renamed.
pub fn save(path: &Path, c: &Checkpoint) -> Result<()> {
    save_with(path, c, |f, bytes| f.write_all(bytes))
}

/// [`save`] with the writing of the bytes into the open temporary file given (tests inject
/// a disk that fills up part-way). On any failure the temporary file is removed, whatever
/// was at `path` stays as it was, and the error names `path`.
pub fn save_with(
    path: &Path,
    c: &Checkpoint,
    write: impl FnOnce(&mut std::fs::File, &[u8]) -> std::io::Result<()>,
) -> Result<()> {
    let bytes = to_bytes(c).with_context(|| format!("writing checkpoint {}", path.display()))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        write(&mut f, &bytes)?;
        // a full disk can surface only when the data is flushed
        f.sync_all()
    });
    let renamed = written.and_then(|_| std::fs::rename(&tmp, path));
    if let Err(e) = renamed {
        let _ = std::fs::remove_file(&tmp);
        return Err(anyhow::Error::new(e).context(format!(
            "writing checkpoint {} failed (via {}); the previous checkpoints are untouched",
            path.display(),
            tmp.display()
        )));
    }
    Ok(())
}

/// Reads a checkpoint; every error names the file.
pub fn load(path: &Path) -> Result<Checkpoint> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (c, verified) =
        parse(&bytes).with_context(|| format!("checkpoint {} is unusable", path.display()))?;
    if !verified {
        eprintln!(
            "note: {} is a {FORMAT_V1} checkpoint, which has no checksum: loaded unverified",
            path.display()
        );
    }
    Ok(c)
}

pub fn from_bytes(bytes: &[u8]) -> Result<Checkpoint> {
    Ok(parse(bytes)?.0)
}

/// The checkpoint, and whether a checksum verified it (version 1 files have none).
fn parse(bytes: &[u8]) -> Result<(Checkpoint, bool)> {
    let (_, header) = SafeTensors::read_metadata(bytes)
        .map_err(|e| anyhow::anyhow!("not a safetensors file (truncated or corrupt?): {e}"))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let get = |k: &str| -> Result<&String> {
        meta.get(k)
            .with_context(|| format!("metadata has no {k:?} (not a gsd checkpoint?)"))
    };
    let format = get("format")?;
    ensure!(
        format == FORMAT || format == FORMAT_V1,
        "format {format:?}, expected {FORMAT:?} (a checkpoint of another version?)"
    );
    if format == FORMAT {
        let want = get(CHECKSUM_KEY)?;
        let have = checksum(&meta, data_section(bytes)?);
        ensure!(
            *want == have,
            "checksum mismatch (stored {want}, computed {have}): the file is damaged or truncated"
        );
    }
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
    let c = Checkpoint {
        step,
        splats,
        adam,
        stats,
        rng_state,
        view_queue,
        run,
        config,
    };
    Ok((c, format == FORMAT))
}
