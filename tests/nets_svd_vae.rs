//! Stable Video Diffusion's VAE (AutoencoderKLTemporalDecoder) and the blocks it shares with
//! the UNet (src/nets/svd_blocks.rs) against diffusers (fixtures of
//! scripts/make_svd_fixtures_vae.py): forward ≤ 1e-4 and input gradients of Σ output·proj
//! ≤ 1e-3 relative error, with f32 weights and with f16-stored ones; and the full-size key set
//! of the published config against ../shared/reference/svd/vae_params.json.

mod common;

use common::nets::*;
use common::{ctx, rel_err};
use gsd::nets::svd_blocks::{
    AlphaBlender, ImageOnly, MergeStrategy, SpatioTemporalArgs, SpatioTemporalResBlock,
};
use gsd::nets::svd_vae::{
    blocked_attention, normal_noise, AutoencoderKLTemporalDecoder,
    AutoencoderKLTemporalDecoderConfig,
};
use gsd::nets::weights::{Loader, Weights};
use gsd::nn::{Ctx, Tensor};
use std::collections::BTreeMap;
use std::path::PathBuf;

const FWD: f64 = 1e-4;
const BWD: f64 = 1e-3;

fn dir() -> PathBuf {
    common::fixture("svd/vae")
}

fn io(name: &str) -> Io {
    Io(Weights::from_file(&dir().join(name)).unwrap())
}

/// The fixture weights: offset + splitmix_uniform(key, numel, bound) per key of the spec file,
/// rounded through f16 when `f16` (what a `.fp16.safetensors` save stores).
fn generated(spec_file: &str, f16: bool) -> Weights {
    generated_weights(&dir().join(spec_file), f16)
}

fn check(ctx: &Ctx, what: &str, t: &Tensor, want: &gsd::nets::weights::HostTensor, tol: f64) {
    let e = compare(ctx, what, t, want);
    assert!(e <= tol, "{what}: rel err {e:.2e} > {tol:.0e}");
}

#[test]
fn alpha_blender_matches_diffusers_for_every_strategy() {
    let ctx = ctx();
    let io = io("blender.safetensors");
    let mut w = Weights::new("blender");
    let m = io.host("mix_factor");
    w.insert("mix_factor", &[1], m.data.clone()).unwrap();
    let ind = io.host("image_only_indicator");
    let image_only = ImageOnly::from_values(2, 3, &ind.data).unwrap();
    for (name, strategy) in [
        ("fixed", MergeStrategy::Fixed),
        ("learned", MergeStrategy::Learned),
        ("learned_with_images", MergeStrategy::LearnedWithImages),
    ] {
        assert_eq!(MergeStrategy::from_name(name).unwrap(), strategy);
        for switch in [false, true] {
            let loader = Loader::new(&ctx, &w);
            let b = AlphaBlender::load(&loader.root(), strategy, switch).unwrap();
            loader.finish("AlphaBlender", &[]).unwrap();
            // [B, C, F, H, W] is [B, C, F, H·W] here; [B·F, T, C] as is
            for (nd, frame_shape) in [(5, vec![2, 1, 3, 1]), (3, vec![6, 1, 1])] {
                let xs = io.upload(&ctx, &format!("x_spatial{nd}"));
                let xt = io.upload(&ctx, &format!("x_temporal{nd}"));
                let (xs, xt) = if nd == 5 {
                    let s = [2, 3, 3, 4];
                    (ctx.reshape(&xs, &s).unwrap(), ctx.reshape(&xt, &s).unwrap())
                } else {
                    (xs, xt)
                };
                let y = b
                    .forward(&ctx, &xs, &xt, Some(&image_only), &frame_shape)
                    .unwrap();
                let key = format!("out_{name}_{}_{nd}", switch as u8);
                let want = io.host(&key);
                let e = rel_err(&ctx.to_vec(&y), &want.data);
                assert!(e <= 1e-6, "{key}: rel err {e:.2e}");
            }
        }
    }
    assert!(MergeStrategy::from_name("average").is_err());
}

