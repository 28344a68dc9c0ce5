//! Config presets, overrides and errors; checkpoint serialisation and corruption (no GPU).

mod common;

use clap::Parser;
use gsd::loss::depth::{DepthSpace, MonoDepth};
use gsd::prior::backend::BackendKind;
use gsd::splat::Splats;
use gsd::train::adam::AdamState;
use gsd::train::binocular::BinocularConfig;
use gsd::train::checkpoint::{self, Checkpoint, RunInfo};
use gsd::train::config::{TrainConfig, PRESETS};
use gsd::train::drop_gaussian::DropConfig;
use gsd::train::drop_gaussian::DropSchedule;
use gsd::train::opacity_decay::OpacityDecayConfig;

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_train_config_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

#[test]
fn every_preset_parses_and_validates() {
    for (name, _) in PRESETS {
        let c = TrainConfig::preset(name).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        c.validate().unwrap();
        let dataset = name
            .trim_end_matches("_gsd_paper")
            .trim_end_matches("_fewshot")
            .trim_end_matches("_oracle")
            .trim_end_matches("_gsd");
        assert_eq!(c.dataset, dataset);
        let gsd_on = ["_gsd", "_gsd_paper", "_oracle"]
            .iter()
            .any(|s| name.ends_with(s));
        assert_eq!(c.gsd.enabled, gsd_on, "{name}");
        assert!(!c.method.is_empty());
    }
    let llff = TrainConfig::preset("llff").unwrap();
    assert_eq!(llff.lr.means_init, 1.6e-4);
    assert_eq!(llff.lr.sh_rest, 2.5e-3 / 20.0);
    assert_eq!(llff.lr.adam_eps, 1e-15);
    assert_eq!(llff.densify.grad_threshold, 0.0005);
    assert_eq!(llff.densify_until(), 5000);
    assert_eq!(llff.densify.opacity_reset_interval, 3000);
    assert_eq!(llff.ssim_lambda, 0.2);
}

#[test]
fn fewshot_presets_are_their_dataset_preset_plus_the_regularisers() {
    for dataset in ["llff", "mip360", "dtu"] {
        let base = TrainConfig::preset(dataset).unwrap();
        let mut few = TrainConfig::preset(&format!("{dataset}_fewshot")).unwrap();
        // measured on fern (see config::PRESETS): LLFF few-shot runs go without the reset
        if dataset == "llff" {
            assert_eq!(few.densify.opacity_reset_interval, 0);
            assert_eq!(
                few.method,
                "3DGS + DropGaussian + opacity decay, no opacity reset"
            );
            few.densify.opacity_reset_interval = base.densify.opacity_reset_interval;
        } else {
            assert_eq!(few.method, "3DGS + DropGaussian + opacity decay");
        }
        assert_eq!(few.section::<DropConfig>().rate, 0.1);
        assert_eq!(few.section::<DropConfig>().schedule, DropSchedule::Linear);
        assert_eq!(few.section::<OpacityDecayConfig>().factor, 0.995);
        assert_eq!(few.depth.weight, 0.0, "no depth loss without maps");
        assert_eq!(
            few.section::<BinocularConfig>().weight,
            0.0,
            "binocular consistency: exposed, off"
        );
        // everything else is the dataset preset's
        few.method = base.method.clone();
        *few.section_mut::<DropConfig>() = base.section::<DropConfig>().clone();
        *few.section_mut::<OpacityDecayConfig>() = base.section::<OpacityDecayConfig>().clone();
        assert_eq!(few, base, "{dataset}_fewshot drifted from {dataset}");
    }
    // the base presets keep every regulariser off
    let base = TrainConfig::preset("llff").unwrap();
    assert_eq!(base.section::<DropConfig>().rate, 0.0);
    assert_eq!(base.section::<OpacityDecayConfig>().factor, 1.0);
    assert_eq!(base.depth, TrainConfig::default().depth);
}

