"""Crops and overlay backgrounds of a 20-megapixel photo (core/io/photo.py) against the reference in the same run:
PIL decoding the whole JPEG, then cropping and `thumbnail` (what the crop routes did before), or the whole
photo decoded for an overlay.

    .venv/bin/python bench/photo.py [--width 5472 --height 3648] [--repeat 5]

The photo is made here (a textured gradient saved as a quality-92 JPEG); each figure is the median of --repeat.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.io.photo import read_reduced, read_region  # noqa: E402


def _median_ms(f, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return 1000 * statistics.median(ts)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=5472)
    ap.add_argument("--height", type=int, default=3648)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    w, h = args.width, args.height
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h:8, 0:w:8]
    small = np.stack([xx * 255 // w, yy * 255 // h, rng.integers(0, 256, xx.shape)], -1).astype(np.uint8)
    path = Path(tempfile.mkdtemp(prefix="reeflift-photo-")) / "photo.jpg"
    Image.fromarray(small).resize((w, h), Image.Resampling.BILINEAR).save(path, quality=92)
    print(f"photo {w} x {h} px, {path.stat().st_size / 1e6:.1f} MB JPEG; medians of {args.repeat}")

    def full_crop(box, size):
        with Image.open(path) as im:
            out = im.convert("RGB").crop(box)
        out.thumbnail((size, size))
        return out

    cx, cy = w // 2, h // 2
    for side, size in ((w // 2, 384), (w // 4, 384), (w // 9, 384), (w // 18, 384)):
        box = (cx - side // 2, cy - side * h // (2 * w), cx + side // 2, cy + side * h // (2 * w))
        ref = _median_ms(lambda: full_crop(box, size), args.repeat)
        new = _median_ms(lambda: read_region(path, box, size), args.repeat)
        print(f"  crop of a {box[2] - box[0]} x {box[3] - box[1]} px region as {size} px: read_region {new:6.1f} ms, "
              f"reference (whole decode, crop, thumbnail) {ref:6.1f} ms: {ref / new:4.1f}x")

    def full_decode():
        with Image.open(path) as im:
            return im.convert("RGB")

    ref = _median_ms(full_decode, args.repeat)
    new = _median_ms(lambda: read_reduced(path, 640), args.repeat)
    print(f"  overlay background (longest side >= 640 px): read_reduced {new:6.1f} ms, reference (whole decode) "
          f"{ref:6.1f} ms: {ref / new:4.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
