//! Stable Video Diffusion's UNet (diffusers UNetSpatioTemporalConditionModel) against the
//! diffusers fixtures of scripts/make_svd_fixtures_unet.py (tiny config, generated weights):
//! forward ≤ 1e-4 relative error, the gradient of Σ output·proj with respect to `sample`
//! ≤ 1e-3, with f32 weights and with f16-stored ones; and the full-size published config
//! requesting exactly the checkpoint's 1428 keys and shapes.

mod common;

use common::nets::*;
use common::{ctx, rel_err};
use gsd::nets::svd_blocks::ImageOnly;
use gsd::nets::svd_unet::{
    GegluFeedForward, TransformerSpatioTemporal, UNetSpatioTemporalConditionModel,
    UNetSpatioTemporalConfig,
};
use gsd::nets::weights::{Loader, Weights};
use gsd::nn::{Ctx, CtxOptions};
use std::collections::BTreeMap;
use std::path::PathBuf;

const FWD: f64 = 1e-4;

fn unet_fixture(name: &str) -> PathBuf {
    common::fixture("svd/unet").join(name)
}

fn io(case: &str) -> Io {
    Io(Weights::from_file(&unet_fixture(&format!("io_{case}.safetensors"))).unwrap())
}

/// The tiny UNet's weights from the generator spec in weights.json (offset + splitmix).
fn tiny_weights() -> Weights {
    generated_weights(&unet_fixture("weights.json"), false)
}

#[test]
fn transformer_spatio_temporal_matches_diffusers() {
    let ctx = ctx();
    let w = tiny_weights();
    let loader = Loader::new(&ctx, &w);
    let vb = loader.root().pp("down_blocks.0.attentions.0");
    let t = TransformerSpatioTemporal::load(&vb, 32, 2, 1, 32).unwrap();
    let io = io("f32_b1f2_11x15");
    let x = io.upload(&ctx, "attn_in");
    let context = io.upload(&ctx, "encoder_hidden_states");
    let y = t
        .forward(&ctx, &x, &ImageOnly::videos(1, 2), &context)
        .unwrap();
    let e = compare(&ctx, "down_blocks.0.attentions.0", &y, io.host("attn_out"));
    assert!(e <= FWD, "transformer rel err {e:.2e}");
}

const BWD: f64 = 1e-3;

fn tiny_config() -> UNetSpatioTemporalConfig {
    let text = std::fs::read_to_string(unet_fixture("config.json")).unwrap();
    UNetSpatioTemporalConfig::from_json(&text).unwrap()
}

/// Runs one io case: output, the time embedding and, where recorded, the mid block; then
/// the gradient of Σ output·proj with respect to `sample`.
fn parity(ctx: &Ctx, model: &UNetSpatioTemporalConditionModel, case: &str) {
    let io = io(case);
    let x = io.upload(ctx, "sample").with_grad();
    let context = io.upload(ctx, "encoder_hidden_states");
    let t = &io.host("timestep").data;
    let ids = &io.host("added_time_ids").data;
    let emb = model.embedding(ctx, t, ids).unwrap();
    let e_emb = compare(ctx, &format!("{case} emb"), &emb, io.host("emb"));
    assert!(e_emb <= FWD, "{case}: embedding rel err {e_emb:.2e}");
    let y = model.forward(ctx, &x, t, &context, ids).unwrap();
    let e = compare(ctx, &format!("{case} output"), &y, io.host("output"));
    assert!(e <= FWD, "{case}: output rel err {e:.2e} > {FWD:.0e}");
    let proj = io.upload(ctx, "proj");
    let grads = ctx.backward_with(&[(&y, &proj)]).unwrap();
    let g = grads.get(&x).expect("gradient of sample");
    let e_g = compare(
        ctx,
        &format!("{case} grad_sample"),
        g,
        io.host("grad_sample"),
    );
    assert!(
        e_g <= BWD,
        "{case}: sample gradient rel err {e_g:.2e} > {BWD:.0e}"
    );
}

#[test]
fn unet_matches_diffusers_f32() {
    let ctx = ctx();
    let model =
        UNetSpatioTemporalConditionModel::new(&ctx, &tiny_config(), &tiny_weights()).unwrap();
    // B=2, F=3 at 12×16; B=1, F=2 at 11×15 (the forced upsample size path)
    parity(&ctx, &model, "f32_b2f3_12x16");
    parity(&ctx, &model, "f32_b1f2_11x15");
}

