//! Animated GIFs of RGBA frames (`gsd render --path`, `gsd video`, GSD previews).

use anyhow::{Context, Result};
use std::path::Path;

/// `images` (`[H*W*4]` RGBA in [0, 1] each) as a looping GIF at `fps`, written through a
/// temporary file and renamed.
pub fn write_gif(path: &Path, images: &[Vec<f32>], w: u32, h: u32, fps: u32) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    let tmp = path.with_extension("gif.tmp");
    let file =
        std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite)
        .with_context(|| format!("writing {}", path.display()))?;
    for img in images {
        let rgba: Vec<u8> = img
            .chunks_exact(4)
            .flat_map(|p| {
                let c = |v: f32| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
                [c(p[0]), c(p[1]), c(p[2]), 255]
            })
            .collect();
        let buf = image::RgbaImage::from_raw(w, h, rgba).context("frame size")?;
        let frame = image::Frame::from_parts(
            buf,
            0,
            0,
            image::Delay::from_numer_denom_ms(1000, fps.max(1)),
        );
        enc.encode_frame(frame)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    drop(enc);
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}
