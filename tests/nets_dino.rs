//! DINO (HF ViTModel) and DINOv2 (HF Dinov2Model) against the PyTorch fixtures: forward
//! ‖ours − ref‖/‖ref‖ ≤ 1e-4 on `last_hidden_state` (embeddings and the first layer's output
//! checked too, to locate a mismatch), the position table actually added, and the input
//! gradient of Σ output·proj within 1e-3. Plus the loader's error reporting and the Hub
//! cache lookup.

mod common;

use common::nets::*;
use common::{ctx, rel_err};
use gsd::nets::layers::ViTOutput;
use gsd::nets::{Dinov2Model, ModelDir, ViTModel, Weights};
use gsd::nn::{Ctx, Tensor};

const FWD: f64 = 1e-4;
const BWD: f64 = 1e-3;

fn parity(
    ctx: &Ctx,
    case: &str,
    table: &dyn Fn(usize, usize) -> Vec<f32>,
    fwd: &dyn Fn(&Tensor) -> ViTOutput,
) {
    let io = Io::load(case);
    let x = io.upload(ctx, "input").with_grad();
    let (h, w) = (x.shape()[2], x.shape()[3]);
    let pos = table(h, w);
    let e_pos = rel_err(&pos, &io.host("pos_embed").data);
    eprintln!("{case} pos_embed: rel err {e_pos:.2e}");
    assert!(e_pos <= 1e-6, "{case}: position table rel err {e_pos:.2e}");
    let out = fwd(&x);
    let e_emb = compare(
        ctx,
        &format!("{case} embeddings"),
        &out.embeddings,
        io.host("embeddings"),
    );
    let e_h1 = compare(
        ctx,
        &format!("{case} hidden_1"),
        &out.hidden_states[0],
        io.host("hidden_1"),
    );
    let e_out = compare(
        ctx,
        &format!("{case} output"),
        &out.last_hidden_state,
        io.host("output"),
    );
    assert!(
        e_emb <= FWD && e_h1 <= FWD,
        "{case}: intermediates off ({e_emb:.2e}, {e_h1:.2e})"
    );
    assert!(
        e_out <= FWD,
        "{case}: output rel err {e_out:.2e} > {FWD:.0e}"
    );
    let proj = io.upload(ctx, "proj");
    let grads = ctx
        .backward_with(&[(&out.last_hidden_state, &proj)])
        .unwrap();
    let g = grads.get(&x).expect("input gradient");
    let e_g = compare(ctx, &format!("{case} grad_input"), g, io.host("grad_input"));
    assert!(
        e_g <= BWD,
        "{case}: input gradient rel err {e_g:.2e} > {BWD:.0e}"
    );
}

#[test]
fn dino_matches_pytorch() {
    let ctx = ctx();
    let model = ViTModel::from_pretrained(&ctx, nn_fixture("dino").to_str().unwrap()).unwrap();
    for case in ["dino/io_32x32.safetensors", "dino/io_40x48.safetensors"] {
        parity(
            &ctx,
            case,
            &|h, w| model.embeddings.position_table(h, w),
            &|x| model.forward_all(&ctx, x).unwrap(),
        );
    }
}

#[test]
fn dinov2_matches_pytorch() {
    let ctx = ctx();
    let model = Dinov2Model::from_pretrained(&ctx, nn_fixture("dinov2").to_str().unwrap()).unwrap();
    for case in ["dinov2/io_42x42.safetensors", "dinov2/io_56x70.safetensors"] {
        parity(
            &ctx,
            case,
            &|h, w| model.embeddings.position_table(h, w),
            &|x| model.forward_all(&ctx, x).unwrap(),
        );
    }
}

