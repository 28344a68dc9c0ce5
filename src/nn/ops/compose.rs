//! Ops composed from the others (their gradients come from the parts): attention, nearest
//! upsampling, average pooling, resizing through interpolation matrices.

use crate::nn::tensor::Tensor;
use crate::nn::Ctx;
use anyhow::{ensure, Result};

impl Ctx {
    /// softmax(q·kᵀ·scale)·v over the last two axes: q [..., Lq, D], k [..., Lk, D],
    /// v [..., Lk, Dv]. Not fused: the [..., Lq, Lk] scores are materialised, so memory is
    /// quadratic in the sequence length.
    pub fn attention(&self, q: &Tensor, k: &Tensor, v: &Tensor, scale: f32) -> Result<Tensor> {
        ensure!(
            q.rank() >= 2 && k.rank() == q.rank() && v.rank() == q.rank(),
            "attention of {:?}, {:?}, {:?}",
            q.shape(),
            k.shape(),
            v.shape()
        );
        let s = self.matmul_t(q, k, false, true)?;
        let p = self.softmax(&self.scale(&s, scale)?)?;
        self.matmul(&p, v)
    }

    /// Nearest-neighbour upsampling of NC…HW by integer factors (fy, fx).
    pub fn upsample_nearest(&self, x: &Tensor, fy: usize, fx: usize) -> Result<Tensor> {
        ensure!(
            x.rank() >= 2 && fy > 0 && fx > 0,
            "upsample_nearest of {:?} by {fy}×{fx}",
            x.shape()
        );
        let r = x.rank();
        let (h, w) = (x.shape()[r - 2], x.shape()[r - 1]);
        let lead = &x.shape()[..r - 2];
        let mut s6: Vec<usize> = lead.to_vec();
        s6.extend([h, 1, w, 1]);
        let mut big = lead.to_vec();
        big.extend([h, fy, w, fx]);
        let mut out = lead.to_vec();
        out.extend([h * fy, w * fx]);
        let e = self.expand(&self.reshape(x, &s6)?, &big)?;
        self.reshape(&e, &out)
    }

    /// Average pooling of NC…HW over non-overlapping (ky, kx) windows (stride = kernel);
    /// H and W must be multiples of the kernel.
    pub fn avg_pool(&self, x: &Tensor, ky: usize, kx: usize) -> Result<Tensor> {
        let r = x.rank();
        ensure!(r >= 2 && ky > 0 && kx > 0, "avg_pool of {:?}", x.shape());
        let (h, w) = (x.shape()[r - 2], x.shape()[r - 1]);
        ensure!(
            h % ky == 0 && w % kx == 0,
            "avg_pool {ky}×{kx} of {h}×{w} (sizes must divide)"
        );
        let lead = &x.shape()[..r - 2];
        let mut s = lead.to_vec();
        s.extend([h / ky, ky, w / kx, kx]);
        let n = s.len() as isize;
        self.mean(&self.reshape(x, &s)?, &[n - 3, n - 1], false)
    }

    /// Bilinear resize of NC…HW to (oh, ow), PyTorch `interpolate(mode="bilinear")`
    /// semantics for either `align_corners`. Runs as two small matrix products with the
    /// interpolation matrices (built on the host), so its gradient comes from matmul.
    pub fn resize_bilinear(
        &self,
        x: &Tensor,
        oh: usize,
        ow: usize,
        align_corners: bool,
    ) -> Result<Tensor> {
        let (h, w) = image_size(x, oh, ow)?;
        let ry = self.from_slice(&bilinear_matrix(h, oh, align_corners), &[oh, h])?;
        let rx = self.from_slice(&bilinear_matrix(w, ow, align_corners), &[ow, w])?;
        self.resize_with(x, &ry, &rx)
    }

    /// Nearest resize of NC…HW to (oh, ow), PyTorch `mode="nearest"` (source index
    /// floor(dst · in / out)).
    pub fn resize_nearest(&self, x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
        let (h, w) = image_size(x, oh, ow)?;
        let ry = self.from_slice(&nearest_matrix(h, oh), &[oh, h])?;
        let rx = self.from_slice(&nearest_matrix(w, ow), &[ow, w])?;
        self.resize_with(x, &ry, &rx)
    }