fn block_parity(weights: &Weights, case: &str) {
    let ctx = ctx();
    let io = io(case);
    let loader = Loader::new(&ctx, weights);
    let args = SpatioTemporalArgs {
        eps: 1e-5,
        ..SpatioTemporalArgs::new(32, 64, Some(16))
    };
    let block = SpatioTemporalResBlock::load(&loader.root(), &args).unwrap();
    loader.finish("SpatioTemporalResBlock", &[]).unwrap();
    let x = io.upload(&ctx, "input").with_grad();
    let temb = io.upload(&ctx, "temb").with_grad();
    let image_only = ImageOnly::from_values(2, 3, &io.host("image_only_indicator").data).unwrap();
    assert!(
        image_only.mask.iter().any(|&m| m),
        "the case has image entries"
    );
    let y = block.forward(&ctx, &x, Some(&temb), &image_only).unwrap();
    check(&ctx, &format!("{case} output"), &y, io.host("output"), FWD);
    let proj = io.upload(&ctx, "proj");
    let grads = ctx.backward_with(&[(&y, &proj)]).unwrap();
    let gx = grads.get(&x).expect("input gradient");
    check(
        &ctx,
        &format!("{case} grad_input"),
        gx,
        io.host("grad_input"),
        BWD,
    );
    let gt = grads.get(&temb).expect("temb gradient");
    check(
        &ctx,
        &format!("{case} grad_temb"),
        gt,
        io.host("grad_temb"),
        BWD,
    );
}

#[test]
fn spatio_temporal_res_block_with_temb_matches_diffusers() {
    block_parity(
        &generated("block_weights.json", false),
        "block_f32.safetensors",
    );
}

#[test]
fn spatio_temporal_res_block_from_an_f16_file_matches_diffusers() {
    let w = Weights::from_file(&dir().join("block.fp16.safetensors")).unwrap();
    assert_eq!(w.dtypes().keys().collect::<Vec<_>>(), ["F16"]);
    block_parity(&w, "block_f16.safetensors");
}

fn tiny_config() -> AutoencoderKLTemporalDecoderConfig {
    let text = std::fs::read_to_string(dir().join("config.json")).unwrap();
    AutoencoderKLTemporalDecoderConfig::from_json(&text).unwrap()
}

fn vae_parity(f16: bool) {
    let ctx = ctx();
    let case = if f16 { "vae_f16" } else { "vae_f32" };
    let io = io(&format!("{case}.safetensors"));
    let w = generated("vae_weights.json", f16);
    let vae = AutoencoderKLTemporalDecoder::new(&ctx, &tiny_config(), &w).unwrap();

    let x = io.upload(&ctx, "input").with_grad();
    let post = vae.encode(&ctx, &x).unwrap();
    check(
        &ctx,
        &format!("{case} mean"),
        &post.mean,
        io.host("mean"),
        FWD,
    );
    check(
        &ctx,
        &format!("{case} logvar"),
        &post.logvar,
        io.host("logvar"),
        FWD,
    );
    let noise = io.upload(&ctx, "noise");
    let s = post.sample_with(&ctx, &noise).unwrap();
    check(&ctx, &format!("{case} sample"), &s, io.host("sample"), FWD);
    let (pm, pl) = (io.upload(&ctx, "proj_mean"), io.upload(&ctx, "proj_logvar"));
    let grads = ctx
        .backward_with(&[(&post.mean, &pm), (&post.logvar, &pl)])
        .unwrap();
    let g = grads.get(&x).expect("image gradient");
    check(
        &ctx,
        &format!("{case} grad_input"),
        g,
        io.host("grad_input"),
        BWD,
    );

    let z = io.upload(&ctx, "latents").with_grad();
    let y = vae.decode(&ctx, &z, 3).unwrap();
    check(
        &ctx,
        &format!("{case} decoded"),
        &y,
        io.host("decoded"),
        FWD,
    );
    let p = io.upload(&ctx, "proj_decoded");
    let grads = ctx.backward_with(&[(&y, &p)]).unwrap();
    let g = grads.get(&z).expect("latent gradient");
    check(
        &ctx,
        &format!("{case} grad_latents"),
        g,
        io.host("grad_latents"),
        BWD,
    );

    if f16 {
        return; // chunking is weight-independent: the f32 case covers it
    }
    let z = io.upload(&ctx, "latents").with_grad();
    let y = vae.decode_chunked(&ctx, &z, 2).unwrap();
    check(
        &ctx,
        &format!("{case} decoded_chunk2"),
        &y,
        io.host("decoded_chunk2"),
        FWD,
    );
    let p = io.upload(&ctx, "proj_chunk2");
    let grads = ctx.backward_with(&[(&y, &p)]).unwrap();
    let g = grads.get(&z).expect("latent gradient");
    let want = io.host("grad_latents_chunk2");
    check(&ctx, &format!("{case} grad_latents_chunk2"), g, want, BWD);
}

