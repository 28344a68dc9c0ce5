//! `gsd depth` with the tiny DPT-Hybrid fixture on images of the synthetic scene: the maps it
//! writes are what `gsd train --mono-depth DIR` loads (same stems, sizes, formats).

mod common;

use common::nets::nn_fixture;
use gsd::prior::mono_depth::{self, MonoDepthSource};
use gsd::scene::npy::read_npy;

fn gsd(args: &[&str]) -> anyhow::Result<()> {
    let mut all = vec!["gsd"];
    all.extend(args);
    gsd::cli::run(<gsd::cli::Cli as clap::Parser>::try_parse_from(all)?)
}

#[test]
fn depth_maps_load_as_mono_depth() {
    let base = std::env::temp_dir().join(format!("gsd_cli_depth_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let (images, maps, run) = (base.join("images"), base.join("maps"), base.join("run"));
    std::fs::create_dir_all(&images).unwrap();
    let scene = gsd::scene::synthetic::load(0, None).unwrap();
    let views = [0usize, 1, 2];
    let mut paths = vec![];
    for &v in &views {
        let view = &scene.views[v];
        // synthetic view names have no extension; the maps are matched by stem anyway
        let p = images.join(format!("{}.png", mono_depth::stem_of(&view.name)));
        let c = &view.camera;
        gsd::render::image::save_rgb(&p, &view.image, c.width, c.height, 3).unwrap();
        paths.push(p.to_str().unwrap().to_string());
    }
    nn_fixture("dpt_hybrid/model.safetensors");
    let weights = nn_fixture("dpt_hybrid");
    let mut args = vec!["depth"];
    args.extend(paths.iter().map(String::as_str));
    args.extend([
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        maps.to_str().unwrap(),
        // the fixture is a 64-pixel model: 256×192 → 96×64, a non-square 6×4 token grid
        "--size",
        "64",
    ]);
    gsd(&args).unwrap();

    let loaded =
        mono_depth::load(&MonoDepthSource::Dir(maps.clone()), &run, &scene, &views).unwrap();
    for &v in &views {
        let view = &scene.views[v];
        let (w, h) = (view.camera.width as usize, view.camera.height as usize);
        let stem = mono_depth::stem_of(&view.name);
        let npy = read_npy(&maps.join(format!("{stem}.npy"))).unwrap();
        assert_eq!(npy.shape, [h, w], "{stem}");
        let m = &loaded[&v];
        assert_eq!(m.len(), w * h);
        assert!(m.iter().all(|x| x.is_finite() && *x >= 0.0), "{stem}");
        let spread =
            m.iter().cloned().fold(f32::MIN, f32::max) - m.iter().cloned().fold(f32::MAX, f32::min);
        assert!(spread > 0.0, "{stem}: a constant map");
        for (a, b) in m.iter().zip(&npy.data) {
            assert_eq!(*a, *b as f32);
        }
        let png = image::open(maps.join(format!("{stem}.png"))).unwrap();
        let image::DynamicImage::ImageLuma16(g) = png else {
            panic!("{stem}.png is not 16-bit grayscale");
        };
        assert_eq!(g.dimensions(), (w as u32, h as u32));
        let levels = g.into_raw();
        assert_eq!(levels.iter().min(), Some(&1));
        assert_eq!(levels.iter().max(), Some(&65535));
        // the PNG alone loads as well (read as u16 levels)
        let alone =
            mono_depth::read_map(&maps.join(format!("{stem}.png")), w as u32, h as u32).unwrap();
        assert_eq!(alone.len(), w * h);
    }
    // the run keeps its own converted copy, named by stem
    assert!(run
        .join(mono_depth::CACHE_DIR)
        .join(format!("{}.npy", mono_depth::stem_of(&scene.views[0].name)))
        .is_file());

    // errors name the file
    let missing = images.join("nope.png");
    let e = gsd(&[
        "depth",
        missing.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        maps.to_str().unwrap(),
    ])
    .unwrap_err();
    assert!(format!("{e:#}").contains("nope.png"), "{e:#}");
    let twin = base.join(format!("{}.png", mono_depth::stem_of(&scene.views[0].name)));
    std::fs::copy(&paths[0], &twin).unwrap();
    let e = gsd(&[
        "depth",
        &paths[0],
        twin.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        maps.to_str().unwrap(),
    ])
    .unwrap_err();
    assert!(format!("{e:#}").contains("same file stem"), "{e:#}");
    let _ = std::fs::remove_dir_all(&base);
}
