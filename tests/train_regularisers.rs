//! The regularisers in the trainer, on the synthetic scene: the depth correlation loss
//! (Eq. 13-14) against ground-truth depth maps, opacity decay in the densification window,
//! DropGaussian, monocular-map input errors, and a bit-identical resume with all of them on.

mod common;

use common::gpu;
use gsd::gpu::Gpu;
use gsd::loss::depth::MonoDepth;
use gsd::prior::mono_depth::{self, MonoDepthSource};
use gsd::render::grads::add_assign_chunked;
use gsd::scene::npy::{read_npy, save_npy_f32, write_npy_f64};
use gsd::scene::synthetic;
use gsd::train::binocular::BinocularConfig;
use gsd::train::checkpoint::{self, RunInfo};
use gsd::train::config::TrainConfig;
use gsd::train::drop_gaussian::DropConfig;
use gsd::train::drop_gaussian::DropSchedule;
use gsd::train::folder;
use gsd::train::log::LogRecord;
use gsd::train::opacity_decay::OpacityDecayConfig;
use gsd::train::regularise::opacity_decay_f64;
use gsd::train::run::{self, TrainOptions};
use gsd::train::trainer::Trainer;
use std::path::{Path, PathBuf};

/// A fresh folder, unique per call (the tests of this file run in parallel).
fn tmp(name: &str) -> PathBuf {
    static COUNT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let k = COUNT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let d = std::env::temp_dir().join(format!(
        "gsd_regularisers_{}_{k}_{name}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run_info() -> RunInfo {
    RunInfo {
        scene: "synthetic".into(),
        views: "3".into(),
    }
}

/// Ground-truth depth (0 where empty) of every synthetic view as `STEM.npy`: what
/// `--mono-depth` reads, and a perfect depth map for the loss.
fn gt_depth_dir(gpu: &Gpu, dir: &Path) {
    for (i, cam) in synthetic::cameras().iter().enumerate() {
        let d = synthetic::render_depth(gpu, 0, cam).unwrap();
        let shape = [cam.height as usize, cam.width as usize];
        save_npy_f32(&dir.join(format!("synthetic_{i:02}.npy")), &shape, &d).unwrap();
    }
}

fn config(iters: u32) -> TrainConfig {
    let mut c = TrainConfig::preset("synthetic").unwrap();
    c.iters = iters;
    c
}

/// A trainer on the synthetic scene with the given config, maps from `maps` when given.
fn trainer<'g>(gpu: &'g Gpu, cfg: TrainConfig, maps: Option<&Path>) -> Trainer<'g> {
    let scene = folder::load_scene(gpu, &run_info(), &cfg).unwrap();
    let split = folder::split(&scene, &run_info()).unwrap();
    let mono = maps.map(|dir| {
        let run = tmp("trainer_cache");
        let m = mono_depth::load(
            &MonoDepthSource::Dir(dir.into()),
            &run,
            &scene,
            &split.train,
        );
        let _ = std::fs::remove_dir_all(&run);
        m.unwrap()
    });
    let mut t = Trainer::new(gpu, scene, split, cfg).unwrap();
    if let Some(m) = mono {
        t.set_mono_depth(&m).unwrap();
    }
    t
}

fn steps(t: &mut Trainer, n: u32) -> Vec<LogRecord> {
    (0..n).map(|_| t.step(true).unwrap().unwrap()).collect()
}

#[test]
fn depth_loss_changes_training_and_decreases() {
    let gpu = gpu();
    let maps = tmp("gt_depth");
    gt_depth_dir(&gpu, &maps);
    let mut cfg = config(30);
    cfg.depth.weight = 0.5;
    cfg.depth.mono = MonoDepth::AsGiven;
    let mut with = trainer(&gpu, cfg.clone(), Some(&maps));
    let rec = steps(&mut with, 30);
    let d: Vec<f32> = rec.iter().map(|r| r.depth_loss.unwrap()).collect();
    // one epoch = the three train views: compare whole epochs
    let (first, last) = (d[..3].iter().sum::<f32>(), d[27..].iter().sum::<f32>());
    println!("L_depth per step: {d:?}");
    assert!(last < 0.7 * first, "L_depth should drop: {first} → {last}");
    for r in &rec {
        let rgb = (1.0 - cfg.ssim_lambda) * r.l1 + cfg.ssim_lambda * (1.0 - r.ssim);
        let total = rgb + cfg.depth.weight * r.depth_loss.unwrap();
        assert!(
            (r.loss - total).abs() < 1e-4,
            "loss {} ≠ L_rgb + λ·L_depth {total}",
            r.loss
        );
    }
    cfg.depth.weight = 0.0;
    let mut without = trainer(&gpu, cfg, Some(&maps));
    let rec0 = steps(&mut without, 30);
    assert!(rec0.iter().all(|r| r.depth_loss.is_none()));
    assert_ne!(
        with.splats.download(&gpu),
        without.splats.download(&gpu),
        "the depth loss changed nothing"
    );
    let _ = std::fs::remove_dir_all(&maps);
}

