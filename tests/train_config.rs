//! Config presets, overrides and errors; checkpoint serialisation and corruption (no GPU).

use gsd::splat::Splats;
use gsd::train::adam::AdamState;
use gsd::train::checkpoint::{self, Checkpoint, RunInfo};
use gsd::train::config::{TrainConfig, PRESETS};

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
        assert_eq!(c.dataset, name);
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