#[test]
fn vae_matches_diffusers_f32_weights() {
    vae_parity(false);
}

#[test]
fn vae_matches_diffusers_f16_weights() {
    vae_parity(true);
}

#[test]
fn checkpointed_encode_and_decode_match_diffusers() {
    let ctx = ctx();
    let io = io("vae_f32.safetensors");
    let w = generated("vae_weights.json", false);
    let vae = AutoencoderKLTemporalDecoder::new(&ctx, &tiny_config(), &w).unwrap();
    let x = io.upload(&ctx, "input").with_grad();
    let post = vae.encode_checkpointed(&ctx, &x, 2).unwrap();
    check(&ctx, "checkpointed mean", &post.mean, io.host("mean"), FWD);
    check(
        &ctx,
        "checkpointed logvar",
        &post.logvar,
        io.host("logvar"),
        FWD,
    );
    let (pm, pl) = (io.upload(&ctx, "proj_mean"), io.upload(&ctx, "proj_logvar"));
    let grads = ctx
        .backward_with(&[(&post.mean, &pm), (&post.logvar, &pl)])
        .unwrap();
    let g = grads.get(&x).expect("image gradient");
    check(
        &ctx,
        "checkpointed grad_input",
        g,
        io.host("grad_input"),
        BWD,
    );

    let z = io.upload(&ctx, "latents").with_grad();
    let y = vae.decode_chunked_checkpointed(&ctx, &z, 2).unwrap();
    check(
        &ctx,
        "checkpointed decoded_chunk2",
        &y,
        io.host("decoded_chunk2"),
        FWD,
    );
    let p = io.upload(&ctx, "proj_chunk2");
    let grads = ctx.backward_with(&[(&y, &p)]).unwrap();
    let g = grads.get(&z).expect("latent gradient");
    let want = io.host("grad_latents_chunk2");
    check(&ctx, "checkpointed grad_latents_chunk2", g, want, BWD);
}

#[test]
fn seeded_sample_is_mean_plus_std_times_the_seeded_noise() {
    let ctx = ctx();
    let io = io("vae_f32.safetensors");
    let vae = AutoencoderKLTemporalDecoder::new(
        &ctx,
        &tiny_config(),
        &generated("vae_weights.json", false),
    )
    .unwrap();
    let x = io.upload(&ctx, "input");
    let post = vae.encode(&ctx, &x).unwrap();
    let a = ctx.to_vec(&post.sample(&ctx, 7).unwrap());
    let b = ctx.to_vec(&post.sample(&ctx, 7).unwrap());
    assert_eq!(a, b, "same seed, same sample");
    let noise = normal_noise(7, post.mean.numel());
    let (mean, logvar) = (ctx.to_vec(&post.mean), ctx.to_vec(&post.logvar));
    for i in 0..a.len() {
        let want = mean[i] + (0.5 * logvar[i]).exp() * noise[i];
        assert!((a[i] - want).abs() <= 1e-5 * (1.0 + want.abs()), "{i}");
    }
    let c = ctx.to_vec(&post.sample(&ctx, 8).unwrap());
    assert_ne!(a, c, "another seed, another sample");
}

