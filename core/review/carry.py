"""Carrying a reviewer's edits from one result of a survey to another (a rerun of the pipeline): which colony of
the new result an edited colony has become, by facet overlap, and how a facet-set edit reads on it.

Pure maths over facet id sets of one mesh (sorted unique int64 arrays); services/store/carry.py re-applies the
edits through the ordinary edit path. See docs/review.md.
"""
from __future__ import annotations

import numpy as np

# An old colony *is* a new one when their facet sets overlap at least this much (intersection over union):
# the same threshold the 3D evaluation counts a detection right with (AP3D@0.5).
MIN_OVERLAP = 0.5


def facet_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two facet id sets a (K,) and b (L,) int."""
    a, b = np.unique(np.asarray(a, dtype=np.int64)), np.unique(np.asarray(b, dtype=np.int64))
    if len(a) == 0 and len(b) == 0:
        return 0.0
    inter = len(np.intersect1d(a, b, assume_unique=True))
    return inter / (len(a) + len(b) - inter)


def best_match(faces: np.ndarray, candidates: dict[int, np.ndarray], min_overlap: float = MIN_OVERLAP
               ) -> tuple[int | None, float]:
    """(id of the candidate whose facets overlap `faces` (K,) most, its IoU), or (None, best IoU) when none
    reaches `min_overlap`. Ties go to the lowest id (deterministic)."""
    best, best_iou = None, 0.0
    for cid in sorted(candidates):
        iou = facet_iou(faces, candidates[cid])
        if iou > best_iou:
            best, best_iou = cid, iou
    return (best, best_iou) if best_iou >= min_overlap else (None, best_iou)


def split_parts(colony_faces: np.ndarray, parts: list[np.ndarray], centroids: np.ndarray) -> list[np.ndarray]:
    """The parts of an old split as parts of a new colony `colony_faces` (K,): each part clipped to the colony,
    and every facet of the colony no part has given to the part whose facets' mean centroid is nearest.
    centroids : (F, 3) float64, every facet's centroid. Parts left empty are dropped (the caller refuses a
    split with fewer than two)."""
    faces = np.unique(np.asarray(colony_faces, dtype=np.int64))
    clipped = [np.intersect1d(np.asarray(p, dtype=np.int64), faces) for p in parts]
    clipped = [p for p in clipped if len(p)]
    if not clipped:
        return []
    rest = np.setdiff1d(faces, np.concatenate(clipped))
    if len(rest):
        means = np.stack([centroids[p].mean(axis=0) for p in clipped])  # (P, 3)
        d = np.linalg.norm(centroids[rest][:, None, :] - means[None], axis=2)  # (R, P)
        owner = np.argmin(d, axis=1)
        clipped = [np.union1d(p, rest[owner == k]) for k, p in enumerate(clipped)]
    return clipped


def reshape_delta(colony_faces: np.ndarray, target_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(facets to add, facets to remove) that turn `colony_faces` (K,) into `target_faces` (L,)."""
    a = np.unique(np.asarray(colony_faces, dtype=np.int64))
    b = np.unique(np.asarray(target_faces, dtype=np.int64))
    return np.setdiff1d(b, a, assume_unique=True), np.setdiff1d(a, b, assume_unique=True)
