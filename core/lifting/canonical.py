"""Canonical orders of detections, so that every lifting method is a function of the *set* of detections.

Two orders, for two jobs:
- `canonical_order`: the order in which the CLI and the worker read a detection set (image name, then
  score descending, then box, then class). Readers use it so that a set has one order whatever file or
  database order it came in.
- `content_order`: the order the lifting methods work in. It uses only what a detection *is* (class,
  score, box and the pose of the camera that took it), never image names or ids, so renaming the images
  (and so changing the reading order) cannot change a tie-break either. Image ids come last, only for
  two images taken from exactly the same pose.

Both are total orders on distinct detections; detections equal in every key are interchangeable (any
order among them gives the same colonies).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from core.boxes import Detections2D
from core.cameras import Camera


def _string_ranks(names: Sequence[str]) -> np.ndarray:
    """(N,) int64 rank of each string in code-point order (equal strings, equal ranks)."""
    uniq = sorted(set(names))
    rank = {n: k for k, n in enumerate(uniq)}
    return np.array([rank[n] for n in names], dtype=np.int64)


def canonical_order(image_names: Sequence[str], scores: np.ndarray, boxes: np.ndarray,
                    class_ids: np.ndarray) -> np.ndarray:
    """(N,) int64 permutation that sorts detections by image name (code points), then score descending,
    then box (x0, y0, x1, y1 ascending), then class id.

    image_names : N strings (the image each detection belongs to); scores : (N,) float64;
    boxes : (N, 4) float64 xyxy pixels; class_ids : (N,) int64. `dets.subset(perm)` is the canonical set.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    class_ids = np.asarray(class_ids, dtype=np.int64).reshape(-1)
    n = len(scores)
    if not (len(image_names) == len(boxes) == len(class_ids) == n):
        raise ValueError("canonical_order: arrays differ in length")
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    # np.lexsort sorts by the last key first
    keys = (class_ids, boxes[:, 3], boxes[:, 2], boxes[:, 1], boxes[:, 0], -scores, _string_ranks(list(image_names)))
    return np.lexsort(keys).astype(np.int64)


def canonical_detections(dets: Detections2D, image_names: Mapping[int, str]) -> tuple[Detections2D, np.ndarray]:
    """`dets` in canonical order, and the permutation (N,) int64 used (row k of the result is row perm[k]
    of `dets`). image_names: image id -> file name; an id without a name sorts by its decimal id."""
    names = [image_names.get(int(i), str(int(i))) for i in dets.image_ids]
    perm = canonical_order(names, dets.scores, dets.boxes, dets.class_ids)
    return dets.subset(perm), perm


def content_order(dets: Detections2D, cameras: Mapping[int, Camera]) -> np.ndarray:
    """(N,) int64 permutation sorting detections by class, score descending, box, then their camera's
    pose (centre, then rotation), then image id: independent of input order and of image names.

    cameras: image id -> Camera; a detection whose image has no camera sorts after those that have one.
    """
    n = len(dets)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pose = np.full((n, 12), np.inf)
    for image_id in np.unique(dets.image_ids):
        cam = cameras.get(int(image_id))
        if cam is not None:
            pose[dets.image_ids == image_id] = np.r_[cam.pose[:3, 3], cam.pose[:3, :3].ravel()]
    b = dets.boxes
    keys = (dets.image_ids,) + tuple(pose[:, k] for k in range(11, -1, -1)) + (
        b[:, 3], b[:, 2], b[:, 1], b[:, 0], -dets.scores, dets.class_ids)
    return np.lexsort(keys).astype(np.int64)
