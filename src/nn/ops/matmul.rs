//! Batched matrix products (either side transposed, optional bias, f16 or f32 right-hand
//! side, f32 accumulation) and `linear`.

use crate::gpu::specialise;
use crate::nn::kernels::{to_f16, MATMUL, MATMUL_ROWS};
use crate::nn::tensor::{broadcast_shape, strides, DType, Tensor};
use crate::nn::Ctx;
use anyhow::{bail, ensure, Result};

/// Workgroup tile (BM×BN, K step BK) and per-invocation register block (TM×TN).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmTile {
    pub bm: u32,
    pub bn: u32,
    pub bk: u32,
    pub tm: u32,
    pub tn: u32,
}

impl GemmTile {
    /// For GPUs: 256 invocations, 4×4 each (8 KiB of workgroup memory).
    pub const GPU: GemmTile = GemmTile {
        bm: 64,
        bn: 64,
        bk: 16,
        tm: 4,
        tn: 4,
    };
    /// For CPU adapters (lavapipe): every workgroup-memory access is a per-lane loop there,
    /// so large register blocks (more FMAs per load) and few invocations win.
    pub const CPU: GemmTile = GemmTile {
        bm: 64,
        bn: 64,
        bk: 16,
        tm: 8,
        tn: 8,
    };
    /// For adapters whose limits refuse the tile above: 64 invocations, 2 KiB.
    pub const SMALL: GemmTile = GemmTile {
        bm: 32,
        bn: 32,
        bk: 8,
        tm: 4,
        tn: 4,
    };

    pub fn invocations(self) -> u32 {
        (self.bm / self.tm) * (self.bn / self.tn)
    }

    /// Whether the kernel can take this tile (multiples of 4 that divide evenly).
    pub fn valid(self) -> bool {
        let p4 = |x: u32| x >= 4 && x.is_multiple_of(4);
        p4(self.bm)
            && p4(self.bn)
            && p4(self.bk)
            && p4(self.tm)
            && p4(self.tn)
            && self.bm.is_multiple_of(self.tm)
            && self.bn.is_multiple_of(self.tn)
    }

    /// Parses `BM,BN,BK,TM,TN`.
    pub fn parse(s: &str) -> Option<GemmTile> {
        let v: Vec<u32> = s.split(',').filter_map(|x| x.trim().parse().ok()).collect();
        let t = match v[..] {
            [bm, bn, bk, tm, tn] => GemmTile { bm, bn, bk, tm, tn },
            _ => return None,
        };
        t.valid().then_some(t)
    }

    fn name(self) -> String {
        format!(
            "{}x{}x{}_{}x{}",
            self.bm, self.bn, self.bk, self.tm, self.tn
        )
    }
}

/// Compile-time choices of one matmul kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Variant {
    tile: GemmTile,
    ta: bool,
    tb: bool,
    a_vec: bool,
    b_vec: bool,
    c_vec: bool,
    b_f16: bool,
}

impl Variant {
    fn name(&self) -> String {
        let f = |b: bool| if b { '1' } else { '0' };
        format!(
            "nn/matmul_{}_{}{}{}{}{}_{}",
            self.tile.name(),
            f(self.ta),
            f(self.tb),
            f(self.a_vec),
            f(self.b_vec),
            f(self.c_vec),
            if self.b_f16 { "f16" } else { "f32" }
        )
    }

    fn source(&self) -> String {
        let t = self.tile;
        let s = specialise(
            MATMUL,
            &[
                ("const BM", format!("{}u", t.bm)),
                ("const BN", format!("{}u", t.bn)),
                ("const BK", format!("{}u", t.bk)),
                ("const TM", format!("{}u", t.tm)),
                ("const TN", format!("{}u", t.tn)),
                ("const WG", format!("{}u", t.invocations())),
                ("const TA", self.ta.to_string()),
                ("const TB", self.tb.to_string()),
                ("const A_VEC", self.a_vec.to_string()),
                ("const B_VEC", self.b_vec.to_string()),
                ("const C_VEC", self.c_vec.to_string()),
            ],
        );
        if self.b_f16 {
            to_f16(&s, "BT")
        } else {
            s
        }
    }
}

