"""True 3D scoring where the survey has truth (synthetic surveys): AP at 3D IoU against the true
colonies' aabbs (one scene, greedy by score, per class), the colony count error, and the truth
*reference* (the true colonies scored with random distinct scores, averaged over draws)."""
from __future__ import annotations

import numpy as np

from core.boxes import iou_3d
from core.evaluation.ap import ClassCurve, RankedMatcher, match_ranked, mean_ap
from core.evaluation.ap import class_curves_2d
from core.evaluation.protocol import project_colony_modes
from core.lifting.colony import Colony

# Draws of random distinct scores for the truth reference: AP of tied scores depends on tie order.
REFERENCE_DRAWS = 20


def truth_boxes(truth) -> tuple[np.ndarray, np.ndarray]:
    """(T, 6) aabbs and (T,) class ids of the true colonies."""
    cols = truth.colonies
    boxes = np.array([c["aabb"] for c in cols], dtype=np.float64).reshape(-1, 6)
    cls = np.array([int(c["class_id"]) for c in cols], dtype=np.int64)
    return boxes, cls


def dont_care_mask(pb: np.ndarray, pc: np.ndarray, tp: np.ndarray, ob: np.ndarray, oc: np.ndarray,
                   threshold: float) -> np.ndarray:
    """KITTI's rule: a prediction is don't-care when it is not a true positive and it matches an
    out-of-scope true colony of its class (3D IoU >= threshold).

    pb : (N, 6) predicted aabbs, pc : (N,) classes, tp : (N,) bool true-positive flags against the in-scope
    truth, ob : (M, 6) / oc : (M,) out-of-scope true colonies. Returns (N,) bool."""
    return ~tp & (_out_of_scope_overlap(pb, pc, ob, oc) >= threshold)


def _out_of_scope_overlap(pb: np.ndarray, pc: np.ndarray, ob: np.ndarray, oc: np.ndarray) -> np.ndarray:
    """(N,) each prediction's highest 3D IoU with an out-of-scope true colony of its class (0 if none of its
    class; -1 when there is no out-of-scope colony at all); `dont_care_mask` is ~tp & (this >= threshold)."""
    if len(pb) == 0 or len(ob) == 0:
        return np.full(len(pb), -1.0)
    return np.where(pc[:, None] == oc[None, :], iou_3d(pb, ob), 0.0).max(axis=1)


def evaluate_truth3d(colonies, truth, class_ids, thresholds=(0.25, 0.5), method: str = "11point",
                     true_ids=None, iou_cache: dict | None = None) -> dict:
    """{"ap3d": {thr: {"map": %, "ap": {cid: %}, "n_dont_care"}}, "n_pred", "n_true", "count_error" (relative)}.

    true_ids: optional ids of the true colonies in scope (e.g. those annotated in the evaluation images);
    the others are left out of the truth. A prediction that is no hit and matches an out-of-scope colony
    of its class at IoU >= the AP threshold is "don't care" at that threshold (KITTI's rule): it found a
    real colony this evaluation does not cover. One that merely touches such a colony (IoU below the
    threshold) stays a false positive. n_pred and count_error leave out the don't-care predictions at the
    lowest threshold. iou_cache: a dict kept between calls whose colonies differ only in their scores
    (the truth reference's draws): each class's matching is prepared once; the result is the same."""
    tb, tc = truth_boxes(truth)
    pb = np.array([c.box for c in colonies], dtype=np.float64).reshape(-1, 6)
    pc = np.array([c.class_id for c in colonies], dtype=np.int64)
    ps = np.array([c.score for c in colonies], dtype=np.float64)
    ob, oc = np.zeros((0, 6)), np.zeros(0, np.int64)
    if true_ids is not None:
        ids = np.array([int(c["id"]) for c in truth.colonies], dtype=np.int64)
        tm = np.isin(ids, np.asarray(list(true_ids), dtype=np.int64))
        ob, oc = tb[~tm], tc[~tm]
        tb, tc = tb[tm], tc[tm]
    out = {"ap3d": {}, "n_true": int(len(tb))}
    n_counted = None
    for thr in sorted(thresholds):
        curves = {}
        dc_all = np.zeros(len(pb), dtype=bool)
        for c in class_ids:
            pi, gi = np.flatnonzero(pc == c), np.flatnonzero(tc == c)
            overlap = lambda a, b: iou_3d(pb[pi][a], tb[gi][b])  # noqa: E731
            if iou_cache is None:
                tp = match_ranked(np.zeros(len(pi)), ps[pi], np.zeros(len(gi)), overlap, thr)
            else:
                if ("truth", int(c)) not in iou_cache:
                    iou_cache[("truth", int(c))] = RankedMatcher(np.zeros(len(pi)), np.zeros(len(gi)), overlap)
                tp = iou_cache[("truth", int(c))].match(ps[pi], thr)
            if iou_cache is None:
                dc = dont_care_mask(pb[pi], pc[pi], tp, ob, oc, thr)
            else:  # the best overlap with an out-of-scope colony does not change with the scores either
                if ("out of scope", int(c)) not in iou_cache:
                    iou_cache[("out of scope", int(c))] = _out_of_scope_overlap(pb[pi], pc[pi], ob, oc)
                dc = ~tp & (iou_cache[("out of scope", int(c))] >= thr)
            dc_all[pi] = dc
            keep = ~dc
            order = np.argsort(-ps[pi][keep], kind="stable")
            curves[int(c)] = ClassCurve(int(c), ps[pi][keep][order], tp[keep][order], int(len(gi)))
        m, per = mean_ap(curves, method)
        out["ap3d"][thr] = {"map": 100 * m, "ap": {c: 100 * v for c, v in per.items()},
                            "n_dont_care": int(dc_all[np.isin(pc, list(class_ids))].sum())}
        if n_counted is None:
            n_counted = int(len(pb) - dc_all.sum())
    out["n_pred"] = int(len(pb)) if n_counted is None else n_counted
    out["count_error"] = (out["n_pred"] - len(tb)) / max(len(tb), 1)
    return out


