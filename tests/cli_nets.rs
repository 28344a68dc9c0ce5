//! `gsd nets check` and `gsd nets run` on the fixture networks.

mod common;

use common::nets::*;
use common::rel_err;

fn gsd(args: &[&str]) -> anyhow::Result<()> {
    let mut all = vec!["gsd"];
    all.extend(args);
    gsd::cli::run(<gsd::cli::Cli as clap::Parser>::try_parse_from(all)?)
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_cli_nets_{}_{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn check_lists_fixture_networks_and_fails_on_bad_ones() {
    let dir = tmp("check");
    let lp = dir.join("lpips_alex.safetensors");
    lpips_fixture_weights("lpips_alex").save(&lp, None).unwrap();
    let dino = nn_fixture("dino");
    let dinov2 = nn_fixture("dinov2");
    let dpt = nn_fixture("dpt_large");
    let hybrid = nn_fixture("dpt_hybrid");
    gsd(&[
        "nets",
        "check",
        "--weights",
        dino.to_str().unwrap(),
        "--weights",
        dinov2.to_str().unwrap(),
        "--weights",
        dpt.to_str().unwrap(),
        "--weights",
        hybrid.to_str().unwrap(),
        "--weights",
        lp.to_str().unwrap(),
    ])
    .unwrap();
    // heads only, no trunk: reported, not a panic
    let heads = nn_fixture("lpips_alex/model.safetensors");
    let err = gsd(&["nets", "check", "--weights", heads.to_str().unwrap()]).unwrap_err();
    assert!(format!("{err:#}").contains("failed to load"), "{err:#}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn run_dino_and_lpips_reproduce_the_fixtures() {
    let dir = tmp("run");
    let out = dir.join("out.safetensors");
    let input = nn_fixture("dino/io_40x48.safetensors");
    let weights = nn_fixture("dino");
    gsd(&[
        "nets",
        "run",
        "dino",
        "--weights",
        weights.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ])
    .unwrap();
    let got = gsd::nets::Weights::from_file(&out).unwrap();
    let want = Io::load("dino/io_40x48.safetensors");
    let e = rel_err(&got.get("output").unwrap().data, &want.host("output").data);
    assert!(e <= 1e-4, "dino via CLI rel err {e:.2e}");

    for (name, case) in [("dpt_large", "io_48x48"), ("dpt_hybrid", "io_64x64")] {
        let input = nn_fixture(&format!("{name}/{case}.safetensors"));
        gsd(&[
            "nets",
            "run",
            "dpt",
            "--weights",
            nn_fixture(name).to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ])
        .unwrap();
        let got = gsd::nets::Weights::from_file(&out).unwrap();
        let want = Io::load(&format!("{name}/{case}.safetensors"));
        let e = rel_err(&got.get("output").unwrap().data, &want.host("output").data);
        assert!(e <= 1e-4, "{name} via CLI rel err {e:.2e}");
    }

    let lp = dir.join("lpips_vgg.safetensors");
    lpips_fixture_weights("lpips_vgg").save(&lp, None).unwrap();
    let input = nn_fixture("lpips_vgg/io_48x40.safetensors");
    gsd(&[
        "nets",
        "run",
        "lpips",
        "--weights",
        lp.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ])
    .unwrap();
    let got = gsd::nets::Weights::from_file(&out).unwrap();
    let want = Io::load("lpips_vgg/io_48x40.safetensors");
    let e = rel_err(&got.get("output").unwrap().data, &want.host("output").data);
    assert!(e <= 1e-4, "lpips via CLI rel err {e:.2e}");
    // the wrong network for the weights
    let err = gsd(&[
        "nets",
        "run",
        "dinov2",
        "--weights",
        weights.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ])
    .unwrap_err();
    assert!(format!("{err:#}").contains("not dinov2"), "{err:#}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Zero tensors with the keys and shapes of a fixture spec (`weights.json`): `nets check`
/// reads headers only.
fn spec_weights(spec: &std::path::Path) -> gsd::nets::Weights {
    let mut w = gsd::nets::Weights::new("fixture spec");
    for (key, shape, _, _) in spec_entries(spec) {
        let n = shape.iter().product();
        w.insert(&key, &shape, vec![0.0; n]).unwrap();
    }
    w
}

/// A pipeline folder as diffusers saves it, with the CLIP fixture as its image encoder, the
/// tiny UNet and VAE fixture configs with zero weights of their shapes, and the published
/// scheduler / feature-extractor configs.
fn svd_pipeline(dir: &std::path::Path) -> std::path::PathBuf {
    let root = common::fixture("svd");
    let p = dir.join("svd_pipeline");
    std::fs::remove_dir_all(&p).ok();
    for c in [
        "image_encoder",
        "unet",
        "vae",
        "scheduler",
        "feature_extractor",
    ] {
        std::fs::create_dir_all(p.join(c)).unwrap();
    }
    std::fs::write(
        p.join("model_index.json"),
        r#"{"_class_name": "StableVideoDiffusionPipeline",
            "feature_extractor": ["transformers", "CLIPImageProcessor"],
            "image_encoder": ["transformers", "CLIPVisionModelWithProjection"],
            "scheduler": ["diffusers", "EulerDiscreteScheduler"],
            "unet": ["diffusers", "UNetSpatioTemporalConditionModel"],
            "vae": ["diffusers", "AutoencoderKLTemporalDecoder"]}"#,
    )
    .unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(root.join("clip").join(f), p.join("image_encoder").join(f)).unwrap();
    }
    std::fs::copy(
        root.join("schedule/scheduler_config.json"),
        p.join("scheduler/scheduler_config.json"),
    )
    .unwrap();
    std::fs::copy(
        root.join("clip/preprocessor_config.json"),
        p.join("feature_extractor/preprocessor_config.json"),
    )
    .unwrap();
    for (c, spec) in [
        ("unet", "unet/weights.json"),
        ("vae", "vae/vae_weights.json"),
    ] {
        let cfg = std::path::Path::new(spec)
            .parent()
            .unwrap()
            .join("config.json");
        std::fs::copy(root.join(cfg), p.join(c).join("config.json")).unwrap();
        spec_weights(&root.join(spec))
            .save(&p.join(c).join("diffusion_pytorch_model.safetensors"), None)
            .unwrap();
    }
    p
}

#[test]
fn clip_vision_runs_from_its_folder_and_from_a_pipeline() {
    let dir = tmp("clip");
    let out = dir.join("out.safetensors");
    let root = common::fixture("svd");
    let input = root.join("clip/io_f32.safetensors");
    let want = gsd::nets::Weights::from_file(&input).unwrap();
    let pipe = svd_pipeline(&dir);
    for weights in [root.join("clip"), pipe.clone()] {
        gsd(&[
            "nets",
            "run",
            "clip-vision",
            "--weights",
            weights.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ])
        .unwrap();
        let got = gsd::nets::Weights::from_file(&out).unwrap();
        let y = got.get("output").unwrap();
        assert_eq!(y.shape, [2, 48]);
        let e = rel_err(&y.data, &want.get("output").unwrap().data);
        assert!(
            e <= 1e-4,
            "clip-vision via CLI ({}) rel err {e:.2e}",
            weights.display()
        );
    }
    // dino weights are not a CLIP
    let err = gsd(&[
        "nets",
        "run",
        "clip-vision",
        "--weights",
        nn_fixture("dino").to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ])
    .unwrap_err();
    assert!(format!("{err:#}").contains("not clip-vision"), "{err:#}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn check_knows_pipeline_folders() {
    let dir = tmp("check_pipeline");
    let pipe = svd_pipeline(&dir);
    let clip = common::fixture("svd/clip");
    gsd(&[
        "nets",
        "check",
        "--weights",
        pipe.to_str().unwrap(),
        "--weights",
        clip.to_str().unwrap(),
    ])
    .unwrap();
    // an image encoder with a wrong-shaped tensor: the pipeline fails the check, and the
    // header comparison names the file, the key and both shapes
    let f = pipe.join("image_encoder/model.safetensors");
    let mut w = gsd::nets::Weights::from_file(&f).unwrap();
    w.tensors.remove("visual_projection.weight");
    w.insert("visual_projection.weight", &[47, 64], vec![0.0; 47 * 64])
        .unwrap();
    w.save(&f, None).unwrap();
    let err = gsd(&["nets", "check", "--weights", pipe.to_str().unwrap()]).unwrap_err();
    assert!(format!("{err:#}").contains("failed"), "{err:#}");
    let header = gsd::nets::hub::read_header(&f).unwrap();
    let cfg = gsd::nets::hub::read_config(
        &pipe.join("image_encoder/config.json"),
        gsd::nets::ClipVisionConfig::from_json,
    )
    .unwrap();
    let shapes = gsd::nets::Weights::shapes_only();
    gsd::nets::ClipVisionModel::new(&common::ctx(), &cfg, &shapes).unwrap();
    let e = gsd::nets::hub::check_keys(&shapes.requested(), &header, &f, "CLIP")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("visual_projection.weight")
            && e.contains("[47, 64]")
            && e.contains("[48, 64]")
            && e.contains(&f.display().to_string()),
        "{e}"
    );
    // a component folder that model_index.json lists but is gone
    std::fs::remove_dir_all(pipe.join("scheduler")).unwrap();
    let err = gsd(&["nets", "check", "--weights", pipe.to_str().unwrap()]).unwrap_err();
    assert!(format!("{err:#}").contains("failed"), "{err:#}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn check_compares_unet_and_vae_keys_with_their_headers() {
    let dir = tmp("check_svd_keys");
    let pipe = svd_pipeline(&dir);
    gsd(&["nets", "check", "--weights", pipe.to_str().unwrap()]).unwrap();
    let ctx = common::ctx();
    // a stray VAE tensor fails the check
    let f = pipe.join("vae/diffusion_pytorch_model.safetensors");
    let good = gsd::nets::Weights::from_file(&f).unwrap();
    let mut w = good.clone();
    w.insert("decoder.extra.weight", &[2, 2], vec![0.0; 4])
        .unwrap();
    w.save(&f, None).unwrap();
    let err = gsd(&["nets", "check", "--weights", pipe.to_str().unwrap()]).unwrap_err();
    assert!(format!("{err:#}").contains("failed"), "{err:#}");
    let cfg = gsd::nets::hub::read_config(
        &pipe.join("vae/config.json"),
        gsd::nets::svd_vae::AutoencoderKLTemporalDecoderConfig::from_json,
    )
    .unwrap();
    let shapes = gsd::nets::Weights::shapes_only();
    gsd::nets::svd_vae::AutoencoderKLTemporalDecoder::new(&ctx, &cfg, &shapes).unwrap();
    let header = gsd::nets::hub::read_header(&f).unwrap();
    let e = gsd::nets::hub::check_keys(&shapes.requested(), &header, &f, "VAE")
        .unwrap_err()
        .to_string();
    assert!(e.contains("unexpected decoder.extra.weight"), "{e}");
    good.save(&f, None).unwrap();

    // a UNet tensor of the wrong shape: named with its file, key and both shapes
    let f = pipe.join("unet/diffusion_pytorch_model.safetensors");
    let mut w = gsd::nets::Weights::from_file(&f).unwrap();
    let want = w.get("conv_in.weight").unwrap().shape.clone();
    let mut bad = want.clone();
    bad[0] += 1;
    w.tensors.remove("conv_in.weight");
    w.insert("conv_in.weight", &bad, vec![0.0; bad.iter().product()])
        .unwrap();
    w.save(&f, None).unwrap();
    let err = gsd(&["nets", "check", "--weights", pipe.to_str().unwrap()]).unwrap_err();
    assert!(format!("{err:#}").contains("failed"), "{err:#}");
    let cfg = gsd::nets::hub::read_config(
        &pipe.join("unet/config.json"),
        gsd::nets::svd_unet::UNetSpatioTemporalConfig::from_json,
    )
    .unwrap();
    let shapes = gsd::nets::Weights::shapes_only();
    gsd::nets::svd_unet::UNetSpatioTemporalConditionModel::new(&ctx, &cfg, &shapes).unwrap();
    let header = gsd::nets::hub::read_header(&f).unwrap();
    let e = gsd::nets::hub::check_keys(&shapes.requested(), &header, &f, "UNet")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("conv_in.weight")
            && e.contains(&format!("{bad:?}"))
            && e.contains(&format!("{want:?}"))
            && e.contains(&f.display().to_string()),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