/// The UNet in frame tiles (as at SVD's native size, where one activation would exceed the
/// binding limit) against the same diffusers fixtures: tiles of whole samples, samples split
/// over tiles (temporal layers on pixel bands, the temporal GroupNorm's statistics across
/// tiles), one frame per tile; no buffer above the tile budget.
#[test]
fn unet_in_frame_tiles_matches_diffusers() {
    let config = tiny_config();
    for (case, (h, w), per_tile) in [
        ("f32_b2f3_12x16", (12, 16), 3),
        ("f32_b2f3_12x16", (12, 16), 2),
        ("f32_b1f2_11x15", (11, 15), 1),
    ] {
        let budget = per_tile * config.frame_bytes(h, w);
        let ctx = Ctx::with_options(
            common::gpu(),
            CtxOptions {
                tile_bytes: Some(budget),
                conv_col_bytes: Some(budget),
                ..Default::default()
            },
        );
        let model = UNetSpatioTemporalConditionModel::new(&ctx, &config, &tiny_weights()).unwrap();
        assert_eq!(
            config.frames_per_tile(&ctx, h, w).unwrap(),
            per_tile as usize
        );
        ctx.trim_pool();
        parity(&ctx, &model, case);
        let largest = ctx.pool_stats().largest_bytes;
        assert!(
            largest <= budget * 5 / 4,
            "{case} in tiles of {per_tile}: a {largest}-byte buffer over the {budget}-byte budget"
        );
    }
}

/// Writes `w` rounded to f16 as a unet/ folder (config.json +
/// diffusion_pytorch_model.fp16.safetensors), as diffusers' fp16 variant stores it.
fn write_fp16_folder(dir: &std::path::Path, w: &Weights) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::copy(unet_fixture("config.json"), dir.join("config.json")).unwrap();
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = w
        .tensors
        .iter()
        .map(|(k, t)| {
            let b = t
                .data
                .iter()
                .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
                .collect();
            (k.clone(), b, t.shape.clone())
        })
        .collect();
    let views = bytes.iter().map(|(k, b, s)| {
        let v =
            safetensors::tensor::TensorView::new(safetensors::Dtype::F16, s.clone(), b).unwrap();
        (k.clone(), v)
    });
    let path = dir.join("diffusion_pytorch_model.fp16.safetensors");
    safetensors::tensor::serialize_to_file(views, None, &path).unwrap();
}

#[test]
fn unet_matches_diffusers_f16_weights() {
    let ctx = ctx();
    let dir = std::env::temp_dir().join(format!("gsd_svd_unet_fp16_{}", std::process::id()));
    write_fp16_folder(&dir, &tiny_weights());
    let model = UNetSpatioTemporalConditionModel::from_dir(&ctx, &dir);
    std::fs::remove_dir_all(&dir).ok();
    let model = model.unwrap();
    // the f16 file's matrices stay f16 on the device where the adapter has shader f16
    if ctx.f16_weights() {
        let w = &model.down_blocks[0].attentions[0].blocks[0]
            .attn1
            .to_q
            .weight;
        assert_eq!(
            w.dtype(),
            gsd::nn::DType::F16,
            "f16 weights widened on upload"
        );
    }
    parity(&ctx, &model, "f16_b2f3_12x16");
}

#[test]
fn full_size_config_requests_the_checkpoint_keys() {
    let svd = common::reference_root().join("svd");
    if !common::present(&[
        &svd.join("unet_params.json"),
        &svd.join("configs_img2vid_xt.json"),
    ]) {
        return;
    }
    let configs: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(svd.join("configs_img2vid_xt.json")).unwrap(),
    )
    .unwrap();
    let text = configs["unet/config.json"].to_string();
    let config = UNetSpatioTemporalConfig::from_json(&text).unwrap();
    let ctx = ctx();
    let weights = Weights::shapes_only();
    UNetSpatioTemporalConditionModel::new(&ctx, &config, &weights).unwrap();
    let requested = weights.requested();
    let got: BTreeMap<String, Vec<usize>> = requested.iter().cloned().collect();
    assert_eq!(got.len(), requested.len(), "a key requested twice");
    let params: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(svd.join("unet_params.json")).unwrap())
            .unwrap();
    let want: BTreeMap<String, Vec<usize>> = params
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            let s = v
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize);
            (k.clone(), s.collect())
        })
        .collect();
    let missing: Vec<&String> = want.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<&String> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    let misshaped: Vec<&String> = want
        .iter()
        .filter(|(k, s)| got.get(*k).is_some_and(|g| g != *s))
        .map(|(k, _)| k)
        .collect();
    assert!(
        missing.is_empty() && extra.is_empty() && misshaped.is_empty(),
        "missing {missing:?}\nextra {extra:?}\nmis-shaped {misshaped:?}"
    );
    assert_eq!(got.len(), 1428);
    // the published config is diffusers' default one
    let defaults = UNetSpatioTemporalConfig::published();
    assert_eq!(defaults.block_out_channels, config.block_out_channels);
    assert_eq!(defaults.num_attention_heads, config.num_attention_heads);
}

