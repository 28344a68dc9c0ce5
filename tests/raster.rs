//! GPU rasterizer against independent references: gsplat CUDA fixtures, the f64 CPU renderer,
//! and finite differences of the f64 forward.

mod common;

use common::splat::{load_gsplat_case, random_scene};
use common::{gpu, max_abs_diff, rel_err, to_f64};
use gsd::gpu::Gpu;
use gsd::render::raster::{
    new_stats, supported_pixels_per_thread, Frame, GpuGrads, GpuSplats, RasterKernel, Rasterizer,
};
use gsd::render::reference::{fd_gradients, render_f64, RefParams};
use gsd::render::{Camera, RenderSettings};
use gsd::splat::Splats;

struct Run {
    img: Vec<f32>,
    depth: Vec<f32>,
    grads: Option<(Splats, Vec<f32>)>,
}

/// Forward, and backward when upstream gradients are given ([H*W*4], [H*W]).
fn run(
    gpu: &Gpu,
    splats: &Splats,
    cam: &Camera,
    s: &RenderSettings,
    v: Option<(&[f32], &[f32])>,
) -> Run {
    let r = Rasterizer::new(gpu);
    let gs = GpuSplats::upload(gpu, splats).unwrap();
    let f: Frame = r.forward(gpu, &gs, cam, s).unwrap();
    let px = (cam.width * cam.height) as usize;
    let img = gpu.read(&f.img, 4 * px);
    let depth = gpu.read(&f.depth, px);
    let grads = v.map(|(v_img, v_depth)| {
        let vi = gpu.buffer_from("v_img", v_img);
        let vd = gpu.buffer_from("v_depth", v_depth);
        let g = GpuGrads::new(gpu, &gs);
        let stats = new_stats(gpu, gs.n);
        r.backward(gpu, &gs, &f, &vi, &vd, &g, &stats);
        (g.download(gpu, &gs), gpu.read(&g.proj2d, 5 * splats.len()))
    });
    Run { img, depth, grads }
}

fn column(v: &[f32], stride: usize, cols: std::ops::Range<usize>) -> Vec<f32> {
    v.chunks_exact(stride)
        .flat_map(|c| c[cols.clone()].to_vec())
        .collect()
}

fn check_rel(name: &str, ours: &[f32], reference: &[f32], tol: f64) {
    let e = rel_err(&to_f64(ours), &to_f64(reference));
    println!("{name}: rel err {e:.2e}");
    assert!(e <= tol, "{name}: relative error {e:.3e} > {tol:.0e}");
}

#[test]
fn matches_gsplat_fixtures() {
    let gpu = gpu();
    for name in ["tiny_case", "basic_case"] {
        let Some(case) = load_gsplat_case(name) else {
            return;
        };
        let s = RenderSettings {
            detach_view_dir: true,
            ..Default::default()
        };
        let zero_depth = vec![0.0; (case.cam.width * case.cam.height) as usize];
        let out = run(
            &gpu,
            &case.splats,
            &case.cam,
            &s,
            Some((&case.v_out_img, &zero_depth)),
        );
        let e = max_abs_diff(&to_f64(&out.img), &to_f64(&case.out_img));
        println!("{name}: image max abs err {e:.2e}");
        assert!(e <= 1e-4, "{name}: image error {e}");
        let (g, proj2d) = out.grads.unwrap();
        check_rel(
            &format!("{name} v_xy"),
            &column(&proj2d, 5, 0..2),
            &case.v_xy,
            1e-3,
        );
        check_rel(
            &format!("{name} v_conics"),
            &column(&proj2d, 5, 2..5),
            &case.v_conics,
            1e-3,
        );
        check_rel(&format!("{name} v_coeffs"), &g.sh, &case.v_coeffs, 1e-3);
        check_rel(
            &format!("{name} v_opacities"),
            &g.opacities,
            &case.v_opacities,
            1e-3,
        );
        check_rel(
            &format!("{name} v_scales"),
            &g.log_scales,
            &case.v_scales,
            1e-3,
        );
        check_rel(&format!("{name} v_quats"), &g.quats, &case.v_quats, 1e-3);
        check_rel(&format!("{name} v_means"), &g.means, &case.v_means, 1e-3);
    }
}