#[test]
fn vit_prefix_is_stripped() {
    let ctx = ctx();
    let dir = ModelDir::resolve(nn_fixture("dino").to_str().unwrap()).unwrap();
    let w = dir.weights().unwrap();
    let mut prefixed = Weights::new("prefixed");
    for (k, t) in &w.tensors {
        prefixed
            .insert(&format!("vit.{k}"), &t.shape, t.data.clone())
            .unwrap();
    }
    prefixed
        .insert("classifier.weight", &[2, 32], vec![0.0; 64])
        .unwrap();
    let cfg =
        gsd::nets::hub::read_config(&dir.config_path(), gsd::nets::ViTConfig::from_json).unwrap();
    assert!(ViTModel::new(&ctx, &cfg, &prefixed).is_ok());
}

#[test]
fn bad_weights_list_every_problem() {
    let ctx = ctx();
    let dir = ModelDir::resolve(nn_fixture("dinov2").to_str().unwrap()).unwrap();
    let mut w = dir.weights().unwrap();
    w.tensors.remove("encoder.layer.1.mlp.fc2.bias");
    w.tensors.remove("layernorm.weight");
    w.insert("encoder.layer.0.norm1.weight", &[31], vec![0.0; 31])
        .unwrap();
    w.insert("encoder.layer.7.extra", &[1], vec![0.0]).unwrap();
    let cfg = gsd::nets::hub::read_config(&dir.config_path(), gsd::nets::Dinov2Config::from_json)
        .unwrap();
    let err = Dinov2Model::new(&ctx, &cfg, &w).err().expect("must fail");
    let msg = format!("{err:#}");
    eprintln!("{msg}");
    for part in [
        "missing (2)",
        "encoder.layer.1.mlp.fc2.bias",
        "layernorm.weight",
        "unexpected (1): encoder.layer.7.extra",
        "mis-shaped (1): encoder.layer.0.norm1.weight (file [31], expected [32])",
    ] {
        assert!(msg.contains(part), "{part:?} not in {msg}");
    }
}

#[test]
fn bad_config_names_the_file() {
    let tmp = std::env::temp_dir().join(format!("gsd_nets_cfg_{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    std::fs::write(
        tmp.join("config.json"),
        r#"{"hidden_size": 30, "num_attention_heads": 4}"#,
    )
    .unwrap();
    let ctx = ctx();
    let err = ViTModel::from_pretrained(&ctx, tmp.to_str().unwrap())
        .err()
        .expect("must fail");
    let msg = format!("{err:#}");
    assert!(
        msg.contains("config.json") && msg.contains("multiple"),
        "{msg}"
    );
    std::fs::write(tmp.join("config.json"), "{}").unwrap();
    let err = ViTModel::from_pretrained(&ctx, tmp.to_str().unwrap())
        .err()
        .expect("must fail");
    assert!(
        format!("{err:#}").contains("no model.safetensors"),
        "{err:#}"
    );
    std::fs::remove_dir_all(&tmp).ok();
}

#[test]
fn hub_cache_layout_resolves() {
    let cache = std::env::temp_dir().join(format!("gsd_hub_{}", std::process::id()));
    let repo = cache.join("models--facebook--dino-tiny");
    for rev in ["aaa", "bbb"] {
        let d = repo.join("snapshots").join(rev);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("config.json"), "{}").unwrap();
    }
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), "aaa\n").unwrap();
    let d = ModelDir::resolve_in("facebook/dino-tiny", Some(&cache)).unwrap();
    assert!(d.dir.ends_with("snapshots/aaa"), "{}", d.dir.display());
    let err = ModelDir::resolve_in("facebook/other", Some(&cache)).unwrap_err();
    assert!(format!("{err}").contains("never downloads"), "{err}");
    std::fs::remove_dir_all(&cache).ok();
}

