"""Issue 19: every method's colonies are a function of the *set* of detections, not of their order nor of
the sort order of the image names (shuffled inputs, renamed images; `tiny` and a hand-built scene with ties)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from core.boxes import Detections2D
from core.cameras import CameraSet, FileReference
from core.lifting.canonical import canonical_detections, canonical_order, content_order
from core.lifting.lift import survey_cameras
from core.pipeline import METHODS, run_pipeline
from core.survey import ImageInfo, Survey
from test_lifting_helpers import POSITIONS, make_survey

SEEDS = (0, 1, 2)


def _renamed(survey: Survey, dets: Detections2D) -> tuple[Survey, Detections2D]:
    """The same survey with every image renamed so that the names sort in reverse, ids reassigned 1..N in
    the new name order (the rule for files without annotations) and the cameras listed in reverse."""
    old = sorted(survey.images.values(), key=lambda im: im.file_name)
    n = len(old)
    new_label = {im.camera_label: f"shot_{n - k:04d}" for k, im in enumerate(old)}
    new_id = {im.id: n - k for k, im in enumerate(old)}
    cams = CameraSet([dataclasses.replace(c, label=new_label[c.label]) for c in reversed(list(survey.cameras.values()))
                      if c.label in new_label], reference=FileReference(up=survey.cameras.up))
    images = {new_id[im.id]: ImageInfo(new_id[im.id], new_label[im.camera_label] + ".jpg", im.path,
                                       new_label[im.camera_label], im.width, im.height) for im in old}
    renamed = Survey(root=survey.root, mesh=survey.mesh, cameras=cams, vocabulary=survey.vocabulary,
                     images=dict(sorted(images.items())), truth=survey.truth)
    d = Detections2D([new_id[int(i)] for i in dets.image_ids], dets.class_ids, dets.boxes, dets.scores)
    return renamed, d


def _flat(coords) -> list[float]:
    """The numbers of nested GeoJSON coordinates, in order."""
    if isinstance(coords, (int, float)):
        return [float(coords)]
    return [x for c in coords for x in _flat(c)]


def _assert_same(a, b, rows_b: np.ndarray, names_a: dict, names_b: dict, dets: Detections2D) -> None:
    """Colonies `b` (from detections row-permuted by rows_b: row k of b's input is row rows_b[k] of a's)
    equal colonies `a`: same order, classes, scores, boxes to 1e-9, facet sets, measurements, support."""
    content = [(names_a[int(i)], int(c), tuple(bx), float(sc))
               for i, c, bx, sc in zip(dets.image_ids, dets.class_ids, dets.boxes.tolist(), dets.scores)]
    assert len(a) == len(b)
    for ca, cb in zip(a, b):
        assert (ca.id, ca.class_id, ca.class_name) == (cb.id, cb.class_id, cb.class_name)
        assert ca.score == pytest.approx(cb.score, abs=1e-12)
        np.testing.assert_allclose(ca.box, cb.box, rtol=0, atol=1e-9)
        if ca.face_ids is None:
            assert cb.face_ids is None
        else:
            np.testing.assert_array_equal(ca.face_ids, cb.face_ids)
        # exact duplicates are interchangeable: compare the supporting detections by what they are
        support_a = sorted(content[i] for i in ca.detection_indices)
        assert support_a == sorted(content[i] for i in rows_b[cb.detection_indices])
        assert sorted(names_a[int(i)] for i in ca.image_ids) == sorted(names_b[int(i)] for i in cb.image_ids)
        assert ca.measurements.keys() == cb.measurements.keys()
        for k, v in ca.measurements.items():
            if isinstance(v, dict):  # a GeoJSON outline: its rings, to the same tolerance
                assert v["type"] == cb.measurements[k]["type"], k
                v, cb.measurements[k] = _flat(v["coordinates"]), _flat(cb.measurements[k]["coordinates"])
            np.testing.assert_allclose(np.asarray(v, dtype=np.float64),
                                       np.asarray(cb.measurements[k], dtype=np.float64), rtol=1e-9, atol=1e-12,
                                       err_msg=k)


def _check_order_independence(survey: Survey, dets: Detections2D, method: str) -> None:
    ref = run_pipeline(survey, dets, method)
    assert ref
    ident = {i: survey.images[i].file_name for i in survey.images}
    for seed in SEEDS:
        perm = np.random.default_rng(seed).permutation(len(dets))
        _assert_same(ref, run_pipeline(survey, dets.subset(perm), method), perm, ident, ident, dets)
    renamed, rdets = _renamed(survey, dets)
    perm = np.random.default_rng(7).permutation(len(dets))
    got = run_pipeline(renamed, rdets.subset(perm), method)
    # image names differ after renaming: compare by which original image each renamed one is
    back = {new: survey.images[old_id].file_name
            for old_id, new in zip(sorted(survey.images, key=lambda i: survey.images[i].file_name),
                                   sorted(renamed.images, reverse=True))}
    _assert_same(ref, got, perm, ident, back, dets)


@pytest.fixture(scope="module")
def tiny(tiny_dir):
    from core.survey import load_survey
    from core.synth.detections import simulate_detections

    survey = load_survey(tiny_dir)
    return survey, simulate_detections(survey, "thesis-faster-rcnn", 0)


@pytest.mark.parametrize("method", METHODS)
def test_tiny_colonies_do_not_depend_on_detection_order_or_image_names(tiny, method):
    survey, dets = tiny
    _check_order_independence(survey, dets, method)


def _tie_scene():
    """Two touching same-class blobs and a lone one under a symmetric 3x3 grid of nadir cameras: every score
    0.9, boxes mirror each other across views (equal link strengths), plus exact duplicates and boxes
    differing only in score or class."""
    blobs = ((1.6, 2.0, 0.5, 0.4, 1), (2.4, 2.0, 0.5, 0.4, 1), (2.0, 0.9, 0.3, 0.25, 2))
    survey, d = make_survey(blobs, POSITIONS)
    extra = [0, 0, 3, 5]  # two duplicates of row 0, one of 3 and 5
    cls = d.class_ids.copy()
    scores = d.scores.copy()
    d = Detections2D(np.r_[d.image_ids, d.image_ids[extra], d.image_ids[[1, 2]]],
                     np.r_[cls, cls[extra], np.where(cls[[1, 2]] == 1, 2, 1)],
                     np.r_[d.boxes, d.boxes[extra], d.boxes[[1, 2]]],
                     np.r_[scores, scores[extra], [0.9, 0.9]])
    return survey, d


@pytest.mark.parametrize("method", METHODS)
def test_tie_scene_colonies_do_not_depend_on_order_or_names(method):
    survey, dets = _tie_scene()
    _check_order_independence(survey, dets, method)


def test_canonical_order_is_name_then_score_then_box_then_class():
    names = ["b.jpg", "a.jpg", "b.jpg", "b.jpg", "a.jpg", "b.jpg", "b.jpg", "a10.jpg", "a2.jpg"]
    scores = np.array([0.5, 0.1, 0.9, 0.5, 0.1, 0.5, 0.5, 1.0, 1.0])
    boxes = np.array([[1, 2, 3, 4], [0, 0, 1, 1], [5, 5, 6, 6], [1, 2, 3, 3], [0, 0, 1, 1],
                      [1, 2, 3, 4], [0, 9, 9, 9], [0, 0, 1, 1], [0, 0, 1, 1]], dtype=np.float64)
    cls = np.array([2, 3, 1, 1, 1, 1, 7, 1, 1])
    perm = canonical_order(names, scores, boxes, cls)
    # a.jpg: rows 4 (class 1) then 1 (class 3); a10 before a2 (code points); b.jpg: 0.9 first, then the
    # 0.5s by box: row 6 (x0 0), row 3 (y1 3), then rows 5 and 0 by class
    assert perm.tolist() == [4, 1, 7, 8, 2, 6, 3, 5, 0]
    rng = np.random.default_rng(0)
    for _ in range(5):
        p = rng.permutation(len(names))
        q = canonical_order([names[i] for i in p], scores[p], boxes[p], cls[p])
        assert p[q].tolist() == perm.tolist()
    assert canonical_order([], np.zeros(0), np.zeros((0, 4)), np.zeros(0)).size == 0
    with pytest.raises(ValueError):
        canonical_order(["a"], np.zeros(2), np.zeros((2, 4)), np.zeros(2))


def test_canonical_detections_and_content_order_ignore_input_order():
    survey, dets = _tie_scene()
    names = {i: im.file_name for i, im in survey.images.items()}
    cams = survey_cameras(survey)
    canon, perm = canonical_detections(dets, names)
    key = content_order(dets, cams)
    for seed in SEEDS:
        p = np.random.default_rng(seed).permutation(len(dets))
        c2, perm2 = canonical_detections(dets.subset(p), names)
        for f in ("image_ids", "class_ids", "boxes", "scores"):
            np.testing.assert_array_equal(getattr(canon, f), getattr(c2, f))
        np.testing.assert_array_equal(dets.boxes[key], dets.boxes[p][content_order(dets.subset(p), cams)])
    # renaming the images changes the canonical (name) order but not the content order
    renamed, rdets = _renamed(survey, dets)
    rkey = content_order(rdets, survey_cameras(renamed))
    np.testing.assert_array_equal(dets.boxes[key], rdets.boxes[rkey])
    np.testing.assert_array_equal(dets.scores[key], rdets.scores[rkey])


def test_run_cli_writes_the_same_file_for_a_shuffled_detection_file(tiny, tmp_path):
    from core.io.coco import detections_to_coco_results
    from reeflift.cli import main

    survey, dets = tiny
    entries = detections_to_coco_results(dets)
    outs = []
    for seed in (0, 1):
        order = np.random.default_rng(seed).permutation(len(entries))
        f = tmp_path / f"dets{seed}.json"
        f.write_text(json.dumps([entries[i] for i in order]))
        out = tmp_path / f"out{seed}"
        assert main(["run", str(survey.root), "--detections", str(f), "--method", "consensus", "--out", str(out)]) == 0
        outs.append((out / "colonies.json").read_text())
    assert outs[0] == outs[1] and json.loads(outs[0])["colonies"]
