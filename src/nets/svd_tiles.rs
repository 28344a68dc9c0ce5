//! Frame tiles: how the SVD UNet runs at sizes where one activation would not fit one
//! buffer (SVD's native 576×1024 at 14 or 25 frames: the first level's [B·F, 320, 72, 128]
//! is 165 MiB in f32 at 14 frames, above lavapipe's 128 MiB storage-binding limit).
//!
//! An activation [B·F, ...] is held as consecutive frame ranges, each either whole samples or
//! part of one sample, each under [`crate::nn::CtxOptions::tile_bytes`]. Per-frame layers
//! (2-D convs, per-frame GroupNorm, spatial attention, up/downsampling) run tile by tile. The
//! temporal layers need every frame of a pixel: where a sample's frames are split over tiles
//! they run on pixel bands gathered from all of them ([`by_bands`]), and the temporal ResNet's
//! GroupNorm, whose statistics span all frames, takes them from [`group_stats`]. With one
//! tile everything is the untiled computation, op for op.

use crate::nn::{Ctx, Tensor};
use anyhow::{ensure, Result};

/// Rows [first, first + n) of t (t itself when that is all of it): a tile's frames of a
/// per-frame tensor such as the time embedding.
pub fn rows(ctx: &Ctx, t: &Tensor, first: usize, n: usize) -> Result<Tensor> {
    if first == 0 && n == t.shape()[0] {
        return Ok(t.clone());
    }
    ctx.narrow(t, 0, first, n)
}

/// An activation over N = B·F frames as frame ranges.
#[derive(Clone)]
pub struct Tiles {
    pub parts: Vec<Tensor>,
    /// First frame (of the B·F) of each part.
    pub starts: Vec<usize>,
    /// Frames per sample.
    pub frames: usize,
}

/// Frame ranges (start, length) over `batch`×`frames`: samples grouped `per_tile / frames`
/// to a tile when a tile holds at least one sample, else each sample cut into ranges of
/// `per_tile` frames.
pub fn tile_ranges(batch: usize, frames: usize, per_tile: usize) -> Vec<(usize, usize)> {
    let n = batch * frames;
    let per_tile = per_tile.max(1);
    if per_tile >= frames {
        let step = per_tile / frames * frames;
        return (0..n).step_by(step).map(|s| (s, step.min(n - s))).collect();
    }
    (0..batch)
        .flat_map(|b| {
            (0..frames)
                .step_by(per_tile)
                .map(move |f| (b * frames + f, per_tile.min(frames - f)))
        })
        .collect()
}

impl Tiles {
    /// `x` [B·F, ...] cut into `ranges` (one range: `x` itself, no copy).
    pub fn split(ctx: &Ctx, x: &Tensor, frames: usize, ranges: &[(usize, usize)]) -> Result<Tiles> {
        let parts = match ranges {
            [(0, n)] if *n == x.shape()[0] => vec![x.clone()],
            _ => ranges
                .iter()
                .map(|&(s, n)| ctx.narrow(x, 0, s, n))
                .collect::<Result<_>>()?,
        };
        Ok(Tiles {
            parts,
            starts: ranges.iter().map(|r| r.0).collect(),
            frames,
        })
    }

    /// The whole activation as one tile.
    pub fn whole(x: &Tensor, frames: usize) -> Tiles {
        Tiles {
            parts: vec![x.clone()],
            starts: vec![0],
            frames,
        }
    }

    /// The parts joined back into one tensor.
    pub fn join(&self, ctx: &Ctx) -> Result<Tensor> {
        match self.parts.as_slice() {
            [one] => Ok(one.clone()),
            parts => ctx.concat(&parts.iter().collect::<Vec<_>>(), 0),
        }
    }

    /// Frames of part `i`.
    pub fn len(&self, i: usize) -> usize {
        self.parts[i].shape()[0]
    }

    /// Whether every part holds whole samples (then temporal layers run part by part).
    pub fn whole_samples(&self) -> bool {
        (0..self.parts.len()).all(|i| {
            self.starts[i].is_multiple_of(self.frames) && self.len(i).is_multiple_of(self.frames)
        })
    }

    /// The same ranges over new parts.
    fn with_parts(&self, parts: Vec<Tensor>) -> Tiles {
        Tiles {
            parts,
            starts: self.starts.clone(),
            frames: self.frames,
        }
    }

    /// `f(part, first frame, frames)` on every part.
    pub fn map(&self, mut f: impl FnMut(&Tensor, usize, usize) -> Result<Tensor>) -> Result<Tiles> {
        let parts = (0..self.parts.len())
            .map(|i| f(&self.parts[i], self.starts[i], self.len(i)))
            .collect::<Result<_>>()?;
        Ok(self.with_parts(parts))
    }

    /// `f(a part, b part, first frame, frames)` over two activations with the same ranges.
    pub fn zip(
        &self,
        other: &Tiles,
        mut f: impl FnMut(&Tensor, &Tensor, usize, usize) -> Result<Tensor>,
    ) -> Result<Tiles> {
        ensure!(
            self.starts == other.starts,
            "frame tiles {:?} and {:?} do not line up",
            self.starts,
            other.starts
        );
        let parts = (0..self.parts.len())
            .map(|i| f(&self.parts[i], &other.parts[i], self.starts[i], self.len(i)))
            .collect::<Result<_>>()?;
        Ok(self.with_parts(parts))
    }

    /// Indices of the parts holding sample `s` (tiles that split samples).
    pub fn of_sample(&self, s: usize) -> Vec<usize> {
        (0..self.parts.len())
            .filter(|&i| self.starts[i] / self.frames == s)
            .collect()
    }