/// `DATASET_gsd_paper`, the paper's recipe to compare ours with: 3DGS (densification from 500 every
/// 100) + L_depth + GSD from step 3000, and nothing of ours; `DATASET_gsd` is ours
/// (`DATASET_fewshot` + GSD). Both carry the same GSD section and schedule length.
#[test]
fn gsd_paper_presets_are_the_papers_recipe() {
    for dataset in ["llff", "dtu", "mip360"] {
        let name = format!("{dataset}_gsd_paper");
        let c = TrainConfig::preset(&name).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        c.validate().unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert_eq!(c.dataset, dataset);
        assert!(c.method.contains("the paper's recipe"), "{}", c.method);
        // nothing of ours: no DropGaussian, opacity decay, train-view depth loss, binocular
        assert_eq!(c.section::<DropConfig>().rate, 0.0, "{name}");
        assert_eq!(c.section::<OpacityDecayConfig>().factor, 1.0, "{name}");
        assert_eq!(c.depth.weight, 0.0, "{name}");
        assert_eq!(c.depth.maps, None, "{name}");
        assert_eq!(c.section::<BinocularConfig>().weight, 0.0, "{name}");
        assert!(c.densify.enabled);
        assert_eq!((c.densify.from, c.densify.interval), (500, 100), "{name}");
        // GSD from step 3000, with L_depth on the trajectory frames
        assert!(c.gsd.enabled, "{name}");
        assert_eq!(c.gsd.from_step, 3000, "{name}");
        assert!(c.gsd.active(3000) && !c.gsd.active(2999));
        assert!(c.gsd.depth_weight > 0.0, "{name}: L_depth");
        // the GSD side equals ours: a table cell's difference is our regularisers alone
        let ours = TrainConfig::preset(&format!("{dataset}_gsd")).unwrap();
        assert_eq!(c.gsd, ours.gsd, "{name}");
        assert_eq!(c.iters, ours.iters, "{name}");
        assert!(
            ours.section::<DropConfig>().rate > 0.0
                && ours.section::<OpacityDecayConfig>().factor < 1.0
        );
        // everything else is the plain dataset preset's (mip360: the paper's 30k steps)
        let base = TrainConfig::preset(dataset).unwrap();
        assert_eq!(c.iters, if dataset == "mip360" { 30_000 } else { 10_000 });
        assert_eq!(
            TrainConfig {
                method: base.method.clone(),
                iters: base.iters,
                gsd: base.gsd.clone(),
                ..c.clone()
            },
            base,
            "{name} drifted from {dataset}"
        );
        // `--config DATASET_gsd_paper` picks it (no --prior needed; --prior gsd changes nothing)
        for extra in [&[][..], &["--prior", "gsd"][..]] {
            let a = train_args(&[&["--config", name.as_str()][..], extra].concat());
            assert_eq!(gsd::cli::commands_train_config(&a).unwrap(), c, "{extra:?}");
        }
    }
    // --prior gsd still picks ours
    assert_eq!(
        gsd::cli::prior_preset("mip360", gsd::cli::Prior::Gsd).unwrap(),
        "mip360_gsd"
    );
}

#[test]
fn regulariser_keys_set_and_validate() {
    let mut c = TrainConfig::default();
    c.set("depth.weight=0.1").unwrap();
    c.set("depth.space=raw").unwrap();
    c.set("depth.mono=inverse").unwrap();
    c.set("drop.rate=0.2").unwrap();
    c.set("drop.schedule=constant").unwrap();
    c.set("drop.ramp_until=300").unwrap();
    c.set("opacity_decay.factor=0.99").unwrap();
    c.validate().unwrap();
    assert_eq!(c.depth.space, DepthSpace::Raw);
    assert_eq!(c.depth.mono, MonoDepth::Inverse);
    assert_eq!(c.section::<DropConfig>().ramp_until, Some(300));
    let e = format!("{:#}", c.clone().set("depth.mono=upside_down").unwrap_err());
    assert!(e.contains("depth.mono"), "{e}");
    let e = format!("{:#}", c.clone().set("drop.rato=0.1").unwrap_err());
    assert!(e.contains("drop.rato"), "{e}");
    for (bad, field) in [
        ("drop.rate=1.0", "drop.rate"),
        ("opacity_decay.factor=1.5", "opacity_decay.factor"),
        ("opacity_decay.factor=0", "opacity_decay.factor"),
        ("depth.weight=-1", "depth.weight"),
    ] {
        let mut d = c.clone();
        d.set(bad).unwrap();
        let e = format!("{:#}", d.validate().unwrap_err());
        assert!(e.contains(field), "{bad}: {e}");
    }
}