/// Rows of A per workgroup of the CPU kernel (`TM` of matmul_rows.wgsl, unrolled there by
/// scripts/gen_matmul_rows.py).
const ROWS_TM: usize = 32;
/// Columns of C per workgroup of the CPU kernel (`BN`: 32 invocations × 8 columns).
const ROWS_BN: usize = 256;

/// The CPU-adapter kernel (matmul_rows.wgsl) for these transposes and right-hand dtype.
fn rows_source(ta: bool, tb: bool, b_f16: bool) -> (String, String) {
    (
        rows_name(ta, tb, b_f16),
        rows_specialise(MATMUL_ROWS, ta, tb, b_f16),
    )
}

fn rows_specialise(src: &str, ta: bool, tb: bool, b_f16: bool) -> String {
    let s = specialise(
        src,
        &[("const TA", ta.to_string()), ("const TB", tb.to_string())],
    );
    if b_f16 {
        to_f16(&s, "BT")
    } else {
        s
    }
}

/// Development only: `GSD_NN_ROWS_WGSL=PATH:TM:BN` replaces the CPU-adapter kernel by the
/// file at PATH (same contract and specialisation constants as matmul_rows.wgsl, e.g. a
/// variant written by scripts/gen_matmul_rows.py) whose workgroups cover TM rows × BN
/// columns of C, so variants can be timed without rebuilding. Read at every GEMM; the
/// kernel is cached per path.
struct RowsOverride {
    path: String,
    tm: usize,
    bn: usize,
}

fn rows_override() -> Option<RowsOverride> {
    let v = std::env::var("GSD_NN_ROWS_WGSL").ok()?;
    let mut it = v.rsplitn(3, ':');
    let (bn, tm, path) = (it.next()?, it.next()?, it.next()?);
    let parsed = RowsOverride {
        path: path.to_string(),
        tm: tm.parse().ok()?,
        bn: bn.parse().ok()?,
    };
    // a malformed value or a missing file means the built-in kernel, never a mismatched TM/BN
    (parsed.tm > 0 && parsed.bn > 0 && std::path::Path::new(&parsed.path).is_file())
        .then_some(parsed)
}

fn rows_name(ta: bool, tb: bool, b_f16: bool) -> String {
    format!(
        "nn/matmul_rows_{}{}_{}",
        ta as u8,
        tb as u8,
        if b_f16 { "f16" } else { "f32" }
    )
}

/// Sources of the variants the built-in kernels can compile to, for validation (a tile set
/// through [`crate::nn::CtxOptions`] is any valid one: the built-in tiles stand for them).
pub fn variants() -> Vec<(String, String)> {
    let mut out = vec![];
    for bits in 0..8u32 {
        out.push(rows_source(bits & 1 != 0, bits & 2 != 0, bits & 4 != 0));
    }
    for tile in [GemmTile::GPU, GemmTile::CPU, GemmTile::SMALL] {
        for bits in 0..64u32 {
            let v = Variant {
                tile,
                ta: bits & 1 != 0,
                tb: bits & 2 != 0,
                a_vec: bits & 4 != 0,
                b_vec: bits & 8 != 0,
                c_vec: bits & 16 != 0,
                b_f16: bits & 32 != 0,
            };
            out.push((v.name(), v.source()));
        }
    }
    out
}

/// Batch axes collapsed to (outer, inner), each with its element stride per operand.
#[derive(Debug, Default)]
struct Batch {
    size: [usize; 2],
    sa: [usize; 2],
    sb: [usize; 2],
    sc: [usize; 2],
}

