//! Training throughput on fern, 3 views: `cargo bench --bench train`.
//! Prints `train scene=fern views=3 steps=K steps_per_s=… gaussians=…` for K steps after a
//! warm-up (GSD_BENCH_STEPS, default 1000; GSD_BENCH_WARMUP, default 20). The scene is
//! $GSD_DATA/llff/fern, else ../shared/data/llff/fern; without it the synthetic scene is used.
//! With GSD_BENCH_CKPT=RUN/ckpt_STEP.safetensors it instead resumes that checkpoint (a model
//! at a later, larger state) and prints `train_ckpt … ms_per_step=… gaussians=…` and the
//! per-phase profile, once as the run was configured and once per GSD_BENCH_SET entry, in the
//! same process: entries are `;`-separated, each a `,`-separated list of `key=value` overrides
//! (e.g. `binocular.weight=1;drop.rate=0.1,drop.schedule=constant`). A run with monocular depth
//! maps (RUN/mono_depth) gets them, so its depth loss is timed too.

use gsd::gpu::Gpu;
use gsd::train::checkpoint::RunInfo;
use gsd::train::config::TrainConfig;
use gsd::train::trainer::Trainer;
use gsd::train::{folder, run};
use std::path::PathBuf;
use std::time::Instant;

fn env_u32(name: &str, default: u32) -> u32 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn fern() -> Option<PathBuf> {
    let root = std::env::var_os("GSD_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let d = root.join("llff/fern");
    d.join("poses_bounds.npy").exists().then_some(d)
}

/// Runs `warmup` untimed steps, then `steps` timed ones: seconds.
fn timed_steps(gpu: &Gpu, t: &mut Trainer, warmup: u32, steps: u32) -> f64 {
    for _ in 0..warmup {
        t.step(false).expect("step");
    }
    gpu.wait();
    let start = Instant::now();
    for _ in 0..steps {
        t.step(false).expect("step");
    }
    gpu.wait();
    start.elapsed().as_secs_f64()
}

/// Where a step's time goes over `steps` profiled steps (each phase waits for the GPU, so the
/// sum exceeds a free-running step): `phase=ms` per step.
fn profile(t: &mut Trainer, steps: u32) -> String {
    t.enable_profiling();
    for _ in 0..steps {
        t.step(false).expect("step");
    }
    let phases: Vec<String> = t
        .take_profile()
        .iter()
        .map(|(name, ms)| format!("{name}={:.1}", ms / steps as f64))
        .collect();
    phases.join(" ")
}

/// Resumes `ckpt`, applies the `,`-separated overrides in `set`, runs 3 warm-up steps and
/// `steps` timed ones, then `steps` profiled ones.
fn bench_checkpoint(gpu: &Gpu, ckpt: &std::path::Path, set: &str, steps: u32) {
    let mut c = gsd::train::checkpoint::load(ckpt).expect("checkpoint loads");
    c.config.test_every = 0;
    for kv in set.split(',').filter(|s| !s.is_empty()) {
        c.config.set(kv).expect("GSD_BENCH_SET entry");
    }
    let scene = folder::load_scene(gpu, &c.run, &c.config).expect("scene loads");
    let split = folder::split(&scene, &c.run).expect("split");
    let mut t = Trainer::from_checkpoint(gpu, scene, split, &c).expect("trainer");
    let run_dir = ckpt.parent().expect("checkpoint inside a run directory");
    run::attach_mono_depth(&mut t, run_dir, true).expect("monocular depth maps");
    let ms = 1e3 * timed_steps(gpu, &mut t, 3, steps) / steps as f64;
    let phases = profile(&mut t, steps);
    println!(
        "train_ckpt step={} set={:?} steps={steps} ms_per_step={ms:.1} gaussians={} profile_ms: {phases}",
        c.step,
        set,
        t.gaussians(),
    );
}

fn main() {
    if let Some(ckpt) = std::env::var_os("GSD_BENCH_CKPT") {
        let gpu = Gpu::new(None).expect("GPU adapter");
        let steps = env_u32("GSD_BENCH_STEPS", 20);
        bench_checkpoint(&gpu, std::path::Path::new(&ckpt), "", steps);
        for set in std::env::var("GSD_BENCH_SET")
            .unwrap_or_default()
            .split(';')
        {
            if !set.is_empty() {
                bench_checkpoint(&gpu, std::path::Path::new(&ckpt), set, steps);
            }
        }
        return;
    }
    let steps = env_u32("GSD_BENCH_STEPS", 1000);
    let warmup = env_u32("GSD_BENCH_WARMUP", 20);
    let (scene_arg, label, preset) = match fern() {
        Some(d) => (d.to_string_lossy().to_string(), "fern", "llff"),
        None => {
            eprintln!("fern not found: benchmarking the synthetic scene");
            ("synthetic".to_string(), "synthetic", "synthetic")
        }
    };
    let gpu = Gpu::new(None).expect("GPU adapter");
    let mut cfg = TrainConfig::preset(preset).expect("preset");
    // The schedule of a full run, so densification happens where it would.
    cfg.iters = cfg.iters.max(warmup + steps);
    let run = RunInfo {
        scene: scene_arg,
        views: "3".into(),
    };
    let scene = folder::load_scene(&gpu, &run, &cfg).expect("scene loads");
    let split = folder::split(&scene, &run).expect("split");
    let mut t = Trainer::new(&gpu, scene, split, cfg).expect("trainer");
    let secs = timed_steps(&gpu, &mut t, warmup, steps);
    println!(
        "train scene={label} views=3 steps={steps} steps_per_s={:.2} gaussians={}",
        steps as f64 / secs,
        t.gaussians()
    );
    let prof_steps = env_u32("GSD_BENCH_PROFILE_STEPS", 50);
    if prof_steps > 0 {
        println!(
            "train_profile scene={label} views=3 steps={prof_steps} ms_per_step: {}",
            profile(&mut t, prof_steps)
        );
    }
}
