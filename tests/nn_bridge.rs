//! The buffer ↔ tensor bridge (src/nn/bridge.rs) against the CPU copy path: regions read
//! and summed exactly (also past one storage binding), the RGBA → RGB layout, and a
//! network-side gradient handed to the rasterizer backward giving the same Gaussian
//! gradients as the same image gradient uploaded from the host.

mod common;

use gsd::render::raster::{new_stats, GpuGrads, GpuSplats, Rasterizer};
use gsd::render::RenderSettings;

fn pattern(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / 65536.0 - 128.0
        })
        .collect()
}

#[test]
fn region_copy_and_add_match_the_host() {
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    let data = pattern(1000, 7);
    let buf = gpu.buffer_from("region", &data);
    // 3·5·7 values from element 100
    let t = ctx.tensor_from_buffer(&buf, 400, &[3, 5, 7]).unwrap();
    assert_eq!(ctx.to_vec(&t), data[100..205].to_vec());
    let add = pattern(105, 9);
    let a = ctx.from_slice(&add, &[3, 5, 7]).unwrap();
    ctx.add_into_buffer(&a, &buf, 400).unwrap();
    let got: Vec<f32> = gpu.read(&buf, 1000);
    let mut want = data.clone();
    for (w, x) in want[100..205].iter_mut().zip(&add) {
        *w += x;
    }
    assert_eq!(got, want, "only the region changes, by exactly the tensor");
    // errors, not panics, for regions that do not fit
    let e = ctx.tensor_from_buffer(&buf, 3996, &[2]).unwrap_err();
    assert!(format!("{e}").contains("past the end"), "{e}");
    let e = ctx.tensor_from_buffer(&buf, 2, &[2]).unwrap_err();
    assert!(format!("{e}").contains("multiple of 4"), "{e}");
}

#[test]
fn regions_beyond_one_binding() {
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    // a frame stack larger than a storage binding (128 MiB on lavapipe): frames are regions
    let limit = gpu.info.max_storage_binding.min(1 << 28);
    let frame = 64 * 48 * 4;
    let frames = (limit / (4 * frame as u64)) as usize + 2;
    let bytes = 4 * (frames * frame) as u64;
    assert!(bytes > gpu.info.max_storage_binding);
    let big = gpu.buffer("stack", bytes);
    let last = frames - 1;
    let off = 4 * (last * frame) as u64;
    let v = pattern(frame, 3);
    ctx.add_into_buffer(&ctx.from_slice(&v, &[48, 64, 4]).unwrap(), &big, off)
        .unwrap();
    ctx.add_into_buffer(&ctx.from_slice(&v, &[48, 64, 4]).unwrap(), &big, off)
        .unwrap();
    let got: Vec<f32> = gpu.read_at(&big, last * frame, frame);
    let want: Vec<f32> = v.iter().map(|x| x + x).collect();
    assert_eq!(got, want);
    let t = ctx.tensor_from_buffer(&big, off, &[48, 64, 4]).unwrap();
    assert_eq!(ctx.to_vec(&t), want);
}

#[test]
fn rgb_from_rgba_is_the_channel_permutation() {
    let ctx = common::ctx();
    let (h, w) = (5, 6);
    let v = pattern(h * w * 4, 1);
    let rgba = ctx.from_slice(&v, &[h, w, 4]).unwrap();
    let rgb = ctx.to_vec(&ctx.rgb_from_rgba(&rgba).unwrap());
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                assert_eq!(rgb[(c * h + y) * w + x], v[(y * w + x) * 4 + c]);
            }
        }
    }
    assert!(ctx.rgb_from_rgba(&ctx.zeros(&[4, 4, 3]).unwrap()).is_err());
}