fn collapse_batch(ba: &[usize], bb: &[usize], bc: &[usize], mat: [usize; 3]) -> Result<Batch> {
    // per batch axis: (size, stride a, stride b, stride c), broadcast axes stride 0
    let n = bc.len();
    let st = |shape: &[usize], mat: usize| -> Vec<usize> {
        let mut s = strides(shape);
        for v in s.iter_mut() {
            *v *= mat;
        }
        let off = n - shape.len();
        (0..n)
            .map(|i| {
                if i < off || shape[i - off] == 1 {
                    0
                } else {
                    s[i - off]
                }
            })
            .collect()
    };
    let (sa, sb, sc) = (st(ba, mat[0]), st(bb, mat[1]), st(bc, mat[2]));
    let mut axes: Vec<[usize; 4]> = vec![];
    for i in 0..n {
        if bc[i] == 1 {
            continue;
        }
        let cur = [bc[i], sa[i], sb[i], sc[i]];
        if let Some(last) = axes.last_mut() {
            let merges = (1..4).all(|j| last[j] == cur[j] * cur[0]);
            if merges {
                *last = [last[0] * cur[0], cur[1], cur[2], cur[3]];
                continue;
            }
        }
        axes.push(cur);
    }
    if axes.len() > 2 {
        bail!("matmul batch broadcast {ba:?} × {bb:?} needs more than 2 batch axes");
    }
    while axes.len() < 2 {
        axes.insert(0, [1, 0, 0, 0]);
    }
    Ok(Batch {
        size: [axes[0][0], axes[1][0]],
        sa: [axes[0][1], axes[1][1]],
        sb: [axes[0][2], axes[1][2]],
        sc: [axes[0][3], axes[1][3]],
    })
}

impl Ctx {
    /// Whether aligned GEMMs use the CPU-adapter kernel (matmul_rows.wgsl): on CPU
    /// adapters with subgroups of at least 8 lanes ([`Ctx::cpu_kernels`]), unless
    /// `CtxOptions::gemm_tile` forces a tile.
    pub fn gemm_rows(&self) -> bool {
        self.cpu_kernels() && self.gemm_tile.is_none()
    }

    /// The tile of the workgroup-memory GEMM kernel (used for every GEMM on GPUs, and for
    /// unaligned ones on CPU adapters).
    pub fn gemm_tile(&self) -> GemmTile {
        if let Some(t) = self.gemm_tile {
            return t;
        }
        let cpu = self.gpu.info.device_type == "Cpu";
        let t = if cpu { GemmTile::CPU } else { GemmTile::GPU };
        let wg_bytes = 4 * t.bk * (t.bm + t.bn);
        if t.invocations() > self.gpu.info.max_invocations_per_workgroup
            || wg_bytes > self.gpu.info.max_workgroup_storage
        {
            return GemmTile::SMALL;
        }
        t
    }

    /// `a · b` over the last two axes, numpy-broadcast over the others.
    pub fn matmul(&self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.matmul_t(a, b, false, false)
    }

