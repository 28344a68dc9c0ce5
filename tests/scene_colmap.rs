//! COLMAP sparse models (.txt and .bin fixtures written here) and the
//! COLMAP scene loader.

mod common;

use gsd::scene::colmap::{self, ColmapCamera, ColmapImage, ColmapPoints};
use gsd::scene::{self, make_split, LoadOptions, SceneFormat, ViewCount};
use std::fmt::Write;
use std::path::{Path, PathBuf};

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_test_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// OpenCV world-to-camera of a camera at `c` looking at the origin.
fn look_at(c: [f64; 3]) -> ([[f64; 3]; 3], [f64; 3]) {
    let norm = |v: [f64; 3]| {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        v.map(|x| x / n)
    };
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let z = norm(c.map(|v| -v));
    let x = norm(cross(z, [0.0, 0.0, 1.0]));
    let y = cross(z, x);
    let r = [x, y, z];
    let t = [0, 1, 2].map(|i| -(r[i][0] * c[0] + r[i][1] * c[1] + r[i][2] * c[2]));
    (r, t)
}

/// Quaternion (w, x, y, z) of a rotation matrix (w > 0 branch is enough
/// for the look-at cameras used here, checked by the round trip below).
fn rotmat_to_qvec(r: [[f64; 3]; 3]) -> [f64; 4] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let s = (tr + 1.0).sqrt() * 2.0;
    [
        0.25 * s,
        (r[2][1] - r[1][2]) / s,
        (r[0][2] - r[2][0]) / s,
        (r[1][0] - r[0][1]) / s,
    ]
}

fn fixture_model() -> (Vec<ColmapCamera>, Vec<ColmapImage>, ColmapPoints) {
    let cams = vec![ColmapCamera {
        id: 1,
        model: "PINHOLE".into(),
        width: 32,
        height: 24,
        params: vec![30.0, 31.0, 16.0, 12.0],
    }];
    let centers = [[0.5, -4.0, 0.3], [-0.5, -4.0, 0.2], [0.0, -3.5, 0.8]];
    let images = centers
        .iter()
        .enumerate()
        .map(|(i, &c)| {
            let (r, t) = look_at(c);
            ColmapImage {
                id: i as u32 + 1,
                qvec: rotmat_to_qvec(r),
                tvec: t,
                camera_id: 1,
                // Written out of name order: the loader sorts by name.
                name: format!("img_{}.png", 2 - i),
            }
        })
        .collect();
    let mut pts = ColmapPoints::default();
    for k in 0..50 {
        let a = k as f32 * 0.37;
        pts.xyz
            .push([0.3 * a.sin(), 0.3 * a.cos(), 0.01 * k as f32 - 0.25]);
        pts.rgb.push([k as f32 / 50.0, 0.2, 0.8]);
    }
    (cams, images, pts)
}

fn model_txt(cams: &[ColmapCamera], images: &[ColmapImage], pts: &ColmapPoints) -> [String; 3] {
    let mut c = String::from("# Camera list\n");
    for cam in cams {
        let p: Vec<String> = cam.params.iter().map(|v| v.to_string()).collect();
        let _ = writeln!(
            c,
            "{} {} {} {} {}",
            cam.id,
            cam.model,
            cam.width,
            cam.height,
            p.join(" ")
        );
    }
    let mut im = String::from("# Image list with two lines of data per image:\n");
    for img in images {
        let q = img.qvec;
        let t = img.tvec;
        let _ = writeln!(
            im,
            "{} {} {} {} {} {} {} {} {} {}",
            img.id, q[0], q[1], q[2], q[3], t[0], t[1], t[2], img.camera_id, img.name
        );
        let _ = writeln!(im, "10.5 11.5 -1");
    }
    let mut p = String::from("# 3D point list\n");
    for (i, (x, c)) in pts.xyz.iter().zip(&pts.rgb).enumerate() {
        let c = c.map(|v| (v * 255.0).round() as u8);
        let _ = writeln!(
            p,
            "{} {} {} {} {} {} {} 0.5 1 0 2 0",
            i + 1,
            x[0],
            x[1],
            x[2],
            c[0],
            c[1],
            c[2]
        );
    }
    [c, im, p]
}