#[test]
fn forward_matches_f64_reference_on_awkward_scenes() {
    let gpu = gpu();
    for (seed, n, w, h, deg) in [
        (1u64, 300usize, 128u32, 96u32, 3u32),
        (2, 500, 77, 53, 2),
        (3, 200, 40, 33, 0),
    ] {
        let (splats, cam) = random_scene(seed, n, w, h);
        let s = RenderSettings {
            sh_degree: deg,
            background: [0.2, 0.5, 0.9],
            ..Default::default()
        };
        let out = run(&gpu, &splats, &cam, &s, None);
        let r = render_f64(&splats, &cam, &s);
        let rgb = column(&out.img, 4, 0..3);
        let alpha = column(&out.img, 4, 3..4);
        let e_rgb = max_abs_diff(&to_f64(&rgb), &r.rgb);
        let e_a = max_abs_diff(&to_f64(&alpha), &r.alpha);
        // depth is Σw·z with z up to ~10: compare relative to the depth scale
        let e_d = max_abs_diff(&to_f64(&out.depth), &r.depth) / 10.0;
        println!("seed {seed}: rgb {e_rgb:.2e} alpha {e_a:.2e} depth/10 {e_d:.2e}");
        assert!(
            e_rgb <= 1e-4 && e_a <= 1e-4 && e_d <= 1e-4,
            "seed {seed}: forward mismatch"
        );
    }
}

/// Random upstream gradients for rgb, alpha and depth (a fixed linear loss).
fn upstream(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut rng = common::splat::Rng::new(seed);
    let rgb = (0..3 * n).map(|_| rng.range(-1.0, 1.0) as f64).collect();
    let a = (0..n).map(|_| rng.range(-1.0, 1.0) as f64).collect();
    let d = (0..n).map(|_| 0.1 * rng.range(-1.0, 1.0) as f64).collect();
    (rgb, a, d)
}

fn pack_img(rgb: &[f64], a: &[f64]) -> Vec<f32> {
    rgb.chunks_exact(3)
        .zip(a)
        .flat_map(|(c, a)| [c[0] as f32, c[1] as f32, c[2] as f32, *a as f32])
        .collect()
}

fn fd_check(splats: &Splats, cam: &Camera, s: &RenderSettings, tol: f64) {
    let gpu = gpu();
    let px = (cam.width * cam.height) as usize;
    let (v_rgb, v_a, v_d) = upstream(px, 99);
    let v_img = pack_img(&v_rgb, &v_a);
    let v_depth: Vec<f32> = v_d.iter().map(|v| *v as f32).collect();
    let out = run(&gpu, splats, cam, s, Some((&v_img, &v_depth)));
    let (g, _) = out.grads.unwrap();
    let fd = fd_gradients(
        &RefParams::from_splats(splats),
        cam,
        s,
        &v_rgb,
        &v_a,
        &v_d,
        1e-5,
    );
    for (name, ours, reference) in [
        ("means", &g.means, &fd.means),
        ("log_scales", &g.log_scales, &fd.log_scales),
        ("quats", &g.quats, &fd.quats),
        ("opacities", &g.opacities, &fd.opacities),
        ("sh", &g.sh, &fd.sh),
    ] {
        let e = rel_err(&to_f64(ours), reference);
        println!("fd {name}: rel err {e:.2e}");
        assert!(
            e <= tol,
            "{name}: gradient rel err {e:.3e} > {tol:.0e} vs finite differences"
        );
    }
}

/// A small well-conditioned scene: every parameter matters, nothing sits on a culling edge.
fn smooth_scene(seed: u64, n: usize, opacity_hi: f32) -> (Splats, Camera) {
    let (mut s, cam) = gsd::render::demo::random_scene(seed, n, 48, 40);
    let mut rng = gsd::rng::Rng::new(seed + 1);
    for i in 0..n {
        // bigger footprints than the bench scenes so that pixels see several Gaussians
        for c in 0..3 {
            s.log_scales[3 * i + c] += 1.6;
        }
        let o = rng.range(0.2, opacity_hi);
        s.opacities[i] = (o / (1.0 - o)).ln();
    }
    (s, cam)
}