def truth_colonies(truth, true_ids=None, scores=None) -> list:
    """The true colonies as `Colony` records (true aabb and facets), for the truth reference.

    scores: optional (T,) scores in the order of the kept colonies (default 1.0 each; tied scores make
    AP depend on tie order, see `truth_reference`). true_ids: optional scope."""
    fc = np.asarray(truth.face_colony, dtype=np.int64)
    order = np.argsort(fc, kind="stable")
    sfc = fc[order]
    keep = None if true_ids is None else set(int(i) for i in true_ids)
    out = []
    for c in truth.colonies:
        cid = int(c["id"])
        if keep is not None and cid not in keep:
            continue
        lo, hi = np.searchsorted(sfc, cid, "left"), np.searchsorted(sfc, cid, "right")
        score = 1.0 if scores is None else float(scores[len(out)])
        out.append(Colony(id=len(out), class_id=int(c["class_id"]), class_name=str(c.get("class_name", c["class_id"])),
                          score=score, box=np.asarray(c["aabb"], dtype=np.float64), face_ids=np.sort(order[lo:hi]),
                          detection_indices=np.zeros(0, np.int64), image_ids=np.zeros(0, np.int64)))
    return out


def _scope_ids(survey, image_ids):
    ids = survey.annotations.colony_ids(image_ids)
    return np.unique(ids[ids >= 0])


def truth_reference(survey, image_ids, n_draws: int = REFERENCE_DRAWS, seed: int = 0) -> dict:
    """The truth reference row of a report: the true colonies annotated in `image_ids`, each draw with
    random distinct scores (a permutation), scored by the thesis protocol (plain and occlusion-aware)
    and in true 3D.

    Not a ceiling: the protocol's AP of perfect colonies depends on their ranking, and a method whose
    scores rank better than a random order can beat it. Returns a row with the mean over `n_draws` under
    the usual keys (map_3d, map_3d_allpoint, map_3d_occl, ap3d_iou25, ap3d_iou50, ap_3d per class) and
    the standard deviation under `<key>_sd`, plus n_draws, n_true, n_pred (= n_true), count_error (0)."""
    from dataclasses import replace

    if survey.annotations is None or survey.truth is None:
        raise ValueError("the truth reference needs a survey with annotations and truth")
    image_ids = list(image_ids)
    class_ids = list(survey.vocabulary.ids)
    scope = _scope_ids(survey, image_ids)
    cols = truth_colonies(survey.truth, scope)
    gt = survey.annotations.boxes_for(image_ids)
    # what does not change between draws: the projections, their IoUs with the annotations, the 3D IoUs
    projected = project_colony_modes(survey, cols, image_ids, (False, True))
    iou_2d_cache = {occl: {} for occl in projected}
    iou_3d_cache: dict = {}
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 4711]))
    name = survey.vocabulary.name
    draws: dict[str, list] = {k: [] for k in ("map_3d", "map_3d_allpoint", "map_3d_occl", "ap3d_iou25", "ap3d_iou50")}
    per_class = []
    for _ in range(n_draws):
        scores = (rng.permutation(len(cols)) + 1.0) / max(len(cols), 1)
        for occl, (dets, owner) in projected.items():
            d = type(dets)(dets.image_ids, dets.class_ids, dets.boxes, scores[owner])
            curves = class_curves_2d(d, gt, 0.25, class_ids, iou_cache=iou_2d_cache[occl])
            m11, ap11 = mean_ap(curves, "11point")
            if occl:
                draws["map_3d_occl"].append(100 * m11)
            else:
                draws["map_3d"].append(100 * m11)
                draws["map_3d_allpoint"].append(100 * mean_ap(curves, "all")[0])
                per_class.append([100 * ap11[c] for c in class_ids])
        scored = [replace(c, score=float(s)) for c, s in zip(cols, scores)]
        t = evaluate_truth3d(scored, survey.truth, class_ids, (0.25, 0.5), true_ids=scope, iou_cache=iou_3d_cache)
        draws["ap3d_iou25"].append(t["ap3d"][0.25]["map"])
        draws["ap3d_iou50"].append(t["ap3d"][0.5]["map"])
    rnd = lambda v: None if not np.isfinite(v) else round(float(v), 3)
    row: dict = {"detections": "truth", "method": "truth (reference)", "tau_merge": None,
                 "n_eval_images": len(image_ids), "map_2d": None, "n_draws": int(n_draws),
                 "n_true": len(cols), "n_pred": len(cols), "count_error": 0.0}
    for k, v in draws.items():
        a = np.asarray(v, dtype=np.float64)
        row[k], row[f"{k}_sd"] = rnd(a.mean()), rnd(a.std(ddof=1) if len(a) > 1 else 0.0)
    pc = np.asarray(per_class, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        row["ap_3d"] = {name(c): rnd(np.nanmean(pc[:, k])) if np.isfinite(pc[:, k]).any() else None
                        for k, c in enumerate(class_ids)}
    return row