fn write_txt_model(dir: &Path) {
    let (cams, images, pts) = fixture_model();
    let [c, im, p] = model_txt(&cams, &images, &pts);
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("cameras.txt"), c).unwrap();
    std::fs::write(dir.join("images.txt"), im).unwrap();
    std::fs::write(dir.join("points3D.txt"), p).unwrap();
}

fn write_bin_model(dir: &Path) {
    let (cams, images, pts) = fixture_model();
    let (c, im, p) = colmap::write_model_bin(&cams, &images, &pts).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("cameras.bin"), c).unwrap();
    std::fs::write(dir.join("images.bin"), im).unwrap();
    std::fs::write(dir.join("points3D.bin"), p).unwrap();
}

fn write_png(path: &Path, w: u32, h: u32, value: u8) {
    let img = image::RgbImage::from_pixel(w, h, image::Rgb([value, value / 2, 255 - value]));
    img.save(path).unwrap();
}

#[test]
fn txt_and_bin_models_agree() {
    let root = tempdir("colmap_txt_bin");
    write_txt_model(&root.join("txt"));
    write_bin_model(&root.join("bin"));
    for part in ["txt", "bin"] {
        let d = root.join(part);
        let (cams, images, pts) = fixture_model();
        assert_eq!(colmap::read_cameras(&d).unwrap().unwrap(), cams, "{part}");
        let got = colmap::read_images(&d).unwrap().unwrap();
        assert_eq!(got.len(), 3);
        for (a, b) in got.iter().zip(&images) {
            assert_eq!(a.name, b.name);
            assert_eq!(a.camera_id, b.camera_id);
            for k in 0..4 {
                assert!((a.qvec[k] - b.qvec[k]).abs() < 1e-9);
            }
        }
        let p = colmap::read_points3d(&d).unwrap().unwrap();
        assert_eq!(p.xyz.len(), pts.xyz.len());
        for (a, b) in p.xyz.iter().zip(&pts.xyz) {
            assert!((a[0] - b[0]).abs() < 1e-5 && (a[2] - b[2]).abs() < 1e-5);
        }
    }
}

#[test]
fn quaternion_round_trip() {
    let (r, _) = look_at([0.5, -4.0, 0.3]);
    let back = colmap::qvec_to_rotmat(rotmat_to_qvec(r));
    for i in 0..3 {
        for j in 0..3 {
            assert!((back[i][j] - r[i][j]).abs() < 1e-9);
        }
    }
}