#[test]
fn gradients_match_finite_differences() {
    let (s, cam) = smooth_scene(5, 40, 0.9);
    fd_check(
        &s,
        &cam,
        &RenderSettings {
            background: [0.3, 0.1, 0.6],
            ..Default::default()
        },
        1e-4,
    );
}

#[test]
fn gradients_match_finite_differences_detached_and_low_degree() {
    let (s, cam) = smooth_scene(6, 30, 0.9);
    fd_check(
        &s,
        &cam,
        &RenderSettings {
            detach_view_dir: true,
            sh_degree: 1,
            ..Default::default()
        },
        1e-4,
    );
}

#[test]
fn gradients_match_finite_differences_with_saturated_alpha() {
    // opacities up to 0.999: α clamps at 0.99 and pixels terminate early
    let (s, cam) = smooth_scene(7, 40, 0.999);
    fd_check(&s, &cam, &RenderSettings::default(), 1e-4);
}

#[test]
fn gradients_match_finite_differences_with_a_screen_filling_splat() {
    // The per-Gaussian sums run in blocks of 32 intersection slots (sum_segments): a backdrop
    // splat behind everything, touching all 120 8-px tiles, has a segment spanning several
    // blocks, next to small splats whose segments lie inside one block or straddle two.
    let (mut s, cam) = smooth_scene(8, 30, 0.9);
    let (w, h) = (96, 80);
    let cam = Camera {
        width: w,
        height: h,
        cx: w as f32 / 2.0,
        cy: h as f32 / 2.0,
        ..cam
    };
    let z = 12.0;
    s.means[0..3].copy_from_slice(&[0.3, -0.2, z]);
    let sigma = 60.0 * z / cam.fx;
    s.log_scales[0..3].copy_from_slice(&[sigma.ln(), (1.2 * sigma).ln(), sigma.ln()]);
    s.opacities[0] = 0.0; // 0.5
    let p = render_f64(&s, &cam, &RenderSettings::default()).projected[0]
        .expect("the backdrop splat is visible");
    assert_eq!(
        (p.tile_min, p.tile_max),
        ([0, 0], [6, 5]),
        "covers every tile"
    );
    fd_check(&s, &cam, &RenderSettings::default(), 1e-4);
}

#[test]
fn gradients_are_bit_identical_across_runs_100k() {
    let gpu = gpu();
    let (splats, cam) = gsd::render::demo::random_scene(11, 100_000, 504, 378);
    let px = (cam.width * cam.height) as usize;
    let (v_rgb, v_a, v_d) = upstream(px, 3);
    let v_img = pack_img(&v_rgb, &v_a);
    let v_depth: Vec<f32> = v_d.iter().map(|v| *v as f32).collect();
    let s = RenderSettings::default();
    let a = run(&gpu, &splats, &cam, &s, Some((&v_img, &v_depth)));
    let b = run(&gpu, &splats, &cam, &s, Some((&v_img, &v_depth)));
    let (ga, _) = a.grads.unwrap();
    let (gb, _) = b.grads.unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    assert_eq!(bits(&a.img), bits(&b.img), "images differ");
    for (name, x, y) in [
        ("means", &ga.means, &gb.means),
        ("log_scales", &ga.log_scales, &gb.log_scales),
        ("quats", &ga.quats, &gb.quats),
        ("opacities", &ga.opacities, &gb.opacities),
        ("sh", &ga.sh, &gb.sh),
    ] {
        assert!(x.iter().any(|v| *v != 0.0), "{name}: all-zero gradient");
        assert_eq!(bits(x), bits(y), "{name}: gradients differ between runs");
    }
}

