#!/usr/bin/env python3
"""Writes tests/fixtures/ssim/: small image pairs and the SSIM / PSNR that scikit-image computes.

Each pair is stored as raw little-endian float32, H*W*C interleaved (row-major, channel last).
The reference values are computed on the float32 images promoted to float64, so they are the
exact (f64) definition the Rust `ssim_skimage` / `psnr` implement:

    structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                          data_range=1, channel_axis=-1)
    peak_signal_noise_ratio(a, b, data_range=1)

`ssim_3dgs` is the training definition (3DGS `ssim()`: zero padding, same-size map, no crop,
mean over map and channels), computed independently with scipy for the Rust `ssim_3dgs`.

`ssim_f32` records what skimage gives on the float32 arrays themselves (it then filters in
float32), for information only.

Usage: pip install scikit-image numpy && python3 scripts/make_ssim_fixtures.py
"""

import json
import os

import numpy as np
import skimage
from scipy.ndimage import gaussian_filter
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "ssim")


def ssim_3dgs(a, b):
    """3DGS training SSIM: torch conv2d(padding=5) with the 11-tap σ=1.5 window is scipy's
    gaussian_filter with mode='constant' (cval 0) and truncate 3.5 (radius 5)."""
    c1, c2 = 0.01**2, 0.03**2
    maps = []
    for ch in range(a.shape[2]):
        x, y = a[..., ch], b[..., ch]
        f = lambda v: gaussian_filter(v, sigma=1.5, truncate=3.5, mode="constant", cval=0.0)
        mx, my = f(x), f(y)
        vx, vy, vxy = f(x * x) - mx * mx, f(y * y) - my * my, f(x * y) - mx * my
        num = (2 * mx * my + c1) * (2 * vxy + c2)
        den = (mx * mx + my * my + c1) * (vx + vy + c2)
        maps.append(num / den)
    return float(np.mean(maps))


def structured(rng, h, w, c):
    """Smooth gradients, a sinusoid, a disc edge and mild noise: SSIM far from 0 and 1."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.empty((h, w, c))
    for ch in range(c):
        f = 0.15 + 0.1 * ch
        disc = ((x - w * 0.4) ** 2 + (y - h * 0.6) ** 2 < (min(h, w) * 0.3) ** 2) * 0.3
        img[..., ch] = 0.3 + 0.2 * np.sin(f * x + 0.3 * y + ch) + 0.2 * x / w + disc
    img += 0.03 * rng.standard_normal(img.shape)
    return np.clip(img, 0, 1)


def degrade(rng, a):
    """Shift by one pixel, change contrast and add noise."""
    b = np.roll(a, 1, axis=1) * 0.9 + 0.05
    b += 0.05 * rng.standard_normal(a.shape)
    return np.clip(b, 0, 1)


def cases(rng):
    yield "random_37x29", rng.random((29, 37, 3)), rng.random((29, 37, 3))
    a = structured(rng, 48, 64, 3)
    yield "structured_64x48", a, degrade(rng, a)
    a = structured(rng, 16, 24, 3)
    yield "close_24x16", a, np.clip(a + 0.01 * rng.standard_normal(a.shape), 0, 1)
    # The smallest size skimage accepts with an 11-wide window: the cropped map is 1 pixel.
    a = rng.random((11, 11, 3))
    yield "tiny_11x11", a, np.clip(a * 0.5 + 0.25 * rng.random(a.shape), 0, 1)


def main():
    rng = np.random.default_rng(20261212)
    os.makedirs(OUT, exist_ok=True)
    index = []
    for name, a, b in cases(rng):
        a32, b32 = a.astype(np.float32), b.astype(np.float32)
        a64, b64 = a32.astype(np.float64), b32.astype(np.float64)
        kw = dict(
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
            data_range=1.0,
            channel_axis=-1,
        )
        h, w, c = a32.shape
        for tag, img in (("a", a32), ("b", b32)):
            img.astype("<f4").tofile(os.path.join(OUT, f"{name}_{tag}.bin"))
        index.append(
            {
                "name": name,
                "width": w,
                "height": h,
                "channels": c,
                "a": f"{name}_a.bin",
                "b": f"{name}_b.bin",
                "ssim": float(structural_similarity(a64, b64, **kw)),
                "ssim_3dgs": ssim_3dgs(a64, b64),
                "ssim_f32": float(structural_similarity(a32, b32, **kw)),
                "psnr": float(peak_signal_noise_ratio(a64, b64, data_range=1.0)),
            }
        )
    meta = {"skimage": skimage.__version__, "numpy": np.__version__, "cases": index}
    with open(os.path.join(OUT, "fixtures.json"), "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