#[test]
fn colmap_scene_loads_scales_intrinsics_and_projects_points() {
    for part in ["txt", "bin"] {
        let root = tempdir(&format!("colmap_scene_{part}"));
        if part == "txt" {
            write_txt_model(&root.join("sparse/0"));
        } else {
            write_bin_model(&root.join("sparse/0"));
        }
        // Full-size images/ and half-size images_2/ (Mip-NeRF360 layout).
        for (dir, w, h) in [("images", 32, 24), ("images_2", 16, 12)] {
            std::fs::create_dir_all(root.join(dir)).unwrap();
            for i in 0..3 {
                write_png(
                    &root.join(dir).join(format!("img_{i}.png")),
                    w,
                    h,
                    40 * i as u8,
                );
            }
        }
        assert_eq!(scene::detect_format(&root).unwrap(), SceneFormat::Colmap);
        let opts = LoadOptions {
            resolution: Some(2),
            ..Default::default()
        };
        let s = scene::load_scene(root.to_str().unwrap(), &opts).unwrap();
        assert_eq!(s.views.len(), 3);
        let names: Vec<&str> = s.views.iter().map(|v| v.name.as_str()).collect();
        assert_eq!(names, ["img_0.png", "img_1.png", "img_2.png"]);
        let c = s.views[0].camera;
        assert_eq!((c.width, c.height), (16, 12));
        assert!((c.fx - 15.0).abs() < 1e-5 && (c.fy - 15.5).abs() < 1e-5);
        assert!((c.cx - 8.0).abs() < 1e-5 && (c.cy - 6.0).abs() < 1e-5);
        // img_0 is the third image of the file: camera at (0, -3.5, 0.8).
        let centre = c.center();
        assert!(
            (centre[1] + 3.5).abs() < 1e-4 && (centre[2] - 0.8).abs() < 1e-4,
            "{centre:?}"
        );
        // The points near the origin project near the image centre.
        let m = &c.world_to_camera;
        let p = [0.0f32, 0.0, 0.0];
        let z = m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3];
        let u = c.fx * m[0][3] / z + c.cx;
        let v = c.fy * m[1][3] / z + c.cy;
        assert!(
            z > 3.0 && (u - 8.0).abs() < 1.0 && (v - 6.0).abs() < 1.0,
            "z {z} u {u} v {v}"
        );
        assert_eq!(s.points.as_ref().unwrap().positions.len(), 50);
        assert!(s.views.iter().all(|v| v.bounds.is_some()));
        let split = make_split(&s, ViewCount::Few(2)).unwrap();
        assert_eq!(split.test, vec![0]);
        assert_eq!(split.train, vec![1, 2]);
    }
}

#[test]
fn distorted_camera_is_refused_with_undistorter_hint() {
    let cam = ColmapCamera {
        id: 1,
        model: "OPENCV".into(),
        width: 32,
        height: 24,
        params: vec![30.0, 30.0, 16.0, 12.0, 0.1, 0.0, 0.0, 0.0],
    };
    let msg = format!("{:#}", cam.pinhole().unwrap_err());
    assert!(msg.contains("colmap image_undistorter"), "{msg}");
    // Zero distortion is a pinhole camera.
    for (model, params) in [
        ("SIMPLE_RADIAL", vec![30.0, 16.0, 12.0, 0.0]),
        ("RADIAL", vec![30.0, 16.0, 12.0, 0.0, 0.0]),
        ("SIMPLE_PINHOLE", vec![30.0, 16.0, 12.0]),
    ] {
        let c = ColmapCamera {
            model: model.into(),
            params,
            ..cam.clone()
        };
        assert_eq!(c.pinhole().unwrap(), [30.0, 30.0, 16.0, 12.0], "{model}");
    }
    // Wrong parameter count: an error, not a panic.
    let bad = ColmapCamera {
        params: vec![1.0],
        ..cam
    };
    assert!(bad.pinhole().is_err());
}

#[test]
fn fern_cameras_bin_reads() {
    let Some(bin) = common::data("llff/fern/sparse/0/cameras.bin") else {
        return;
    };
    let d = bin.parent().unwrap().to_path_buf();
    let cams = colmap::read_cameras(&d).unwrap().unwrap();
    assert_eq!(cams.len(), 1);
    assert_eq!(cams[0].model, "SIMPLE_RADIAL");
    assert_eq!((cams[0].width, cams[0].height), (4032, 3024));
}

#[test]
fn jpg_images_are_listed_and_read() {
    // Mip-NeRF360 ships upper-case .JPG files.
    let dir = tempdir("colmap_jpg");
    let img = image::RgbImage::from_pixel(16, 8, image::Rgb([200, 100, 50]));
    img.save(dir.join("DSC0001.JPG")).unwrap();
    img.save(dir.join("DSC0000.jpg")).unwrap();
    let files = scene::image_io::list_images(&dir).unwrap();
    assert_eq!(files.len(), 2);
    assert!(files[0].ends_with("DSC0000.jpg"));
    let got = scene::image_io::read_rgb(&files[1]).unwrap();
    assert_eq!((got.width, got.height), (16, 8));
    assert!((got.data[0] - 200.0 / 255.0).abs() < 0.03);
}
