//! Faults injected into real training runs on the synthetic scene: SIGTERM to a `gsd train`
//! process, a damaged newest checkpoint, a checkpoint write that fails, a diverging learning
//! rate. Each run must either continue bit-identically or stop with an error that names what
//! went wrong, never leaving a bad checkpoint behind.

mod common;

use gsd::gpu::Gpu;
use gsd::train::checkpoint::{self, RunInfo};
use gsd::train::config::TrainConfig;
use gsd::train::run::{self, TrainOptions};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

const ITERS: u32 = 30;

/// The schedule of every run here, as `--set` assignments (densification, an opacity reset,
/// random backgrounds and an SH increase all inside 30 steps).
const SETTINGS: [&str; 8] = [
    "random_background=true",
    "sh_increase_every=10",
    "densify.from=5",
    "densify.interval=10",
    "densify.until=25",
    "densify.opacity_reset_interval=20",
    "checkpoint_every=10",
    "checkpoint_keep=2",
];

fn config() -> TrainConfig {
    let mut c = TrainConfig::preset("synthetic").unwrap();
    for s in SETTINGS {
        c.set(s).unwrap();
    }
    c.iters = ITERS;
    c
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_train_faults_{}/{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn options(out: &Path, config: TrainConfig, resume: bool, stop_after: Option<u32>) -> TrainOptions {
    TrainOptions {
        run: RunInfo {
            scene: "synthetic".into(),
            views: "3".into(),
        },
        config,
        out: out.to_path_buf(),
        resume,
        fork: None,
        iters: Some(ITERS),
        stop_after,
        quiet: true,
    }
}

/// The shared GPU for the in-process runs, taken in turn (the machine has few cores).
fn gpu_in_turn() -> std::sync::MutexGuard<'static, Gpu> {
    static GPU: OnceLock<Mutex<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| Mutex::new(common::own_gpu()))
        .lock()
        .unwrap_or_else(|e| e.into_inner())
}

/// The straight run every other run is compared with.
fn straight() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let out = dir("straight");
        run::train(&gpu_in_turn(), &options(&out, config(), false, None)).unwrap();
        out
    })
}

fn steps(dir: &Path) -> Vec<u32> {
    checkpoint::list(dir)
        .unwrap()
        .into_iter()
        .map(|(s, _)| s)
        .collect()
}