/// f16 weight storage (`Weights::with_f16`): matrices are uploaded as f16 where the adapter
/// has SHADER_F16, norms and biases stay f32, and the output stays within f16 rounding.
#[test]
fn dino_with_f16_weights_stays_close() {
    let ctx = ctx();
    let dir = ModelDir::resolve(nn_fixture("dino").to_str().unwrap()).unwrap();
    let config =
        gsd::nets::hub::read_config(&dir.config_path(), gsd::nets::ViTConfig::from_json).unwrap();
    let model = ViTModel::new(&ctx, &config, &dir.weights().unwrap().with_f16(true)).unwrap();
    let want = if ctx.f16_weights() {
        gsd::nn::DType::F16
    } else {
        eprintln!("adapter without SHADER_F16: f16 weights fall back to f32");
        gsd::nn::DType::F32
    };
    assert_eq!(model.layers[0].fc1.weight.dtype(), want);
    assert_eq!(model.layernorm.weight.dtype(), gsd::nn::DType::F32);
    let io = Io::load("dino/io_32x32.safetensors");
    let x = io.upload(&ctx, "input").with_grad();
    let out = model.forward(&ctx, &x).unwrap();
    let e = compare(&ctx, "dino f16 output", &out, io.host("output"));
    assert!(e <= 3e-3, "f16 weights: output rel err {e:.2e}");
    let proj = io.upload(&ctx, "proj");
    let grads = ctx.backward_with(&[(&out, &proj)]).unwrap();
    let e_g = compare(
        &ctx,
        "dino f16 grad_input",
        grads.get(&x).unwrap(),
        io.host("grad_input"),
    );
    assert!(e_g <= 1e-2, "f16 weights: input gradient rel err {e_g:.2e}");
}

/// `Weights::random` builds a network of any config without files: every key the model
/// asks for is drawn (nothing reported missing), deterministically per seed, and scaled so the
/// output is neither vanishing nor exploding.
#[test]
fn random_weights_build_any_config() {
    let ctx = ctx();
    let dir = ModelDir::resolve(nn_fixture("dino").to_str().unwrap()).unwrap();
    let config =
        gsd::nets::hub::read_config(&dir.config_path(), gsd::nets::ViTConfig::from_json).unwrap();
    let x = Io::load("dino/io_32x32.safetensors").upload(&ctx, "input");
    let run = |seed| {
        let m = ViTModel::new(&ctx, &config, &Weights::random(seed)).unwrap();
        ctx.to_vec(&m.forward(&ctx, &x).unwrap())
    };
    let (a, b, c) = (run(3), run(3), run(4));
    assert_eq!(a, b, "same seed, same weights");
    assert_ne!(a, c, "another seed, other weights");
    let rms = (a.iter().map(|v| (v * v) as f64).sum::<f64>() / a.len() as f64).sqrt();
    assert!(
        a.iter().all(|v| v.is_finite()) && (0.1..10.0).contains(&rms),
        "rms {rms}"
    );
    // the real ViT-S/16 config parses
    let real = gsd::nets::ViTConfig::from_json(gsd::nets::presets::DINO_VITS16).unwrap();
    assert_eq!((real.hidden_size, real.num_hidden_layers), (384, 12));
}

/// A shapes-only build requests exactly the fixture checkpoint's keys and shapes (the
/// mechanism the full-size SVD key-set tests use).
#[test]
fn shapes_only_build_requests_the_checkpoint_keys() {
    let ctx = ctx();
    let dir = ModelDir::resolve(nn_fixture("dino").to_str().unwrap()).unwrap();
    let cfg =
        gsd::nets::hub::read_config(&dir.config_path(), gsd::nets::ViTConfig::from_json).unwrap();
    let weights = Weights::shapes_only();
    ViTModel::new(&ctx, &cfg, &weights).unwrap();
    let got: std::collections::BTreeMap<String, Vec<usize>> =
        weights.requested().into_iter().collect();
    let stored = dir.weights().unwrap();
    let want: std::collections::BTreeMap<String, Vec<usize>> = stored
        .tensors
        .iter()
        .filter(|(k, _)| !k.starts_with("pooler."))
        .map(|(k, t)| (k.clone(), t.shape.clone()))
        .collect();
    assert!(!want.is_empty());
    assert_eq!(got, want);
}
