#!/usr/bin/env python3
"""Writes tests/fixtures/nn/resize/resize.safetensors: PyTorch's antialiased resizes and the
Stable Video Diffusion pipeline's `_resize_with_antialiasing` (Gaussian blur + bicubic,
align_corners=True: what SVD applies before its CLIP image encoder) on a random image, for
the Rust `Ctx::resize_antialias` / `Ctx::resize_svd`.

    pip install torch diffusers safetensors
    python3 scripts/make_resize_fixtures.py

Tensors: `input` (1, 3, 37, 53) uniform in [-1, 1] (seeded); `aa_bilinear_HxW` and
`aa_bicubic_HxW` = F.interpolate(input, (H, W), mode, align_corners=False, antialias=True)
for down- and upscaling sizes; `svd_HxW` = _resize_with_antialiasing(input, (H, W)).
Deterministic (byte-identical on a rerun).
"""
import importlib.metadata
import json
import os

import torch
import torch.nn.functional as F
from diffusers.pipelines.stable_video_diffusion.pipeline_stable_video_diffusion import (
    _resize_with_antialiasing,
)

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
OUT = os.path.join(REPO, "tests", "fixtures", "nn", "resize", "resize.safetensors")
SIZES = [(17, 24), (9, 11), (37, 20), (50, 61)]
SVD_SIZES = [(14, 20), (8, 8), (24, 30)]


def write_safetensors(path, tensors, metadata):
    """Sorted header, float32 little-endian, so reruns are byte-identical."""
    header, blobs, offset = {"__metadata__": dict(sorted(metadata.items()))}, [], 0
    for k in sorted(tensors):
        b = tensors[k].detach().to(torch.float32).contiguous().numpy().astype("<f4").tobytes()
        header[k] = {"dtype": "F32", "shape": list(tensors[k].shape),
                     "data_offsets": [offset, offset + len(b)]}
        blobs.append(b)
        offset += len(b)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(len(h).to_bytes(8, "little") + h + b"".join(blobs))


def main():
    torch.manual_seed(0)
    x = torch.rand(1, 3, 37, 53) * 2 - 1
    t = {"input": x}
    for h, w in SIZES:
        for mode in ["bilinear", "bicubic"]:
            t[f"aa_{mode}_{h}x{w}"] = F.interpolate(
                x, size=(h, w), mode=mode, align_corners=False, antialias=True)
    for h, w in SVD_SIZES:
        t[f"svd_{h}x{w}"] = _resize_with_antialiasing(x, (h, w))
    meta = {"torch": torch.__version__, "diffusers": importlib.metadata.version("diffusers")}
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    write_safetensors(OUT, t, meta)
    print(f"wrote {OUT}: {sorted(t)}")


if __name__ == "__main__":
    main()
