"""The evaluation's shared work gives the figures of the work done afresh; outline errors in report rows (tiny)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.evaluation.ap import class_curves_2d, mean_ap
from core.evaluation.outlines import outline_errors, outline_pairs
from core.cameras import Distortion, Intrinsics
from core.evaluation.projection import (ANYWHERE, IN_BBOX, NOWHERE, ON_RAYS, _ray_slopes, face_render, render_of,
                                        visible_faces)
from core.evaluation.protocol import (evaluate_protocol, evaluation_images, project_colonies, project_colony_modes,
                                     visible_boxes)
from core.evaluation.report import evaluate_colonies, markdown_report
from core.evaluation.truth3d import evaluate_truth3d, truth_colonies, truth_reference
from core.survey import load_survey


@pytest.fixture(scope="module")
def tiny(tiny_dir):
    return load_survey(tiny_dir)


def _scope(survey, image_ids):
    ids = survey.annotations.colony_ids(image_ids)
    return np.unique(ids[ids >= 0])


def test_visible_boxes_are_the_bbox_of_each_sets_pixels(tiny):
    image_ids, _ = evaluation_images(tiny, in_sample=True)
    fc = tiny.truth.face_colony
    sets = [np.flatnonzero(fc == rec["id"]) for rec in tiny.truth.colonies] + [None, np.array([0, 0, 1])]
    for image_id in image_ids[:4]:
        ids, step = face_render(tiny, image_id)
        xy, ok = visible_boxes(tiny, image_id, sets)
        cam = tiny.camera(image_id)
        for k, fs in enumerate(sets):
            if fs is None:
                assert not ok[k]
                continue
            ys, xs = np.nonzero(np.isin(ids, fs))
            assert ok[k] == (len(xs) >= 2)
            if ok[k]:
                want = np.clip([xs.min() * step, ys.min() * step, (xs.max() + 1) * step, (ys.max() + 1) * step],
                               0, [cam.width, cam.height, cam.width, cam.height])
                np.testing.assert_array_equal(xy[k], want)


def test_occlusion_aware_projection_casts_only_where_colonies_reach(tiny_dir):
    """The render cast where the colonies' facet boxes reach gives the projections of the full render."""
    partial, full = load_survey(tiny_dir), load_survey(tiny_dir)  # two meshes: two render caches
    image_ids, _ = evaluation_images(partial, in_sample=True)
    cols = truth_colonies(partial.truth)
    # three colonies, one with a box that is not its facets' (the facet boxes are projected on their own)
    few = [cols[0], cols[1], replace(cols[2], box=np.asarray(cols[2].box) + np.r_[-0.2, -0.1, 0, 0.3, 0.2, 0.1])]
    for image_id in image_ids:
        face_render(full, image_id)
    for sets in ([few], [few, cols]):
        for colonies in sets:
            a = project_colony_modes(partial, colonies, image_ids)
            b = project_colony_modes(full, colonies, image_ids)
            for mode in (False, True):
                np.testing.assert_array_equal(a[mode][1], b[mode][1])
                for f in ("image_ids", "class_ids", "boxes", "scores"):
                    np.testing.assert_array_equal(getattr(a[mode][0], f), getattr(b[mode][0], f))
        renders = [render_of(partial, i) for i in image_ids]
        cast = sum(int(r.cast.sum()) for r in renders) / sum(r.cast.size for r in renders)
        if len(sets) == 1:
            assert 0 < cast < 0.6, cast  # three colonies reach a fraction of the images
    codes = np.concatenate([render_of(partial, i).box_reach(np.array([c.box for c in cols]))[2] for i in image_ids])
    assert set(np.unique(codes)) <= {NOWHERE, IN_BBOX, ON_RAYS, ANYWHERE} and (codes == NOWHERE).any()


def test_truth_reference_equals_its_draws_scored_afresh(tiny):
    image_ids, _ = evaluation_images(tiny, in_sample=True)
    class_ids = list(tiny.vocabulary.ids)
    ref = truth_reference(tiny, image_ids, n_draws=3, seed=5)
    scope = _scope(tiny, image_ids)
    cols = truth_colonies(tiny.truth, scope)
    gt = tiny.annotations.boxes_for(image_ids)
    rng = np.random.default_rng(np.random.SeedSequence([5, 4711]))
    got = {"map_3d": [], "map_3d_occl": [], "ap3d_iou50": []}
    for _ in range(3):
        scores = (rng.permutation(len(cols)) + 1.0) / len(cols)
        scored = [replace(c, score=float(s)) for c, s in zip(cols, scores)]
        for occl, key in ((False, "map_3d"), (True, "map_3d_occl")):
            dets, _ = project_colonies(tiny, scored, image_ids, occlusion_aware=occl)
            got[key].append(100 * mean_ap(class_curves_2d(dets, gt, 0.25, class_ids), "11point")[0])
        got["ap3d_iou50"].append(evaluate_truth3d(scored, tiny.truth, class_ids, (0.25, 0.5), true_ids=scope)
                                 ["ap3d"][0.5]["map"])
    for key, vals in got.items():
        assert ref[key] == pytest.approx(round(float(np.mean(vals)), 3), abs=1e-9), key
        assert ref[f"{key}_sd"] == pytest.approx(round(float(np.std(vals, ddof=1)), 3), abs=1e-9), key