/// The regularisers' own sections (`drop`, `opacity_decay`, `binocular`) behave as fields:
/// they are written out, read back equal, filled with defaults when absent, and a misspelt key
/// inside one or a section no regulariser registers is refused by name.
#[test]
fn regulariser_sections_behave_as_config_fields() {
    let mut c = TrainConfig::preset("llff_fewshot").unwrap();
    c.section_mut::<BinocularConfig>().weight = 0.25;
    let v = serde_json::to_value(&c).unwrap();
    for key in ["drop", "opacity_decay", "binocular"] {
        assert!(v[key].is_object(), "{key} missing from {v}");
    }
    assert_eq!(v["binocular"]["weight"], 0.25);
    let back = TrainConfig::from_json(&v.to_string()).unwrap();
    assert_eq!(back, c);
    // absent sections take their defaults; a partial one keeps its other defaults
    let c = TrainConfig::from_json(r#"{"drop": {"rate": 0.2}}"#).unwrap();
    assert_eq!(c.section::<DropConfig>().rate, 0.2);
    assert_eq!(c.section::<DropConfig>().schedule, DropSchedule::Constant);
    assert_eq!(c.section::<BinocularConfig>(), &BinocularConfig::default());
    assert_eq!(c.section::<OpacityDecayConfig>().factor, 1.0);
    for (json, named) in [
        (r#"{"drop": {"rat": 0.2}}"#, "drop.rat"),
        (r#"{"drop": {"rate": "high"}}"#, "drop.rate"),
        (r#"{"dropp": {"rate": 0.2}}"#, "dropp"),
        (r#"{"binocular": 3}"#, "binocular"),
    ] {
        let e = format!("{:#}", TrainConfig::from_json(json).unwrap_err());
        assert!(e.contains(named), "{json}: {e}");
    }
    // the schedule-dependent default is resolved into the run's config.json
    let mut c = TrainConfig {
        iters: 700,
        ..TrainConfig::default()
    };
    c.set("drop.rate=0.1").unwrap();
    c.sections.resolve(c.iters);
    assert_eq!(c.section::<DropConfig>().ramp_until, Some(700));
}

fn train_args(args: &[&str]) -> gsd::cli::TrainArgs {
    let mut all = vec!["gsd", "train"];
    all.extend(args);
    match gsd::cli::Cli::try_parse_from(all).unwrap().command {
        gsd::cli::Command::Train(a) => a,
        _ => unreachable!("parsed train"),
    }
}

#[test]
fn prior_none_selects_the_fewshot_presets() {
    use gsd::cli::{prior_preset, Prior};
    for d in ["llff", "mip360", "dtu"] {
        assert_eq!(
            prior_preset(d, Prior::None).unwrap(),
            format!("{d}_fewshot")
        );
    }
    // datasets without a few-shot preset keep their own
    assert_eq!(prior_preset("blender", Prior::None).unwrap(), "blender");
    assert_eq!(prior_preset("synthetic", Prior::None).unwrap(), "synthetic");
    // --prior gsd: the dataset's _gsd preset (the _fewshot one plus the prior), or GSD on
    // the given --config
    assert_eq!(prior_preset("llff", Prior::Gsd).unwrap(), "llff_gsd");
    let e = format!("{:#}", prior_preset("blender", Prior::Gsd).unwrap_err());
    assert!(e.contains("no GSD preset") && e.contains("llff_gsd"), "{e}");
    let a = train_args(&[
        "--scene",
        "synthetic",
        "--prior",
        "gsd",
        "--backend",
        "tiny",
    ]);
    let c = gsd::cli::commands_train_config(&a).unwrap();
    assert!(c.gsd.enabled && c.gsd.backend == BackendKind::Tiny);
    let a = train_args(&["--config", "llff", "--prior", "gsd", "--svd", "/x/svd"]);
    let c = gsd::cli::commands_train_config(&a).unwrap();
    assert!(c.gsd.enabled && c.gsd.svd == "/x/svd" && c.gsd.backend == BackendKind::Real);
    let base = TrainConfig::preset("llff_fewshot").unwrap();
    let gsd = TrainConfig::preset("llff_gsd").unwrap();
    assert_eq!((gsd.gsd.from_step, gsd.iters), (3000, 10_000));
    assert_eq!(
        TrainConfig {
            gsd: base.gsd.clone(),
            method: base.method.clone(),
            ..gsd
        },
        base,
        "llff_gsd is llff_fewshot plus the gsd section"
    );
    let mut late = TrainConfig::preset("synthetic_gsd").unwrap();
    late.gsd.from_step = late.iters + 1;
    let e = format!("{:#}", late.validate().unwrap_err());
    assert!(e.contains("gsd.from_step"), "{e}");
    // --config still picks any preset, --set still overrides
    let a = train_args(&["--config", "llff_fewshot", "--set", "drop.rate=0.3"]);
    let c = gsd::cli::commands_train_config(&a).unwrap();
    assert_eq!(
        (c.dataset.as_str(), c.section::<DropConfig>().rate),
        ("llff", 0.3)
    );

    // a real LLFF scene, when the data is there: --prior none (the default) is llff_fewshot
    let Some(fern) = common::data("llff/fern") else {
        return;
    };
    let a = train_args(&["--scene", fern.to_str().unwrap()]);
    let c = gsd::cli::commands_train_config(&a).unwrap();
    assert_eq!(c, TrainConfig::preset("llff_fewshot").unwrap());
}

#[test]
fn mono_depth_turns_the_depth_loss_on_unless_set() {
    let w = gsd::cli::MONO_DEPTH_WEIGHT;
    let a = train_args(&["--config", "llff_fewshot", "--mono-depth", "some/maps"]);
    let c = gsd::cli::commands_train_config(&a).unwrap();
    assert_eq!(c.depth.weight, w);
    assert_eq!(c.depth.maps.as_deref(), Some("some/maps"));
    assert!(c.method.contains("depth"), "{}", c.method);
    let a = train_args(&[
        "--config",
        "llff",
        "--mono-depth",
        "m",
        "--set",
        "depth.weight=0.2",
    ]);
    assert_eq!(
        gsd::cli::commands_train_config(&a).unwrap().depth.weight,
        0.2
    );
    // a config that sets its own weight keeps it
    let p = tmp("depth_weight.json");
    std::fs::write(&p, r#"{"depth": {"weight": 0.3}}"#).unwrap();
    let a = train_args(&["--config", p.to_str().unwrap(), "--mono-depth", "m"]);
    assert_eq!(
        gsd::cli::commands_train_config(&a).unwrap().depth.weight,
        0.3
    );
}

#[test]
fn defaults_fill_missing_keys_and_until_defaults_to_half() {
    let c = TrainConfig::from_json(r#"{"iters": 800}"#).unwrap();
    assert_eq!(c.iters, 800);
    assert_eq!(c.densify_until(), 400);
    assert_eq!(c.lr, TrainConfig::default().lr);
}

#[test]
fn set_overrides_single_values() {
    let mut c = TrainConfig::default();
    c.set("lr.opacities=0.02").unwrap();
    c.set("method=My method").unwrap();
    c.set("densify.until=null").unwrap();
    c.set("background=[1,1,1]").unwrap();
    assert_eq!(c.lr.opacities, 0.02);
    assert_eq!(c.method, "My method");
    assert_eq!(c.densify.until, None);
    assert_eq!(c.background, [1.0; 3]);
    let e = c.set("lr.nope=1").unwrap_err().to_string();
    assert!(e.contains("lr.nope"), "{e}");
    let e = format!("{:#}", c.set("iters=many").unwrap_err());
    assert!(e.contains("iters"), "{e}");
    assert!(c.set("no_equals_sign").is_err());
}

#[test]
fn configs_written_before_gsd_video_still_load() {
    // run folders and checkpoints from before SVD's conditioning left `gsd.update`
    let old = r#"{"gsd": {"enabled": true, "update": {"weight": 0.01, "fps": 9, "decode_chunk": 3},
                          "video": {"decode_chunk": 5}}}"#;
    let c = TrainConfig::from_json(old).unwrap();
    assert_eq!(c.gsd.update.weight, 0.01);
    assert_eq!(c.gsd.video.fps, 9);
    assert_eq!(
        c.gsd.video.decode_chunk, 5,
        "a value in the new section wins"
    );
    let e = format!(
        "{:#}",
        TrainConfig::default().set("gsd.update.fps=8").unwrap_err()
    );
    assert!(e.contains("is now \"gsd.video.fps\""), "{e}");
}

#[test]
fn choices_are_named_and_misspellings_list_the_valid_ones() {
    let mut c = TrainConfig::default();
    c.set("init=sfm-train").unwrap();
    c.set("gsd.backend=oracle").unwrap();
    assert_eq!(c.init, gsd::scene::Init::SfmTrain);
    assert_eq!(c.gsd.backend, BackendKind::Oracle);
    // the file spells them as the flags do
    let v = serde_json::to_value(&c).unwrap();
    assert_eq!(
        (v["init"].as_str(), v["gsd"]["backend"].as_str()),
        (Some("sfm-train"), Some("oracle"))
    );
    for (set, valid) in [
        ("init=sfm", "`auto`, `sfm-train`, `sfm-all`, `random`"),
        ("gsd.backend=svd", "`real`, `tiny`, `oracle`"),
    ] {
        let e = format!("{:#}", c.set(set).unwrap_err());
        assert!(
            e.contains(set.split('=').next().unwrap()) && e.contains(valid),
            "{e}"
        );
    }
}

#[test]
fn bad_config_files_name_the_file_and_the_field() {
    let p = tmp("bad_type.json");
    std::fs::write(&p, r#"{"iters": 100, "lr": {"opacities": "fast"}}"#).unwrap();
    let e = format!("{:#}", TrainConfig::from_file(&p).unwrap_err());
    assert!(e.contains("bad_type.json"), "{e}");
    assert!(e.contains("lr.opacities"), "{e}");

    let p = tmp("unknown.json");
    std::fs::write(&p, r#"{"iterz": 100}"#).unwrap();
    let e = format!("{:#}", TrainConfig::from_file(&p).unwrap_err());
    assert!(e.contains("unknown.json") && e.contains("iterz"), "{e}");

    let p = tmp("not_json.json");
    std::fs::write(&p, "{ iters: ").unwrap();
    let e = format!("{:#}", TrainConfig::from_file(&p).unwrap_err());
    assert!(e.contains("not_json.json") && e.contains("JSON"), "{e}");

    let e = format!("{:#}", TrainConfig::preset("no_such_preset").unwrap_err());
    assert!(e.contains("no_such_preset") && e.contains("llff"), "{e}");
}

fn splats(n: usize, sh_degree: u32, v: f32) -> Splats {
    let k = gsd::splat::sh_coeffs(sh_degree);
    Splats {
        means: (0..3 * n).map(|i| v + i as f32).collect(),
        log_scales: vec![v; 3 * n],
        quats: vec![v; 4 * n],
        opacities: vec![v; n],
        sh: vec![v; 3 * k * n],
        sh_degree,
    }
}

fn sample() -> Checkpoint {
    Checkpoint {
        step: 42,
        splats: splats(5, 3, 1.5),
        adam: AdamState {
            step: 42,
            m: splats(5, 3, 0.25),
            v: splats(5, 3, 0.125),
        },
        stats: (0..15).map(|i| i as f32).collect(),
        rng_state: u64::MAX - 7,
        view_queue: vec![3, 1],
        run: RunInfo {
            scene: "synthetic".into(),
            views: "3".into(),
        },
        config: TrainConfig::default(),
    }
}

#[test]
fn checkpoint_round_trips() {
    let c = sample();
    let p = tmp("ckpt_000042.safetensors");
    checkpoint::save(&p, &c).unwrap();
    let back = checkpoint::load(&p).unwrap();
    assert_eq!(back.step, 42);
    assert_eq!(back.splats, c.splats);
    assert_eq!(back.adam.m, c.adam.m);
    assert_eq!(back.adam.v, c.adam.v);
    assert_eq!(back.stats, c.stats);
    assert_eq!(back.rng_state, c.rng_state);
    assert_eq!(back.view_queue, c.view_queue);
    assert_eq!(back.run, c.run);
    assert_eq!(back.config, c.config);
    assert_eq!(checkpoint::latest(p.parent().unwrap()).unwrap().unwrap(), p);
}

#[test]
fn corrupt_checkpoints_give_clear_errors() {
    let bytes = checkpoint::to_bytes(&sample()).unwrap();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("truncated", bytes[..bytes.len() / 2].to_vec(), "corrupt"),
        ("empty", Vec::new(), "not a safetensors file"),
        ("garbage", vec![0xff; 64], "not a safetensors file"),
    ];
    for (name, data, want) in cases {
        let p = tmp(&format!("ckpt_{name}.safetensors"));
        std::fs::write(&p, &data).unwrap();
        let e = format!("{:#}", checkpoint::load(&p).unwrap_err());
        assert!(
            e.contains(&format!("ckpt_{name}.safetensors")),
            "{name}: {e}"
        );
        assert!(e.contains(want), "{name}: {e}");
    }
    // A foreign safetensors file: no gsd metadata.
    let t =
        safetensors::tensor::TensorView::new(safetensors::tensor::Dtype::F32, vec![1], &[0u8; 4])
            .unwrap();
    let foreign = safetensors::serialize([("x", t)], None).unwrap();
    let e = format!("{:#}", checkpoint::from_bytes(&foreign).unwrap_err());
    assert!(e.contains("not a gsd checkpoint"), "{e}");
    let e = format!(
        "{:#}",
        checkpoint::load(&tmp("missing.safetensors")).unwrap_err()
    );
    assert!(e.contains("missing.safetensors"), "{e}");
}

/// Every numeric setting (the `--set` key, a value out of its range, what the error must say
/// about the range, a value in range). Checked against the config's own keys below, so a new
/// numeric setting without a range fails this test.
const RANGES: &[(&str, &str, &str, &str)] = &[
    ("iters", "0", "> 0", "5000"),
    ("seed", "-1", "u64", "7"),
    ("resolution", "0", "≥ 1", "4"),
    ("background", "[0,2,0]", "in [0, 1]", "[1,1,1]"),
    ("sh_degree", "4", "in [0, 3]", "1"),
    ("sh_increase_every", "0", "> 0", "500"),
    ("ssim_lambda", "1.5", "in [0, 1]", "0.5"),
    ("extent_scale", "0", "> 0", "2"),
    ("lr.means_init", "-1", "≥ 0", "0.001"),
    ("lr.means_final", "-0.001", "≥ 0", "0.0001"),
    ("lr.sh_dc", "-1", "≥ 0", "0"),
    ("lr.sh_rest", "-1", "≥ 0", "0.001"),
    ("lr.opacities", "-0.05", "≥ 0", "0.1"),
    ("lr.log_scales", "-1", "≥ 0", "0.01"),
    ("lr.quats", "-1", "≥ 0", "0.01"),
    ("lr.adam_beta1", "1", "in [0, 1)", "0.8"),
    ("lr.adam_beta2", "1.5", "in [0, 1)", "0.99"),
    ("lr.adam_eps", "0", "> 0", "1e-8"),
    ("densify.from", "-1", "u32", "100"),
    ("densify.until", "20000", "in [0, 10000]", "3000"),
    ("densify.interval", "0", "> 0", "50"),
    ("densify.grad_threshold", "-1", "≥ 0", "0.001"),
    ("densify.percent_dense", "2", "in [0, 1]", "0.05"),
    ("densify.min_opacity", "1", "in [0, 1)", "0.01"),
    ("densify.max_screen_size", "0", "> 0", "30"),
    ("densify.split_samples", "0", "≥ 1", "3"),
    ("densify.split_scale_divisor", "0", "> 0", "2"),
    ("densify.opacity_reset_interval", "-1", "u32", "0"),
    ("densify.opacity_reset_value", "0", "in (0, 1)", "0.05"),
    ("random_points", "0", "≥ 1", "500"),
    ("log_every", "-1", "u32", "0"),
    ("progress_every", "-1", "u32", "10"),
    ("test_every", "-1", "u32", "100"),
    ("checkpoint_every", "-1", "u32", "0"),
    ("checkpoint_keep", "-1", "u32", "0"),
    ("depth.weight", "-0.5", "≥ 0", "0.1"),
    ("depth.from_step", "20000", "in [0, 10000]", "500"),
    ("depth.alpha_min", "1", "in [0, 1)", "0.1"),
    ("depth.dpt_size", "16", "in [32, 4096]", "512"),
    ("drop.rate", "1", "in [0, 1)", "0.2"),
    ("drop.ramp_until", "0", "in [1, 10000]", "2000"),
    ("opacity_decay.factor", "0", "in (0, 1]", "0.9"),
    ("param_reg.opacity", "-0.1", "≥ 0", "0.01"),
    ("param_reg.scale", "-1", "≥ 0", "0.01"),
    ("binocular.weight", "-1", "≥ 0", "0.5"),
    ("binocular.max_shift", "0", "> 0", "0.1"),
    ("binocular.from_step", "10001", "in [0, 10000]", "2000"),
    ("binocular.alpha_min", "-0.1", "in [0, 1)", "0.3"),
    ("gsd.from_step", "-1", "u32", "2000"),
    ("gsd.every", "0", "> 0", "2"),
    ("gsd.long_side", "2", "in [4, 4096]", "256"),
    ("gsd.depth_weight", "-1", "≥ 0", "0.1"),
    ("gsd.alpha_min", "1", "in [0, 1)", "0.3"),
    ("gsd.preview_every", "-1", "u32", "0"),
    ("gsd.frames", "1", "≥ 2", "8"),
    ("gsd.second_frame", "1", "≥ 2", "4"),
    ("gsd.update.weight", "-1", "≥ 0", "0.5"),
    ("gsd.oracle.noise", "-1", "≥ 0", "0.5"),
    ("gsd.update.tau", "0", "> 0", "20"),
    ("gsd.update.inversion_steps", "0", "> 0", "2"),
    ("gsd.update.t_min", "1000", "in [0, 999]", "100"),
    ("gsd.update.t_max", "1000", "in [0, 999]", "600"),
    ("gsd.update.rho", "-1", "≥ 0", "0.5"),
    ("gsd.update.eta_semantic", "-1", "≥ 0", "2"),
    ("gsd.update.eta_depth", "-1", "≥ 0", "2"),
    ("gsd.video.min_guidance_scale", "-1", "≥ 0", "1"),
    ("gsd.video.max_guidance_scale", "-1", "≥ 0", "2"),
    ("gsd.video.fps", "0", "> 0", "6"),
    ("gsd.video.motion_bucket_id", "-1", "u32", "100"),
    ("gsd.video.noise_aug_strength", "-1", "≥ 0", "0.1"),
    ("gsd.video.encode_chunk", "0", "> 0", "2"),
    ("gsd.video.decode_chunk", "0", "> 0", "7"),
];

/// Optional numeric settings (null by default, so invisible to the walk below).
const OPTIONAL_NUMERIC: [&str; 5] = [
    "resolution",
    "densify.until",
    "drop.ramp_until",
    "gsd.frames",
    "gsd.second_frame",
];

fn numeric_keys(v: &serde_json::Value, prefix: &str, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Object(o) => {
            for (k, x) in o {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                numeric_keys(x, &key, out);
            }
        }
        serde_json::Value::Number(_) => out.push(prefix.to_string()),
        serde_json::Value::Array(a) if a.iter().all(|x| x.is_number()) => {
            out.push(prefix.to_string())
        }
        _ => {}
    }
}

#[test]
fn every_numeric_setting_is_range_checked() {
    let mut keys = Vec::new();
    numeric_keys(
        &serde_json::to_value(TrainConfig::default()).unwrap(),
        "",
        &mut keys,
    );
    keys.extend(OPTIONAL_NUMERIC.iter().map(|k| k.to_string()));
    keys.sort();
    keys.dedup();
    let mut table: Vec<String> = RANGES.iter().map(|r| r.0.to_string()).collect();
    table.sort();
    assert_eq!(
        keys, table,
        "every numeric config key needs a row in RANGES"
    );

    let base = TrainConfig::preset("llff").unwrap(); // iters 10000
    for &(key, bad, range, good) in RANGES {
        let mut c = base.clone();
        // refused by the type (a negative count) or by the range check, before anything runs
        let e = match c.set(&format!("{key}={bad}")) {
            Err(e) => format!("{e:#}"),
            Ok(()) => format!("{:#}", c.validate().unwrap_err()),
        };
        let shown = if key == "background" {
            "background[1] = 2"
        } else {
            key
        };
        assert!(e.contains(shown), "{key}={bad}: {e}");
        if key != "background" {
            assert!(e.contains(bad), "{key}={bad}: value missing: {e}");
        }
        assert!(
            e.contains(range),
            "{key}={bad}: range {range:?} missing: {e}"
        );
        let mut c = base.clone();
        c.set(&format!("{key}={good}")).unwrap();
        c.validate()
            .unwrap_or_else(|e| panic!("{key}={good} should be accepted: {e:#}"));
    }
    // non-finite values never get through
    let mut c = base.clone();
    c.lr.sh_dc = f32::INFINITY;
    c.densify.grad_threshold = f32::NAN;
    let e = format!("{:#}", c.validate().unwrap_err());
    assert!(
        e.contains("lr.sh_dc = inf") && e.contains("densify.grad_threshold = NaN"),
        "{e}"
    );
    // the position lr decays log-linearly between two positive rates (or stays 0)
    let mut c = base.clone();
    c.set("lr.means_final=0").unwrap();
    let e = format!("{:#}", c.validate().unwrap_err());
    assert!(
        e.contains("lr.means_final = 0") && e.contains("both > 0 or both 0"),
        "{e}"
    );
    c.set("lr.means_init=0").unwrap();
    c.validate().unwrap();
}

#[test]
fn cli_settings_are_checked_against_iters_before_anything_runs() {
    // the issue's example: a negative threshold would densify every Gaussian
    let a = train_args(&["--config", "llff", "--set", "densify.grad_threshold=-1"]);
    let e = format!("{:#}", gsd::cli::commands_train_config(&a).unwrap_err());
    assert!(
        e.contains("densify.grad_threshold = -1 is out of range: must be ≥ 0"),
        "{e}"
    );
    // a step past the end of a shortened schedule
    let a = train_args(&[
        "--config",
        "llff",
        "--set",
        "densify.until=3000",
        "--iters",
        "2000",
    ]);
    let e = format!("{:#}", gsd::cli::commands_train_config(&a).unwrap_err());
    assert!(
        e.contains("densify.until = 3000") && e.contains("[0, 2000]"),
        "{e}"
    );
    // a config file's bad value is named with the file
    let p = tmp("bad_range.json");
    std::fs::write(&p, r#"{"drop": {"rate": 1.5}}"#).unwrap();
    let a = train_args(&["--config", p.to_str().unwrap()]);
    let e = format!("{:#}", gsd::cli::commands_train_config(&a).unwrap_err());
    assert!(
        e.contains("bad_range.json") && e.contains("drop.rate = 1.5"),
        "{e}"
    );
    // every preset, as shipped, checkpoints at a bounded cadence
    for (name, _) in PRESETS {
        let c = TrainConfig::preset(name).unwrap();
        assert_eq!((c.checkpoint_every, c.checkpoint_keep), (1000, 2), "{name}");
    }
}

#[test]
fn a_missing_absolute_scene_path_is_named_once() {
    let missing = std::env::temp_dir().join("gsd_no_such_scene_dir");
    let m = missing.to_str().unwrap();
    let e = format!("{:#}", gsd::scene::resolve_scene_dir(m).unwrap_err());
    assert_eq!(e.matches(m).count(), 1, "{e}");
    assert!(e.contains("no such folder"), "{e}");
    // a bare name still lists where it was looked for
    let e = format!(
        "{:#}",
        gsd::scene::resolve_scene_dir_in("fernz", std::path::Path::new("/data")).unwrap_err()
    );
    assert!(
        e.contains("/data/llff/fernz") && e.contains("GSD_DATA"),
        "{e}"
    );
}

#[test]
fn fnv1a64_matches_the_published_test_vectors() {
    let h = |s: &str| checkpoint::fnv1a64(checkpoint::FNV1A64_INIT, s.as_bytes());
    assert_eq!(h(""), 0xcbf2_9ce4_8422_2325);
    assert_eq!(h("a"), 0xaf63_dc4c_8601_ec8c);
    assert_eq!(h("foobar"), 0x8594_4171_f739_67e8);
}

/// The byte offset of the tensor data section of a safetensors file.
fn data_start(bytes: &[u8]) -> usize {
    8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize
}

#[test]
fn damaged_checkpoints_fail_their_checksum_and_name_the_file() {
    let bytes = checkpoint::to_bytes(&sample()).unwrap();
    // one flipped bit in the middle of the tensor data still parses as safetensors
    let mut flipped = bytes.clone();
    let i = data_start(&bytes) + (bytes.len() - data_start(&bytes)) / 2;
    flipped[i] ^= 0x10;
    let p = empty_dir("flipped").join("ckpt_000050.safetensors");
    std::fs::write(&p, &flipped).unwrap();
    let e = format!("{:#}", checkpoint::load(&p).unwrap_err());
    assert!(
        e.contains("ckpt_000050.safetensors") && e.contains("checksum mismatch"),
        "{e}"
    );
    // a changed metadata value of the same length (the header still parses)
    let from = (u64::MAX - 7).to_string();
    let to = (u64::MAX - 8).to_string();
    let at = bytes
        .windows(from.len())
        .position(|w| w == from.as_bytes())
        .unwrap();
    let mut edited = bytes.clone();
    edited[at..at + to.len()].copy_from_slice(to.as_bytes());
    let e = format!("{:#}", checkpoint::from_bytes(&edited).unwrap_err());
    assert!(e.contains("checksum mismatch"), "{e}");
}

#[test]
fn version_1_checkpoints_without_a_checksum_still_load() {
    let bytes = checkpoint::to_bytes(&sample()).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut meta = safetensors::SafeTensors::read_metadata(&bytes)
        .unwrap()
        .1
        .metadata()
        .clone()
        .unwrap();
    meta.remove("checksum");
    meta.insert("format".into(), "gsd-checkpoint-1".into());
    let v1 = safetensors::serialize(st.tensors(), Some(meta)).unwrap();
    let p = empty_dir("v1").join("ckpt_000001.safetensors");
    std::fs::write(&p, &v1).unwrap();
    let back = checkpoint::load(&p).unwrap();
    assert_eq!(back.splats, sample().splats);
    assert_eq!(back.adam.v, sample().adam.v);
}

#[test]
fn checkpoints_with_non_finite_values_are_never_written() {
    let mut c = sample();
    c.adam.m.quats[6] = f32::NAN;
    let p = empty_dir("non_finite").join("ckpt_000077.safetensors");
    let e = format!("{:#}", checkpoint::save(&p, &c).unwrap_err());
    assert!(
        e.contains("adam.m.quats") && e.contains("non-finite") && e.contains("row 1"),
        "{e}"
    );
    assert!(e.contains("ckpt_000077.safetensors"), "{e}");
    assert!(!p.exists());
}

/// A fresh, empty folder for one test.
fn empty_dir(name: &str) -> std::path::PathBuf {
    let d = tmp(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_write_that_fails_part_way_leaves_the_previous_checkpoint_intact() {
    let dir = empty_dir("failing_write");
    let old = checkpoint::checkpoint_path(&dir, 42);
    checkpoint::save(&old, &sample()).unwrap();
    let before = std::fs::read(&old).unwrap();
    // the disk fills up after half the bytes, once into a new file, once over the old one
    let full = |f: &mut std::fs::File, b: &[u8]| {
        use std::io::Write;
        f.write_all(&b[..b.len() / 2])?;
        Err(std::io::Error::new(
            std::io::ErrorKind::StorageFull,
            "no space left on device",
        ))
    };
    for target in [checkpoint::checkpoint_path(&dir, 43), old.clone()] {
        let mut c = sample();
        c.step = 43;
        let e = format!(
            "{:#}",
            checkpoint::save_with(&target, &c, full).unwrap_err()
        );
        assert!(e.contains(&target.display().to_string()), "{e}");
        assert!(e.contains("no space left"), "{e}");
    }
    assert_eq!(
        std::fs::read(&old).unwrap(),
        before,
        "the old checkpoint changed"
    );
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        vec!["ckpt_000042.safetensors"],
        "temporary files left"
    );
    assert_eq!(checkpoint::latest_good(&dir).unwrap().unwrap().1, old);
}

#[test]
fn retention_keeps_the_newest_checkpoints_and_the_final_one() {
    let dir = empty_dir("retention");
    for step in [1000, 2000, 3000, 4000, 10_000, 10_500] {
        let mut c = sample();
        c.step = step;
        checkpoint::save(&checkpoint::checkpoint_path(&dir, step), &c).unwrap();
    }
    checkpoint::prune(&dir, 2, 10_000).unwrap();
    let steps: Vec<u32> = checkpoint::list(&dir)
        .unwrap()
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    // the final checkpoint and anything past it (a lengthened schedule's) are never pruned
    assert_eq!(steps, vec![10_500, 10_000, 4000, 3000]);
    checkpoint::prune(&dir, 0, 10_000).unwrap();
    assert_eq!(checkpoint::list(&dir).unwrap().len(), 4, "0 keeps all");
}

#[test]
fn resume_skips_a_truncated_newest_checkpoint() {
    let dir = empty_dir("truncated_newest");
    for step in [10, 20] {
        let mut c = sample();
        c.step = step;
        checkpoint::save(&checkpoint::checkpoint_path(&dir, step), &c).unwrap();
    }
    let newest = checkpoint::checkpoint_path(&dir, 20);
    let bytes = std::fs::read(&newest).unwrap();
    std::fs::write(&newest, &bytes[..bytes.len() - 100]).unwrap();
    let (c, p) = checkpoint::latest_good(&dir).unwrap().unwrap();
    assert_eq!((c.step, p), (10, checkpoint::checkpoint_path(&dir, 10)));
    // nothing usable: the error names every file
    let first = checkpoint::checkpoint_path(&dir, 10);
    std::fs::write(&first, b"garbage").unwrap();
    let e = format!("{:#}", checkpoint::latest_good(&dir).unwrap_err());
    assert!(
        e.contains("ckpt_000010") && e.contains("ckpt_000020"),
        "{e}"
    );
    assert!(checkpoint::latest_good(&empty_dir("none"))
        .unwrap()
        .is_none());
}