/// The tensor data of a checkpoint file, byte for byte, and its metadata.
fn contents(path: &Path) -> (Vec<u8>, std::collections::HashMap<String, String>) {
    let bytes = std::fs::read(path).unwrap();
    let (n, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    (bytes[8 + n..].to_vec(), meta.metadata().clone().unwrap())
}

fn assert_same_final_model(a: &Path, b: &Path) {
    let (da, ma) = contents(&checkpoint::checkpoint_path(a, ITERS));
    let (db, mb) = contents(&checkpoint::checkpoint_path(b, ITERS));
    assert!(
        da == db,
        "final tensors differ between {} and {}",
        a.display(),
        b.display()
    );
    assert_eq!(
        ma, mb,
        "final metadata (step, RNG, view queue, config) differs"
    );
}

#[test]
fn retention_keeps_the_newest_two_and_the_final_checkpoint() {
    // the final checkpoint (30) and the newest two before it
    assert_eq!(steps(straight()), vec![30, 20, 10]);
    // a longer schedule: 40 and 50 push 10 and 20 out
    let out = dir("retention");
    let mut c = config();
    c.iters = 50;
    let mut o = options(&out, c, false, None);
    o.iters = Some(50);
    run::train(&gpu_in_turn(), &o).unwrap();
    assert_eq!(steps(&out), vec![50, 40, 30]);
}

#[test]
fn a_truncated_newest_checkpoint_resumes_from_the_previous_one() {
    let out = dir("truncated");
    run::train(&gpu_in_turn(), &options(&out, config(), false, Some(20))).unwrap();
    assert_eq!(steps(&out), vec![20, 10]);
    let newest = checkpoint::checkpoint_path(&out, 20);
    let bytes = std::fs::read(&newest).unwrap();
    std::fs::write(&newest, &bytes[..bytes.len() * 2 / 3]).unwrap();
    // resumes from step 10 (with a warning naming ckpt_000020) and rewrites 20 on the way
    run::train(&gpu_in_turn(), &options(&out, config(), true, None)).unwrap();
    checkpoint::load(&newest).unwrap();
    assert_same_final_model(straight(), &out);
}

#[test]
fn a_failed_checkpoint_write_names_the_path_and_keeps_the_previous_one() {
    let out = dir("failed_write");
    std::fs::create_dir_all(&out).unwrap();
    // the temporary file of the step-20 checkpoint cannot be created (even as root): a folder
    // with something in it sits at its name
    let blocker = out.join(format!(
        ".ckpt_000020.safetensors.tmp{}",
        std::process::id()
    ));
    std::fs::create_dir_all(blocker.join("x")).unwrap();
    let e = run::train(&gpu_in_turn(), &options(&out, config(), false, None)).unwrap_err();
    let e = format!("{e:#}");
    assert!(
        e.contains(&checkpoint::checkpoint_path(&out, 20).display().to_string()),
        "{e}"
    );
    assert_eq!(steps(&out), vec![10]);
    checkpoint::load(&checkpoint::checkpoint_path(&out, 10)).unwrap();
    // once the disk is fixed the run resumes from step 10 and ends as a straight run
    std::fs::remove_dir_all(&blocker).unwrap();
    run::train(&gpu_in_turn(), &options(&out, config(), true, None)).unwrap();
    assert_same_final_model(straight(), &out);
}

#[test]
fn a_diverging_learning_rate_stops_at_that_step_without_a_bad_checkpoint() {
    let out = dir("diverged");
    let mut c = config();
    c.checkpoint_every = 1;
    c.checkpoint_keep = 0;
    // finite, and in range, but one Adam step puts the colours at ~3e38: the next loss overflows
    c.lr.sh_dc = 3e38;
    let e = format!(
        "{:#}",
        run::train(&gpu_in_turn(), &options(&out, c, false, None)).unwrap_err()
    );
    let at: u32 = e
        .split("training diverged at step ")
        .nth(1)
        .and_then(|r| r.split(':').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no step in: {e}"));
    assert!(
        gsd::train::finite::TENSORS
            .iter()
            .any(|t| e.contains(&format!("the {t} holds a non-finite value"))),
        "{e}"
    );
    assert!((1..ITERS).contains(&at), "{e}");
    // every step before it was checkpointed, and only with finite values
    let written = steps(&out);
    assert_eq!(written.first(), Some(&(at - 1)).filter(|&&s| s > 0), "{e}");
    for (_, p) in checkpoint::list(&out).unwrap() {
        let c = checkpoint::load(&p).unwrap();
        let s = &c.splats;
        for v in [
            &s.means,
            &s.log_scales,
            &s.quats,
            &s.opacities,
            &s.sh,
            &c.adam.v.sh,
        ] {
            assert!(v.iter().all(|x| x.is_finite()), "{}", p.display());
        }
    }
}

/// `gsd train` of the test runs, as a command.
fn gsd_train(out: &Path, extra: &[&str]) -> std::process::Command {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_gsd"));
    cmd.args([
        "train",
        "--scene",
        "synthetic",
        "--views",
        "3",
        "--config",
        "synthetic",
    ]);
    cmd.args([
        "--iters",
        &ITERS.to_string(),
        "--out",
        out.to_str().unwrap(),
    ]);
    for s in SETTINGS {
        cmd.args(["--set", s]);
    }
    cmd.args(extra);
    cmd
}

#[cfg(unix)]
#[test]
fn sigterm_checkpoints_exits_75_and_resumes_bit_identically() {
    use std::io::BufRead;
    let out = dir("sigterm");
    let mut child = gsd_train(&out, &["--set", "progress_every=1"])
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut lines = stderr.lines();
    let mut log = String::new();
    // progress lines ("step 12/30 …") come after each step; signal mid-run, off the cadence
    for line in lines.by_ref() {
        let line = line.unwrap();
        log += &line;
        log.push('\n');
        if line.starts_with("step 12/") {
            let pid = child.id().to_string();
            let killed = std::process::Command::new("kill")
                .args(["-TERM", &pid])
                .status();
            assert!(killed.unwrap().success(), "kill -TERM {pid}");
            break;
        }
    }
    for line in lines {
        log += &line.unwrap();
        log.push('\n');
    }
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(75), "{log}");
    let line = log
        .lines()
        .find(|l| l.starts_with("stopped by SIGTERM after step "))
        .unwrap_or_else(|| panic!("no stop message: {log}"));
    let at: u32 = line["stopped by SIGTERM after step ".len()..]
        .split(',')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    // the step in flight was finished, nothing more: at most a step or two past the signal
    assert!((12..ITERS).contains(&at), "{line}");
    assert_eq!(steps(&out), vec![at, 10], "{log}");
    assert!(line.contains("--resume"), "{line}");
    let resumed = gsd_train(&out, &["--resume", "--quiet"]).output().unwrap();
    assert!(
        resumed.status.success(),
        "{}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    let straight = dir("sigterm_straight");
    let done = gsd_train(&straight, &["--set", "progress_every=1", "--quiet"])
        .output()
        .unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    assert_same_final_model(&straight, &out);
}

#[test]
fn the_guard_finds_the_first_non_finite_element_and_nothing_else() {
    use gsd::train::finite::{FiniteGuard, NonFinite, TENSORS};
    let gpu = gpu_in_turn();
    // extremes that are finite: largest, smallest normal, subnormal, negative zero
    let mut clean: Vec<f32> = (0..70_000).map(|i| (i as f32 * 0.37).sin() * 1e3).collect();
    clean[10] = f32::MAX;
    clean[11] = -f32::MAX;
    clean[12] = f32::MIN_POSITIVE;
    clean[13] = 1e-45;
    clean[14] = -0.0;
    let mut bad = clean.clone();
    bad[65_001] = f32::NAN;
    bad[777] = f32::NEG_INFINITY;
    bad[69_999] = f32::INFINITY;
    let (c, b) = (
        gpu.buffer_from("clean", &clean),
        gpu.buffer_from("bad", &bad),
    );
    let run = |tensors: &[(usize, &wgpu::Buffer, u64)]| {
        let guard = FiniteGuard::new(&gpu);
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        guard.record(&gpu, &mut enc, tensors);
        gpu.queue.submit(Some(enc.finish()));
        guard.first_bad(&gpu)
    };
    assert_eq!(run(&[(0, &c, 70_000), (10, &c, 70_000)]), None);
    // the slot order decides which tensor is reported first, the index is the smallest bad one
    let found = run(&[(0, &c, 70_000), (9, &b, 70_000), (4, &b, 70_000)]);
    assert_eq!(
        found,
        Some(NonFinite {
            tensor: TENSORS[4],
            index: 777
        })
    );
    // only the first `len` elements count
    assert_eq!(run(&[(3, &b, 777)]), None);
}