def test_report_row_protocol_and_outline_errors(tiny):
    image_ids, _ = evaluation_images(tiny, in_sample=True)
    class_ids = list(tiny.vocabulary.ids)
    scope = _scope(tiny, image_ids)
    cols = truth_colonies(tiny.truth, scope, scores=np.linspace(1, 0.1, len(scope)))
    row = evaluate_colonies(tiny, cols, "truth-sets", "truth", None, image_ids=image_ids)
    p = evaluate_protocol(tiny, cols, image_ids, class_ids, 0.25)
    o = evaluate_protocol(tiny, cols, image_ids, class_ids, 0.25, occlusion_aware=True)
    assert row["map_3d"] == round(p.map, 3) and row["map_3d_occl"] == round(o.map, 3)
    # the true facet sets are their own truth: every one pairs, with no error
    pairs = outline_pairs(tiny, cols, scope)
    assert row["n_outline_pairs"] == len(pairs) == sum(1 for p in pairs if p["true_area"] > 0) > 0
    assert row["outline_area_error"] == 0 and row["perimeter_error"] == 0 and row["perimeter_within_25"] == 100
    assert set(row["perimeter_error_per_class"]) == set(tiny.vocabulary.names)
    # a colony leaking onto the substrate beside it pairs with a larger outline
    big = max(cols, key=lambda c: len(c.face_ids))
    c = tiny.mesh.face_centroids
    x0, y0, _, x1, y1, _ = big.box
    strip = np.flatnonzero((c[:, 0] > x1) & (c[:, 0] < x1 + 0.1 * (x1 - x0)) & (c[:, 1] > y0) & (c[:, 1] < y1)
                           & (tiny.truth.face_colony < 0))
    assert len(strip) > 0
    grown = replace(big, face_ids=np.union1d(big.face_ids, strip))
    e = outline_errors(tiny, [grown], class_ids, scope)
    assert e["n_outline_pairs"] == 1 and e["outline_area_error"] > 0
    md = markdown_report([row], None, list(tiny.vocabulary.names))
    assert "## Outlines against the true outlines" in md


def test_ray_slopes_within_is_the_test_on_every_ray():
    """The rows' extents only skip rows that cannot hold a ray in the slope box: the same pixels as testing
    every ray, on a strongly distorted lens (rows curve) for boxes inside, across and outside the frame."""
    intr = Intrinsics(451, 254, 230.0, 231.0, 228.0, 125.0, 0.2,
                      Distortion(k1=-0.25, k2=0.08, k3=-0.004, p1=0.0006, p2=-0.0004))
    rays = _ray_slopes(intr, 3)
    rng = np.random.default_rng(11)
    n_some = 0
    for _ in range(300):
        c = rng.uniform(rays.lo - 0.2, rays.hi + 0.2)
        half = rng.uniform(0.0, 0.6, 2) * (rays.hi - rays.lo)
        lo, hi = c - half, c + half
        a, b, flags = rays.within(lo, hi)
        want = ((rays.uv >= lo) & (rays.uv <= hi)).all(axis=1)
        got = np.zeros(len(want), dtype=bool)
        got[a:b] = flags
        np.testing.assert_array_equal(got, want)
        n_some += bool(want.any())
    assert 30 < n_some < 300


def test_reach_mask_sets_few_rectangles_as_the_corner_sums_do(tiny):
    """A few rectangles are set one by one, many through sums over the grid: the same union either way (the
    rectangles repeated past the threshold give the same union)."""
    image_ids, _ = evaluation_images(tiny, in_sample=True)
    boxes = np.array([c.box for c in truth_colonies(tiny.truth)])
    n_in = 0
    for image_id in image_ids:
        r = render_of(tiny, image_id)
        xy, _, reach, sb = r.box_reach(boxes)
        few = r.reach_mask(xy, reach, sb)
        k = int((reach == IN_BBOX).sum())
        if few is None or k == 0:
            continue
        n_in += k
        reps = 65 // k + 1
        many = r.reach_mask(np.tile(xy, (reps, 1)), np.tile(reach, reps), np.tile(sb, (reps, 1)))
        np.testing.assert_array_equal(few, many)
    assert n_in > 0


def test_occlusion_aware_boxes_over_many_images_are_each_images_render(tiny_dir):
    """The occlusion-aware boxes of project_colony_modes (one facet table kept between the images, the render
    stats made from the cast pixels) are the bboxes of each colony's pixels in each image's full render."""
    survey = load_survey(tiny_dir)
    image_ids, _ = evaluation_images(survey, in_sample=True)
    cols = truth_colonies(survey.truth)
    dets, owner = project_colony_modes(survey, cols, image_ids, (True,))[True]
    n = 0
    for image_id in image_ids:
        ids, step = face_render(survey, image_id)
        cam = survey.camera(image_id)
        faces, cnt, x0, y0, x1, y1 = visible_faces(survey, image_id)
        seen, counts = np.unique(ids[ids >= 0], return_counts=True)
        np.testing.assert_array_equal(faces, seen)
        np.testing.assert_array_equal(cnt, counts)
        for k, c in enumerate(cols):
            ys, xs = np.nonzero(np.isin(ids, c.face_ids))
            sel = (dets.image_ids == image_id) & (owner == k)
            assert sel.sum() == (len(xs) >= 2)
            if len(xs) >= 2:
                want = np.clip([xs.min() * step, ys.min() * step, (xs.max() + 1) * step, (ys.max() + 1) * step],
                               0, [cam.width, cam.height, cam.width, cam.height])
                np.testing.assert_array_equal(dets.boxes[sel][0], want)
                n += 1
    assert n > len(image_ids)