    /// Samples covered.
    pub fn samples(&self) -> usize {
        (0..self.parts.len()).map(|i| self.len(i)).sum::<usize>() / self.frames
    }

    /// Sample by sample, `f(gathered inputs, sample)` on bands of pixels: each input part is
    /// viewed as [n, X, P, Y] with P the pixels (`pixel_axis` 1: [n, P, Y] with X = 1;
    /// `pixel_axis` 2: [n, X, P]); a band gathers pixels [p0, p0 + len) of every frame of
    /// the sample into [F, ...] and `f` returns [F, ...] of the band for the output, which
    /// goes back to the tiles. Bands hold at most `band_bytes` of each input (f32).
    pub fn by_bands(
        ctx: &Ctx,
        inputs: &[&Tiles],
        pixel_axis: usize,
        band_bytes: u64,
        mut f: impl FnMut(&[Tensor], usize) -> Result<Tensor>,
    ) -> Result<Tiles> {
        let first = inputs[0];
        let pixels = first.parts[0].shape()[pixel_axis];
        let per_pixel = (first.frames * first.parts[0].numel() / first.len(0) / pixels * 4) as u64;
        let band = ((band_bytes / per_pixel.max(1)) as usize).clamp(1, pixels);
        let mut out: Vec<Vec<Tensor>> = vec![vec![]; first.parts.len()];
        for s in 0..first.samples() {
            let idx = first.of_sample(s);
            for p0 in (0..pixels).step_by(band) {
                let len = band.min(pixels - p0);
                let gathered = inputs
                    .iter()
                    .map(|t| {
                        let pieces = idx
                            .iter()
                            .map(|&i| ctx.narrow(&t.parts[i], pixel_axis as isize, p0, len))
                            .collect::<Result<Vec<_>>>()?;
                        ctx.concat(&pieces.iter().collect::<Vec<_>>(), 0)
                    })
                    .collect::<Result<Vec<_>>>()?;
                let y = f(&gathered, s)?;
                let mut f0 = 0;
                for &i in &idx {
                    out[i].push(ctx.narrow(&y, 0, f0, first.len(i))?);
                    f0 += first.len(i);
                }
            }
        }
        let parts = out
            .iter()
            .map(|bands| match bands.as_slice() {
                [one] => Ok(one.clone()),
                bands => ctx.concat(&bands.iter().collect::<Vec<_>>(), pixel_axis as isize),
            })
            .collect::<Result<_>>()?;
        Ok(first.with_parts(parts))
    }
}

/// Per-group mean and standard deviation √(var + eps) over all frames of one sample, as
/// GroupNorm over [C, F, P] computes them, from its tiles' parts [n, C, P]: [G] each. Two
/// passes (the mean, then the squared deviations from it), as torch does, not E[x²] − E[x]².
pub fn group_stats(
    ctx: &Ctx,
    parts: &[&Tensor],
    groups: usize,
    eps: f32,
) -> Result<(Tensor, Tensor)> {
    let grouped = |p: &Tensor| -> Result<Tensor> {
        let n = p.shape()[0];
        ctx.reshape(p, &[n, groups, p.numel() / n / groups])
    };
    let count: usize = parts.iter().map(|p| p.numel()).sum::<usize>() / groups;
    let total = |f: &dyn Fn(&Tensor) -> Result<Tensor>| -> Result<Tensor> {
        let mut acc: Option<Tensor> = None;
        for p in parts {
            let s = ctx.sum(&f(&grouped(p)?)?, &[0, 2], false)?;
            acc = Some(match acc {
                Some(a) => ctx.add(&a, &s)?,
                None => s,
            });
        }
        Ok(acc.expect("at least one part"))
    };
    let inv = 1.0 / count as f32;
    let mean = ctx.scale(&total(&|g| Ok(g.clone()))?, inv)?;
    let m = ctx.reshape(&mean, &[1, groups, 1])?;
    let var = ctx.scale(&total(&|g| ctx.square(&ctx.sub(g, &m)?))?, inv)?;
    let std = ctx.sqrt(&ctx.add_scalar(&var, eps)?)?;
    Ok((mean, std))
}

#[cfg(test)]
mod tests {
    use super::tile_ranges;

    #[test]
    fn ranges_cover_every_frame_once_and_respect_samples() {
        assert_eq!(tile_ranges(2, 3, 2), [(0, 2), (2, 1), (3, 2), (5, 1)]);
        assert_eq!(tile_ranges(2, 3, 3), [(0, 3), (3, 3)]);
        assert_eq!(tile_ranges(2, 3, 5), [(0, 3), (3, 3)]);
        assert_eq!(tile_ranges(2, 3, 7), [(0, 6)]);
        assert_eq!(tile_ranges(3, 2, 4), [(0, 4), (4, 2)]);
        for (b, f, per) in [(1, 14, 2), (2, 25, 3), (3, 5, 1), (2, 4, 100)] {
            let r = tile_ranges(b, f, per);
            let mut next = 0;
            for &(s, n) in &r {
                assert_eq!(s, next, "{b}×{f} by {per}: contiguous");
                assert!(n >= 1 && n <= per.max(1), "{b}×{f} by {per}: tile of {n}");
                let whole = s % f == 0 && n % f == 0;
                assert!(
                    whole || s / f == (s + n - 1) / f,
                    "{b}×{f} by {per}: ({s}, {n})"
                );
                next = s + n;
            }
            assert_eq!(next, b * f);
        }
    }
}