    /// `op(a) · op(b)` where op transposes the last two axes when `ta` / `tb`.
    pub fn matmul_t(&self, a: &Tensor, b: &Tensor, ta: bool, tb: bool) -> Result<Tensor> {
        let a = self.f32_of(a)?;
        let out = self.gemm(&a, b, ta, tb, None)?;
        let (ga, gb) = (a.requires_grad(), b.requires_grad());
        let (ad, bd) = (a.detach(), b.detach());
        Ok(self.record1(
            "matmul",
            &[&a, b],
            out,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                let da = if !ga {
                    None
                } else if ta {
                    Some(ctx.matmul_t(&bd, g, tb, true)?)
                } else {
                    Some(ctx.matmul_t(g, &bd, false, !tb)?)
                };
                let db = if !gb {
                    None
                } else if tb {
                    Some(ctx.matmul_t(g, &ad, true, ta)?)
                } else {
                    Some(ctx.matmul_t(&ad, g, !ta, false)?)
                };
                Ok(vec![
                    da.map(|d| ctx.sum_to(&d, ad.shape())).transpose()?,
                    db.map(|d| ctx.sum_to(&d, bd.shape())).transpose()?,
                ])
            }),
        ))
    }

    /// `x · wᵀ + bias` over the last axis of `x`: x `[..., in]`, w `[out, in]`, bias `[out]`.
    pub fn linear(&self, x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        ensure!(w.rank() == 2, "linear weight of shape {:?}", w.shape());
        let (n_out, n_in) = (w.shape()[0], w.shape()[1]);
        ensure!(
            x.rank() >= 1 && x.shape()[x.rank() - 1] == n_in,
            "linear input {:?} for weight {:?}",
            x.shape(),
            w.shape()
        );
        if let Some(b) = bias {
            ensure!(
                b.shape() == [n_out],
                "bias {:?} for {n_out} outputs",
                b.shape()
            );
        }
        let x = self.f32_of(x)?;
        let bias = bias.map(|b| self.f32_of(b)).transpose()?;
        let rows = x.numel() / n_in;
        let x2 = x.detach();
        let x2 = self.reshape(&x2, &[rows, n_in])?;
        let y = self.gemm(&x2, w, false, true, bias.as_ref())?;
        let mut shape = x.shape().to_vec();
        *shape.last_mut().expect("rank ≥ 1") = n_out;
        let y = self.reshape(&y, &shape)?;
        let (gx, gw) = (x.requires_grad(), w.requires_grad());
        let gb = bias.as_ref().is_some_and(|b| b.requires_grad());
        let (xd, wd) = (x2, w.detach());
        let x_shape = x.shape().to_vec();
        let mut inputs = vec![&x, w];
        if let Some(b) = &bias {
            inputs.push(b);
        }
        Ok(self.record1(
            "linear",
            &inputs,
            y,
            Box::new(move |ctx, g, _| {
                let g = g[0].as_ref().expect("one output");
                let g2 = ctx.reshape(g, &[rows, n_out])?;
                let dx = if gx {
                    let d = ctx.matmul(&g2, &wd)?;
                    Some(ctx.reshape(&d, &x_shape)?)
                } else {
                    None
                };
                let dw = if gw {
                    Some(ctx.matmul_t(&g2, &xd, true, false)?)
                } else {
                    None
                };
                let db = if gb {
                    Some(ctx.sum(&g2, &[0], false)?)
                } else {
                    None
                };
                Ok(vec![dx, dw, db])
            }),
        ))
    }

    /// The GEMM itself, unrecorded; `a` must be f32.
    pub(super) fn gemm(
        &self,
        a: &Tensor,
        b: &Tensor,
        ta: bool,
        tb: bool,
        bias: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.op_phase("gemm", || self.gemm_impl(a, b, ta, tb, bias))
    }

    fn gemm_impl(
        &self,
        a: &Tensor,
        b: &Tensor,
        ta: bool,
        tb: bool,
        bias: Option<&Tensor>,
    ) -> Result<Tensor> {
        ensure!(
            a.rank() >= 2 && b.rank() >= 2,
            "matmul needs rank ≥ 2, got {:?} and {:?}",
            a.shape(),
            b.shape()
        );
        let (ra, rb) = (a.rank(), b.rank());
        let (a_rows, a_cols) = (a.shape()[ra - 2], a.shape()[ra - 1]);
        let (b_rows, b_cols) = (b.shape()[rb - 2], b.shape()[rb - 1]);
        let (m, k) = if ta {
            (a_cols, a_rows)
        } else {
            (a_rows, a_cols)
        };
        let (k2, n) = if tb {
            (b_cols, b_rows)
        } else {
            (b_rows, b_cols)
        };
        ensure!(
            k == k2,
            "matmul of {:?}{} and {:?}{}: inner sizes {k} and {k2}",
            a.shape(),
            if ta { "ᵀ" } else { "" },
            b.shape(),
            if tb { "ᵀ" } else { "" }
        );
        let (ba, bb) = (&a.shape()[..ra - 2], &b.shape()[..rb - 2]);
        let bc = broadcast_shape(ba, bb)?;
        let batch = collapse_batch(ba, bb, &bc, [m * k, k * n, m * n])?;
        let mut shape = bc.clone();
        shape.extend([m, n]);
        let c = self.empty(&shape)?;
        if c.numel() == 0 {
            return Ok(c);
        }
        let b_f16 = b.dtype() == DType::F16;
        let aligned = a_cols % 4 == 0 && b_cols % 4 == 0 && n % 4 == 0 && k % 4 == 0;
        if aligned && self.gemm_rows() {
            let ovr = rows_override();
            let (tm, bn) = ovr.as_ref().map_or((ROWS_TM, ROWS_BN), |o| (o.tm, o.bn));
            let (tiles_m, tiles_n) = (m.div_ceil(tm), n.div_ceil(bn));
            let mut name = rows_name(ta, tb, b_f16);
            if let Some(o) = &ovr {
                name = format!("{name}@{}", o.path);
            }
            let kern = self.kernel(&name, "matmul_rows", || match &ovr {
                Some(o) => {
                    let src = std::fs::read_to_string(&o.path)
                        .unwrap_or_else(|e| panic!("GSD_NN_ROWS_WGSL {}: {e}", o.path));
                    rows_specialise(&src, ta, tb, b_f16)
                }
                None => rows_source(ta, tb, b_f16).1,
            });
            self.gemm_dispatch(&kern, a, b, bias, &c, [m, n, k], &batch, (tiles_m, tiles_n))?;
            return Ok(c);
        }
        let tile = self.gemm_tile();
        let v = Variant {
            tile,
            ta,
            tb,
            a_vec: a_cols % 4 == 0,
            b_vec: b_cols % 4 == 0,
            c_vec: n % 4 == 0,
            b_f16,
        };
        let tiles = (m.div_ceil(tile.bm as usize), n.div_ceil(tile.bn as usize));
        let kern = self.kernel(&v.name(), "matmul", || v.source());
        self.gemm_dispatch(&kern, a, b, bias, &c, [m, n, k], &batch, tiles)?;
        Ok(c)
    }

    #[allow(clippy::too_many_arguments)]
    fn gemm_dispatch(
        &self,
        kern: &wgpu::ComputePipeline,
        a: &Tensor,
        b: &Tensor,
        bias: Option<&Tensor>,
        c: &Tensor,
        [m, n, k]: [usize; 3],
        batch: &Batch,
        (tiles_m, tiles_n): (usize, usize),
    ) -> Result<()> {
        let wgs = tiles_m * tiles_n * batch.size[0] * batch.size[1];
        ensure!(wgs <= u32::MAX as usize, "matmul too large");
        let u = |x: usize| x as u32;
        let params = [
            u(m),
            u(n),
            u(k),
            bias.is_some() as u32,
            u(batch.size[0]),
            u(batch.size[1]),
            u(tiles_m),
            u(tiles_n),
            u(batch.sa[0]),
            u(batch.sa[1]),
            u(batch.sb[0]),
            u(batch.sb[1]),
            u(batch.sc[0]),
            u(batch.sc[1]),
            0,
            0,
        ];
        let bias_buf = bias.map_or(&self.dummy, |t| t.buffer());
        self.dispatch(
            kern,
            &params,
            &[
                (1, a.buffer()),
                (2, b.buffer()),
                (3, bias_buf),
                (4, c.buffer()),
            ],
            wgs as u32,
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::collapse_batch;

    #[test]
    fn rows_kernel_constants_match_the_host() {
        let src = crate::nn::kernels::MATMUL_ROWS;
        assert!(src.contains(&format!("const TM: u32 = {}u;", super::ROWS_TM)));
        assert!(src.contains(&format!("const BN: u32 = {}u;", super::ROWS_BN)));
    }

    #[test]
    fn batch_axes_merge_and_broadcast() {
        let b = collapse_batch(&[2, 3], &[2, 3], &[2, 3], [4, 5, 6]).unwrap();
        assert_eq!(b.size, [1, 6]);
        assert_eq!((b.sa[1], b.sb[1], b.sc[1]), (4, 5, 6));
        let b = collapse_batch(&[1, 3], &[2, 3], &[2, 3], [4, 5, 6]).unwrap();
        assert_eq!(b.size, [2, 3]);
        assert_eq!(b.sa, [0, 4]);
        assert_eq!(b.sb, [15, 5]);
        let b = collapse_batch(&[], &[7], &[7], [4, 5, 6]).unwrap();
        assert_eq!((b.size, b.sa, b.sb), ([1, 7], [0, 0], [0, 5]));
        assert!(collapse_batch(&[2, 1, 2], &[1, 2, 1], &[2, 2, 2], [1, 1, 1]).is_err());
    }
}
