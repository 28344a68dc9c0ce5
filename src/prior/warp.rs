//! Depth warping between views (paper Eq. 12) and the alignment of relative monocular depth
//! to the rendered (metric) depth.
//!
//! [`DepthWarp::warp`] forward-warps a depth map of view j into camera i: every pixel centre is
//! unprojected with K_j⁻¹ and its depth, moved by the relative pose [R | t] = W2C_i · W2C_j⁻¹,
//! and projected with K_i into the target pixel that contains it; where several land on one
//! pixel the nearest wins (atomicMin on the u32 pattern of the positive depth, which is
//! deterministic). Unmapped target pixels are invalid (mask 0, depth 0).
//!
//! [`align_scale_shift`] fits the monocular map to the rendered depth at v_j by least squares
//! over valid pixels (as SparseGS does); for an inverse-depth map (DPT) the fit is done in
//! inverse-depth space, where the network's output is affine, and the result inverted.

use crate::gpu::layout::host_struct;
use crate::gpu::{dispatch, Gpu};
use crate::render::Camera;
use anyhow::{ensure, Result};
use wgpu::Buffer;

const WARP_WGSL: &str = include_str!("../../shaders/prior/warp.wgsl");
const SHADER: &str = "prior/warp";
const WG: u64 = 256;

/// The WGSL source of the warp kernels, for validation.
pub fn shader_source() -> (&'static str, String) {
    (SHADER, WARP_WGSL.to_string())
}

host_struct! {
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct Params {
        dims: [u32; 4],
        src_k: [f32; 4],
        dst_k: [f32; 4],
        rel: [[f32; 4]; 3],
        misc: [f32; 4],
    }
}

/// A depth map warped into a target view.
pub struct WarpedDepth {
    /// `[H*W]` depth along the target camera's z (0 where invalid).
    pub depth: Buffer,
    /// `[H*W]` 1 where some source pixel landed, else 0.
    pub mask: Buffer,
    pub width: u32,
    pub height: u32,
}

/// Points closer to the target camera than this are dropped (they would project wildly).
const NEAR: f32 = 1e-4;

pub struct DepthWarp {
    normalise: wgpu::ComputePipeline,
    clear: wgpu::ComputePipeline,
    splat: wgpu::ComputePipeline,
    resolve: wgpu::ComputePipeline,
}

impl DepthWarp {
    pub fn new(gpu: &Gpu) -> DepthWarp {
        let p = |entry| gpu.pipeline(SHADER, WARP_WGSL, entry);
        DepthWarp {
            normalise: p("warp_normalise"),
            clear: p("warp_clear"),
            splat: p("warp_splat"),
            resolve: p("warp_resolve"),
        }
    }

    /// The normalised depth Σwz / alpha of a render (`[H*W]` `depth`, `[H*W*4]` `img`), 0 (no
    /// depth) where alpha ≤ `alpha_min`: the input [`Self::warp`] expects.
    #[allow(clippy::too_many_arguments)]
    pub fn normalised_depth(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        depth: &Buffer,
        img: &Buffer,
        width: u32,
        height: u32,
        alpha_min: f32,
    ) -> Result<Buffer> {
        let px = width as u64 * height as u64;
        ensure!(px > 0, "normalised depth: empty image");
        ensure!(
            depth.size() >= 4 * px && img.size() >= 16 * px,
            "normalised depth: buffers too small for {width}x{height}"
        );
        let mut p: Params = bytemuck::Zeroable::zeroed();
        p.dims = [width, height, width, height];
        p.misc[1] = alpha_min;
        let params = gpu.params("warp_params", &p);
        let out = gpu.buffer("normalised_depth", 4 * px);
        dispatch(
            gpu,
            enc,
            &self.normalise,
            &[
                (0, params.as_entire_binding()),
                (3, out.as_entire_binding()),
                (5, depth.as_entire_binding()),
                (6, img.as_entire_binding()),
            ],
            px.div_ceil(WG) as u32,
        );
        Ok(out)
    }

