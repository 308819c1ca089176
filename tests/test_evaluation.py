"""Evaluation: AP worked examples, box projection, thesis protocol, occlusion-aware protocol, true 3D."""
from __future__ import annotations

import json

import numpy as np
import pytest

from core.boxes import Detections2D
from core.cameras import Camera, Intrinsics, look_at
from core.evaluation.ap import ClassCurve, average_precision, evaluate_2d
from core.evaluation.projection import project_boxes
from core.evaluation.protocol import evaluate_protocol, visible_boxes
from core.evaluation.evaluate import evaluate_survey
from core.evaluation.report import evaluate_colonies, markdown_report
from core.evaluation.truth3d import evaluate_truth3d
from core.lifting.colony import Colony
from test_lifting_helpers import POSITIONS, TWO_BLOBS, make_survey


def test_ap_worked_example_voc():
    # ranked TP/FP = 1 0 1 0 1, 4 ground truths: P = 1, .5, .667, .5, .6; R = .25, .25, .5, .5, .75
    cur = ClassCurve(1, np.array([5, 4, 3, 2, 1.0]), np.array([1, 0, 1, 0, 1], bool), 4)
    # 11-point: t=0..0.2 -> 1; t=0.3..0.5 -> 2/3; t=0.6, 0.7 -> 0.6; t>=0.8 -> 0
    assert cur.ap("11point") == pytest.approx((3 * 1 + 3 * 2 / 3 + 2 * 0.6) / 11)
    # all-point: 0.25 * 1 + 0.25 * 2/3 + 0.25 * 0.6
    assert cur.ap("all") == pytest.approx(0.25 + 0.25 * 2 / 3 + 0.15)
    assert average_precision([], [], "all") == 0.0


def test_evaluate_2d_duplicate_is_false_positive():
    gt = Detections2D([1, 1], [1, 1], [[0, 0, 10, 10], [20, 20, 30, 30]], [1, 1])
    pred = Detections2D([1, 1, 1], [1, 1, 1], [[0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 31]], [0.9, 0.8, 0.7])
    r = evaluate_2d(pred, gt, [1], 0.5, "all")
    # TP FP TP: P 1, .5, .667; R .5 .5 1 -> 0.5*1 + 0.5*0.667
    assert r["map"] == pytest.approx(100 * (0.5 + 0.5 * 2 / 3))


def _cam():
    intr = Intrinsics(200, 200, 100.0, 100.0, 100.0, 100.0)
    return Camera("c", intr, look_at([0, 0, 10], [0, 0, 0], up=[0, 1, 0]))


def test_project_known_box():
    cam = _cam()
    # image x = +world x, image y (down) = -world y; depth 10 -> 10 px per world unit
    xy, ok = project_boxes(cam, np.array([[0, -1, 0, 2, 3, 0], [0, 0, 0, 1, 1, 5]]))
    assert ok.all()
    np.testing.assert_allclose(xy[0], [100, 70, 120, 110], atol=1e-9)
    # a box with height: the top face (depth 5) projects larger
    np.testing.assert_allclose(xy[1], [100, 80, 120, 100], atol=1e-9)


def test_project_clips_to_image_and_near_plane():
    cam = _cam()
    boxes = np.array([[5, 5, 0, 50, 50, 0],       # partly outside the image -> clipped
                      [-1, -1, 9, 1, 1, 12],      # straddles the camera plane -> clipped to near plane
                      [-1, -1, 11, 1, 1, 12],     # fully behind the camera
                      [100, 100, 0, 101, 101, 0]])  # in front but outside the image
    xy, ok = project_boxes(cam, boxes)
    assert ok.tolist() == [True, True, False, False]
    np.testing.assert_allclose(xy[0], [150, 0, 200, 50])
    np.testing.assert_allclose(xy[1], [0, 0, 200, 200])