#[test]
fn portable_and_subgroup_kernels_agree() {
    let gpu = gpu();
    let (splats, cam) = random_scene(21, 400, 100, 75);
    let s = RenderSettings::default();
    let px = (cam.width * cam.height) as usize;
    let (v_rgb, v_a, v_d) = upstream(px, 5);
    let v_img = gpu.buffer_from("v_img", &pack_img(&v_rgb, &v_a));
    let v_depth = gpu.buffer_from(
        "v_depth",
        &v_d.iter().map(|v| *v as f32).collect::<Vec<_>>(),
    );
    let gs = GpuSplats::upload(&gpu, &splats).unwrap();
    // every pixels-per-thread this adapter's subgroup sizes allow; the others are refused
    let fits = supported_pixels_per_thread(&gpu.info);
    if gpu.info.subgroups {
        assert!(
            !fits.is_empty(),
            "no pixels-per-thread fits subgroups of {}..{} lanes",
            gpu.info.subgroup_min,
            gpu.info.subgroup_max
        );
    }
    let mut rasterizers = vec![Rasterizer::portable(&gpu)];
    for ppt in [1, 2, 4, 8] {
        let r = Rasterizer::with_pixels_per_thread(&gpu, ppt);
        if fits.contains(&ppt) {
            assert_eq!(r.kernel(&gpu).unwrap(), RasterKernel::Subgroup { ppt });
            rasterizers.push(r);
        } else {
            let e = r.forward(&gpu, &gs, &cam, &s).err().expect("refused");
            let e = e.to_string();
            assert!(e.contains("cannot cover"), "{ppt} pixels per thread: {e}");
        }
    }
    let default = Rasterizer::new(&gpu).kernel(&gpu).unwrap();
    let overridden = ["GSD_PPT", "GSD_NO_SUBGROUPS"]
        .iter()
        .any(|v| std::env::var_os(v).is_some());
    assert!(
        overridden || matches!(default, RasterKernel::Subgroup { .. }) == !fits.is_empty(),
        "default kernel {default}"
    );
    let mut outs = Vec::new();
    for r in rasterizers {
        let f = r.forward(&gpu, &gs, &cam, &s).unwrap();
        let g = GpuGrads::new(&gpu, &gs);
        r.backward(&gpu, &gs, &f, &v_img, &v_depth, &g, &new_stats(&gpu, gs.n));
        outs.push((gpu.read::<f32>(&f.img, 4 * px), g.download(&gpu, &gs)));
    }
    for o in &outs[1..] {
        // same arithmetic per pixel in the same order: identical images
        assert_eq!(outs[0].0, o.0);
        // only the order of the per-tile sums differs
        for (name, a, b) in [
            ("means", &o.1.means, &outs[0].1.means),
            ("sh", &o.1.sh, &outs[0].1.sh),
            ("opacities", &o.1.opacities, &outs[0].1.opacities),
            ("quats", &o.1.quats, &outs[0].1.quats),
        ] {
            let e = rel_err(&to_f64(a), &to_f64(b));
            assert!(e < 1e-5, "{name}: subgroup vs portable rel err {e:.2e}");
        }
    }
}

#[test]
fn chunked_projection_is_identical() {
    // Millions of Gaussians exceed one storage binding (SH at degree 3 is 192 B each) and are
    // projected in chunks bound at offsets; small chunks exercise the same path here.
    let gpu = gpu();
    let (splats, cam) = gsd::render::demo::random_scene(8, 3000, 160, 120);
    let s = RenderSettings::default();
    let px = (cam.width * cam.height) as usize;
    let (v_rgb, v_a, v_d) = upstream(px, 7);
    let v_img = gpu.buffer_from("v_img", &pack_img(&v_rgb, &v_a));
    let v_depth = gpu.buffer_from(
        "v_depth",
        &v_d.iter().map(|v| *v as f32).collect::<Vec<_>>(),
    );
    let gs = GpuSplats::upload(&gpu, &splats).unwrap();
    let mut outs = Vec::new();
    for r in [
        Rasterizer::new(&gpu),
        Rasterizer::with_chunk_size(&gpu, 512),
    ] {
        let f = r.forward(&gpu, &gs, &cam, &s).unwrap();
        // with 512-Gaussian chunks the gradients are split in parts of 2048 intersections
        let m = f.num_intersections;
        assert!(
            m > 3 * 2048 && m <= 4 * 2048,
            "{m} intersections do not span all 4 parts"
        );
        let g = GpuGrads::new(&gpu, &gs);
        r.backward(&gpu, &gs, &f, &v_img, &v_depth, &g, &new_stats(&gpu, gs.n));
        outs.push((gpu.read::<f32>(&f.img, 4 * px), g.download(&gpu, &gs)));
    }
    assert_eq!(outs[0].0, outs[1].0);
    assert_eq!(outs[0].1, outs[1].1);
}

