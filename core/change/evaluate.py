"""Scoring predicted transitions against a synthetic survey pair's truth (truth/transitions.json).

A predicted colony stands for the true colony it overlaps best at 3D IoU >= MIN_IOU, the IoU of their
facet sets weighted by facet area on the survey's mesh (box IoU for box-only colonies). A true
transition is recovered when a predicted one has its type and, on each side, colonies that stand for
exactly the true ones; each predicted transition recovers at most one true transition.
"""
from __future__ import annotations

import numpy as np

from core.boxes import iou_3d

MIN_IOU = 0.25


def stand_for(face_sets: list[np.ndarray | None], boxes: np.ndarray, face_colony: np.ndarray,
              face_areas: np.ndarray, true_boxes: dict[int, np.ndarray], class_ids: np.ndarray,
              true_class: dict[int, int], min_iou: float = MIN_IOU) -> list[int | None]:
    """For each predicted colony, the id of the same-class true colony with the highest 3D IoU >= min_iou, or None."""
    fc = np.asarray(face_colony, dtype=np.int64)
    true_area = {}
    present = fc >= 0
    ids, inv = np.unique(fc[present], return_inverse=True)
    sums = np.bincount(inv, weights=face_areas[present], minlength=len(ids))
    true_area = dict(zip(ids.tolist(), sums.tolist()))
    out: list[int | None] = []
    for k, faces in enumerate(face_sets):
        best, best_iou = None, min_iou
        if faces is not None and len(faces):
            faces = np.unique(np.asarray(faces, dtype=np.int64))
            w = face_areas[faces]
            tid = fc[faces]
            inside = tid >= 0
            if inside.any():
                u, winv = np.unique(tid[inside], return_inverse=True)
                inter = np.bincount(winv, weights=w[inside], minlength=len(u))
                total = float(w.sum())
                for t, x in zip(u.tolist(), inter.tolist()):
                    if true_class.get(t) != int(class_ids[k]):
                        continue
                    iou = x / (total + true_area[t] - x)
                    if iou >= best_iou:
                        best, best_iou = t, iou
        else:
            for t, tb in true_boxes.items():
                if true_class.get(t) != int(class_ids[k]):
                    continue
                iou = float(iou_3d(boxes[k][None], tb[None])[0, 0])
                if iou >= best_iou:
                    best, best_iou = t, iou
        out.append(best)
    return out


def score_transitions(predicted: list[dict], truth: list[dict], rep_a: list[int | None],
                      rep_b: list[int | None]) -> dict:
    """predicted: {"type", "a": [pred indices A], "b": [pred indices B]}; truth: {"type", "a": [true ids],
    "b": [true ids]}; rep_x[k]: the true id predicted colony k stands for. Returns precision, recall,
    per-type counts and the matched pairs."""
    def key(side, rep):
        ids = [rep[k] for k in side]
        if any(i is None for i in ids) or len(set(ids)) != len(ids):
            return None
        return tuple(sorted(ids))

    wanted: dict[tuple, list[int]] = {}
    for n, t in enumerate(truth):
        wanted.setdefault((t["type"], tuple(sorted(t["a"])), tuple(sorted(t["b"]))), []).append(n)
    hit_pred, hit_true = {}, {}
    for m, p in enumerate(predicted):
        ka, kb = key(p["a"], rep_a), key(p["b"], rep_b)
        if ka is None or kb is None:
            continue
        free = [n for n in wanted.get((p["type"], ka, kb), []) if n not in hit_true]
        if free:
            hit_true[free[0]] = m
            hit_pred[m] = free[0]
    types = sorted({t["type"] for t in truth} | {p["type"] for p in predicted})
    per_type = {}
    for ty in types:
        n_t = sum(1 for t in truth if t["type"] == ty)
        n_p = sum(1 for p in predicted if p["type"] == ty)
        per_type[ty] = {"n_true": n_t, "n_pred": n_p,
                        "recovered": sum(1 for n in hit_true if truth[n]["type"] == ty)}
    return {"transition_precision": len(hit_pred) / len(predicted) if predicted else float("nan"),
            "transition_recall": len(hit_true) / len(truth) if truth else float("nan"),
            "n_true": len(truth), "n_pred": len(predicted), "n_recovered": len(hit_true), "per_type": per_type,
            "min_iou": MIN_IOU, **confusion(predicted, truth, rep_a, rep_b, hit_true, hit_pred)}


def confusion(predicted: list[dict], truth: list[dict], rep_a: list[int | None], rep_b: list[int | None],
              hit_true: dict[int, int], hit_pred: dict[int, int]) -> dict:
    """What went wrong, for reading (the score above does not use it).

    "confusion"[true type][what]: for each true transition, "ok" when recovered, else the types of the
    predicted transitions holding any of its true colonies ("fusion+same" for several), or "unseen"
    when no predicted colony stands for any of them. "false_positives"[predicted type][what]: for each
    predicted transition that recovered nothing, the types of the true transitions its colonies stand
    for, or "no true colony"."""
    owner_a = {k: n for n, t in enumerate(truth) for k in t["a"]}
    owner_b = {k: n for n, t in enumerate(truth) for k in t["b"]}
    touches: list[set[int]] = []
    for p in predicted:
        touches.append({owner_a[rep_a[k]] for k in p["a"] if rep_a[k] in owner_a}
                       | {owner_b[rep_b[k]] for k in p["b"] if rep_b[k] in owner_b})
    conf: dict[str, dict[str, int]] = {}
    for n, t in enumerate(truth):
        if n in hit_true:
            what = "ok"
        else:
            kinds = sorted({predicted[m]["type"] for m, ts in enumerate(touches) if n in ts})
            what = "+".join(kinds) if kinds else "unseen"
        row = conf.setdefault(t["type"], {})
        row[what] = row.get(what, 0) + 1
    fps: dict[str, dict[str, int]] = {}
    for m, p in enumerate(predicted):
        if m in hit_pred:
            continue
        what = "+".join(sorted({truth[n]["type"] for n in touches[m]})) or "no true colony"
        row = fps.setdefault(p["type"], {})
        row[what] = row.get(what, 0) + 1
    return {"confusion": conf, "false_positives": fps}