def test_project_with_distortion_matches_camera_project():
    from core.cameras import Distortion

    intr = Intrinsics(400, 300, 300.0, 300.0, 200.0, 150.0, distortion=Distortion(k1=-0.2, k2=0.05))
    cam = Camera("d", intr, look_at([0, 0, 10], [0, 0, 0], up=[0, 1, 0]))
    box = np.array([0.5, 0.5, 0, 2.0, 1.5, 0])
    xy, ok = project_boxes(cam, box[None])
    dense = np.stack(np.meshgrid(np.linspace(0.5, 2, 50), np.linspace(0.5, 1.5, 50)), -1).reshape(-1, 2)
    px = cam.project(np.c_[dense, np.zeros(len(dense))])
    ref = np.r_[px.min(0), px.max(0)]
    np.testing.assert_allclose(xy[0], ref, atol=0.05)


def _perfect_colonies(survey):
    out = []
    col = survey.mesh.face_properties["colony"]
    for c in survey.truth.colonies:
        out.append(Colony(c["id"], c["class_id"], c["class_name"], 0.9, np.array(c["aabb"]),
                          np.flatnonzero(col == c["id"]), np.zeros(0), np.zeros(0)))
    return out


def test_protocol_perfect_and_inflated_colonies():
    survey, dets = make_survey(TWO_BLOBS, POSITIONS)
    ids = survey.image_ids("test")
    cols = _perfect_colonies(survey)
    r = evaluate_protocol(survey, cols, ids, [1, 2, 3], 0.25)
    assert r.map == pytest.approx(100.0) and r.map_all == pytest.approx(100.0)
    # boxes inflated 3x in x,y -> low IoU in 2D
    infl = []
    for c in cols:
        b = c.box.copy(); mid = 0.5 * (b[:3] + b[3:]); half = 0.5 * (b[3:] - b[:3]) * np.array([3, 3, 1])
        infl.append(Colony(c.id, c.class_id, c.class_name, 0.9, np.r_[mid - half, mid + half], None, [], []))
    r2 = evaluate_protocol(survey, infl, ids, [1, 2, 3], 0.25)
    assert r2.map < 30


def test_occlusion_aware_boxes_are_visible_pixels():
    survey, _ = make_survey(TWO_BLOBS, POSITIONS)
    cols = _perfect_colonies(survey)
    xy, ok = visible_boxes(survey, 5, [c.face_ids for c in cols] + [None])
    assert not ok[-1]
    box_xy, box_ok = project_boxes(survey.camera(5), np.array([c.box for c in cols]))
    for k in np.flatnonzero(ok[:-1] & box_ok):
        # visible pixels lie within the box projection
        assert xy[k, 0] >= box_xy[k, 0] - 2 and xy[k, 2] <= box_xy[k, 2] + 2


def test_truth3d_ap_and_count():
    survey, _ = make_survey(TWO_BLOBS, POSITIONS)
    cols = _perfect_colonies(survey)
    t = evaluate_truth3d(cols, survey.truth, [1, 2, 3])
    assert t["ap3d"][0.25]["map"] == pytest.approx(100) and t["count_error"] == 0
    shifted = [Colony(c.id, c.class_id, c.class_name, c.score, c.box + np.r_[0.8, 0, 0, 0.8, 0, 0] * 2, None, [], [])
               for c in cols]
    t2 = evaluate_truth3d(shifted + cols[:1], survey.truth, [1, 2, 3])
    assert t2["ap3d"][0.5]["map"] < 40 and t2["n_pred"] == 5


def test_truth3d_scope_ignores_predictions_of_out_of_scope_colonies():
    survey, _ = make_survey(TWO_BLOBS, POSITIONS)
    cols = _perfect_colonies(survey)
    ids = [int(c["id"]) for c in survey.truth.colonies]
    scoped = evaluate_truth3d(cols, survey.truth, [1, 2, 3], true_ids=ids[:1])
    # the other perfect colonies found real colonies outside the scope: neither hits nor false positives
    assert scoped["n_true"] == 1 and scoped["n_pred"] == 1 and scoped["count_error"] == 0
    assert scoped["ap3d"][0.25]["map"] == pytest.approx(100)
    far = Colony(99, cols[0].class_id, cols[0].class_name, 0.9, cols[0].box + 50.0, None, [], [])
    with_fp = evaluate_truth3d(cols + [far], survey.truth, [1, 2, 3], true_ids=ids[:1])
    assert with_fp["n_pred"] == 2  # a box overlapping no true colony still counts against the method


