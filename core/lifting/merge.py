"""Order-independent merging of same-class 3D boxes (the thesis's tau_merge step).

Each round builds the graph of same-class pairs whose overlap exceeds tau_merge, takes its connected
components and replaces each component by the union (aabb) of its boxes; rounds repeat until no pair
qualifies. A component does not depend on the order of the inputs, so neither does the result (the
output is sorted canonically).
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from core.boxes import box3d_volume, intersection_3d

OVERLAPS = ("iou", "ios")
DEFAULT_OVERLAP = "iou"
# Boxes are padded by this fraction of the scene diagonal before volumes are taken, so that flat boxes
# (all corner hits on a plane) and points (one hit) have a volume and can overlap.
DEFAULT_EPS_REL = 1e-3


def pad_boxes(boxes: np.ndarray, eps: float) -> np.ndarray:
    """(N, 6) -> (N, 6) grown by eps on every side."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 6).copy()
    b[:, :3] -= eps
    b[:, 3:] += eps
    return b


def overlap_matrix(a: np.ndarray, b: np.ndarray, overlap: str = DEFAULT_OVERLAP) -> np.ndarray:
    """(N, 6) x (M, 6) -> (N, M): intersection over union ("iou") or over the smaller volume ("ios")."""
    return _ratio(intersection_3d(a, b), box3d_volume(a)[:, None], box3d_volume(b)[None, :], overlap)


def _ratio(inter: np.ndarray, va: np.ndarray, vb: np.ndarray, overlap: str) -> np.ndarray:
    """Intersection volume over the union ("iou") or over the smaller volume ("ios"), 0 where that is 0."""
    if overlap == "iou":
        den = va + vb - inter
    elif overlap == "ios":
        den = np.minimum(va, vb)
    else:
        raise ValueError(f"unknown overlap {overlap!r} (use 'iou' or 'ios')")
    return np.divide(inter, den, out=np.zeros_like(inter), where=den > 0)


def candidate_pairs(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) with i != j, each unordered pair once, of boxes whose x ranges overlap (sweep on xmin):
    only these can intersect, and on a survey they are a small fraction of all N^2 pairs."""
    n = len(boxes)
    order = np.argsort(boxes[:, 0], kind="stable")
    xs = boxes[order, 0]
    # j after i in xmin order starts inside i's x range
    hi = np.searchsorted(xs, boxes[order, 3], "right")
    cnt = np.maximum(hi - np.arange(n) - 1, 0)
    ii = np.repeat(np.arange(n), cnt)
    start = np.r_[0, np.cumsum(cnt)[:-1]]
    jj = ii + 1 + (np.arange(cnt.sum()) - np.repeat(start, cnt))
    return order[ii], order[jj]


def _pair_overlap(a: np.ndarray, b: np.ndarray, overlap: str) -> np.ndarray:
    lo = np.maximum(a[:, :3], b[:, :3])
    hi = np.minimum(a[:, 3:], b[:, 3:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=1)
    return _ratio(inter, box3d_volume(a), box3d_volume(b), overlap)


def _merge_once(boxes: np.ndarray, tau: float, overlap: str, eps: float) -> list[np.ndarray]:
    padded = pad_boxes(boxes, eps)
    n = len(padded)
    i, j = candidate_pairs(padded)
    ok = _pair_overlap(padded[i], padded[j], overlap) > tau
    adj = sparse.coo_matrix((np.ones(int(ok.sum()), dtype=np.int8), (i[ok], j[ok])), shape=(n, n))
    ncomp, lab = csgraph.connected_components(adj.tocsr(), directed=False)
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(ncomp + 1))
    return [np.sort(order[bounds[k]:bounds[k + 1]]) for k in range(ncomp)]


def merge_boxes(boxes: np.ndarray, class_ids: np.ndarray, tau: float, overlap: str = DEFAULT_OVERLAP,
                eps: float | None = None, scale: float | None = None) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Merge same-class boxes whose overlap exceeds `tau`, repeatedly, into their unions.

    boxes : (N, 6); class_ids : (N,). eps: padding in world units (default DEFAULT_EPS_REL x `scale`,
    `scale` defaulting to the diagonal of all boxes). Returns merged boxes (M, 6), their classes (M,),
    and for each the sorted input indices it covers. Output order: by class, then by box coordinates.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
    class_ids = np.asarray(class_ids, dtype=np.int64).reshape(-1)
    if len(boxes) == 0:
        return np.zeros((0, 6)), np.zeros(0, dtype=np.int64), []
    if eps is None:
        if scale is None:
            scale = float(np.linalg.norm(boxes[:, 3:].max(axis=0) - boxes[:, :3].min(axis=0))) or 1.0
        eps = DEFAULT_EPS_REL * scale
    out_boxes, out_cls, out_groups = [], [], []
    for c in np.unique(class_ids):
        idx = np.flatnonzero(class_ids == c)
        cur = boxes[idx]
        groups = [np.array([i]) for i in idx]
        while len(cur) > 1:
            comps = _merge_once(cur, tau, overlap, eps)
            if len(comps) == len(cur):
                break
            cur = np.stack([np.concatenate([cur[m, :3].min(axis=0), cur[m, 3:].max(axis=0)]) for m in comps])
            groups = [np.sort(np.concatenate([groups[j] for j in m])) for m in comps]
        out_boxes.append(cur)
        out_cls.extend([int(c)] * len(cur))
        out_groups.extend(groups)
    allb = np.concatenate(out_boxes)
    cls = np.array(out_cls, dtype=np.int64)
    order = np.lexsort(tuple(allb.T[::-1]) + (cls,))
    return allb[order], cls[order], [out_groups[i] for i in order]


def same_class_overlaps(boxes: np.ndarray, class_ids: np.ndarray, min_overlap: float = 0.5,
                        overlap: str = "ios") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs of same-class boxes that overlap by at least `min_overlap` (intersection over the smaller volume by
    default): two colonies of one class where there may be one (a colony split in two, or neighbours fused).

    boxes : (N, 6) float64, class_ids : (N,) int -> (i, j, ratio), each (P,), i < j in input order, ratio
    descending."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
    cls = np.asarray(class_ids).reshape(-1)
    if len(b) < 2:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0)
    ii, jj = candidate_pairs(b)
    keep = cls[ii] == cls[jj]
    ii, jj = ii[keep], jj[keep]
    ratio = _pair_overlap(b[ii], b[jj], overlap) if len(ii) else np.zeros(0)
    keep = ratio >= min_overlap
    ii, jj, ratio = ii[keep], jj[keep], ratio[keep]
    lo, hi = np.minimum(ii, jj), np.maximum(ii, jj)
    order = np.argsort(-ratio, kind="stable")
    return lo[order], hi[order], ratio[order]
