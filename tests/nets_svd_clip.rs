//! SVD's image encoder (CLIPVisionModelWithProjection, src/nets/clip_vision.rs) against
//! transformers (tests/fixtures/svd/clip, scripts/make_svd_fixtures_clip.py): image_embeds
//! within 1e-4 and the pixel gradient of Σ output·proj within 1e-3, with f32 weights and with
//! the fp16 file (kept f16 on the device; torch ran those weights upcast); SVD's preprocessing
//! against the pipeline's; the full-size key set against the published checkpoint's list.

mod common;

use common::ctx;
use common::nets::*;
use gsd::nets::clip_vision::{
    svd_clip_pixels, ClipImageProcessorConfig, ClipVisionConfig, ClipVisionModel,
};
use gsd::nets::hub::ModelDir;
use gsd::nets::weights::Weights;
use gsd::nn::{Ctx, DType};
use std::collections::BTreeMap;
use std::path::PathBuf;

const FWD: f64 = 1e-4;
const BWD: f64 = 1e-3;

fn dir() -> PathBuf {
    common::fixture("svd/clip")
}

fn io(name: &str) -> Io {
    Io(Weights::from_file(&dir().join(name)).unwrap())
}

fn parity(ctx: &Ctx, model: &ClipVisionModel, case: &str) {
    let io = io(case);
    let x = io.upload(ctx, "input").with_grad();
    let out = model.forward_all(ctx, &x).unwrap();
    let e_emb = compare(
        ctx,
        &format!("{case} embeddings"),
        &out.embeddings,
        io.host("embeddings"),
    );
    let e_h = compare(
        ctx,
        &format!("{case} last_hidden_state"),
        &out.last_hidden_state,
        io.host("last_hidden_state"),
    );
    let e = compare(
        ctx,
        &format!("{case} image_embeds"),
        &out.image_embeds,
        io.host("output"),
    );
    assert!(
        e_emb <= FWD && e_h <= FWD,
        "{case}: intermediates off ({e_emb:.2e}, {e_h:.2e})"
    );
    assert!(e <= FWD, "{case}: image_embeds rel err {e:.2e} > {FWD:.0e}");
    let proj = io.upload(ctx, "proj");
    let grads = ctx.backward_with(&[(&out.image_embeds, &proj)]).unwrap();
    let g = grads.get(&x).expect("pixel gradient");
    let e_g = compare(ctx, &format!("{case} grad_input"), g, io.host("grad_input"));
    assert!(
        e_g <= BWD,
        "{case}: pixel gradient rel err {e_g:.2e} > {BWD:.0e}"
    );
}

#[test]
fn clip_vision_matches_transformers_with_f32_weights() {
    let ctx = ctx();
    let d = ModelDir::resolve(dir().to_str().unwrap()).unwrap();
    let model = ClipVisionModel::from_dir(&ctx, &d, false).unwrap();
    assert_eq!(model.visual_projection.weight.dtype(), DType::F32);
    parity(&ctx, &model, "io_f32.safetensors");
}

#[test]
fn clip_vision_matches_transformers_with_f16_weights() {
    let ctx = ctx();
    let d = ModelDir::resolve(dir().to_str().unwrap()).unwrap();
    assert!(d
        .weights_file(true)
        .unwrap()
        .path()
        .ends_with("model.fp16.safetensors"));
    let model = ClipVisionModel::from_dir(&ctx, &d, true).unwrap();
    if ctx.f16_weights() {
        assert_eq!(model.visual_projection.weight.dtype(), DType::F16);
        assert_eq!(model.layers[0].fc1.weight.dtype(), DType::F16);
    }
    // norms and biases stay f32
    assert_eq!(model.pre_layrnorm.weight.dtype(), DType::F32);
    parity(&ctx, &model, "io_f16.safetensors");
}