def test_evaluate_colonies_row_and_report(tmp_path):
    survey, dets = make_survey(TWO_BLOBS, POSITIONS[:4])
    row = evaluate_colonies(survey, _perfect_colonies(survey), "oracle", "truth", None, detections=dets)
    for k in ("detections", "method", "tau_merge", "map_2d", "map_3d", "ap_3d", "ap3d_iou25", "ap3d_iou50", "n_pred", "n_true"):
        assert k in row
    assert row["map_3d"] == pytest.approx(100) and row["map_2d"] == pytest.approx(100)
    json.dumps(row)
    rep = evaluate_survey(survey, {"oracle": dets}, tmp_path, methods=("base", "consensus"), taus=(0.6,), plots=False)
    assert {r["method"] for r in rep["rows"]} == {"base", "consensus", "truth (reference)"}
    ceil = next(r for r in rep["rows"] if r["detections"] == "truth")
    assert ceil["ap3d_iou25"] == pytest.approx(100.0) and ceil["count_error"] == 0.0
    md = (tmp_path / "report.md").read_text()
    assert "mAP_3D0" in md and "Acropora palmata" in md and "Consensus against its goals" in md
    assert json.loads((tmp_path / "report.json").read_text())["rows"][0]["detections"] == "oracle"
    assert "thesis" in markdown_report(rep["rows"], {"table_3_2_map3d": {}, "table_3_3_ap_per_class": {}}, ["a"])


def test_truth_colonies_are_the_truth():
    from core.evaluation.truth3d import truth_colonies

    survey, _ = make_survey(TWO_BLOBS, POSITIONS)
    cols = truth_colonies(survey.truth)
    assert len(cols) == len(TWO_BLOBS)
    col = survey.mesh.face_properties["colony"]
    for k, c in enumerate(cols):
        np.testing.assert_array_equal(c.face_ids, np.flatnonzero(col == k))
    assert [c.id for c in truth_colonies(survey.truth, [1, 3])] == [0, 1]
    t = evaluate_truth3d(cols, survey.truth, [1, 2, 3])
    assert t["ap3d"][0.5]["map"] == pytest.approx(100.0)


def _shifted(col, frac, score, cid=None):
    """`col`'s aabb moved along x by `frac` of its width (1D overlap: IoU = (1 - frac) / (1 + frac))."""
    w = col.box[3] - col.box[0]
    return Colony(99, col.class_id if cid is None else cid, col.class_name, score, col.box + np.r_[frac * w, 0, 0, frac * w, 0, 0],
                  None, [], [])


