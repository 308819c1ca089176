"""Reading a region of a survey photo at the size it is shown: the review view's crops and the evaluation's
overlays ask for a few hundred pixels of 20-megapixel photos, and a JPEG can be decoded at 1/2, 1/4 or 1/8 of its
size (DCT scaling, PIL's `draft`) for a fraction of a full decode."""
from __future__ import annotations

import math
from pathlib import Path

from PIL import Image


def read_region(path: str | Path, box: tuple[int, int, int, int], size: int) -> Image.Image:
    """The region `box` (x0, y0, x1, y1) in the photo's pixels, RGB, scaled down to a longest side of at most `size` px
    (never up; the aspect kept, PIL's `thumbnail`). A JPEG is decoded at the coarsest DCT scale that leaves the region
    at least `size` px on its longest side: the result has the longest side a full decode gives (the other within a
    pixel) and nearly its pixels; a region no larger than `size` is decoded whole, as before."""
    x0, y0, x1, y1 = box
    with Image.open(path) as im:
        full_w = im.width
        shrink = max(x1 - x0, y1 - y0) // max(int(size), 1)
        if shrink >= 2 and im.format == "JPEG":
            im.draft("RGB", (max(1, im.width // shrink), max(1, im.height // shrink)))
        f = im.width / full_w  # the decoded scale: 1, or about 1/2, 1/4, 1/8
        region = (max(0, math.floor(x0 * f)), max(0, math.floor(y0 * f)),
                  min(im.width, math.ceil(x1 * f)), min(im.height, math.ceil(y1 * f)))
        out = im.convert("RGB").crop(region)
    out.thumbnail((size, size))
    return out


def read_reduced(path: str | Path, least_side: int) -> Image.Image:
    """The whole photo, RGB, reduced by a whole factor to a longest side of `least_side` to twice that (as it is when
    smaller): a JPEG by DCT scaling as far as it goes, the rest by PIL's `reduce` (box averages)."""
    with Image.open(path) as im:
        factor = max(1, max(im.width, im.height) // max(int(least_side), 1))
        if factor >= 2 and im.format == "JPEG":
            im.draft("RGB", (max(1, im.width // factor), max(1, im.height // factor)))
        out = im.convert("RGB")
    k = max(1, max(out.width, out.height) // max(int(least_side), 1))  # what the draft left to reduce
    return out.reduce(k) if k > 1 else out