/// The subgroup kernels trust the adapter's reported subgroup sizes: check that a workgroup
/// of 64 is made of whole subgroups of a reported size, numbered as `subgroup_id` says, whose
/// shuffles and sums cover exactly their lanes. (llvmpipe with LP_NATIVE_VECTOR_WIDTH=1024
/// reports 32 lanes but runs 16: no configuration to test kernels on.)
#[test]
fn subgroups_are_what_the_adapter_reports() {
    let gpu = gpu();
    if !gpu.info.subgroups {
        eprintln!("adapter without subgroups: nothing to check");
        return;
    }
    const SRC: &str = r#"
@group(0) @binding(0) var<storage, read_write> out: array<u32>;
@compute @workgroup_size(64)
fn probe(@builtin(local_invocation_index) lid: u32,
         @builtin(subgroup_invocation_id) lane: u32,
         @builtin(subgroup_size) size: u32,
         @builtin(subgroup_id) sid: u32,
         @builtin(num_subgroups) count: u32) {
    let v = lid + 1u;
    var shuffled = 0u;
    for (var j = 0u; j < min(size, 64u); j++) { shuffled += subgroupShuffle(v, j); }
    out[lid * 6u] = lane;
    out[lid * 6u + 1u] = size;
    out[lid * 6u + 2u] = sid;
    out[lid * 6u + 3u] = count;
    out[lid * 6u + 4u] = shuffled;
    out[lid * 6u + 5u] = subgroupAdd(v);
}
"#;
    let p = gpu.pipeline("test/subgroup_probe", SRC, "probe");
    let out = gpu.buffer("probe", 64 * 6 * 4);
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    gsd::gpu::dispatch(&gpu, &mut enc, &p, &[(0, out.as_entire_binding())], 1);
    gpu.queue.submit(Some(enc.finish()));
    let v: Vec<u32> = gpu.read(&out, 64 * 6);
    let size = v[1];
    let (min, max) = (gpu.info.subgroup_min, gpu.info.subgroup_max);
    assert!(
        (min..=max).contains(&size) && size.is_power_of_two(),
        "subgroup size {size}, adapter reports {min}..{max}"
    );
    // lanes per subgroup (a subgroup wider than the workgroup has 64 of them)
    let lanes_in = size.min(64);
    // members of each subgroup and the sum of their values (lid + 1)
    let mut members = vec![Vec::new(); 64];
    for lid in 0..64usize {
        let r = &v[6 * lid..6 * lid + 6];
        assert_eq!(r[1], size, "lid {lid}: sizes differ within a dispatch");
        assert_eq!(
            r[3],
            64 / lanes_in,
            "lid {lid}: subgroups of a workgroup of 64"
        );
        assert!(
            r[0] < size && r[2] < r[3],
            "lid {lid}: lane {} of {}",
            r[0],
            r[2]
        );
        members[r[2] as usize].push((r[0], lid as u32 + 1));
    }
    for lid in 0..64usize {
        let r = &v[6 * lid..6 * lid + 6];
        let m = &members[r[2] as usize];
        let mut lanes: Vec<u32> = m.iter().map(|x| x.0).collect();
        lanes.sort();
        assert_eq!(
            lanes,
            (0..lanes_in).collect::<Vec<_>>(),
            "subgroup {}",
            r[2]
        );
        let sum: u32 = m.iter().map(|x| x.1).sum();
        assert_eq!((r[4], r[5]), (sum, sum), "lid {lid}: shuffles, sum");
    }
}
