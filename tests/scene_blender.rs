//! Blender / nerfstudio transforms json (fixtures written here).

use gsd::scene::split::BLENDER_TRAIN_IDS;
use gsd::scene::{self, make_split, LoadOptions, SceneFormat, Subset, ViewCount};
use serde_json::json;
use std::path::{Path, PathBuf};

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_test_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// OpenGL camera-to-world of a camera at (0, -4, 0) looking at the origin
/// (+y in world), up = +z: x right, y up, z backwards.
fn c2w(x_shift: f64) -> serde_json::Value {
    json!([
        [1.0, 0.0, 0.0, x_shift],
        [0.0, 0.0, -1.0, -4.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0]
    ])
}

/// Half-transparent red RGBA 4×4 images.
fn write_rgba(path: &Path) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::RgbaImage::from_pixel(4, 4, image::Rgba([255, 0, 0, 128]))
        .save(path)
        .unwrap();
}

fn write_blender(dir: &Path, train: usize, test: usize) {
    for (split, n) in [("train", train), ("test", test)] {
        let frames: Vec<_> = (0..n)
            .map(|i| {
                write_rgba(&dir.join(split).join(format!("r_{i}.png")));
                json!({"file_path": format!("./{split}/r_{i}"), "transform_matrix": c2w(i as f64 * 0.01)})
            })
            .collect();
        let j = json!({"camera_angle_x": 0.6911112070083618, "frames": frames});
        std::fs::write(dir.join(format!("transforms_{split}.json")), j.to_string()).unwrap();
    }
}

#[test]
fn blender_loads_composites_and_converts_axes() {
    let dir = tempdir("blender_lego");
    write_blender(&dir, 100, 16);
    assert_eq!(scene::detect_format(&dir).unwrap(), SceneFormat::Blender);
    let opts = LoadOptions {
        resolution: Some(1),
        background: [0.0, 0.0, 1.0],
        ..Default::default()
    };
    let s = scene::load_scene(dir.to_str().unwrap(), &opts).unwrap();
    assert_eq!(s.views.len(), 116);
    let v = &s.views[0];
    assert_eq!(v.subset, Subset::Train);
    let c = v.camera;
    let fx = 0.5 * 4.0 / (0.5f32 * 0.691_111_2).tan();
    assert!((c.fx - fx).abs() < 1e-3 && (c.cx - 2.0).abs() < 1e-6);
    // RGBA over blue: rgb·a + bg·(1−a).
    let a = 128.0 / 255.0;
    assert!((v.image[0] - a).abs() < 1e-5 && (v.image[2] - (1.0 - a)).abs() < 1e-5);
    // The origin is straight ahead in OpenCV axes, 4 units away; world +z
    // (up) is camera −y (up in the image).
    let m = &c.world_to_camera;
    assert!((m[2][3] - 4.0).abs() < 1e-6 && m[0][3].abs() < 1e-6);
    assert!((m[1][2] + 1.0).abs() < 1e-6, "{m:?}");
    assert!((c.center()[1] + 4.0).abs() < 1e-6);

    let split = make_split(&s, ViewCount::Few(8)).unwrap();
    let ids: Vec<usize> = split.train.iter().map(|&i| s.views[i].id).collect();
    assert_eq!(ids, BLENDER_TRAIN_IDS);
    assert!(split
        .train
        .iter()
        .all(|&i| s.views[i].subset == Subset::Train));
    let test_ids: Vec<usize> = split.test.iter().map(|&i| s.views[i].id).collect();
    assert_eq!(test_ids, vec![0, 8]);
    assert!(split
        .test
        .iter()
        .all(|&i| s.views[i].subset == Subset::Test));
    assert_eq!(make_split(&s, ViewCount::All).unwrap().train.len(), 100);
    assert!(make_split(&s, ViewCount::Few(9)).is_err());
}

#[test]
fn blender_half_resolution_scales_focal() {
    let dir = tempdir("blender_half");
    write_blender(&dir, 3, 1);
    let opts = LoadOptions {
        resolution: Some(2),
        ..Default::default()
    };
    let s = scene::load_scene(dir.to_str().unwrap(), &opts).unwrap();
    let c = s.views[0].camera;
    assert_eq!((c.width, c.height), (2, 2));
    let fx = 0.5 * 2.0 / (0.5f32 * 0.691_111_2).tan();
    assert!((c.fx - fx).abs() < 1e-3);
    assert!(
        make_split(&s, ViewCount::Few(2)).is_err(),
        "train split has no id 26"
    );
}

#[test]
fn nerfstudio_transforms_with_focal_lengths() {
    let dir = tempdir("nerfstudio");
    let frames: Vec<_> = (0..3)
        .map(|i| {
            write_rgba(&dir.join(format!("images/f{i}.png")));
            json!({"file_path": format!("images/f{i}.png"), "transform_matrix": c2w(0.1 * i as f64)})
        })
        .collect();
    let j =
        json!({"fl_x": 8.0, "fl_y": 9.0, "cx": 1.5, "cy": 2.5, "w": 4, "h": 4, "frames": frames});
    std::fs::write(dir.join("transforms.json"), j.to_string()).unwrap();
    let opts = LoadOptions {
        resolution: Some(2),
        ..Default::default()
    };
    let s = scene::load_scene(dir.to_str().unwrap(), &opts).unwrap();
    let c = s.views[1].camera;
    assert_eq!((c.fx, c.fy, c.cx, c.cy), (4.0, 4.5, 0.75, 1.25));
    assert_eq!(s.views[1].subset, Subset::All);
    assert!(s.views[1].bounds.is_none());
}

#[test]
fn blender_bad_json_and_missing_image_name_the_file() {
    let dir = tempdir("blender_bad");
    write_blender(&dir, 3, 1);
    std::fs::remove_file(dir.join("train/r_1.png")).unwrap();
    let msg = format!("{:#}", scene::blender::load(&dir, 1, [1.0; 3]).unwrap_err());
    assert!(msg.contains("r_1.png") && msg.contains("missing"), "{msg}");
    std::fs::write(dir.join("transforms_train.json"), "{\"frames\": [").unwrap();
    let msg = format!("{:#}", scene::blender::load(&dir, 1, [1.0; 3]).unwrap_err());
    assert!(
        msg.contains("transforms_train.json") && msg.contains("invalid JSON"),
        "{msg}"
    );
    std::fs::write(
        dir.join("transforms_train.json"),
        json!({"camera_angle_x": 0.5, "frames": [{"file_path": "./train/r_0", "transform_matrix": [[1, 0], [0, 1]]}]}).to_string(),
    )
    .unwrap();
    let msg = format!("{:#}", scene::blender::load(&dir, 1, [1.0; 3]).unwrap_err());
    assert!(
        msg.contains("transforms_train.json") && msg.contains("frame 0"),
        "{msg}"
    );
}
