//! Diffusers pipeline folders (src/nets/hub.rs): by path and by Hub id in a temp cache laid
//! out as huggingface_hub writes it (blobs, symlinked snapshot files, refs/main); component
//! folders with fp32, fp16 and sharded weights; f16 files staying f16 on the device; every
//! missing piece an error naming its path.

mod common;

use common::nets::*;
use common::{ctx, rel_err};
use gsd::nets::hub::{ModelDir, PipelineDir, WeightsFile};
use gsd::nets::weights::{Loader, Weights};
use gsd::nn::DType;
use std::path::{Path, PathBuf};

const INDEX: &str = r#"{"_class_name": "StableVideoDiffusionPipeline", "_diffusers_version": "0.24.0",
  "feature_extractor": ["transformers", "CLIPImageProcessor"],
  "image_encoder": ["transformers", "CLIPVisionModelWithProjection"],
  "scheduler": ["diffusers", "EulerDiscreteScheduler"],
  "unet": ["diffusers", "UNetSpatioTemporalConditionModel"],
  "vae": ["diffusers", "AutoencoderKLTemporalDecoder"]}"#;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_nets_hub_{}_{name}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// safetensors bytes of `tensors` (key, shape, values) stored as f16 or f32.
fn st_bytes(tensors: &[(&str, Vec<usize>, Vec<f32>)], f16: bool) -> Vec<u8> {
    let data: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, s, v)| {
            let b: Vec<u8> = if f16 {
                v.iter()
                    .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
                    .collect()
            } else {
                v.iter().flat_map(|x| x.to_le_bytes()).collect()
            };
            (k.to_string(), b, s.clone())
        })
        .collect();
    let dtype = if f16 {
        safetensors::Dtype::F16
    } else {
        safetensors::Dtype::F32
    };
    let views: Vec<(String, safetensors::tensor::TensorView)> = data
        .iter()
        .map(|(k, b, s)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(dtype, s.clone(), b).unwrap(),
            )
        })
        .collect();
    safetensors::tensor::serialize(views, None).unwrap()
}

fn tensors(prefix: &str) -> Vec<(&'static str, Vec<usize>, Vec<f32>)> {
    let w = splitmix_uniform(&format!("{prefix}.w"), 12, 1.0);
    let b = splitmix_uniform(&format!("{prefix}.b"), 4, 1.0);
    vec![("proj.weight", vec![4, 3], w), ("proj.bias", vec![4], b)]
}

/// Writes `bytes` as huggingface_hub does: the content in blobs/<name>, the snapshot path a
/// relative symlink to it.
fn put(repo: &Path, snap: &Path, rel: &str, bytes: &[u8]) {
    let blob_name = format!("{:016x}", fnv1a64(&format!("{rel}{}", bytes.len())));
    let blob = repo.join("blobs").join(&blob_name);
    std::fs::create_dir_all(blob.parent().unwrap()).unwrap();
    std::fs::write(&blob, bytes).unwrap();
    let link = snap.join(rel);
    std::fs::create_dir_all(link.parent().unwrap()).unwrap();
    let depth = rel.matches('/').count() + 2; // snapshots/REV/[dirs/]file → repo
    let up = "../".repeat(depth);
    std::os::unix::fs::symlink(format!("{up}blobs/{blob_name}"), &link).unwrap();
}

