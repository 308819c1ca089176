"""Regions of survey photos at the size they are shown (core/io/photo.py), against a full decode."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from core.io.photo import read_reduced, read_region


@pytest.fixture(scope="module")
def photo(tmp_path_factory):
    """A 5472 x 3648 JPEG (a 20-megapixel camera's) with structure at every scale: smooth gradients and a texture."""
    rng = np.random.default_rng(4)
    w, h = 5472, 3648
    yy, xx = np.mgrid[0:h:8, 0:w:8]
    small = np.stack([xx * 255 // w, yy * 255 // h, (rng.random(xx.shape) * 255).astype(int)], -1).astype(np.uint8)
    path = tmp_path_factory.mktemp("photo") / "p.jpg"
    Image.fromarray(small).resize((w, h), Image.Resampling.BILINEAR).save(path, quality=92)
    return path


def _reference(path, box, size):
    """What the crop routes did before: decode whole, crop, thumbnail."""
    with Image.open(path) as im:
        out = im.convert("RGB").crop(box)
    out.thumbnail((size, size))
    return out


@pytest.mark.parametrize("box, size", [((1000, 800, 3400, 2400), 384),   # 2400 px wide: decoded at 1/4
                                       ((0, 0, 5472, 3648), 512),         # the whole photo: at 1/8
                                       ((4000, 3000, 5472, 3648), 256)])  # at a corner: at 1/4
def test_a_large_region_of_a_jpeg_matches_the_full_decode(photo, box, size):
    got, ref = read_region(photo, box, size), _reference(photo, box, size)
    assert max(got.size) == max(ref.size) == size
    assert abs(got.size[0] - ref.size[0]) <= 1 and abs(got.size[1] - ref.size[1]) <= 1
    g = np.asarray(got.resize(ref.size), dtype=float)
    r = np.asarray(ref, dtype=float)
    assert np.abs(g - r).mean() < 6.0  # grey levels of 255: the same picture, not a shifted or scaled one
    # the gradients say where the region lies: a misplaced region shows other colours at its corners
    assert np.abs(g[:8, :8].mean((0, 1))[:2] - r[:8, :8].mean((0, 1))[:2]).max() < 8
    assert np.abs(g[-8:, -8:].mean((0, 1))[:2] - r[-8:, -8:].mean((0, 1))[:2]).max() < 8


def test_a_region_no_larger_than_the_size_is_the_full_decodes(photo):
    box = (2000, 1500, 2300, 1700)
    assert np.array_equal(np.asarray(read_region(photo, box, 384)), np.asarray(_reference(photo, box, 384)))


def test_a_png_is_cropped_from_the_full_image(tmp_path):
    a = (np.random.default_rng(1).random((1200, 1600, 3)) * 255).astype(np.uint8)
    path = tmp_path / "p.png"
    Image.fromarray(a).save(path)
    box = (100, 50, 1500, 1150)
    assert np.array_equal(np.asarray(read_region(path, box, 300)), np.asarray(_reference(path, box, 300)))


def test_read_reduced_keeps_at_least_the_side_asked(photo):
    im = read_reduced(photo, 640)
    assert im.size == (684, 456)  # 1/8 by DCT scaling: 684 >= 640
    small = read_reduced(photo, 4000)
    assert small.size == (5472, 3648)
