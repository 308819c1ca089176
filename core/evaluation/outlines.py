"""Outline area and perimeter against the truth (synthetic surveys).

Each colony with facets is paired with the true colony that holds most of its facets when their facet
sets overlap at IoU >= PAIR_IOU (so each colony has at most one partner, and each true colony too);
both outlines are made by the same rule (core.lifting.outline.colony_outline), the true one from the
true colony's facets (truth/face_colony.npy). Errors are relative to the true outline: |A - A_true| /
A_true and |P - P_true| / P_true. A row reports, overall and per class, the median of each and the
share of pairs within 25 % perimeter error; the goals (issue 24) are median perimeter error <= 10 %,
median area error <= 5 % and 90 % within 25 %.
"""
from __future__ import annotations

import weakref

import numpy as np

from core.lifting.outline import colony_outline
from core.lifting.measure import estimate_up

# Facet-set IoU a colony and a true colony need to be compared (> 0.5: one partner each way).
PAIR_IOU = 0.5
WITHIN = 0.25

_TRUE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def survey_up(survey) -> np.ndarray:
    """(3,) the up direction the pipeline measures with (core.lifting.measure.estimate_up)."""
    return estimate_up(survey.cameras.values(), camera_set_up=getattr(survey.cameras, "up", None))


class TrueOutlines:
    """The true colonies' facet counts, and their outlines (area u^2, perimeter u) made on first use: a report
    row needs only the true colonies some colony pairs with. One per survey mesh, up and scale (`true_outlines`)."""

    def __init__(self, survey, up: np.ndarray):
        self.survey, self.up = survey, up
        fc = np.asarray(survey.truth.face_colony, dtype=np.int64)
        self._order = np.argsort(fc, kind="stable")
        sfc = fc[self._order]
        ids = np.array([int(rec["id"]) for rec in survey.truth.colonies], dtype=np.int64)
        lo, hi = np.searchsorted(sfc, ids, "left"), np.searchsorted(sfc, ids, "right")
        self._span = {int(c): (int(a), int(b)) for c, a, b in zip(ids, lo, hi)}
        self._outline: dict[int, tuple[float, float]] = {}

    def __contains__(self, cid: int) -> bool:
        return cid in self._span

    def n_faces(self, cid: int) -> int:
        a, b = self._span[cid]
        return b - a

    def outline(self, cid: int) -> tuple[float, float]:
        """(outline area u^2, perimeter u) of true colony `cid`."""
        if cid not in self._outline:
            a, b = self._span[cid]
            poly = colony_outline(self.survey.mesh, self._order[a:b], self.up, self.survey.metres_per_unit)
            self._outline[cid] = (float(poly.area), float(poly.length))
        return self._outline[cid]


def true_outlines(survey, up: np.ndarray) -> TrueOutlines:
    """The true colonies' outlines (`TrueOutlines`), cached per survey mesh, up and scale."""
    cache = _TRUE.setdefault(survey.mesh, {})
    key = (tuple(np.round(np.asarray(up, dtype=np.float64), 12)), survey.metres_per_unit)
    if key not in cache:
        cache[key] = TrueOutlines(survey, up)
    return cache[key]


def outline_pairs(survey, colonies, true_ids=None, up: np.ndarray | None = None) -> list[dict]:
    """[{"class_id", "true_id", "iou", "area", "true_area", "perimeter", "true_perimeter"}] for every
    colony paired with a true colony (facet IoU >= PAIR_IOU; true colony in `true_ids` when given).
    A colony's own outline measurements are used when it has them, else its outline is made here."""
    up = survey_up(survey) if up is None else up
    truth = true_outlines(survey, up)
    fc = np.asarray(survey.truth.face_colony, dtype=np.int64)
    keep = None if true_ids is None else {int(i) for i in true_ids}
    pairs = []
    for c in colonies:
        if c.face_ids is None or len(c.face_ids) == 0:
            continue
        faces = np.unique(np.asarray(c.face_ids, dtype=np.int64))
        lab = fc[faces]
        lab = lab[lab >= 0]
        if len(lab) == 0:
            continue
        ids, cnt = np.unique(lab, return_counts=True)
        k = int(np.argmax(cnt))
        tid = int(ids[k])
        if tid not in truth or (keep is not None and tid not in keep):
            continue
        t_n = truth.n_faces(tid)
        iou = cnt[k] / (len(faces) + t_n - cnt[k])
        if iou < PAIR_IOU:
            continue
        t_area, t_per = truth.outline(tid)
        if t_area <= 0 or t_per <= 0:
            continue
        m = c.measurements if c.measurements and "outline_area" in c.measurements else None
        if m is None:
            poly = colony_outline(survey.mesh, faces, up, survey.metres_per_unit)
            area, per = float(poly.area), float(poly.length)
        else:
            area, per = float(m["outline_area"]), float(m["perimeter"])
        pairs.append({"class_id": int(c.class_id), "true_id": tid, "iou": float(iou), "area": area,
                      "true_area": t_area, "perimeter": per, "true_perimeter": t_per})
    return pairs


def _summary(pairs: list[dict]) -> tuple[float | None, float | None, float | None]:
    if not pairs:
        return None, None, None
    a = np.array([abs(p["area"] / p["true_area"] - 1) for p in pairs])
    q = np.array([abs(p["perimeter"] / p["true_perimeter"] - 1) for p in pairs])
    return 100 * float(np.median(a)), 100 * float(np.median(q)), 100 * float(np.mean(q <= WITHIN))


def outline_errors(survey, colonies, class_ids, true_ids=None) -> dict:
    """Row fields (percent): outline_area_error, perimeter_error (medians of the relative errors),
    perimeter_within_25 (share of pairs within 25 %), each also `<key>_per_class` {class id: value},
    and n_outline_pairs. Values are None where no colony pairs."""
    pairs = outline_pairs(survey, colonies, true_ids)
    keys = ("outline_area_error", "perimeter_error", "perimeter_within_25")
    row: dict = dict(zip(keys, _summary(pairs)))
    row["n_outline_pairs"] = len(pairs)
    per = {int(c): _summary([p for p in pairs if p["class_id"] == int(c)]) for c in class_ids}
    for k, key in enumerate(keys):
        row[f"{key}_per_class"] = {c: v[k] for c, v in per.items()}
    return row
