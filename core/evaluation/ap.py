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
    return RankedMatcher(pred_groups, gt_groups, overlap).match(pred_scores, threshold)


# Cells of one padded block of overlaps that RankedMatcher matches side by side.
_MATCH_CELLS = 1 << 21


class RankedMatcher:
    """`match_ranked` with the groups and overlaps prepared once: `match(scores, threshold)` ranks and matches
    the same predictions under any scores (the truth reference scores the same colonies 20 times).

    The groups are matched side by side, one rank at a time (the greedy order within a group is what matters,
    not the order between groups): each chunk of groups is a padded block of overlaps, of bounded size."""

    def __init__(self, pred_groups: np.ndarray, gt_groups: np.ndarray,
                 overlap: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        pred_groups, gt_groups = np.asarray(pred_groups), np.asarray(gt_groups)
        self.n = len(pred_groups)
        self.blocks: list[tuple[np.ndarray, np.ndarray]] = []  # (members (G, R) pred index or -1, overlaps (G, R, C))
        if self.n == 0 or len(gt_groups) == 0:
            return
        p_order = np.argsort(pred_groups, kind="stable")
        g_order = np.argsort(gt_groups, kind="stable")
        p_keys, p_start, p_n = np.unique(pred_groups[p_order], return_index=True, return_counts=True)
        g_keys, g_start, g_n = np.unique(gt_groups[g_order], return_index=True, return_counts=True)
        both = np.isin(p_keys, g_keys)
        at = np.searchsorted(g_keys, p_keys[both])
        groups = sorted(((p_order[a:a + n], g_order[b:b + m])
                         for a, n, b, m in zip(p_start[both], p_n[both], g_start[at], g_n[at])),
                        key=lambda pg: len(pg[0]))
        k = 0
        while k < len(groups):
            end, cols = k + 1, len(groups[k][1])
            while end < len(groups) and (end + 1 - k) * len(groups[end][0]) * max(cols, len(groups[end][1])) <= _MATCH_CELLS:
                cols = max(cols, len(groups[end][1]))
                end += 1
            self.blocks.append(self._block(groups[k:end], overlap))
            k = end

    @staticmethod
    def _block(groups: list, overlap: Callable) -> tuple[np.ndarray, np.ndarray]:
        rows = max(len(p) for p, _ in groups)
        cols = max(len(g) for _, g in groups)
        ov = np.full((len(groups), rows, cols), -2.0)  # padding: below any real overlap and below "taken" (-1)
        members = np.full((len(groups), rows), -1, dtype=np.int64)
        for i, (p_idx, g_idx) in enumerate(groups):
            ov[i, :len(p_idx), :len(g_idx)] = overlap(p_idx, g_idx)
            members[i, :len(p_idx)] = p_idx
        return members, ov

    def match(self, pred_scores: np.ndarray, threshold: float) -> np.ndarray:
        """(N,) bool true-positive flags in input order for scores (N,) (ties: the earlier prediction first)."""
        scores = np.asarray(pred_scores)
        tp = np.zeros(self.n, dtype=bool)
        if not self.blocks:
            return tp
        rank = np.empty(self.n, dtype=np.int64)
        rank[np.argsort(-scores, kind="stable")] = np.arange(self.n)
        for members, ov in self.blocks:
            perm = np.argsort(np.where(members >= 0, rank[members], self.n), axis=1, kind="stable")
            who = np.take_along_axis(members, perm, axis=1)
            ranked = np.take_along_axis(ov, perm[:, :, None], axis=1)
            taken = np.zeros((len(who), ov.shape[2]), dtype=bool)
            lane = np.arange(len(who))
            for r in range(who.shape[1]):
                cand = np.where(taken, -1.0, ranked[:, r])
                j = np.argmax(cand, axis=1)
                hit = (cand[lane, j] >= threshold) & (who[:, r] >= 0)
                taken[lane[hit], j[hit]] = True
                tp[who[hit, r]] = True
        return tp


def class_curves_2d(pred: Detections2D, gt: Detections2D, iou_threshold: float, class_ids,
                    iou_cache: dict | None = None) -> dict[int, ClassCurve]:
    """Per-class curves of 2D detections against 2D ground truth boxes (matched within each image).

    iou_cache: a dict kept between calls whose detections differ only in their scores (the truth
    reference's draws): each class's matching is prepared once (`RankedMatcher`). The curves are the same
    either way."""
    curves = {}
    for c in class_ids:
        pm = pred.class_ids == c
        gm = gt.class_ids == c
        pb, gb = pred.boxes[pm], gt.boxes[gm]
        matcher = None if iou_cache is None else iou_cache.get(("matcher", int(c)))
        if matcher is None:
            matcher = RankedMatcher(pred.image_ids[pm], gt.image_ids[gm], lambda pi, gi: iou_2d(pb[pi], gb[gi]))
            if iou_cache is not None:
                iou_cache[("matcher", int(c))] = matcher
        tp = matcher.match(pred.scores[pm], iou_threshold)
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
