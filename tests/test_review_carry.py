"""core/review/carry.py: matching colonies of two results by facet overlap, and re-reading a split or reshape;
services/store/colony_rows.py: a colony's confidence and doubts stored from the core Colony's `review`."""
from __future__ import annotations

import numpy as np

from core.review.carry import MIN_OVERLAP, best_match, facet_iou, reshape_delta, split_parts


def test_facet_iou():
    assert facet_iou(np.array([1, 2, 3, 4]), np.array([3, 4, 5, 6])) == 2 / 6
    assert facet_iou(np.array([1, 2]), np.array([2, 1, 1])) == 1.0
    assert facet_iou(np.array([], int), np.array([], int)) == 0.0


def test_best_match_needs_half_overlap_and_breaks_ties_by_id():
    cands = {7: np.arange(0, 10), 3: np.arange(5, 15), 9: np.arange(100, 110)}
    assert best_match(np.arange(0, 9), cands) == (7, 0.9)
    m, iou = best_match(np.arange(5, 10), {4: np.arange(0, 10), 2: np.arange(5, 15)})
    assert (m, iou) == (2, 0.5)  # equal IoU: the lower id
    m, iou = best_match(np.arange(0, 4), {1: np.arange(2, 12)})
    assert m is None and iou < MIN_OVERLAP


def test_split_parts_clip_and_give_leftovers_to_the_nearest_part():
    # facets 0..9 along x; the old parts were {0,1,2} and {7,8,9}; the new colony is 1..8
    centroids = np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)]
    parts = split_parts(np.arange(1, 9), [np.array([0, 1, 2]), np.array([7, 8, 9])], centroids)
    assert [p.tolist() for p in parts] == [[1, 2, 3, 4], [5, 6, 7, 8]]
    assert split_parts(np.arange(1, 5), [np.array([20]), np.array([30])], centroids) == []


def test_reshape_delta():
    add, remove = reshape_delta(np.array([1, 2, 3]), np.array([2, 3, 4, 5]))
    assert add.tolist() == [4, 5] and remove.tolist() == [1]


def test_colony_row_keeps_confidence_and_doubts():
    from core.lifting.colony import Colony
    from services.store.colony_rows import colony_row

    c = Colony(id=0, class_id=2, class_name="Orbicella", score=0.9, box=np.arange(6.0), face_ids=np.array([1, 2]),
               detection_indices=np.array([0]), image_ids=np.array([1, 2]))
    row = colony_row(c, survey_id=1, site_id=1, job_id=1, method="consensus")
    assert "confidence" not in row  # no review: nothing claimed
    c.review = {"confidence": 0.25, "doubts": [{"code": "few_views", "text": "few views"}]}
    row = colony_row(c, survey_id=1, site_id=1, job_id=1, method="consensus")
    assert row["confidence"] == 0.25 and row["doubts"] == [{"code": "few_views", "text": "few views"}]
