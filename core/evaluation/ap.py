"""Average precision: matching ranked detections to ground truth, precision/recall, 11-point and all-point AP."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from core.boxes import Detections2D, iou_2d


def average_precision(recall: np.ndarray, precision: np.ndarray, method: str = "11point") -> float:
    """AP from a precision/recall curve (points in rank order).

    recall, precision : (K,) float. "11point": mean over t in {0, 0.1, ..., 1} of the maximum precision at
    recall >= t (0 if none). "all": area under the monotone precision envelope (VOC 2010+).
    """
    recall = np.asarray(recall, dtype=np.float64).reshape(-1)
    precision = np.asarray(precision, dtype=np.float64).reshape(-1)
    if recall.size == 0:
        return 0.0
    if method == "11point":
        # the 11 thresholds at once: max precision at recall >= t, 0 where no point reaches t
        mask = recall[None, :] >= np.linspace(0.0, 1.0, 11)[:, None] - 1e-12
        best = np.where(mask, precision[None, :], -np.inf).max(axis=1)
        return float(np.mean(np.where(mask.any(axis=1), best, 0.0)))
    if method == "all":
        r = np.concatenate([[0.0], recall, [1.0]])
        p = np.concatenate([[0.0], precision, [0.0]])
        p = np.maximum.accumulate(p[::-1])[::-1]
        idx = np.flatnonzero(r[1:] != r[:-1])
        return float(np.sum((r[idx + 1] - r[idx]) * p[idx + 1]))
    raise ValueError(f"unknown AP method {method!r} (use '11point' or 'all')")


@dataclass
class ClassCurve:
    """Ranked detections of one class: tp flags (K,), scores (K,), number of ground truths, curve."""

    class_id: int
    scores: np.ndarray
    tp: np.ndarray
    n_gt: int

    @property
    def recall(self) -> np.ndarray:
        return np.cumsum(self.tp) / max(self.n_gt, 1)

    @property
    def precision(self) -> np.ndarray:
        ctp = np.cumsum(self.tp)
        return ctp / np.arange(1, len(self.tp) + 1)

    def ap(self, method: str = "11point") -> float:
        if self.n_gt == 0:
            return float("nan")
        return average_precision(self.recall, self.precision, method)


def match_ranked(
    pred_groups: np.ndarray,
    pred_scores: np.ndarray,
    gt_groups: np.ndarray,
    overlap: Callable[[np.ndarray, np.ndarray], np.ndarray],
    threshold: float,
) -> np.ndarray:
    """Greedy matching in score order within groups (an image, or one scene for 3D).

    Each prediction (highest score first) takes the unmatched ground truth of its group with the highest
    overlap; it is a true positive when that overlap >= threshold. `overlap(pred_idx, gt_idx)` returns the
    (len(pred_idx), len(gt_idx)) overlap matrix. Returns (N,) bool true-positive flags in input order.
    """
    scores = np.asarray(pred_scores)
    pred_groups, gt_groups = np.asarray(pred_groups), np.asarray(gt_groups)
    tp = np.zeros(len(scores), dtype=bool)
    if len(scores) == 0 or len(gt_groups) == 0:
        return tp
    order = np.argsort(-scores, kind="stable")
    order = order[np.argsort(pred_groups[order], kind="stable")]  # by group, in score order within each
    g_order = np.argsort(gt_groups, kind="stable")
    p_keys, p_start, p_n = np.unique(pred_groups[order], return_index=True, return_counts=True)
    g_keys, g_start, g_n = np.unique(gt_groups[g_order], return_index=True, return_counts=True)
    both = np.isin(p_keys, g_keys)
    at = np.searchsorted(g_keys, p_keys[both])
    groups = [(order[a:a + n], g_order[b:b + m])
              for a, n, b, m in zip(p_start[both], p_n[both], g_start[at], g_n[at])]
    # the groups are matched side by side, one rank at a time (the greedy order within a group is what
    # matters, not the order between groups): padded overlap blocks, in chunks of bounded size
    groups.sort(key=lambda pg: len(pg[0]))
    k = 0
    while k < len(groups):
        end, cols = k + 1, len(groups[k][1])
        while end < len(groups) and (end + 1 - k) * len(groups[end][0]) * max(cols, len(groups[end][1])) <= _MATCH_CELLS:
            cols = max(cols, len(groups[end][1]))
            end += 1
        _match_block(groups[k:end], overlap, threshold, tp)
        k = end
    return tp


# Cells of one padded block of overlaps that match_ranked matches side by side.
_MATCH_CELLS = 1 << 21


def _match_block(groups: list, overlap: Callable, threshold: float, tp: np.ndarray) -> None:
    """match_ranked's greedy matching of `groups` [(pred idx in rank order, gt idx)] together, into tp."""
    rows = max(len(p) for p, _ in groups)
    cols = max(len(g) for _, g in groups)
    ov = np.full((len(groups), rows, cols), -2.0)  # padding: below any real overlap and below "taken" (-1)
    who = np.full((len(groups), rows), -1, dtype=np.int64)
    for i, (p_idx, g_idx) in enumerate(groups):
        ov[i, :len(p_idx), :len(g_idx)] = overlap(p_idx, g_idx)
        who[i, :len(p_idx)] = p_idx
    taken = np.zeros((len(groups), cols), dtype=bool)
    lane = np.arange(len(groups))
    for r in range(rows):
        cand = np.where(taken, -1.0, ov[:, r])
        j = np.argmax(cand, axis=1)
        hit = (cand[lane, j] >= threshold) & (who[:, r] >= 0)
        taken[lane[hit], j[hit]] = True
        tp[who[hit, r]] = True