/// Frames from several buffers stack in order; `rgba_from_rgb` is `rgb_from_rgba`'s adjoint:
/// ⟨rgb_from_rgba(a), g⟩ = ⟨a, rgba_from_rgb(g)⟩ for any a and g, with alpha 0.
#[test]
fn frames_stack_from_buffers_and_rgba_from_rgb_is_the_adjoint() {
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    let (f, h, w) = (3, 4, 5);
    let n = h * w * 4;
    let frames: Vec<Vec<f32>> = (0..f).map(|i| pattern(n + 8, i as u32)).collect();
    let bufs: Vec<_> = frames.iter().map(|d| gpu.buffer_from("frame", d)).collect();
    // every frame read from element 2 of its buffer
    let regions: Vec<_> = bufs.iter().map(|b| (b, 8u64)).collect();
    let t = ctx.tensor_from_buffers(&regions, &[h, w, 4]).unwrap();
    assert_eq!(t.shape(), &[f, h, w, 4]);
    let want: Vec<f32> = frames.iter().flat_map(|d| d[2..2 + n].to_vec()).collect();
    assert_eq!(ctx.to_vec(&t), want);
    let e = ctx.tensor_from_buffers(&regions, &[h, w, 5]).unwrap_err();
    assert!(format!("{e}").contains("past the end"), "{e}");

    let g = pattern(f * 3 * h * w, 42);
    let gt = ctx.from_slice(&g, &[f, 3, h, w]).unwrap();
    let back = ctx.to_vec(&ctx.rgba_from_rgb(&gt).unwrap());
    let fwd = ctx.to_vec(&ctx.rgb_from_rgba(&t).unwrap());
    let dot = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| *x as f64 * *y as f64)
            .sum::<f64>()
    };
    let (lhs, rhs) = (dot(&fwd, &g), dot(&want, &back));
    assert!(
        (lhs - rhs).abs() <= 1e-9 * lhs.abs().max(1.0),
        "{lhs} vs {rhs}"
    );
    assert!(
        back.iter().skip(3).step_by(4).all(|&a| a == 0.0),
        "alpha stays 0"
    );
    assert!(ctx.rgba_from_rgb(&ctx.zeros(&[4, 4, 4]).unwrap()).is_err());
}

/// Rendered image → tensor → loss Σ rgb·k → gradient → `v_img` → rasterizer backward, against
/// the same `v_img` built on the host: identical Gaussian gradients (the backward is
/// deterministic).
#[test]
fn network_gradient_reaches_the_gaussians() {
    let ctx = common::ctx();
    let gpu = &*ctx.gpu;
    let (w, h) = (40u32, 32u32);
    let (splats, cam) = common::splat::random_scene(11, 60, w, h);
    let r = Rasterizer::new(gpu);
    let gs = GpuSplats::upload(gpu, &splats).unwrap();
    let s = RenderSettings::default();
    let frame = r.forward(gpu, &gs, &cam, &s).unwrap();
    let (hh, ww) = (h as usize, w as usize);
    let px = hh * ww;

    let leaf = ctx
        .tensor_from_buffer(&frame.img, 0, &[hh, ww, 4])
        .unwrap()
        .with_grad();
    assert_eq!(ctx.to_vec(&leaf), gpu.read::<f32>(&frame.img, 4 * px));
    let rgb = ctx.rgb_from_rgba(&leaf).unwrap();
    let k = pattern(3 * px, 5);
    let kt = ctx.from_slice(&k, &[3, hh, ww]).unwrap();
    let loss = ctx.sum_all(&ctx.mul(&rgb, &kt).unwrap()).unwrap();
    let grads = ctx.backward(&loss).unwrap();
    let g = grads.get(&leaf).expect("leaf gradient");
    let v_img = gpu.buffer("v_img", 16 * px as u64);
    ctx.add_into_buffer(g, &v_img, 0).unwrap();

    let mut host = vec![0f32; 4 * px];
    for c in 0..3 {
        for p in 0..px {
            host[4 * p + c] = k[c * px + p];
        }
    }
    assert_eq!(gpu.read::<f32>(&v_img, 4 * px), host);
    let v_depth = gpu.buffer_from("v_depth", &vec![0f32; px]);
    let backward = |v: &wgpu::Buffer| {
        let g = GpuGrads::new(gpu, &gs);
        let stats = new_stats(gpu, gs.n);
        r.backward(gpu, &gs, &frame, v, &v_depth, &g, &stats);
        g.download(gpu, &gs)
    };
    let via_bridge = backward(&v_img);
    let via_host = backward(&gpu.buffer_from("v_img_host", &host));
    assert_eq!(via_bridge.means, via_host.means);
    assert_eq!(via_bridge.opacities, via_host.opacities);
    assert_eq!(via_bridge.sh, via_host.sh);
    assert!(
        via_bridge.means.iter().any(|&x| x != 0.0),
        "gradients reach the means"
    );
}