    /// Antialiased resize of NC…HW to (oh, ow): PyTorch `interpolate(mode, align_corners=False,
    /// antialias=True)`, i.e. PIL's resampling, where a downscale stretches the filter by the
    /// factor so that every input pixel contributes (bicubic with a = −0.5, as PIL). CLIP-style
    /// preprocessing; upscaling equals the plain filter.
    pub fn resize_antialias(
        &self,
        x: &Tensor,
        oh: usize,
        ow: usize,
        filter: AaFilter,
    ) -> Result<Tensor> {
        let (h, w) = image_size(x, oh, ow)?;
        let ry = self.from_slice(&antialias_matrix(h, oh, filter), &[oh, h])?;
        let rx = self.from_slice(&antialias_matrix(w, ow, filter), &[ow, w])?;
        self.resize_with(x, &ry, &rx)
    }

    /// The resize Stable Video Diffusion applies before its CLIP image encoder (diffusers'
    /// `_resize_with_antialiasing`, from kornia): a Gaussian blur with σ = max((in/out − 1)/2,
    /// 0.001) per axis, kernel size ⌊4σ⌋ made odd and ≥ 3, reflect padding; then bicubic
    /// (A = −0.75) with align_corners=True.
    pub fn resize_svd(&self, x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
        let (h, w) = image_size(x, oh, ow)?;
        ensure!(
            h >= 2 && w >= 2,
            "resize_svd of {:?}: reflect padding needs 2 pixels",
            x.shape()
        );
        let ry = self.from_slice(&svd_matrix(h, oh), &[oh, h])?;
        let rx = self.from_slice(&svd_matrix(w, ow), &[ow, w])?;
        self.resize_with(x, &ry, &rx)
    }

    /// ry · x · rxᵀ over the last two axes.
    fn resize_with(&self, x: &Tensor, ry: &Tensor, rx: &Tensor) -> Result<Tensor> {
        let t = self.matmul_t(x, rx, false, true)?;
        self.matmul(ry, &t)
    }
}

/// Row `o` holds the weights of the input samples for output `o` (out × size, row-major).
fn bilinear_matrix(size: usize, out: usize, align_corners: bool) -> Vec<f32> {
    let mut m = vec![0f32; out * size];
    for o in 0..out {
        let src = if align_corners {
            if out > 1 {
                o as f64 * (size - 1) as f64 / (out - 1) as f64
            } else {
                0.0
            }
        } else {
            ((o as f64 + 0.5) * size as f64 / out as f64 - 0.5).max(0.0)
        };
        let i0 = (src.floor() as usize).min(size - 1);
        let i1 = (i0 + 1).min(size - 1);
        let l = (src - i0 as f64) as f32;
        m[o * size + i0] += 1.0 - l;
        m[o * size + i1] += l;
    }
    m
}

fn nearest_matrix(size: usize, out: usize) -> Vec<f32> {
    let mut m = vec![0f32; out * size];
    for o in 0..out {
        let i = ((o as f64 * size as f64 / out as f64).floor() as usize).min(size - 1);
        m[o * size + i] = 1.0;
    }
    m
}

/// (H, W) of an NC…HW tensor resized to a non-empty (oh, ow).
fn image_size(x: &Tensor, oh: usize, ow: usize) -> Result<(usize, usize)> {
    let r = x.rank();
    ensure!(
        r >= 2 && oh > 0 && ow > 0,
        "resize of {:?} to {oh}×{ow}",
        x.shape()
    );
    let (h, w) = (x.shape()[r - 2], x.shape()[r - 1]);
    ensure!(h > 0 && w > 0, "resize of an empty image {:?}", x.shape());
    Ok((h, w))
}

/// The filter of [`Ctx::resize_antialias`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AaFilter {
    Bilinear,
    Bicubic,
}

impl AaFilter {
    /// Support in input pixels at scale 1.
    fn size(self) -> f64 {
        match self {
            AaFilter::Bilinear => 2.0,
            AaFilter::Bicubic => 4.0,
        }
    }