#[test]
fn binocular_loss_from_its_step_joins_the_total_and_changes_training() {
    let gpu = gpu();
    let mut cfg = config(24);
    cfg.section_mut::<BinocularConfig>().weight = 0.7;
    cfg.section_mut::<BinocularConfig>().from_step = 10;
    let mut with = trainer(&gpu, cfg.clone(), None);
    let rec = steps(&mut with, 24);
    for r in &rec {
        let rgb = (1.0 - cfg.ssim_lambda) * r.l1 + cfg.ssim_lambda * (1.0 - r.ssim);
        match r.field("binocular_loss") {
            None => assert!(r.step < 10, "step {}: no binocular loss", r.step),
            Some(l) => {
                assert!(
                    r.step >= 10,
                    "step {}: binocular loss before from_step",
                    r.step
                );
                // a few-pixel shift of a textured scene: clearly nonzero, far below the L1 of
                // unrelated images
                assert!(l > 1e-3 && l < 0.3, "step {}: L_bino {l}", r.step);
                let total = rgb + cfg.section::<BinocularConfig>().weight * l;
                assert!((r.loss - total).abs() < 1e-4, "loss {} ≠ {total}", r.loss);
            }
        }
    }
    // the shifted render as a fixed second view: the same loss at its first step, other
    // parameters after (the gradient reaches the model through the train view alone)
    let mut det_cfg = cfg.clone();
    det_cfg.section_mut::<BinocularConfig>().detach_shifted = true;
    let mut detached = trainer(&gpu, det_cfg, None);
    let rec_d = steps(&mut detached, 24);
    assert_eq!(
        rec_d[9].field("binocular_loss"),
        rec[9].field("binocular_loss")
    );
    assert!(rec_d[10..]
        .iter()
        .all(|r| r.field("binocular_loss").is_some()));
    assert_ne!(detached.splats.download(&gpu), with.splats.download(&gpu));
    cfg.section_mut::<BinocularConfig>().weight = 0.0;
    let mut without = trainer(&gpu, cfg, None);
    let rec0 = steps(&mut without, 24);
    assert!(rec0.iter().all(|r| r.field("binocular_loss").is_none()));
    let (a, b) = (with.splats.download(&gpu), without.splats.download(&gpu));
    // identical until the loss starts (the shift is drawn only at steps with it), different after
    assert_eq!(
        rec[..9]
            .iter()
            .map(|r| r.loss.to_bits())
            .collect::<Vec<_>>(),
        rec0[..9]
            .iter()
            .map(|r| r.loss.to_bits())
            .collect::<Vec<_>>()
    );
    assert_ne!(a, b, "the binocular loss changed nothing");
}

#[test]
fn depth_loss_from_step_and_missing_maps() {
    let gpu = gpu();
    let maps = tmp("gt_depth_from");
    gt_depth_dir(&gpu, &maps);
    let mut cfg = config(6);
    cfg.depth.weight = 0.1;
    cfg.depth.from_step = 4;
    let mut t = trainer(&gpu, cfg.clone(), Some(&maps));
    let rec = steps(&mut t, 6);
    let on: Vec<bool> = rec.iter().map(|r| r.depth_loss.is_some()).collect();
    assert_eq!(on, [false, false, false, true, true, true]);
    // the loss on without maps: a clear error, not a panic
    let mut t = trainer(&gpu, cfg.clone(), None);
    steps(&mut t, 3);
    let e = format!("{:#}", t.step(false).unwrap_err());
    assert!(e.contains("--mono-depth"), "{e}");
    // and in `train`, before any step
    let opts = TrainOptions {
        run: run_info(),
        config: cfg,
        out: tmp("no_maps"),
        resume: false,
        fork: None,
        iters: None,
        stop_after: None,
        quiet: true,
    };
    let e = format!("{:#}", run::train(&gpu, &opts).unwrap_err());
    assert!(e.contains("no monocular depth maps"), "{e}");
    let _ = std::fs::remove_dir_all(&maps);
    let _ = std::fs::remove_dir_all(&opts.out);
}

