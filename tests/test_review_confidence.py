"""Colony confidence and doubts (core/review/confidence.py) on hand-built scenes with known evidence."""
from __future__ import annotations

import numpy as np
import pytest

from core.boxes import Detections2D
from core.lifting.colony import colonies_from_json, colonies_to_json
from core.lifting.lift import survey_cameras
from core.pipeline import run_pipeline
from core.review.confidence import CALIBRATION, FEATURES, colony_confidence, colony_evidence
from core.review.ops import colony_from_faces
from test_lifting_helpers import POSITIONS, TWO_BLOBS, make_survey

UP = np.array([0.0, 0.0, 1.0])
CODES = {"fused", "fragment", "few_views", "class_disagreement", "low_score", "contested", "same_class_overlap"}


@pytest.fixture(scope="module")
def scene():
    survey, dets = make_survey(TWO_BLOBS, POSITIONS)
    owner = np.array([a["colony_id"] for a in survey.annotations.annotations])  # one detection per annotation
    return survey, dets, owner


def _colony(survey, faces, cls, sup, cid):
    c = colony_from_faces(survey.mesh, faces, cls, f"class {cls}", UP, colony_id=cid, score=0.9,
                          detection_indices=sup)
    c.image_ids = np.asarray(sorted(set(c.image_ids.tolist())), dtype=np.int64)
    return c


def _with_views(c, dets, n_seen):
    c.image_ids = np.unique(dets.image_ids[c.detection_indices])
    c.measurements["n_detected_views"] = int(len(c.image_ids))
    c.measurements["n_seen_views"] = int(n_seen)
    return c


def _codes(r: dict) -> set:
    return {d["code"] for d in r["doubts"]}


def test_pipeline_fills_review_and_json_keeps_it(scene):
    survey, dets, _ = scene
    cols = run_pipeline(survey, dets, "consensus")
    assert cols and all(c.review is not None for c in cols if c.face_ids is not None)
    for c in cols:
        assert 0.0 <= c.review["confidence"] <= 1.0
        assert _codes(c.review) <= CODES
        assert all(isinstance(d["text"], str) and d["text"] for d in c.review["doubts"])
    back = colonies_from_json(colonies_to_json(cols))
    assert [b.review for b in back] == [c.review for c in cols]
    # the two touching class-1 mounds flag each other
    ones = [c for c in cols if c.class_id == 1]
    assert len(ones) == 2 and all("same_class_overlap" in _codes(c.review) for c in ones)
    assert f"#{ones[1].id}" in next(d["text"] for d in ones[0].review["doubts"] if d["code"] == "same_class_overlap")
    # box-only colonies (base) get no review
    assert all(c.review is None for c in run_pipeline(survey, dets, "base"))


def test_evidence_of_known_colonies(scene):
    survey, dets, owner = scene
    mesh, cams = survey.mesh, survey_cameras(survey)
    truth = mesh.face_properties["colony"]
    blob = {k: np.flatnonzero(truth == k) for k in range(4)}
    sup = {k: np.flatnonzero(owner == k) for k in range(4)}
    good = _with_views(_colony(survey, blob[3], 3, sup[3], 0), dets, len(sup[3]))
    # two mounds as one colony, detected by the boxes of one of them: fused
    fused = _with_views(_colony(survey, np.r_[blob[0], blob[1]], 1, sup[0], 1), dets, len(sup[0]))
    # half of a mound, detected by boxes of the whole mound: a fragment
    half = blob[2][mesh.face_centroids[blob[2], 0] < 1.0]
    frag = _with_views(_colony(survey, half, 2, sup[2], 2), dets, len(sup[2]))
    ev, contacts = colony_evidence(mesh, [good, fused, frag], dets, cams, survey.caster)
    e = {name: ev[:, k] for k, name in enumerate(FEATURES)}
    assert e["view_ratio"].tolist() == [1.0, 1.0, 1.0]
    assert e["mean_score"] == pytest.approx([0.9, 0.9, 0.9])
    assert e["class_agreement"].tolist() == [1.0, 1.0, 1.0]
    assert abs(e["log_box_ratio"][0]) < 0.25 and e["box_iou"][0] > 0.8
    assert e["log_box_ratio"][1] > np.log(1.8)
    assert e["log_box_ratio"][2] < np.log(0.6)
    assert contacts == [set(), set(), set()]
    rs = colony_confidence(mesh, [good, fused, frag], dets, cams, survey.caster)
    assert _codes(rs[0]) == set()
    assert "fused" in _codes(rs[1]) and "fragment" in _codes(rs[2])
    assert rs[0]["confidence"] > max(rs[1]["confidence"], rs[2]["confidence"])
    assert rs[0]["confidence"] > 0.8


def test_few_views_low_score_class_disagreement_and_contested(scene):
    survey, dets, owner = scene
    mesh, cams = survey.mesh, survey_cameras(survey)
    truth = mesh.face_properties["colony"]
    blob = {k: np.flatnonzero(truth == k) for k in range(4)}
    sup = {k: np.flatnonzero(owner == k) for k in range(4)}
    n = len(dets)
    # every box of mound 3 boxed again as class 2 with the same score: half the score there disagrees
    extra = dets.subset(sup[3])
    extra = Detections2D(extra.image_ids, np.full(len(extra), 2), extra.boxes, extra.scores)
    # the boxes of mound 0, low scores, as another colony's detections
    low = dets.subset(sup[0])
    low = Detections2D(low.image_ids, low.class_ids, low.boxes, np.full(len(low), 0.3))
    all_dets = Detections2D.concatenate([dets, extra, low])
    low_rows = np.arange(n + len(extra), len(all_dets))
    good = _with_views(_colony(survey, blob[3], 3, sup[3], 0), all_dets, len(sup[3]))
    one = _with_views(_colony(survey, blob[2], 2, sup[2][:1], 1), all_dets, len(sup[2]))
    # mound 1's colony is detected by mound 0's low-score boxes; mound 0 by its own: mound 0's facets lie
    # in the boxes of another colony's detections (contested), and both are class 1 and touch
    m0 = _with_views(_colony(survey, blob[0], 1, sup[0], 2), all_dets, len(sup[0]))
    m1 = _with_views(_colony(survey, blob[1], 1, low_rows, 3), all_dets, len(sup[0]))
    rs = colony_confidence(mesh, [good, one, m0, m1], all_dets, cams, survey.caster)
    assert "class_disagreement" in _codes(rs[0])
    text = next(d["text"] for d in rs[0]["doubts"] if d["code"] == "class_disagreement")
    assert "50 %" in text
    assert "few_views" in _codes(rs[1])
    assert "detected in 1 of the" in next(d["text"] for d in rs[1]["doubts"] if d["code"] == "few_views")
    assert {"contested", "same_class_overlap"} <= _codes(rs[2])
    assert {"low_score", "same_class_overlap"} <= _codes(rs[3])
    assert rs[1]["confidence"] < rs[0]["confidence"] or CALIBRATION["weights"][3] == 0.0
    conf = [r["confidence"] for r in rs]
    assert all(0.0 <= p <= 1.0 for p in conf)
    # the well-seen colony beats the one seen once
    good2 = _with_views(_colony(survey, blob[2], 2, sup[2], 1), all_dets, len(sup[2]))
    r2 = colony_confidence(mesh, [good2, one], all_dets, cams, survey.caster)
    assert r2[0]["confidence"] > r2[1]["confidence"]
    assert colony_confidence(mesh, [], all_dets, cams) == []