#[test]
fn svd_preprocessing_matches_the_pipeline() {
    let ctx = ctx();
    let norm =
        ClipImageProcessorConfig::from_file(&dir().join("preprocessor_config.json")).unwrap();
    let io = io("preprocess.safetensors");
    let image = io.upload(&ctx, "image");
    let px = svd_clip_pixels(&ctx, &image, 32, &norm).unwrap();
    let e = compare(&ctx, "pixels", &px, io.host("pixels"));
    assert!(e <= 1e-5, "preprocessing rel err {e:.2e}");
    let model = ClipVisionModel::from_pretrained(&ctx, dir().to_str().unwrap()).unwrap();
    let emb = model.forward(&ctx, &px).unwrap();
    let e = compare(&ctx, "image_embeds of the picture", &emb, io.host("output"));
    assert!(e <= FWD, "rel err {e:.2e}");
}

#[test]
fn bad_inputs_and_configs_are_errors() {
    let ctx = ctx();
    let model = ClipVisionModel::from_pretrained(&ctx, dir().to_str().unwrap()).unwrap();
    let x = ctx.zeros(&[1, 3, 40, 32]).unwrap();
    let err = model.forward(&ctx, &x).unwrap_err();
    assert!(format!("{err:#}").contains("[B, 3, 32, 32]"), "{err:#}");
    for (json, what) in [
        (
            r#"{"hidden_size": 65, "num_attention_heads": 4}"#,
            "multiple",
        ),
        (r#"{"image_size": 30, "patch_size": 8}"#, "patch_size"),
        (r#"{"hidden_act": "swiglu"}"#, "hidden_act"),
    ] {
        let err = ClipVisionConfig::from_json(json).unwrap_err();
        assert!(format!("{err:#}").contains(what), "{json}: {err:#}");
    }
    let err = ClipImageProcessorConfig::from_json(r#"{"image_std": [1, 0, 1]}"#).unwrap_err();
    assert!(format!("{err:#}").contains("positive"), "{err:#}");
    // a missing tensor names the key and the file
    let d = ModelDir::resolve(dir().to_str().unwrap()).unwrap();
    let mut w = d.weights().unwrap();
    w.tensors.remove("visual_projection.weight");
    let cfg = gsd::nets::hub::read_config(&d.config_path(), ClipVisionConfig::from_json).unwrap();
    let err = ClipVisionModel::new(&ctx, &cfg, &w).err().unwrap();
    let m = format!("{err:#}");
    assert!(
        m.contains("visual_projection.weight [48, 64]") && m.contains("model.safetensors"),
        "{m}"
    );
}

/// The model built from the published image_encoder config asks for exactly the tensors of
/// the published checkpoint (image_encoder_params.json), with their shapes.
#[test]
fn full_size_key_set_is_the_published_one() {
    let svd = common::reference_root().join("svd");
    let files = ["configs_img2vid_xt.json", "image_encoder_params.json"].map(|f| svd.join(f));
    if !common::present(&[&files[0], &files[1]]) {
        return;
    }
    let read = |f: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(svd.join(f)).unwrap()).unwrap()
    };
    let cfg = read("configs_img2vid_xt.json")["image_encoder/config.json"].to_string();
    let cfg = ClipVisionConfig::from_json(&cfg).unwrap();
    assert_eq!((cfg.hidden_size, cfg.num_hidden_layers), (1280, 32));
    let want: BTreeMap<String, Vec<usize>> =
        serde_json::from_value(read("image_encoder_params.json")).unwrap();
    let ctx = ctx();
    let w = Weights::shapes_only();
    ClipVisionModel::new(&ctx, &cfg, &w).unwrap();
    let asked = w.requested();
    let got: BTreeMap<String, Vec<usize>> = asked.iter().cloned().collect();
    assert_eq!(asked.len(), got.len(), "a key requested twice");
    assert_eq!(got.len(), 520);
    assert_eq!(got, want);
    let params: usize = got.values().map(|s| s.iter().product::<usize>()).sum();
    eprintln!("image encoder: {} tensors, {params} parameters", got.len());
}