/// The chunked sum of gradient buffers (the shifted render's and the GSD prior's per-frame
/// parameter gradients) with a binding limit
/// that forces ~100 chunks, and with the real limit: both exactly the CPU sum.
#[test]
fn chunked_add_assign_matches_the_cpu_sum() {
    let mut gpu = common::own_gpu();
    let n = 100_003usize;
    let mut rng = gsd::rng::Rng::new(11);
    let a: Vec<f32> = (0..n).map(|_| rng.normal()).collect();
    let b: Vec<f32> = (0..n).map(|_| rng.normal()).collect();
    let want: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
    for limit in [None, Some(4096u64)] {
        if let Some(l) = limit {
            gpu.info.max_storage_binding = l;
        }
        let (dst, src) = (gpu.buffer_from("dst", &a), gpu.buffer_from("src", &b));
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        add_assign_chunked(&gpu, &mut enc, &dst, &src, n as u64);
        gpu.queue.submit(Some(enc.finish()));
        let got: Vec<f32> = gpu.read(&dst, n);
        assert_eq!(got, want, "binding limit {limit:?}");
    }
}

#[test]
fn opacity_decays_only_in_the_densification_window() {
    let gpu = gpu();
    let mut cfg = config(10);
    cfg.lr.opacities = 0.0; // only the decay moves the opacities
    cfg.densify.enabled = false; // the window applies without densification too
    cfg.densify.from = 2;
    cfg.densify.until = Some(8);
    cfg.section_mut::<OpacityDecayConfig>().factor = 0.9;
    let mut t = trainer(&gpu, cfg, None);
    let start = t.splats.download(&gpu).opacities;
    let decayed = |times: usize| -> Vec<f64> {
        start
            .iter()
            .map(|&x| (0..times).fold(x as f64, |y, _| opacity_decay_f64(y, 0.9)))
            .collect()
    };
    // steps 3..=7 decay (from < step < until)
    for (upto, times) in [(2u32, 0usize), (5, 3), (8, 5), (10, 5)] {
        while t.step < upto {
            t.step(false).unwrap();
        }
        let now = t.splats.download(&gpu).opacities;
        let want = decayed(times);
        let worst = now
            .iter()
            .zip(&want)
            .map(|(&a, &b)| (a as f64 - b).abs() / b.abs().max(1.0))
            .fold(0.0, f64::max);
        assert!(
            worst < 1e-5,
            "after step {upto}: {times} decays expected, error {worst}"
        );
    }
}

#[test]
fn drop_gaussian_changes_training_with_its_schedule() {
    let gpu = gpu();
    let run = |rate: f32| {
        let mut cfg = config(12);
        cfg.section_mut::<DropConfig>().rate = rate;
        cfg.section_mut::<DropConfig>().schedule = DropSchedule::Linear;
        cfg.section_mut::<DropConfig>().ramp_until = Some(6);
        let mut t = trainer(&gpu, cfg, None);
        let rec = steps(&mut t, 12);
        (rec, t.splats.download(&gpu))
    };
    let (rec, dropped) = run(0.4);
    let rates: Vec<f32> = rec.iter().map(|r| r.field("drop_rate").unwrap()).collect();
    for (i, r) in rates.iter().enumerate() {
        let want = 0.4 * ((i + 1).min(6) as f32 / 6.0);
        assert!(
            (r - want).abs() < 1e-6,
            "step {}: p {r}, expected {want}",
            i + 1
        );
    }
    let (rec0, plain) = run(0.0);
    assert!(rec0.iter().all(|r| r.field("drop_rate").is_none()));
    assert_ne!(dropped, plain, "dropping changed nothing");
    // a run is reproducible: the masks are a function of (seed, step, index)
    assert_eq!(run(0.4).1, dropped);
}

/// A valid map for every train view but the first, which gets `bad` (file name, bytes).
fn maps_with(dir: &Path, stems: &[String], bad: Option<(&str, Vec<u8>)>) {
    let (w, h) = (synthetic::WIDTH as usize, synthetic::HEIGHT as usize);
    let good = write_npy_f64(&[h, w], &vec![2.0; w * h]);
    for s in &stems[1..] {
        std::fs::write(dir.join(format!("{s}.npy")), &good).unwrap();
    }
    if let Some((name, bytes)) = bad {
        std::fs::write(dir.join(name), bytes).unwrap();
    }
}