def test_dont_care_only_at_the_ap_threshold():
    from core.boxes import iou_3d

    survey, _ = make_survey(TWO_BLOBS, POSITIONS)
    cols = _perfect_colonies(survey)
    ids = [int(c["id"]) for c in survey.truth.colonies]
    # colony 1 (class 1) is out of scope; a box overlapping it at IoU ~0.35 ranks above the perfect colony 0
    partial = _shifted(cols[1], 0.48, 0.95)
    iou = float(iou_3d(partial.box[None], cols[1].box[None])[0, 0])
    assert 0.25 < iou < 0.5
    t = evaluate_truth3d([cols[0], partial], survey.truth, [1, 2, 3], true_ids=ids[:1])
    # at 0.25 it matches the out-of-scope colony: don't care; at 0.5 it is a false positive ranked first
    assert t["ap3d"][0.25]["n_dont_care"] == 1 and t["ap3d"][0.25]["map"] == pytest.approx(100)
    assert t["ap3d"][0.5]["n_dont_care"] == 0 and t["ap3d"][0.5]["ap"][1] == pytest.approx(100 * (11 - 0) / 11 * 0.5)
    assert t["n_pred"] == 1 and t["count_error"] == 0
    # merely touching an out-of-scope colony (IoU ~0.1) is a false positive at every threshold
    touching = _shifted(cols[1], 0.8, 0.95)
    t = evaluate_truth3d([cols[0], touching], survey.truth, [1, 2, 3], true_ids=ids[:1])
    assert t["n_pred"] == 2 and t["ap3d"][0.25]["ap"][1] == pytest.approx(50)
    # a matching box of another class is no excuse either
    other = _shifted(cols[1], 0.0, 0.95, cid=2)
    t = evaluate_truth3d([cols[0], other], survey.truth, [1, 2, 3], true_ids=ids[:1])
    assert t["n_pred"] == 2 and t["ap3d"][0.25]["ap"][1] == pytest.approx(100)


def test_truth_reference_is_the_mean_of_random_distinct_rankings():
    from core.evaluation.truth3d import truth_colonies, truth_reference

    survey, _ = make_survey(TWO_BLOBS, POSITIONS)
    image_ids = survey.image_ids("test")
    ref = truth_reference(survey, image_ids)
    assert ref["n_draws"] == 20 and ref["method"] == "truth (reference)"
    assert ref["ap3d_iou25"] == pytest.approx(100) and ref["ap3d_iou25_sd"] == pytest.approx(0)
    for k in ("map_3d", "map_3d_occl", "map_3d_allpoint"):
        assert 0 <= ref[k] <= 100 and ref[f"{k}_sd"] >= 0
    assert truth_reference(survey, image_ids) == ref  # seeded
    # one draw equals the protocol on the true colonies with that draw's scores (projected afresh)
    one = truth_reference(survey, image_ids, n_draws=1, seed=3)
    rng = np.random.default_rng(np.random.SeedSequence([3, 4711]))
    ids = survey.annotations.colony_ids(image_ids)
    scope = np.unique(ids[ids >= 0])
    scores = (rng.permutation(len(scope)) + 1.0) / len(scope)
    cols = truth_colonies(survey.truth, scope, scores=scores)
    assert len(set(c.score for c in cols)) == len(cols)
    p = evaluate_protocol(survey, cols, image_ids, list(survey.vocabulary.ids), 0.25)
    o = evaluate_protocol(survey, cols, image_ids, list(survey.vocabulary.ids), 0.25, occlusion_aware=True)
    assert one["map_3d"] == pytest.approx(p.map, abs=1e-3) and one["map_3d_occl"] == pytest.approx(o.map, abs=1e-3)


def test_evaluation_without_a_split_refuses_unless_in_sample():
    from dataclasses import replace

    from core.errors import InputError
    from core.evaluation.protocol import evaluation_images

    survey, _ = make_survey(TWO_BLOBS, POSITIONS)
    ids, in_sample = evaluation_images(survey)
    assert ids == survey.image_ids("test") and in_sample is False
    bare = replace(survey, split={})
    with pytest.raises(InputError, match="split.json: test: no test split"):
        evaluation_images(bare)
    ids, in_sample = evaluation_images(bare, in_sample=True)
    assert ids == survey.image_ids() and in_sample is True


def test_training_overlap_is_refused_unless_allowed():
    from core.errors import InputError
    from core.evaluation.protocol import refuse_training_overlap

    assert refuse_training_overlap(None, ["a.jpg"], "ck") == []
    assert refuse_training_overlap(["images/b.JPG".lower()], ["a.jpg"], "ck") == []
    with pytest.raises(InputError, match="1 evaluation image"):
        refuse_training_overlap(["x/a.png"], ["a.jpg", "c.jpg"], "ck")
    assert refuse_training_overlap(["a.jpg"], ["a.jpg"], "ck", allow=True) == ["a.jpg"]
