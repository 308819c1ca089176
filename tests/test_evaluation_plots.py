"""The evaluation's overlay figures: backgrounds decoded and drawn at the panels' scale (core/evaluation/plots.py)."""
from __future__ import annotations

import dataclasses

import numpy as np
from PIL import Image

from core.evaluation.plots import _OVERLAY_SIDE, _background, overlay_figures
from test_lifting_helpers import POSITIONS, TWO_BLOBS, make_survey


def _two_halves(w: int, h: int) -> np.ndarray:
    """(h, w, 3) uint8: left half red, right half blue, a green band over the top quarter."""
    a = np.zeros((h, w, 3), dtype=np.uint8)
    a[:, : w // 2, 0] = 255
    a[:, w // 2:, 2] = 255
    a[: h // 4, :, :] = (0, 255, 0)
    return a


def _survey_with_photo(tmp_path, w: int, h: int, suffix: str):
    survey, dets = make_survey(TWO_BLOBS, POSITIONS)
    path = tmp_path / f"photo{suffix}"
    Image.fromarray(_two_halves(w, h)).save(path, quality=92) if suffix == ".jpg" else \
        Image.fromarray(_two_halves(w, h)).save(path)
    first = min(survey.images)
    survey.images[first] = dataclasses.replace(survey.images[first], path=path, width=w, height=h)
    return survey, dets, first


def _check_halves(bg: np.ndarray, w: int, h: int) -> None:
    bh, bw = bg.shape[:2]
    assert _OVERLAY_SIDE <= max(bw, bh) < 2 * _OVERLAY_SIDE
    assert abs(bw / bh - w / h) < 0.01  # the aspect is kept
    q = bg.astype(int)
    # away from the edges between the parts the colours are the photo's (JPEG's blur stays near the edges)
    assert (q[bh // 2:, : bw // 2 - 4, 0] > 200).all() and (q[bh // 2:, : bw // 2 - 4, 2] < 60).all()
    assert (q[bh // 2:, bw // 2 + 4:, 2] > 200).all() and (q[bh // 2:, bw // 2 + 4:, 0] < 60).all()
    assert (q[: bh // 4 - 4, :, 1] > 200).all()


def test_a_large_jpeg_is_decoded_reduced_with_its_content(tmp_path):
    w, h = 5472, 3648  # a 20-megapixel photo
    survey, _, iid = _survey_with_photo(tmp_path, w, h, ".jpg")
    _check_halves(_background(survey, iid), w, h)


def test_a_large_png_is_reduced_too(tmp_path):
    w, h = 3000, 2000
    survey, _, iid = _survey_with_photo(tmp_path, w, h, ".png")
    _check_halves(_background(survey, iid), w, h)


def test_a_small_image_is_drawn_as_it_is(tmp_path):
    w, h = 400, 300
    survey, _, iid = _survey_with_photo(tmp_path, w, h, ".png")
    np.testing.assert_array_equal(_background(survey, iid), _two_halves(w, h))


def test_an_unreadable_image_gets_a_grey_stand_in_of_the_reduced_size(tmp_path):
    survey, _, iid = _survey_with_photo(tmp_path, 5472, 3648, ".jpg")
    (tmp_path / "photo.jpg").write_bytes(b"not a jpeg")
    bg = _background(survey, iid)
    assert bg.shape == (456, 684, 3) and (bg == 40).all()


def test_overlay_figures_draw_a_large_photo(tmp_path):
    survey, dets, iid = _survey_with_photo(tmp_path, 5472, 3648, ".jpg")
    # the photo's image carries the most detections, so it is the overlay's first row
    k = np.flatnonzero(dets.image_ids == iid)
    many = dets.subset(np.concatenate([np.arange(len(dets)), np.repeat(k, 5)]))
    out = tmp_path / "out"
    out.mkdir()
    paths = overlay_figures(survey, {"d": many}, {}, sorted(survey.images), out, n_images=1)
    assert [p.name for p in paths] == ["overlay_d.png"]
    png = np.asarray(Image.open(paths[0]).convert("RGB")).astype(int)
    # the photo's red and blue halves are in the panel (a grey stand-in would have neither)
    red = (png[..., 0] > 200) & (png[..., 2] < 60) & (png[..., 1] < 60)
    blue = (png[..., 2] > 200) & (png[..., 0] < 60) & (png[..., 1] < 60)
    assert red.sum() > 1000 and blue.sum() > 1000