/// A cached SVD pipeline snapshot: unet fp16 only, vae fp32 + fp16, image_encoder sharded
/// fp16 (transformers' names), scheduler and feature_extractor configs.
fn cached_pipeline(cache: &Path, id: &str, rev: &str) -> PathBuf {
    let repo = cache.join(format!("models--{}", id.replace('/', "--")));
    let snap = repo.join("snapshots").join(rev);
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), rev).unwrap();
    put(&repo, &snap, "model_index.json", INDEX.as_bytes());
    for c in ["unet", "vae", "image_encoder"] {
        put(&repo, &snap, &format!("{c}/config.json"), b"{}");
    }
    put(
        &repo,
        &snap,
        "unet/diffusion_pytorch_model.fp16.safetensors",
        &st_bytes(&tensors("unet"), true),
    );
    put(
        &repo,
        &snap,
        "vae/diffusion_pytorch_model.safetensors",
        &st_bytes(&tensors("vae"), false),
    );
    put(
        &repo,
        &snap,
        "vae/diffusion_pytorch_model.fp16.safetensors",
        &st_bytes(&tensors("vae"), true),
    );
    let t = tensors("clip");
    put(
        &repo,
        &snap,
        "image_encoder/model.fp16-00001-of-00002.safetensors",
        &st_bytes(&t[..1], true),
    );
    put(
        &repo,
        &snap,
        "image_encoder/model.fp16-00002-of-00002.safetensors",
        &st_bytes(&t[1..], true),
    );
    let index = r#"{"metadata": {"total_size": 32}, "weight_map": {
        "proj.weight": "model.fp16-00001-of-00002.safetensors",
        "proj.bias": "model.fp16-00002-of-00002.safetensors"}}"#;
    put(
        &repo,
        &snap,
        "image_encoder/model.safetensors.index.fp16.json",
        index.as_bytes(),
    );
    put(
        &repo,
        &snap,
        "scheduler/scheduler_config.json",
        br#"{"_class_name": "EulerDiscreteScheduler", "use_karras_sigmas": true}"#,
    );
    put(
        &repo,
        &snap,
        "feature_extractor/preprocessor_config.json",
        b"{}",
    );
    snap
}

fn same_values(w: &Weights, prefix: &str) {
    for (k, _, v) in tensors(prefix) {
        let got = &w
            .get(k)
            .unwrap_or_else(|| panic!("{}: no {k}", w.source))
            .data;
        // f16 storage rounds to ~5e-4 relative
        let e = rel_err(got, &v);
        assert!(e < 1e-3, "{k}: rel err {e:.2e}");
    }
}

#[test]
fn cached_pipeline_resolves_with_every_weights_layout() {
    let cache = tmp("cache");
    let id = "stabilityai/stable-video-diffusion-img2vid";
    // an older snapshot that refs/main does not name is ignored
    cached_pipeline(&cache, id, "0ld");
    let snap = cached_pipeline(&cache, id, "abc123");
    let p = PipelineDir::resolve_in(id, Some(&cache)).unwrap();
    assert_eq!(p.dir, snap);
    assert_eq!(p.class_name, "StableVideoDiffusionPipeline");
    assert_eq!(p.class_of("vae"), Some("AutoencoderKLTemporalDecoder"));
    // by path too
    let by_path = PipelineDir::resolve_in(snap.to_str().unwrap(), None).unwrap();
    assert_eq!(by_path.components, p.components);

    let unet = p.component("unet").unwrap();
    assert_eq!(
        unet.weights_file(false).unwrap(),
        WeightsFile::Single(snap.join("unet/diffusion_pytorch_model.fp16.safetensors"))
    );
    let w = unet.weights().unwrap();
    assert!(w.f16, "an fp16 file keeps f16");
    same_values(&w, "unet");

    let vae = p.component("vae").unwrap();
    let w = vae.weights().unwrap();
    assert!(!w.f16, "fp32 preferred when both exist");
    assert_eq!(w.dtypes().keys().collect::<Vec<_>>(), ["F32"]);
    let w16 = vae.weights_with(true).unwrap();
    assert!(w16.f16);
    assert_eq!(w16.dtypes().keys().collect::<Vec<_>>(), ["F16"]);
    same_values(&w16, "vae");

    let clip = p.component("image_encoder").unwrap();
    assert!(matches!(
        clip.weights_file(false).unwrap(),
        WeightsFile::Index(_)
    ));
    // the headers alone, across the shards
    let h = clip.weights_file(false).unwrap().header().unwrap();
    assert_eq!(h.len(), 2);
    assert_eq!(h["proj.weight"].shape, [4, 3]);
    assert_eq!(h["proj.bias"].dtype, "F16");
    assert!(h["proj.bias"]
        .file
        .ends_with("model.fp16-00002-of-00002.safetensors"));
    let w = clip.weights().unwrap();
    assert!(w.f16);
    assert_eq!(w.tensors.len(), 2);
    same_values(&w, "clip");

    let sched = p
        .component_file("scheduler", "scheduler_config.json")
        .unwrap();
    assert!(sched.is_file());
    // a component folder resolves as a model folder by itself, by path
    let d = ModelDir::resolve_in(snap.join("vae").to_str().unwrap(), None).unwrap();
    assert_eq!(d.weights().unwrap().tensors.len(), 2);
    // the pipeline folder itself is not a single model: the message says what it is
    let err = ModelDir::resolve_in(snap.to_str().unwrap(), None).unwrap_err();
    assert!(format!("{err:#}").contains("pipeline"), "{err:#}");
    std::fs::remove_dir_all(&cache).ok();
}