fn png16(w: u32, h: u32, f: impl Fn(u32, u32) -> u16) -> Vec<u8> {
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(w, h, |x, y| {
        image::Luma([f(x, y)])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// (label, the bad file (name, bytes) or none, expected message, the file it must name)
type BadCase<'a> = (&'a str, Option<(String, Vec<u8>)>, &'a str, String);

#[test]
fn bad_mono_depth_inputs_name_the_file() {
    let gpu = gpu();
    let cfg = config(10);
    let scene = folder::load_scene(&gpu, &run_info(), &cfg).unwrap();
    let split = folder::split(&scene, &run_info()).unwrap();
    let stems: Vec<String> = split
        .train
        .iter()
        .map(|&v| mono_depth::stem_of(&scene.views[v].name))
        .collect();
    let (w, h) = (synthetic::WIDTH as usize, synthetic::HEIGHT as usize);
    let s0 = stems[0].clone();
    let mut nan = vec![1.0; w * h];
    nan[w + 3] = f64::NAN;
    let rgb8 = {
        let img = image::RgbImage::new(w as u32, h as u32);
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    };
    let cases: Vec<BadCase> = vec![
        (
            "missing",
            None,
            "no monocular depth map",
            format!("{s0}.npy or {s0}.png"),
        ),
        (
            "shape",
            Some((
                format!("{s0}.npy"),
                write_npy_f64(&[2, h, w], &vec![1.0; 2 * w * h]),
            )),
            "shape [2, 192, 256]",
            format!("{s0}.npy"),
        ),
        (
            "nan",
            Some((format!("{s0}.npy"), write_npy_f64(&[h, w], &nan))),
            "non-finite values (NaN or infinite), the first at pixel (3, 1)",
            format!("{s0}.npy"),
        ),
        (
            "garbage",
            Some((format!("{s0}.npy"), b"not numpy".to_vec())),
            "not a valid .npy",
            format!("{s0}.npy"),
        ),
        (
            "aspect",
            Some((
                format!("{s0}.npy"),
                write_npy_f64(&[h, w / 2], &vec![1.0; w * h / 2]),
            )),
            "aspect ratios differ",
            format!("{s0}.npy"),
        ),
        (
            "8bit",
            Some((format!("{s0}.png"), rgb8)),
            "16-bit grayscale",
            format!("{s0}.png"),
        ),
    ];
    for (label, bad, want, file) in cases {
        let dir = tmp(&format!("bad_{label}"));
        maps_with(
            &dir,
            &stems,
            bad.as_ref().map(|(n, b)| (n.as_str(), b.clone())),
        );
        let run = tmp(&format!("bad_{label}_run"));
        let source = MonoDepthSource::Dir(dir.clone());
        let e = format!(
            "{:#}",
            mono_depth::load(&source, &run, &scene, &split.train).unwrap_err()
        );
        println!("{label}: {e}");
        assert!(e.contains(want), "{label}: {e}");
        let _ = std::fs::remove_dir_all(&run);
        assert!(
            e.contains(&file),
            "{label}: the error should name {file}: {e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
    // a run without its cached maps
    let run = tmp("no_cache");
    let e = format!(
        "{:#}",
        mono_depth::load(&MonoDepthSource::Cached, &run, &scene, &split.train).unwrap_err()
    );
    assert!(e.contains(&format!("mono_depth/{s0}.npy")), "{e}");
    let _ = std::fs::remove_dir_all(&run);
}

#[test]
fn mono_depth_formats_resize_and_cache() {
    let gpu = gpu();
    let cfg = config(10);
    let scene = folder::load_scene(&gpu, &run_info(), &cfg).unwrap();
    let split = folder::split(&scene, &run_info()).unwrap();
    let stems: Vec<String> = split
        .train
        .iter()
        .map(|&v| mono_depth::stem_of(&scene.views[v].name))
        .collect();
    let (w, h) = (synthetic::WIDTH, synthetic::HEIGHT);
    let dir = tmp("formats");
    // half-size 16-bit PNG with a horizontal ramp and a hole; a 1×H×W npy; an H×W npy
    let ramp = png16(w / 2, h / 2, |x, y| {
        if (x, y) == (5, 5) {
            0
        } else {
            1000 + 10 * x as u16
        }
    });
    std::fs::write(dir.join(format!("{}.png", stems[0])), ramp).unwrap();
    let px = (w * h) as usize;
    let one_hw = write_npy_f64(&[1, h as usize, w as usize], &vec![3.0; px]);
    std::fs::write(dir.join(format!("{}.npy", stems[1])), one_hw).unwrap();
    std::fs::write(
        dir.join(format!("{}.npy", stems[2])),
        write_npy_f64(&[h as usize, w as usize], &vec![4.0; px]),
    )
    .unwrap();
    let run = tmp("formats_run");
    let source = MonoDepthSource::Dir(dir.clone());
    let maps = mono_depth::load(&source, &run, &scene, &split.train).unwrap();
    let m0 = &maps[&split.train[0]];
    assert_eq!(m0.len(), px);
    // the ramp survives bilinear upsampling: monotone along a row, within the source range
    let row: Vec<f32> = m0[(w * 40) as usize..(w * 41) as usize].to_vec();
    assert!(
        row.windows(2).all(|p| p[1] >= p[0]),
        "not monotone: {row:?}"
    );
    assert!(row[0] >= 1000.0 && row[w as usize - 1] <= 1000.0 + 10.0 * (w / 2 - 1) as f32);
    // the hole is no depth: neighbours stay non-zero (no blend towards 0), the mask marks it
    assert!(m0.iter().all(|&v| v == 0.0 || v >= 1000.0));
    assert!(mono_depth::valid_mask(&maps[&split.train[1]]).is_none());
    // the cache is float32 H×W at the train size, and reading it gives the same maps
    for s in &stems {
        let a = read_npy(&run.join("mono_depth").join(format!("{s}.npy"))).unwrap();
        assert_eq!(a.shape, [h as usize, w as usize]);
    }
    let cached = mono_depth::load(&MonoDepthSource::Cached, &run, &scene, &split.train).unwrap();
    assert_eq!(cached, maps);
    let _ = std::fs::remove_dir_all(&run);
    let _ = std::fs::remove_dir_all(&dir);
}

fn resume_config() -> TrainConfig {
    let mut c = config(40);
    c.log_every = 15;
    c.random_background = true;
    c.sh_increase_every = 10;
    c.densify.from = 5;
    c.densify.interval = 10;
    c.densify.until = Some(35);
    c.densify.opacity_reset_interval = 30;
    c.depth.weight = 0.2;
    c.depth.mono = MonoDepth::AsGiven;
    c.section_mut::<DropConfig>().rate = 0.3;
    c.section_mut::<DropConfig>().schedule = DropSchedule::Linear;
    c.section_mut::<OpacityDecayConfig>().factor = 0.99;
    c.section_mut::<BinocularConfig>().weight = 0.3;
    c.section_mut::<BinocularConfig>().from_step = 12;
    c
}

#[test]
fn resume_with_every_regulariser_is_bit_identical() {
    let gpu = gpu();
    let base = tmp("resume");
    let maps = base.join("maps");
    std::fs::create_dir_all(&maps).unwrap();
    gt_depth_dir(&gpu, &maps);
    let mut cfg = resume_config();
    cfg.depth.maps = Some(maps.display().to_string());
    let train = |dir: &Path, resume: bool, stop_after: Option<u32>| {
        let opts = TrainOptions {
            run: run_info(),
            config: cfg.clone(),
            out: dir.to_path_buf(),
            resume,
            fork: None,
            iters: Some(40),
            stop_after,
            quiet: true,
        };
        run::train(&gpu, &opts).unwrap();
    };
    let (a, b) = (base.join("straight"), base.join("resumed"));
    train(&a, false, None);
    train(&b, false, Some(20));
    // the run folder is self-contained: resuming needs no maps folder
    std::fs::remove_dir_all(&maps).unwrap();
    train(&b, true, None);
    let ca = checkpoint::load(&checkpoint::checkpoint_path(&a, 40)).unwrap();
    let cb = checkpoint::load(&checkpoint::checkpoint_path(&b, 40)).unwrap();
    assert_eq!(ca.splats, cb.splats, "parameters differ");
    assert_eq!(ca.adam.m, cb.adam.m, "Adam first moments differ");
    assert_eq!(ca.adam.v, cb.adam.v, "Adam second moments differ");
    assert_eq!(ca.stats, cb.stats, "densification statistics differ");
    assert_eq!(ca.rng_state, cb.rng_state);
    let log = gsd::train::log::read_log(&b.join("log.jsonl")).unwrap();
    assert!(log.iter().all(|r| r.depth_loss.is_some()
        && r.field("drop_rate").is_some()
        && r.field("binocular_loss").is_some()));
    let straight = gsd::train::log::read_log(&a.join("log.jsonl")).unwrap();
    let strip = |v: &[LogRecord]| {
        v.iter()
            .filter(|r| r.step != 20) // the stop adds a record at step 20
            .map(|r| (r.step, r.loss.to_bits(), r.depth_loss.map(f32::to_bits)))
            .collect::<Vec<_>>()
    };
    assert_eq!(strip(&straight), strip(&log), "logged losses differ");
    let _ = std::fs::remove_dir_all(&base);
}