#[test]
fn missing_and_misshaped_vae_weights_are_reported_by_key() {
    let ctx = ctx();
    let mut w = generated("vae_weights.json", false);
    w.tensors.remove("decoder.time_conv_out.weight");
    w.insert("quant_conv.bias", &[7], vec![0.0; 7]).unwrap();
    w.insert("post_quant_conv.weight", &[4, 4, 1, 1], vec![0.0; 16])
        .unwrap();
    let e = AutoencoderKLTemporalDecoder::new(&ctx, &tiny_config(), &w)
        .err()
        .expect("bad weights")
        .to_string();
    assert!(
        e.contains("decoder.time_conv_out.weight [3, 3, 3, 1, 1]"),
        "{e}"
    );
    assert!(
        e.contains("quant_conv.bias (file [7], expected [8])"),
        "{e}"
    );
    assert!(e.contains("unexpected (1): post_quant_conv.weight"), "{e}");
}

#[test]
fn bad_vae_configs_are_refused() {
    for (text, what) in [
        (
            r#"{"block_out_channels": [32, 48], "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D"]}"#,
            "multiple of the 32",
        ),
        (
            r#"{"block_out_channels": [32, 64]}"#,
            "1 down_block_types for 2",
        ),
        (
            r#"{"down_block_types": ["AttnDownEncoderBlock2D"]}"#,
            "not supported",
        ),
        (r#"{"layers_per_block": 0}"#, "layers_per_block"),
    ] {
        let e = AutoencoderKLTemporalDecoderConfig::from_json(text)
            .err()
            .unwrap_or_else(|| panic!("{text} accepted"))
            .to_string();
        assert!(e.contains(what), "{text}: {e}");
    }
}

/// `svd/` of the shared reference folder, if it has the VAE's key set and the configs.
fn reference_dir() -> Option<PathBuf> {
    let d = common::reference_root().join("svd");
    common::present(&[
        &d.join("vae_params.json"),
        &d.join("configs_img2vid_xt.json"),
    ])
    .then_some(d)
}

#[test]
fn full_size_vae_requests_exactly_the_published_keys() {
    let Some(d) = reference_dir() else { return };
    let configs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("configs_img2vid_xt.json")).unwrap())
            .unwrap();
    let config =
        AutoencoderKLTemporalDecoderConfig::from_json(&configs["vae/config.json"].to_string())
            .unwrap();
    assert_eq!(config.scaling_factor, 0.18215);
    assert_eq!(config.downscale(), 8);
    let want: BTreeMap<String, Vec<usize>> =
        serde_json::from_str(&std::fs::read_to_string(d.join("vae_params.json")).unwrap()).unwrap();
    let ctx = ctx();
    let w = Weights::shapes_only();
    let vae = AutoencoderKLTemporalDecoder::new(&ctx, &config, &w).unwrap();
    // at 576×1024 the widest decoder tensor is the last up block's input: the 256-channel
    // upsampled output of the block before, at full resolution
    assert_eq!(vae.decode_frame_bytes(72, 128), 4 * 256 * 576 * 1024);
    let requested = w.requested();
    let got: BTreeMap<String, Vec<usize>> = requested.iter().cloned().collect();
    assert_eq!(got.len(), requested.len(), "a key was requested twice");
    let missing: Vec<&String> = want.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<&String> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(missing.is_empty(), "not requested: {missing:?}");
    assert!(extra.is_empty(), "not in the checkpoint: {extra:?}");
    for (k, s) in &want {
        assert_eq!(&got[k], s, "{k}");
    }
    assert_eq!(want.len(), 374);
}