    /// Warps `depth` (`[H*W]` of `src`, ≤ 0 = no depth) into `dst` (paper Eq. 12).
    pub fn warp(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        depth: &Buffer,
        src: &Camera,
        dst: &Camera,
    ) -> Result<WarpedDepth> {
        src.validate()?;
        dst.validate()?;
        let src_px = src.width as u64 * src.height as u64;
        let dst_px = dst.width as u64 * dst.height as u64;
        ensure!(
            depth.size() >= 4 * src_px,
            "warp: depth buffer too small for {}x{}",
            src.width,
            src.height
        );
        gpu.check_binding("the warped depth", 4 * dst_px)?;
        let params = gpu.params("warp_params", &warp_params(src, dst));
        let zbuf = gpu.buffer("warp_zbuf", 4 * dst_px);
        let out = WarpedDepth {
            depth: gpu.buffer("warped_depth", 4 * dst_px),
            mask: gpu.buffer("warped_mask", 4 * dst_px),
            width: dst.width,
            height: dst.height,
        };
        let u = params.as_entire_binding();
        let z = zbuf.as_entire_binding();
        let dst_groups = dst_px.div_ceil(WG) as u32;
        dispatch(
            gpu,
            enc,
            &self.clear,
            &[(0, u.clone()), (2, z.clone())],
            dst_groups,
        );
        dispatch(
            gpu,
            enc,
            &self.splat,
            &[
                (0, u.clone()),
                (1, depth.as_entire_binding()),
                (2, z.clone()),
            ],
            src_px.div_ceil(WG) as u32,
        );
        dispatch(
            gpu,
            enc,
            &self.resolve,
            &[
                (0, u),
                (2, z),
                (3, out.depth.as_entire_binding()),
                (4, out.mask.as_entire_binding()),
            ],
            dst_groups,
        );
        Ok(out)
    }
}

fn warp_params(src: &Camera, dst: &Camera) -> Params {
    let rel = relative_pose(src, dst);
    Params {
        dims: [src.width, src.height, dst.width, dst.height],
        src_k: [src.fx, src.fy, src.cx, src.cy],
        dst_k: [dst.fx, dst.fy, dst.cx, dst.cy],
        rel: rel.map(|row| row.map(|v| v as f32)),
        misc: [NEAR, 0.0, 0.0, 0.0],
    }
}

/// Rows of [R | t] = W2C_dst · W2C_src⁻¹ in f64. The source is inverted as a general 3×3
/// (not transposed), so a view warped into itself gets the identity to f64 rounding even
/// when its f32 rotation is not exactly orthonormal.
pub fn relative_pose(src: &Camera, dst: &Camera) -> [[f64; 4]; 3] {
    let a = &src.world_to_camera;
    let b = &dst.world_to_camera;
    let r: [[f64; 3]; 3] = [0, 1, 2].map(|i| [0, 1, 2].map(|j| a[i][j] as f64));
    let t = [a[0][3] as f64, a[1][3] as f64, a[2][3] as f64];
    let ri = inverse3(&r);
    // W2C_src⁻¹ = [R⁻¹ | −R⁻¹t]
    let inv_t = [0, 1, 2].map(|i| -(0..3).map(|k| ri[i][k] * t[k]).sum::<f64>());
    let mut out = [[0.0f64; 4]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for j in 0..3 {
            row[j] = (0..3).map(|k| b[i][k] as f64 * ri[k][j]).sum();
        }
        row[3] = (0..3).map(|k| b[i][k] as f64 * inv_t[k]).sum::<f64>() + b[i][3] as f64;
    }
    out
}

fn inverse3(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let c = |i: usize, j: usize| {
        let (r0, r1) = ((i + 1) % 3, (i + 2) % 3);
        let (c0, c1) = ((j + 1) % 3, (j + 2) % 3);
        m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0]
    };
    let det = m[0][0] * c(0, 0) + m[0][1] * c(0, 1) + m[0][2] * c(0, 2);
    // inverse = adjugate / det, adjugate = cofactorsᵀ
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| c(j, i) / det))
}