fn gsd(args: &[&str]) -> anyhow::Result<()> {
    let mut all = vec!["gsd"];
    all.extend(args);
    gsd::cli::run(<gsd::cli::Cli as clap::Parser>::try_parse_from(all)?)
}

#[test]
fn cli_run_svd_unet_reproduces_the_fixture() {
    let dir = std::env::temp_dir().join(format!("gsd_cli_svd_unet_{}", std::process::id()));
    let unet = dir.join("unet");
    std::fs::create_dir_all(&unet).unwrap();
    std::fs::copy(unet_fixture("config.json"), unet.join("config.json")).unwrap();
    // a pipeline folder is recognised by its model_index.json
    std::fs::write(dir.join("model_index.json"), "{}").unwrap();
    let weights = unet.join("diffusion_pytorch_model.safetensors");
    tiny_weights().save(&weights, None).unwrap();
    let case = io("f32_b1f2_11x15");
    let mut inputs = Weights::new("inputs");
    for name in [
        "sample",
        "timestep",
        "encoder_hidden_states",
        "added_time_ids",
    ] {
        let t = case.host(name);
        inputs.insert(name, &t.shape, t.data.clone()).unwrap();
    }
    let (input, output) = (dir.join("in.safetensors"), dir.join("out.safetensors"));
    inputs.save(&input, None).unwrap();
    // a pipeline folder (with unet/ inside) is accepted as well as the unet/ folder
    let run = |w: &std::path::Path| {
        gsd(&[
            "nets",
            "run",
            "svd-unet",
            "--weights",
            w.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            output.to_str().unwrap(),
        ])
    };
    let result = run(&dir).and_then(|_| Weights::from_file(&output));
    let bad = {
        inputs.tensors.remove("added_time_ids");
        inputs.save(&input, None).unwrap();
        run(&unet).unwrap_err().to_string()
    };
    std::fs::remove_dir_all(&dir).ok();
    let got = result.unwrap();
    let y = got.get("output").expect("tensor output");
    assert_eq!(y.shape, case.host("output").shape);
    let e = rel_err(&y.data, &case.host("output").data);
    eprintln!("gsd nets run svd-unet: rel err {e:.2e}");
    assert!(e <= FWD, "CLI output rel err {e:.2e}");
    assert!(
        bad.contains("added_time_ids"),
        "error names the missing input: {bad}"
    );
}

/// The GEGLU feed-forward in row blocks (as at SVD's native size, where the [tokens, 8·C]
/// projection exceeds the binding limit) equals the one-block result, gradient included.
#[test]
fn geglu_row_blocks_match_one_block() {
    let ctx = ctx();
    let w = Weights::random(3);
    let loader = Loader::new(&ctx, &w);
    let ff = GegluFeedForward::load(&loader.root().pp("ff"), 8, 8).unwrap();
    let data = splitmix_uniform("geglu input", 2 * 13 * 8, 2.0);
    let x = ctx.from_slice(&data, &[2, 13, 8]).unwrap().with_grad();
    let proj = ctx
        .from_slice(
            &splitmix_uniform("geglu proj", 2 * 13 * 8, 1.0),
            &[2, 13, 8],
        )
        .unwrap();
    let run = |budget: u64| {
        let y = ff.forward_within(&ctx, &x, budget).unwrap();
        let g = ctx.backward_with(&[(&y, &proj)]).unwrap();
        (ctx.to_vec(&y), ctx.to_vec(g.get(&x).unwrap()))
    };
    let (y1, g1) = run(u64::MAX);
    // 64 floats of projection per row: blocks of 3 rows (26 rows → 9 blocks, the last of 2)
    let (y3, g3) = run(3 * 64 * 4);
    assert!(
        rel_err(&y3, &y1) <= 1e-6,
        "forward {:.2e}",
        rel_err(&y3, &y1)
    );
    assert!(
        rel_err(&g3, &g1) <= 1e-6,
        "gradient {:.2e}",
        rel_err(&g3, &g1)
    );
    assert!(y1.iter().any(|v| v.abs() > 1e-3), "non-trivial output");
}