fn gsd(args: &[&str]) -> anyhow::Result<()> {
    let mut all = vec!["gsd"];
    all.extend(args);
    gsd::cli::run(<gsd::cli::Cli as clap::Parser>::try_parse_from(all)?)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_svd_vae_{}_{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A diffusers VAE folder of the tiny fixture model.
fn write_vae_folder(d: &std::path::Path) {
    std::fs::create_dir_all(d).unwrap();
    std::fs::copy(dir().join("config.json"), d.join("config.json")).unwrap();
    generated("vae_weights.json", false)
        .save(&d.join("diffusion_pytorch_model.safetensors"), None)
        .unwrap();
}

fn run_cli(
    net: &str,
    weights: &std::path::Path,
    input: &Weights,
    work: &std::path::Path,
) -> Weights {
    let (i, o) = (work.join("in.safetensors"), work.join("out.safetensors"));
    input.save(&i, None).unwrap();
    gsd(&[
        "nets",
        "run",
        net,
        "--weights",
        weights.to_str().unwrap(),
        "--input",
        i.to_str().unwrap(),
        "--output",
        o.to_str().unwrap(),
    ])
    .unwrap();
    Weights::from_file(&o).unwrap()
}

#[test]
fn cli_encodes_to_the_posterior_mean_and_decodes_all_frames_as_one_video() {
    let work = tmp("cli");
    let vae_dir = work.join("vae");
    write_vae_folder(&vae_dir);
    let io = io("vae_f32.safetensors");
    let mut input = Weights::new("input");
    let x = io.host("input");
    input.insert("input", &x.shape, x.data.clone()).unwrap();
    let out = run_cli("svd-vae-encode", &vae_dir, &input, &work);
    let (got, want) = (out.get("output").unwrap(), io.host("mean"));
    assert_eq!(got.shape, want.shape);
    let e = rel_err(&got.data, &want.data);
    assert!(e <= FWD, "encode: rel err {e:.2e}");

    // a pipeline folder (model_index.json + vae/) works as well
    std::fs::write(work.join("model_index.json"), "{}").unwrap();
    let mut latents = Weights::new("latents");
    let z = io.host("latents");
    latents.insert("input", &z.shape, z.data.clone()).unwrap();
    let out = run_cli("svd-vae-decode", &work, &latents, &work);
    let (got, want) = (out.get("output").unwrap(), io.host("decoded"));
    assert_eq!(got.shape, want.shape);
    let e = rel_err(&got.data, &want.data);
    assert!(e <= FWD, "decode: rel err {e:.2e}");
    std::fs::remove_dir_all(&work).ok();
}

#[test]
fn cli_reports_bad_vae_folders_and_inputs() {
    let work = tmp("cli_bad");
    let vae_dir = work.join("vae");
    write_vae_folder(&vae_dir);
    let (i, o) = (work.join("in.safetensors"), work.join("out.safetensors"));
    let run = |net: &str, weights: &std::path::Path| {
        let e = gsd(&[
            "nets",
            "run",
            net,
            "--weights",
            weights.to_str().unwrap(),
            "--input",
            i.to_str().unwrap(),
            "--output",
            o.to_str().unwrap(),
        ])
        .unwrap_err();
        format!("{e:#}")
    };
    let mut w = Weights::new("bad");
    w.insert("input", &[1, 3, 20, 20], vec![0.0; 1200]).unwrap();
    w.save(&i, None).unwrap();
    // 3-channel "latents"
    let e = run("svd-vae-decode", &vae_dir);
    assert!(e.contains("expected [frames, 4, h, w]"), "{e}");
    let mut w = Weights::new("bad");
    w.insert("image", &[1, 3, 20, 20], vec![0.0; 1200]).unwrap();
    w.save(&i, None).unwrap();
    let e = run("svd-vae-encode", &vae_dir);
    assert!(e.contains("no tensor \"input\""), "{e}");
    std::fs::remove_file(vae_dir.join("diffusion_pytorch_model.safetensors")).unwrap();
    let e = run("svd-vae-encode", &vae_dir);
    assert!(e.contains("no weights"), "{e}");
    std::fs::write(
        vae_dir.join("config.json"),
        r#"{"_class_name": "AutoencoderKL"}"#,
    )
    .unwrap();
    let e = run("svd-vae-encode", &vae_dir);
    assert!(e.contains("not AutoencoderKLTemporalDecoder"), "{e}");
    std::fs::remove_dir_all(&work).ok();
}

/// The fixture weights split over two shards + the index diffusers' `save_pretrained`
/// writes (`diffusion_pytorch_model-0000i-of-00002.safetensors`, `weight_map`).
fn write_sharded_vae_folder(d: &std::path::Path) {
    std::fs::create_dir_all(d).unwrap();
    std::fs::copy(dir().join("config.json"), d.join("config.json")).unwrap();
    let w = generated("vae_weights.json", false);
    let names = [
        "diffusion_pytorch_model-00001-of-00002.safetensors",
        "diffusion_pytorch_model-00002-of-00002.safetensors",
    ];
    let mut shards = [Weights::new("shard 1"), Weights::new("shard 2")];
    let mut map = serde_json::Map::new();
    let half = w.tensors.len() / 2;
    for (i, (k, t)) in w.tensors.iter().enumerate() {
        let s = usize::from(i >= half);
        shards[s].insert(k, &t.shape, t.data.clone()).unwrap();
        map.insert(k.clone(), names[s].into());
    }
    for (s, name) in shards.iter().zip(names) {
        s.save(&d.join(name), None).unwrap();
    }
    let total: usize = w.tensors.values().map(|t| 4 * t.data.len()).sum();
    let index = serde_json::json!({"metadata": {"total_size": total}, "weight_map": map});
    std::fs::write(
        d.join("diffusion_pytorch_model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();
}

#[test]
fn sharded_vae_folder_loads_and_decodes_like_diffusers() {
    let ctx = ctx();
    let work = tmp("sharded");
    write_sharded_vae_folder(&work);
    let vae = AutoencoderKLTemporalDecoder::from_folder(&ctx, &work);
    std::fs::remove_dir_all(&work).ok();
    let vae = vae.unwrap();
    let io = io("vae_f32.safetensors");
    let y = vae.decode(&ctx, &io.upload(&ctx, "latents"), 3).unwrap();
    check(&ctx, "sharded decoded", &y, io.host("decoded"), FWD);
}

/// softmax(q·kᵀ·scale)·v in f64, q [n, l, d], k, v [n, lk, d].
fn attention_f64(q: &[f32], k: &[f32], v: &[f32], dims: [usize; 4], scale: f64) -> Vec<f32> {
    let [n, l, lk, d] = dims;
    let mut out = vec![0f32; n * l * d];
    for b in 0..n {
        for i in 0..l {
            let qi = &q[(b * l + i) * d..][..d];
            let s: Vec<f64> = (0..lk)
                .map(|j| {
                    let kj = &k[(b * lk + j) * d..][..d];
                    scale
                        * qi.iter()
                            .zip(kj)
                            .map(|(a, c)| *a as f64 * *c as f64)
                            .sum::<f64>()
                })
                .collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = e.iter().sum();
            for c in 0..d {
                let acc: f64 = (0..lk).map(|j| e[j] * v[(b * lk + j) * d + c] as f64).sum();
                out[(b * l + i) * d + c] = (acc / z) as f32;
            }
        }
    }
    out
}

#[test]
fn blocked_attention_for_heads_above_the_fused_limit_matches_f64() {
    // D = 136 > 128: the VAE's full-size single head (512) takes this path
    let ctx = ctx();
    let (n, l, d) = (2, 45, 136);
    let q = splitmix_uniform("q", n * l * d, 0.3);
    let k = splitmix_uniform("k", n * l * d, 0.3);
    let v = splitmix_uniform("v", n * l * d, 1.0);
    let up = |x: &[f32]| ctx.from_slice(x, &[n, l, d]).unwrap().with_grad();
    let scale = (d as f32).powf(-0.5);
    let want = attention_f64(&q, &k, &v, [n, l, l, d], scale as f64);
    let (qt, kt, vt) = (up(&q), up(&k), up(&v));
    // 7 query rows per block (the last one 3)
    let y = blocked_attention(&ctx, &qt, &kt, &vt, scale, 4 * n * l * 7).unwrap();
    let e = rel_err(&ctx.to_vec(&y), &want);
    assert!(e <= 1e-6, "blocked: rel err {e:.2e}");
    let whole = ctx.attention(&qt, &kt, &vt, scale).unwrap();
    let proj = ctx
        .from_slice(&splitmix_uniform("p", n * l * d, 1.0), &[n, l, d])
        .unwrap();
    let gb = ctx.backward_with(&[(&y, &proj)]).unwrap();
    let gw = ctx.backward_with(&[(&whole, &proj)]).unwrap();
    for (t, name) in [(&qt, "q"), (&kt, "k"), (&vt, "v")] {
        let (a, b) = (
            ctx.to_vec(gb.get(t).unwrap()),
            ctx.to_vec(gw.get(t).unwrap()),
        );
        let e = rel_err(&a, &b);
        assert!(e <= 1e-5, "grad {name}: rel err {e:.2e}");
    }
}
