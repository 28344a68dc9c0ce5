//! `gsd nets check` and `gsd nets run` on the fixture networks.

mod nets_common;

use nets_common::*;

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
    let dino = fixture("dino");
    let dinov2 = fixture("dinov2");
    let dpt = fixture("dpt_large");
    let hybrid = fixture("dpt_hybrid");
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
    let heads = fixture("lpips_alex/model.safetensors");
    let err = gsd(&["nets", "check", "--weights", heads.to_str().unwrap()]).unwrap_err();
    assert!(format!("{err:#}").contains("failed to load"), "{err:#}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn run_dino_and_lpips_reproduce_the_fixtures() {
    let dir = tmp("run");
    let out = dir.join("out.safetensors");
    let input = fixture("dino/io_40x48.safetensors");
    let weights = fixture("dino");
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
    let e = rel_err(
        &got.get("last_hidden_state").unwrap().data,
        &want.host("output").data,
    );
    assert!(e <= 1e-4, "dino via CLI rel err {e:.2e}");

    for (name, case) in [("dpt_large", "io_48x48"), ("dpt_hybrid", "io_64x64")] {
        let input = fixture(&format!("{name}/{case}.safetensors"));
        gsd(&[
            "nets",
            "run",
            "dpt",
            "--weights",
            fixture(name).to_str().unwrap(),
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
    let input = fixture("lpips_vgg/io_48x40.safetensors");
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
