//! The binary parsers (.npy, .npz, COLMAP .bin, PLY) on thousands of random
//! and truncated inputs derived from real files: Err or Ok, never a panic.

mod common;

use gsd::scene::colmap::{self, ColmapCamera, ColmapImage, ColmapPoints};
use gsd::scene::{init, npy};
use std::panic::catch_unwind;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn data_file(rel: &str) -> Option<Vec<u8>> {
    let p = common::data(rel)?;
    Some(std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
}

/// Truncations, bit flips, overwritten runs (often length fields) and
/// pure noise, all from `seed` bytes.
fn mutants(seed: &[u8], count: usize, rng: &mut Rng) -> Vec<Vec<u8>> {
    (0..count)
        .map(|k| {
            let mut b = seed.to_vec();
            match k % 5 {
                0 => b.truncate(rng.below(seed.len() + 1)),
                1 => {
                    for _ in 0..1 + rng.below(8) {
                        let i = rng.below(b.len());
                        if let Some(x) = b.get_mut(i) {
                            *x ^= 1 << rng.below(8);
                        }
                    }
                }
                2 => {
                    // Overwrite 8 bytes early in the file (headers and counts).
                    let i = rng.below(b.len().min(64));
                    for j in i..(i + 8).min(b.len()) {
                        b[j] = rng.next() as u8;
                    }
                }
                3 => {
                    let i = rng.below(b.len());
                    b.truncate(i);
                    b.extend((0..rng.below(64)).map(|_| rng.next() as u8));
                }
                _ => b = (0..rng.below(256)).map(|_| rng.next() as u8).collect(),
            }
            b
        })
        .collect()
}

fn no_panic<T>(name: &str, inputs: &[Vec<u8>], parse: fn(&[u8]) -> anyhow::Result<T>) {
    for (i, b) in inputs.iter().enumerate() {
        let r = catch_unwind(|| {
            let _ = parse(b);
        });
        assert!(r.is_ok(), "{name}: input {i} ({} bytes) panicked", b.len());
    }
}

fn small_model() -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let cams = vec![ColmapCamera {
        id: 1,
        model: "OPENCV".into(),
        width: 64,
        height: 48,
        params: vec![50.0, 50.0, 32.0, 24.0, 0.0, 0.0, 0.0, 0.0],
    }];
    let images = (0..4)
        .map(|i| ColmapImage {
            id: i + 1,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [i as f64, 0.0, 1.0],
            camera_id: 1,
            name: format!("im{i}.png"),
        })
        .collect::<Vec<_>>();
    let pts = ColmapPoints {
        xyz: (0..40).map(|i| [i as f32, 1.0, 2.0]).collect(),
        rgb: vec![[0.5, 0.5, 0.5]; 40],
    };
    colmap::write_model_bin(&cams, &images, &pts).unwrap()
}

#[test]
fn fuzz_binary_parsers() {
    let start = std::time::Instant::now();
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let (cams, images, pts) = small_model();
    let npy_seed = data_file("llff/fern/poses_bounds.npy")
        .unwrap_or_else(|| npy::write_npy_f64(&[20, 17], &[1.5; 340]));
    no_panic("npy", &mutants(&npy_seed, 3000, &mut rng), npy::parse_npy);

    let npz_seed = npy::write_npz(&[
        ("world_mat_0", npy::write_npy_f64(&[4, 4], &[2.0; 16])),
        ("scale_mat_0", npy::write_npy_f64(&[4, 4], &[1.0; 16])),
    ]);
    no_panic("npz", &mutants(&npz_seed, 3000, &mut rng), npy::parse_npz);

    let real_cams = data_file("llff/fern/sparse/0/cameras.bin").unwrap_or(cams.clone());
    no_panic(
        "cameras.bin",
        &mutants(&real_cams, 2000, &mut rng),
        colmap::parse_cameras_bin,
    );
    no_panic(
        "cameras.bin",
        &mutants(&cams, 2000, &mut rng),
        colmap::parse_cameras_bin,
    );
    no_panic(
        "images.bin",
        &mutants(&images, 3000, &mut rng),
        colmap::parse_images_bin,
    );
    no_panic(
        "points3D.bin",
        &mutants(&pts, 3000, &mut rng),
        colmap::parse_points3d_bin,
    );
    if let Some(real) = data_file("llff/fern/sparse/0/points3D.bin") {
        // The whole file a few times (its length fields), then its first
        // 32 KiB (cheap enough to mutate thousands of times).
        assert!(colmap::parse_points3d_bin(&real).is_ok());
        no_panic(
            "points3D.bin",
            &mutants(&real, 40, &mut rng),
            colmap::parse_points3d_bin,
        );
        let head = &real[..real.len().min(32 << 10)];
        no_panic(
            "points3D.bin",
            &mutants(head, 3000, &mut rng),
            colmap::parse_points3d_bin,
        );
    }
    let ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n\
        property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
        property uchar blue\nend_header\n"
        .iter()
        .copied()
        .chain((0..3).flat_map(|_| [0u8, 0, 128, 63, 0, 0, 0, 64, 0, 0, 64, 64, 1, 2, 3]))
        .collect::<Vec<u8>>();
    assert_eq!(init::parse_points_ply(&ply).unwrap().positions.len(), 3);
    no_panic(
        "ply",
        &mutants(&ply, 3000, &mut rng),
        init::parse_points_ply,
    );
    let secs = start.elapsed().as_secs_f32();
    println!("fuzzing took {secs:.2} s");
    assert!(secs < 30.0, "fuzzing is too slow: {secs} s");
}