/// The CPU counterpart of [`DepthWarp::warp`] in f64 (for tests): warped depth and mask.
pub fn warp_depth_cpu(depth: &[f32], src: &Camera, dst: &Camera) -> (Vec<f32>, Vec<f32>) {
    let rel = relative_pose(src, dst);
    let (w, h) = (dst.width as usize, dst.height as usize);
    let mut z = vec![f64::INFINITY; w * h];
    for (p, &d) in depth.iter().enumerate() {
        if !(d > 0.0 && d.is_finite()) {
            continue;
        }
        let d = d as f64;
        let u = (p % src.width as usize) as f64 + 0.5;
        let v = (p / src.width as usize) as f64 + 0.5;
        let x = [
            d * (u - src.cx as f64) / src.fx as f64,
            d * (v - src.cy as f64) / src.fy as f64,
            d,
        ];
        let xt = rel.map(|r| r[0] * x[0] + r[1] * x[1] + r[2] * x[2] + r[3]);
        if xt[2].is_nan() || xt[2] <= NEAR as f64 {
            continue;
        }
        let ut = (dst.fx as f64 * xt[0] / xt[2] + dst.cx as f64).floor();
        let vt = (dst.fy as f64 * xt[1] / xt[2] + dst.cy as f64).floor();
        if ut >= 0.0 && vt >= 0.0 && ut < w as f64 && vt < h as f64 {
            let q = vt as usize * w + ut as usize;
            z[q] = z[q].min(xt[2]);
        }
    }
    let mask = z.iter().map(|v| v.is_finite() as u8 as f32).collect();
    let depth = z
        .iter()
        .map(|&v| if v.is_finite() { v as f32 } else { 0.0 })
        .collect();
    (depth, mask)
}

/// An affine fit of a monocular map to metric depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    pub scale: f64,
    pub shift: f64,
    /// The fit is scale·m + shift ≈ 1/depth (the map is inverse depth).
    pub inverse: bool,
}

impl Alignment {
    /// Metric depth of one monocular value; None where the fit gives no positive depth.
    pub fn depth(&self, m: f32) -> Option<f32> {
        let y = self.scale * m as f64 + self.shift;
        let d = if self.inverse { 1.0 / y } else { y };
        (d > 0.0 && d.is_finite()).then_some(d as f32)
    }

    /// The aligned depth map, 0 (no depth) where [`Self::depth`] is None.
    pub fn apply(&self, mono: &[f32]) -> Vec<f32> {
        mono.iter().map(|&m| self.depth(m).unwrap_or(0.0)).collect()
    }
}

/// Least-squares scale and shift taking `mono` to `depth` (the rendered normalised depth at
/// the same view) over pixels where `valid` holds, the depth is positive and both are finite.
/// With `inverse`, `mono` is inverse depth and the fit is scale·m + shift ≈ 1/depth.
/// None with fewer than two usable pixels or a constant map.
pub fn align_scale_shift(
    mono: &[f32],
    depth: &[f32],
    valid: &[bool],
    inverse: bool,
) -> Option<Alignment> {
    let pairs: Vec<(f64, f64)> = mono
        .iter()
        .zip(depth)
        .zip(valid)
        .filter(|&((m, d), &ok)| ok && m.is_finite() && d.is_finite() && *d > 0.0)
        .map(|((&m, &d), _)| {
            let y = if inverse { 1.0 / d as f64 } else { d as f64 };
            (m as f64, y)
        })
        .collect();
    if pairs.len() < 2 {
        return None;
    }
    let n = pairs.len() as f64;
    let mx = pairs.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pairs.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pairs.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    let sxy: f64 = pairs.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx.is_nan() || sxx <= 0.0 {
        return None;
    }
    let scale = sxy / sxx;
    Some(Alignment {
        scale,
        shift: my - scale * mx,
        inverse,
    })
}