    fn weight(self, x: f64) -> f64 {
        let x = x.abs();
        match self {
            AaFilter::Bilinear => (1.0 - x).max(0.0),
            AaFilter::Bicubic => {
                // Keys cubic with a = −0.5 (PIL's and torch's antialias kernel)
                let a = -0.5;
                if x < 1.0 {
                    ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * a
                } else {
                    0.0
                }
            }
        }
    }
}

/// torch's `_compute_indices_min_size_weights_aa` (align_corners=False): output o covers the
/// input around (o + 0.5)·scale with the filter stretched by max(scale, 1), weights normalised.
fn antialias_matrix(size: usize, out: usize, filter: AaFilter) -> Vec<f32> {
    let scale = size as f64 / out as f64;
    let (support, inv) = if scale >= 1.0 {
        (filter.size() * 0.5 * scale, 1.0 / scale)
    } else {
        (filter.size() * 0.5, 1.0)
    };
    let mut m = vec![0f32; out * size];
    for o in 0..out {
        let center = scale * (o as f64 + 0.5);
        // truncation toward zero, as the reference's int64 casts
        let lo = ((center - support + 0.5) as i64).max(0) as usize;
        let hi = ((center + support + 0.5) as i64).min(size as i64).max(0) as usize;
        let ws: Vec<f64> = (lo..hi)
            .map(|j| filter.weight((j as f64 - center + 0.5) * inv))
            .collect();
        let total: f64 = ws.iter().sum();
        for (j, w) in (lo..hi).zip(ws) {
            m[o * size + j] = if total != 0.0 {
                (w / total) as f32
            } else {
                w as f32
            };
        }
    }
    m
}

/// Keys cubic with A = −0.75 (torch's bicubic): weights of the taps at floor−1 .. floor+2.
fn cubic_taps(t: f64) -> [f64; 4] {
    let a = -0.75;
    let near = |x: f64| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
    let far = |x: f64| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Bicubic, align_corners=True (taps clamped to the image), out × size.
fn bicubic_corners_matrix(size: usize, out: usize) -> Vec<f64> {
    let scale = if out > 1 {
        (size - 1) as f64 / (out - 1) as f64
    } else {
        0.0
    };
    let mut m = vec![0f64; out * size];
    for o in 0..out {
        let src = scale * o as f64;
        let f = src.floor();
        for (k, w) in cubic_taps(src - f).into_iter().enumerate() {
            let j = (f as i64 - 1 + k as i64).clamp(0, size as i64 - 1) as usize;
            m[o * size + j] += w;
        }
    }
    m
}

/// SVD's resize along one axis: Gaussian blur (reflect padding) then bicubic with corners.
fn svd_matrix(size: usize, out: usize) -> Vec<f32> {
    let sigma = ((size as f64 / out as f64 - 1.0) / 2.0).max(0.001);
    let mut ks = (4.0 * sigma).max(3.0) as usize;
    if ks.is_multiple_of(2) {
        ks += 1;
    }
    let half = (ks / 2) as f64;
    let g: Vec<f64> = (0..ks)
        .map(|t| (-(t as f64 - half).powi(2) / (2.0 * sigma * sigma)).exp())
        .collect();
    let gs: f64 = g.iter().sum();
    // blur[i, j]: weight of input j in blurred sample i; reflect: −1 → 1, size → size − 2
    let reflect = |i: i64| -> usize {
        let n = size as i64;
        let mut i = i;
        while i < 0 || i >= n {
            i = if i < 0 { -i } else { 2 * (n - 1) - i };
        }
        i as usize
    };
    let pad = (ks as i64 - 1) / 2;
    let mut blur = vec![0f64; size * size];
    for i in 0..size {
        for (t, w) in g.iter().enumerate() {
            let j = reflect(i as i64 - pad + t as i64);
            blur[i * size + j] += w / gs;
        }
    }
    let bic = bicubic_corners_matrix(size, out);
    let mut m = vec![0f64; out * size];
    for o in 0..out {
        for i in 0..size {
            let b = bic[o * size + i];
            if b != 0.0 {
                for j in 0..size {
                    m[o * size + j] += b * blur[i * size + j];
                }
            }
        }
    }
    m.into_iter().map(|v| v as f32).collect()
}
