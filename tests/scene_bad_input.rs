//! Corrupt or inconsistent inputs give errors that name the file and the
//! problem (a small LLFF fixture is written here).

use gsd::scene::npy::write_npy_f64;
use gsd::scene::{self, LoadOptions};
use std::path::{Path, PathBuf};

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_test_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A 4-view LLFF scene: identity-ish poses, hwf for 64×48, images_8 of 8×6.
fn write_llff(dir: &Path, nan_in: Option<usize>) {
    let mut data = Vec::new();
    for i in 0..4 {
        // Columns [down, right, backwards] | centre | hwf.
        let rows = [
            [0.0, 1.0, 0.0, i as f64 * 0.1, 48.0],
            [1.0, 0.0, 0.0, 0.0, 64.0],
            [0.0, 0.0, 1.0, 0.0, 50.0],
        ];
        for r in rows {
            data.extend_from_slice(&r);
        }
        data.extend_from_slice(&[1.0, 10.0]);
    }
    if let Some(i) = nan_in {
        data[i * 17 + 3] = f64::NAN;
    }
    std::fs::write(dir.join("poses_bounds.npy"), write_npy_f64(&[4, 17], &data)).unwrap();
    std::fs::create_dir_all(dir.join("images_8")).unwrap();
    for i in 0..4 {
        image::RgbImage::new(8, 6)
            .save(dir.join(format!("images_8/img{i}.png")))
            .unwrap();
    }
}

fn load_err(dir: &Path) -> String {
    let err = scene::load_scene(dir.to_str().unwrap(), &LoadOptions::default()).unwrap_err();
    format!("{err:#}")
}

#[test]
fn llff_fixture_loads() {
    let dir = tempdir("bad_ok");
    write_llff(&dir, None);
    let s = scene::load_scene(dir.to_str().unwrap(), &LoadOptions::default()).unwrap();
    assert_eq!(s.views.len(), 4);
    let c = s.views[0].camera;
    assert_eq!((c.fx, c.cx, c.cy), (50.0 / 8.0, 4.0, 3.0));
    // LLFF backwards = world +z, so the camera looks along world −z.
    assert_eq!(c.world_to_camera[2][..3], [0.0, 0.0, -1.0]);
}

#[test]
fn truncated_npy_names_the_file() {
    let dir = tempdir("bad_npy");
    write_llff(&dir, None);
    let p = dir.join("poses_bounds.npy");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 10]).unwrap();
    let msg = load_err(&dir);
    assert!(
        msg.contains("poses_bounds.npy") && msg.contains("truncated"),
        "{msg}"
    );
    std::fs::write(&p, b"not numpy").unwrap();
    let msg = load_err(&dir);
    assert!(
        msg.contains("poses_bounds.npy") && msg.contains("magic"),
        "{msg}"
    );
    std::fs::write(&p, write_npy_f64(&[4, 16], &[1.0; 64])).unwrap();
    assert!(load_err(&dir).contains("expected (N, 17)"));
}

#[test]
fn nan_pose_is_an_error() {
    let dir = tempdir("bad_nan");
    write_llff(&dir, Some(2));
    let msg = load_err(&dir);
    assert!(
        msg.contains("poses_bounds.npy") && msg.contains("pose 2") && msg.contains("non-finite"),
        "{msg}"
    );
}

#[test]
fn missing_image_is_an_error() {
    let dir = tempdir("bad_missing");
    write_llff(&dir, None);
    std::fs::remove_file(dir.join("images_8/img3.png")).unwrap();
    let msg = load_err(&dir);
    assert!(
        msg.contains("images_8") && msg.contains("3 images") && msg.contains("4 poses"),
        "{msg}"
    );
}

#[test]
fn mixed_image_sizes_are_an_error() {
    let dir = tempdir("bad_sizes");
    write_llff(&dir, None);
    image::RgbImage::new(10, 6)
        .save(dir.join("images_8/img2.png"))
        .unwrap();
    let msg = load_err(&dir);
    assert!(msg.contains("img2.png") && msg.contains("10x6"), "{msg}");
}

#[test]
fn corrupt_image_is_an_error() {
    let dir = tempdir("bad_png");
    write_llff(&dir, None);
    std::fs::write(dir.join("images_8/img1.png"), b"\x89PNG garbage").unwrap();
    let msg = load_err(&dir);
    assert!(msg.contains("img1.png") && msg.contains("decode"), "{msg}");
}

#[test]
fn corrupt_colmap_files_name_the_file() {
    let dir = tempdir("bad_colmap");
    let model = dir.join("sparse/0");
    std::fs::create_dir_all(&model).unwrap();
    std::fs::write(model.join("cameras.txt"), "1 PINHOLE 32 24 30 30 16\n").unwrap();
    std::fs::write(model.join("images.txt"), "1 1 0 0 0 0 0 0 1 a.png\n\n").unwrap();
    let msg = load_err(&dir);
    assert!(
        msg.contains("cameras.txt") && msg.contains("line 1"),
        "{msg}"
    );
    std::fs::write(model.join("cameras.txt"), "1 PINHOLE 32 24 30 30 16 12\n").unwrap();
    std::fs::write(model.join("images.txt"), "1 1 0 0 x 0 0 0 1 a.png\n\n").unwrap();
    let msg = load_err(&dir);
    assert!(
        msg.contains("images.txt") && msg.contains("field 5"),
        "{msg}"
    );
    std::fs::remove_file(model.join("images.txt")).unwrap();
    std::fs::write(model.join("images.bin"), [5u8, 0, 0, 0, 0, 0, 0, 0, 1, 2]).unwrap();
    let msg = load_err(&dir);
    assert!(msg.contains("images.bin"), "{msg}");
}

#[test]
fn unknown_scene_names_the_places_tried() {
    let root = tempdir("bad_root");
    let msg = format!(
        "{:#}",
        scene::resolve_scene_dir_in("nope", &root).unwrap_err()
    );
    assert!(
        msg.contains("nerf_llff_data") && msg.contains("GSD_DATA"),
        "{msg}"
    );
    std::fs::create_dir_all(root.join("nerf_synthetic/lego")).unwrap();
    let found = scene::resolve_scene_dir_in("lego", &root).unwrap();
    assert!(found.ends_with("nerf_synthetic/lego"));
    let msg = format!("{:#}", scene::detect_format(&found).unwrap_err());
    assert!(msg.contains("unknown scene format"), "{msg}");
}
