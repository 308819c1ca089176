"""What the `large` preset relies on: instance maps of every k-th pixel (`label_step`) box within k px of
the full render, one render per camera gives the SfM view counts `sfm.view_counts` gives, and the preset
is what issue 27 asks for."""
from __future__ import annotations

import numpy as np

from core.synth import build_reef, plan_survey, preset
from core.synth import sfm as sfmmod
from core.synth.render import instance_boxes
from core.synth.writer import render_views
from core.raycast import RayCaster


def test_boxes_of_a_stepped_map_are_within_a_step_of_the_full_map():
    rng = np.random.default_rng(1)
    h, w = 203, 317  # not multiples of the step: the last block is cut by the image edge
    full = np.full((h, w), -1, np.int64)
    for k in range(12):
        y, x = rng.integers(0, h - 10), rng.integers(0, w - 10)
        full[y:y + rng.integers(8, 60), x:x + rng.integers(8, 90)] = k
    want = {c: (b, n) for c, b, n in instance_boxes(full, 30, 4)}
    for step in (2, 3, 4):
        got = {c: (b, n) for c, b, n in instance_boxes(full[::step, ::step], 30, 4, step, (w, h))}
        assert set(got) <= set(want) and len(got) >= len(want) - 2
        for c, (b, n) in got.items():
            assert np.abs(np.subtract(b, want[c][0])).max() < step, (step, c)
            assert b[2] <= w and b[3] <= h
            assert abs(n - want[c][1]) <= 0.5 * want[c][1] + step * step


def test_the_shared_render_counts_the_views_as_view_counts_does(tmp_path):
    cfg = preset("tiny", sfm="realistic", images=False, label_step=3, view_step=3)
    reef = build_reef(cfg, 0)
    cams, _, _ = plan_survey(cfg, 0, reef)
    class_of = {c.id: c.class_id for c in reef.colonies}
    views = render_views(cfg, 0, tmp_path, reef, cams, class_of, RayCaster(reef.render_mesh), False,
                         count_views=True)
    want = sfmmod.view_counts(reef.mesh, cams, 3)
    assert want.max() >= 3
    np.testing.assert_array_equal(views.counts, want)
    assert views.annotations and all(a["bbox"][0] + a["bbox"][2] <= cams[0].width for a in views.annotations)


def test_the_large_preset_is_a_survey_at_real_size():
    cfg = preset("large")
    assert cfg.image_size == (5472, 3648) and not cfg.images and cfg.label_step == cfg.view_step > 1
    assert not cfg.coarse  # the mesh is the render mesh: one render per camera serves both uses
    assert "label_step" in cfg.to_dict() and "label_step" not in preset("standard").to_dict()