#[test]
fn f16_files_stay_f16_on_the_device() {
    let cache = tmp("f16");
    let id = "stabilityai/stable-video-diffusion-img2vid-xt";
    cached_pipeline(&cache, id, "r1");
    let p = PipelineDir::resolve_in(id, Some(&cache)).unwrap();
    let ctx = ctx();
    for (comp, f16) in [("unet", true), ("vae", false), ("image_encoder", true)] {
        let w = p.component(comp).unwrap().weights().unwrap();
        let loader = Loader::new(&ctx, &w);
        let m = loader.tensor("proj.weight", &[4, 3]).unwrap();
        let b = loader.tensor("proj.bias", &[4]).unwrap();
        loader.finish(comp, &[]).unwrap();
        let want = if f16 && ctx.f16_weights() {
            DType::F16
        } else {
            DType::F32
        };
        assert_eq!(m.dtype(), want, "{comp} matrix");
        assert_eq!(b.dtype(), DType::F32, "{comp} bias stays f32");
        // the values are the stored ones, exactly (f16 → f32 → f16 is lossless)
        let stored = &w.get("proj.weight").unwrap().data;
        assert_eq!(&ctx.to_vec(&ctx.f32_of(&m).unwrap()), stored);
    }
    std::fs::remove_dir_all(&cache).ok();
}

#[test]
fn missing_pieces_are_errors_naming_the_path() {
    let cache = tmp("missing");
    let id = "stabilityai/stable-video-diffusion-img2vid";
    let snap = cached_pipeline(&cache, id, "m1");
    let msg = |e: anyhow::Error| format!("{e:#}");

    let e = msg(PipelineDir::resolve_in("stabilityai/other", Some(&cache)).unwrap_err());
    assert!(
        e.contains("models--stabilityai--other") && e.contains("never downloads"),
        "{e}"
    );
    let e = msg(PipelineDir::resolve_in(id, None).unwrap_err());
    assert!(e.contains("HF_HOME"), "{e}");
    let e = msg(PipelineDir::resolve_in(snap.join("vae").to_str().unwrap(), None).unwrap_err());
    assert!(e.contains("model_index.json"), "{e}");

    let p = PipelineDir::open(&snap).unwrap();
    let e = msg(p.component("controlnet").unwrap_err());
    assert!(
        e.contains("controlnet") && e.contains("model_index.json"),
        "{e}"
    );
    let e = msg(p.component_file("scheduler", "nope.json").unwrap_err());
    assert!(e.contains("scheduler/nope.json"), "{e}");

    // a listed component whose folder is gone
    std::fs::remove_dir_all(snap.join("unet")).unwrap();
    let e = msg(p.component("unet").unwrap_err());
    assert!(e.contains(&snap.join("unet").display().to_string()), "{e}");

    // a component folder without weights
    std::fs::remove_file(snap.join("vae/diffusion_pytorch_model.safetensors")).unwrap();
    std::fs::remove_file(snap.join("vae/diffusion_pytorch_model.fp16.safetensors")).unwrap();
    let e = msg(p.component("vae").unwrap().weights().unwrap_err());
    assert!(
        e.contains(&snap.join("vae").display().to_string()) && e.contains("no weights"),
        "{e}"
    );

    // a shard the index names is missing
    std::fs::remove_file(snap.join("image_encoder/model.fp16-00002-of-00002.safetensors")).unwrap();
    let e = msg(p.component("image_encoder").unwrap().weights().unwrap_err());
    assert!(e.contains("model.fp16-00002-of-00002.safetensors"), "{e}");

    // a bad model_index.json names the file
    std::fs::remove_file(snap.join("model_index.json")).unwrap();
    std::fs::write(snap.join("model_index.json"), r#"{"unet": "diffusers"}"#).unwrap();
    let e = msg(PipelineDir::open(&snap).unwrap_err());
    assert!(e.contains("model_index.json") && e.contains("unet"), "{e}");
    std::fs::remove_dir_all(&cache).ok();
}