def _cached_iou_2d(cache: dict, class_id: int, groups: np.ndarray, pb: np.ndarray, gb: np.ndarray):
    """overlap(pi, gi) for match_ranked that computes each image's IoU block once into `cache`."""
    def overlap(pi: np.ndarray, gi: np.ndarray) -> np.ndarray:
        key = (class_id, int(groups[pi[0]]))
        if key not in cache:
            members = np.flatnonzero(groups == groups[pi[0]])
            cache[key] = (members, iou_2d(pb[members], gb[gi]))
        members, block = cache[key]
        return block[np.searchsorted(members, pi)]
    return overlap


def class_curves_2d(pred: Detections2D, gt: Detections2D, iou_threshold: float, class_ids,
                    iou_cache: dict | None = None) -> dict[int, ClassCurve]:
    """Per-class curves of 2D detections against 2D ground truth boxes (matched within each image).

    iou_cache: a dict kept between calls whose detections differ only in their scores (the truth
    reference's draws): the IoUs of each image are computed once. The curves are the same either way."""
    curves = {}
    for c in class_ids:
        pm = pred.class_ids == c
        gm = gt.class_ids == c
        pb, gb = pred.boxes[pm], gt.boxes[gm]
        if iou_cache is None:
            overlap = lambda pi, gi: iou_2d(pb[pi], gb[gi])  # noqa: E731
        else:
            overlap = _cached_iou_2d(iou_cache, int(c), pred.image_ids[pm], pb, gb)
        tp = match_ranked(pred.image_ids[pm], pred.scores[pm], gt.image_ids[gm], overlap, iou_threshold)
        order = np.argsort(-pred.scores[pm], kind="stable")
        curves[int(c)] = ClassCurve(int(c), pred.scores[pm][order], tp[order], int(gm.sum()))
    return curves


def mean_ap(curves: dict[int, ClassCurve], method: str = "11point") -> tuple[float, dict[int, float]]:
    """mAP over classes that have ground truth (classes without ground truth are left out, as NaN)."""
    per = {c: cur.ap(method) for c, cur in curves.items()}
    vals = [v for v in per.values() if np.isfinite(v)]
    return (float(np.mean(vals)) if vals else float("nan")), per


def evaluate_2d(pred: Detections2D, gt: Detections2D, class_ids, iou_threshold: float = 0.5,
                method: str = "11point") -> dict:
    """{'map': float (0-100), 'ap': {class_id: float (0-100)}, 'curves': {class_id: ClassCurve}}."""
    curves = class_curves_2d(pred, gt, iou_threshold, class_ids)
    m, per = mean_ap(curves, method)
    return {"map": 100 * m, "ap": {c: 100 * v for c, v in per.items()}, "curves": curves}
