//! DTU's masked metrics (`gsd eval --masks DIR`, RegNeRF's protocol as DNGaussian's
//! metrics_dtu.py scores it): PSNR over the mask's pixels and SSIM of the images composited
//! onto white, against a float64 computation; masks read from a folder, resized by a whole
//! factor or refused, and a missing mask named.

use gsd::eval::metrics::{composite_on_white, load_mask};
use gsd::eval::score::score_masked;
use gsd::loss::ssim_skimage;
use gsd::render::camera::Camera;
use gsd::scene::{Subset, View};
use std::path::{Path, PathBuf};

const W: usize = 16;
const H: usize = 12;

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_test_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Deterministic values in [0, 1) (a 64-bit LCG).
fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32) / (1u64 << 24) as f32
        })
        .collect()
}

/// Object in the middle (1), background (0), and a soft edge column (0.5).
fn mask() -> Vec<f32> {
    (0..W * H)
        .map(|i| {
            let (x, y) = (i % W, i / W);
            match (x, y) {
                (4..=10, 3..=8) => 1.0,
                (11, 3..=8) => 0.5,
                _ => 0.0,
            }
        })
        .collect()
}

fn view(w: u32, h: u32, name: &str) -> View {
    View {
        name: name.into(),
        id: 0,
        subset: Subset::All,
        camera: Camera {
            width: w,
            height: h,
            fx: 1.0,
            fy: 1.0,
            cx: 0.0,
            cy: 0.0,
            world_to_camera: [[0.0; 4]; 4],
        },
        image: vec![0.0; (3 * w * h) as usize],
        mask: None,
        bounds: None,
    }
}

fn save_gray(path: &Path, px: Vec<u8>, w: u32, h: u32) {
    image::GrayImage::from_raw(w, h, px)
        .unwrap()
        .save(path)
        .unwrap();
}

#[test]
fn masked_psnr_over_mask_pixels_and_ssim_of_white_composites_match_f64() {
    let (pred, gt, m) = (noise(3 * W * H, 1), noise(3 * W * H, 2), mask());
    let s = score_masked(&pred, &gt, &m, W, H).unwrap();
    // PSNR: the 7×6 pixels with m == 1, all three channels; the soft edge does not count
    let (mut se, mut n) = (0.0f64, 0usize);
    for i in 0..W * H {
        if m[i] == 1.0 {
            for c in 0..3 {
                se += (pred[3 * i + c] as f64 - gt[3 * i + c] as f64).powi(2);
                n += 1;
            }
        }
    }
    assert_eq!(n, 7 * 6 * 3);
    let want = 10.0 * (1.0 / (se / n as f64)).log10();
    assert!((s.psnr - want).abs() < 1e-9, "psnr {} vs {want}", s.psnr);
    // SSIM of x·m + (1 − m), composited here in f64
    let comp = |x: &[f32]| -> Vec<f32> {
        (0..3 * W * H)
            .map(|k| {
                let mm = m[k / 3] as f64;
                (x[k] as f64 * mm + (1.0 - mm)) as f32
            })
            .collect()
    };
    let (cp, cg) = (comp(&pred), comp(&gt));
    assert_eq!(composite_on_white(&pred, &m), cp);
    let want = ssim_skimage(&cp, &cg, W, H, 3);
    assert!((s.ssim - want).abs() < 1e-12, "ssim {} vs {want}", s.ssim);
    // the background is white on both sides: the masked SSIM is far above the raw one
    let raw = ssim_skimage(&pred, &gt, W, H, 3);
    assert!(s.ssim > raw + 0.2, "masked {} raw {raw}", s.ssim);
    // background differences do not change either number
    let mut pred2 = pred.clone();
    for i in 0..W * H {
        if m[i] == 0.0 {
            pred2[3 * i..3 * i + 3].fill(0.9);
        }
    }
    assert_eq!(score_masked(&pred2, &gt, &m, W, H).unwrap(), s);
}

#[test]
fn mask_without_object_pixels_is_an_error() {
    let img = noise(3 * W * H, 3);
    let e = score_masked(&img, &img, &vec![0.5; W * H], W, H).unwrap_err();
    assert!(format!("{e:#}").contains("no pixel equal to 1"), "{e:#}");
}

#[test]
fn masks_are_read_by_view_index_and_downsampled_by_a_whole_factor() {
    let dir = tempdir("eval_masks_read");
    // view 2 at 4×3; its mask at 8×6 (2×): the left half object, one 2×2 block half set
    let mut px = vec![0u8; 8 * 6];
    for y in 0..6 {
        for x in 0..4 {
            px[y * 8 + x] = 255;
        }
    }
    px[4] = 255;
    px[8 + 5] = 255;
    save_gray(&dir.join("002.png"), px, 8, 6);
    let v = view(4, 3, "rect_003_3_r5000.png");
    let m = load_mask(&dir, &v, 2).unwrap();
    let row = [1.0, 1.0, 0.5, 0.0];
    let want: Vec<f32> = [row, [1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]].concat();
    assert_eq!(m, want);
    // same size: read as is; found by the image's name too
    save_gray(&dir.join("rect_003_3_r5000.png"), vec![255; 12], 4, 3);
    assert_eq!(load_mask(&dir, &v, 7).unwrap(), vec![1.0; 12]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn mask_of_another_size_or_missing_is_refused_naming_the_file() {
    let dir = tempdir("eval_masks_bad");
    save_gray(&dir.join("000.png"), vec![255; 10 * 6], 10, 6);
    let v = view(4, 3, "000000.png");
    let e = format!("{:#}", load_mask(&dir, &v, 0).unwrap_err());
    assert!(
        e.contains(&dir.join("000.png").display().to_string()) && e.contains("10x6"),
        "{e}"
    );
    let e = format!("{:#}", load_mask(&dir, &v, 5).unwrap_err());
    assert!(
        e.contains(&dir.join("005.png").display().to_string()) && e.contains("missing"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn masks_flag_parses_for_one_run() {
    use clap::Parser;
    use gsd::cli::{Cli, Command};
    let cli = Cli::try_parse_from(["gsd", "eval", "--run", "r", "--masks", "scan8/mask"]).unwrap();
    let Command::Eval(a) = cli.command else {
        panic!("not eval")
    };
    assert_eq!(a.masks, Some(PathBuf::from("scan8/mask")));
    assert!(Cli::try_parse_from(["gsd", "eval", "--table", "j", "--masks", "m"]).is_err());
}
