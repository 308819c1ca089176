"""Each colony's confidence in [0, 1] and the reasons to doubt it, from the evidence lifting already has.

Evidence per colony (`colony_evidence`, one row of `FEATURES`):
- `view_ratio`: views that detected it / views that saw it (consensus's `n_detected_views / n_seen_views`);
- `log_views`: log(1 + views that detected it);
- `mean_score`: mean detector score of its supporting detections;
- `class_agreement`: score share of its own class among the detections boxing the same place in the
  images that detected it (its supporters, and every other-class box with 2D IoU >= 0.5 to one of them);
- `log_box_ratio`: median over its supporters of log(area of the colony's visible facets projected into
  the supporter's image / area of the supporter's box): > 0 the colony is larger than what the detector
  boxed (fused with a neighbour?), < 0 smaller (a fragment?);
- `box_misfit`: |log_box_ratio|;
- `box_iou`: median 2D IoU of those projected boxes with the supporters' boxes;
- `contested`: share of its projected facet samples that fall inside same-class boxes of *other* colonies'
  detections in the images that detected it (other views claimed its facets for another colony);
- `same_class_contact`: 1 when it shares a mesh edge with, or its 3D box overlaps, a colony of its class.
Confidence = logistic(weights . standardised evidence + bias), weights fitted on the tuning surveys by
`bench/review.py calibrate` (docs/review.md has the fit and its reliability table).
Doubt codes (stable): fused, fragment, few_views, class_disagreement, low_score, contested, same_class_overlap.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from core.boxes import Detections2D, iou_2d
from core.cameras import Camera
from core.lifting.colony import Colony
from core.lifting.merge import candidate_pairs
from core.mesh import Mesh
from core.raycast import RayCaster

FEATURES = ("view_ratio", "log_views", "mean_score", "class_agreement", "log_box_ratio", "box_misfit", "box_iou",
            "contested", "same_class_contact")
# The sign each weight may take (+1 more evidence -> more confident, -1 less, 0 either): the fit keeps to
# them, so that a quirk of the few tuning colonies cannot make, say, a higher detector score a doubt.
SIGNS = (1, 1, 1, 1, 0, -1, 1, -1, -1)
# Standardised evidence is clipped to this many standard deviations: a feature that hardly varies on the
# tuning surveys (class agreement) must not dominate where it does.
Z_CLIP = 3.0

# Fitted by `bench/review.py calibrate --seeds 0 1 2` (preset small, thesis-retinanet detections, consensus):
# logistic regression of "matches a true colony of its class at 3D IoU >= 0.5" on the standardised FEATURES.
CALIBRATION = {
    "mean": [0.7939, 2.5737, 0.6159, 0.9997, -0.4703, 0.4778, 0.5459, 0.0328, 0.3462],
    "std": [0.1787, 0.4936, 0.054, 0.05, 0.4897, 0.4823, 0.1438, 0.0706, 0.4757],
    "weights": [0.462, 0.4163, 0.0, 0.0, -0.9374, 0.0, 1.3106, 0.0, -0.2671],
    "bias": 1.0514,
}

# Doubt thresholds: a model choice, each the point past which the evidence above is unusual on the tuning
# surveys (docs/review.md).
FEW_VIEWS = 2          # detected in at most this many views
FEW_VIEW_RATIO = 0.5   # or in under half the views that saw it
LOW_SCORE = 0.5
CLASS_AGREEMENT = 0.75
FUSED_RATIO = 1.8      # projected facets / detector box area
FRAGMENT_RATIO = 0.55
CONTESTED = 0.25
_SAMPLES = 64          # facet samples projected per supporting detection
_CLASS_IOU = 0.5       # other-class boxes at this 2D IoU with a supporter box the same place


def _sample(ids: np.ndarray, k: int) -> np.ndarray:
    if len(ids) <= k:
        return ids
    return ids[np.linspace(0, len(ids) - 1, k).round().astype(np.int64)]


def _owner_of_detection(colonies: Sequence[Colony], n_dets: int) -> np.ndarray:
    own = np.full(n_dets, -1, dtype=np.int64)
    for k, c in enumerate(colonies):
        own[np.asarray(c.detection_indices, dtype=np.int64)] = k
    return own


def _contacts(mesh: Mesh, colonies: Sequence[Colony]) -> list[set]:
    """Per colony, the indices of same-class colonies it shares a mesh edge with or whose 3D box overlaps its."""
    m = len(colonies)
    out: list[set] = [set() for _ in range(m)]
    if m < 2:
        return out
    owner = np.full(mesh.n_faces, -1, dtype=np.int64)
    for k, c in enumerate(colonies):
        if c.face_ids is not None:
            owner[c.face_ids] = k
    p = mesh.face_adjacency
    a, b = owner[p[:, 0]], owner[p[:, 1]]
    cls = np.array([c.class_id for c in colonies], dtype=np.int64)
    hit = (a >= 0) & (b >= 0) & (a != b)
    a, b = a[hit], b[hit]
    same = cls[a] == cls[b]
    for i, j in set(zip(a[same].tolist(), b[same].tolist())):
        out[i].add(j)
        out[j].add(i)
    boxes = np.array([c.box for c in colonies], dtype=np.float64)
    i, j = candidate_pairs(boxes)  # x ranges overlap: a small share of the M^2 pairs on a survey
    keep = cls[i] == cls[j]
    i, j = i[keep], j[keep]
    lo = np.maximum(boxes[i, :3], boxes[j, :3])
    hi = np.minimum(boxes[i, 3:], boxes[j, 3:])
    hit = np.all(hi > lo, axis=1)  # the boxes share volume
    for a, b in zip(i[hit].tolist(), j[hit].tolist()):
        out[a].add(b)
        out[b].add(a)
    return out


def colony_evidence(mesh: Mesh, colonies: Sequence[Colony], detections: Detections2D,
                    cameras: Mapping[int, Camera], caster: RayCaster | None = None) -> tuple[np.ndarray, list[set]]:
    """((M, len(FEATURES)) float64 evidence, per colony the indices of its same-class contacts).

    colonies: one result (their `detection_indices` are rows of `detections`, as `run_pipeline` gives them);
    cameras: image id -> Camera; caster: hides occluded facet samples from the projected boxes (None: all).
    One projection and one visibility cast per image, for all the colonies it detected."""
    m = len(colonies)
    ev = np.zeros((m, len(FEATURES)), dtype=np.float64)
    own_w = np.zeros(m)
    contacts = _contacts(mesh, colonies)
    owner = _owner_of_detection(colonies, len(detections))
    lift = 1e-4 * (caster.scale if caster is not None else 1.0)
    samples: list[np.ndarray | None] = []
    for k, c in enumerate(colonies):
        sup = np.asarray(c.detection_indices, dtype=np.int64)
        n_det = int(c.measurements.get("n_detected_views", c.n_views))
        n_seen = int(c.measurements.get("n_seen_views", max(n_det, 1)))
        ev[k, 0] = min(1.0, n_det / max(n_seen, 1))
        ev[k, 1] = np.log1p(n_det)
        # sums over sorted values: the same bits for any order of the detections (run outputs are byte-stable)
        ev[k, 2] = float(np.sort(detections.scores[sup]).mean()) if sup.size else float(c.score)
        own_w[k] = float(np.sort(detections.scores[sup]).sum())
        ev[k, 8] = 1.0 if contacts[k] else 0.0
        has = c.face_ids is not None and len(c.face_ids) > 0
        s = _sample(np.asarray(c.face_ids), _SAMPLES) if has else None
        samples.append(None if s is None else mesh.face_centroids[s] + mesh.face_normals[s] * lift)
    # per supporting detection: (log area ratio, IoU, contested share), and the other-class score there
    ratios: list[list] = [[] for _ in range(m)]
    ious: list[list] = [[] for _ in range(m)]
    cont: list[list] = [[] for _ in range(m)]
    other_w: list[list] = [[] for _ in range(m)]
    # the detections of each image by one stable sort (ascending rows per image, as a per-image
    # flatnonzero gives them): one pass over all N per image made this loop quadratic in the survey's area
    order = np.argsort(detections.image_ids, kind="stable")
    keys = detections.image_ids[order]
    cuts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1], True])
    for a0, b0 in zip(cuts[:-1].tolist(), cuts[1:].tolist()):
        rows = order[a0:b0]
        mine = rows[owner[rows] >= 0]
        if mine.size == 0:  # an image that detected none of these colonies
            continue
        iid = keys[a0]
        cam = cameras.get(int(iid))
        ks = owner[mine]
        # other-class boxes at the same place
        near = (iou_2d(detections.boxes[mine], detections.boxes[rows]) >= _CLASS_IOU) \
            & (owner[rows][None, :] != ks[:, None]) \
            & (detections.class_ids[rows][None, :] != detections.class_ids[mine][:, None])
        for r, k in zip(*np.nonzero(near)):
            other_w[ks[r]].append(float(detections.scores[rows[k]]))
        if cam is None:
            continue
        todo = [(d, k) for d, k in zip(mine, ks) if samples[k] is not None]
        if not todo:
            continue
        pts = np.concatenate([samples[k] for _, k in todo])
        lens = np.array([len(samples[k]) for _, k in todo])
        px = cam.project(pts)
        ok = cam.in_image(px)
        if caster is not None and ok.any():
            ok &= caster.visible(cam, pts)
        starts = np.r_[0, np.cumsum(lens)[:-1]]
        claimed = rows[owner[rows] >= 0]
        ob = detections.boxes[claimed]
        # (P, B): each sample inside each claimed box of this image
        inside = ((px[:, None, 0] >= ob[None, :, 0]) & (px[:, None, 0] <= ob[None, :, 2])
                  & (px[:, None, 1] >= ob[None, :, 1]) & (px[:, None, 1] <= ob[None, :, 3]))
        for (d, k), a, n in zip(todo, starts, lens):
            sel = ok[a:a + n]
            if sel.sum() < 3:
                continue
            q = px[a:a + n][sel]
            bx0, by0, bx1, by1 = detections.boxes[d].tolist()
            (x0, y0), (x1, y1) = q.min(axis=0).tolist(), q.max(axis=0).tolist()
            x0, x1 = min(max(x0, 0.0), cam.width), min(max(x1, 0.0), cam.width)
            y0, y1 = min(max(y0, 0.0), cam.height), min(max(y1, 0.0), cam.height)
            pa, ba = (x1 - x0) * (y1 - y0), max(bx1 - bx0, 0.0) * max(by1 - by0, 0.0)
            inter = max(min(x1, bx1) - max(x0, bx0), 0.0) * max(min(y1, by1) - max(y0, by0), 0.0)
            ratios[k].append(float(np.log(max(pa, 1.0) / max(ba, 1.0))))
            ious[k].append(inter / (pa + ba - inter) if pa + ba - inter > 0 else 0.0)
            other = (owner[claimed] != k) & (detections.class_ids[claimed] == colonies[k].class_id)
            cont[k].append(float(inside[a:a + n][sel][:, other].any(axis=1).mean()) if other.any() else 0.0)
    for k in range(m):
        ow = float(np.sum(np.sort(other_w[k])))
        ev[k, 3] = own_w[k] / (own_w[k] + ow) if own_w[k] + ow > 0 else 1.0
        ev[k, 4] = float(np.median(ratios[k])) if ratios[k] else 0.0
        ev[k, 5] = abs(ev[k, 4])
        ev[k, 6] = float(np.median(ious[k])) if ious[k] else 0.0
        ev[k, 7] = float(np.mean(np.sort(cont[k]))) if cont[k] else 0.0
    return ev, contacts


def confidence_from_evidence(ev: np.ndarray, calibration: Mapping | None = None) -> np.ndarray:
    """(M,) float64 in [0, 1]: the calibrated logistic model of the evidence (M, len(FEATURES))."""
    cal = CALIBRATION if calibration is None else calibration
    z = np.clip((np.asarray(ev, dtype=np.float64) - np.asarray(cal["mean"])) / np.asarray(cal["std"]), -Z_CLIP, Z_CLIP)
    return 1.0 / (1.0 + np.exp(-(z @ np.asarray(cal["weights"]) + float(cal["bias"]))))


def doubts_from_evidence(row: np.ndarray, colony: Colony, contacts: set, colonies: Sequence[Colony]) -> list[dict]:
    """[{"code", "text"}] for one colony's evidence row, in the order of the codes in the module docstring."""
    e = dict(zip(FEATURES, row.tolist()))
    out = []
    ratio = float(np.exp(e["log_box_ratio"]))
    if ratio >= FUSED_RATIO:
        out.append({"code": "fused", "text": f"fused with a neighbour? (its facets cover {ratio:.1f}x the boxes "
                                             "that detected it)"})
    elif ratio <= FRAGMENT_RATIO:
        out.append({"code": "fragment", "text": f"fragment of a neighbour? (its facets cover {ratio:.1f}x the "
                                                "boxes that detected it)"})
    n_det = int(colony.measurements.get("n_detected_views", colony.n_views))
    n_seen = int(colony.measurements.get("n_seen_views", max(n_det, 1)))
    if n_det <= FEW_VIEWS or e["view_ratio"] < FEW_VIEW_RATIO:
        out.append({"code": "few_views", "text": f"few views (detected in {n_det} of the {n_seen} that see it)"})
    if e["class_agreement"] < CLASS_AGREEMENT:
        out.append({"code": "class_disagreement",
                    "text": f"class disagreement ({100 * e['class_agreement']:.0f} % of the detections there "
                            f"say {colony.class_name})"})
    if e["mean_score"] < LOW_SCORE:
        out.append({"code": "low_score", "text": f"low detector score (mean {e['mean_score']:.2f})"})
    if e["contested"] >= CONTESTED:
        out.append({"code": "contested", "text": f"contested facets ({100 * e['contested']:.0f} % lie in boxes "
                                                 "of other colonies)"})
    if contacts:
        # a count, not ids: the pipeline's colony ids are not the ones the store gives them
        n = len(contacts)
        out.append({"code": "same_class_overlap", "text": f"touches or overlaps {n} {colony.class_name} "
                                                          f"neighbour{'s' if n > 1 else ''}"})
    return out


def colony_confidence(mesh: Mesh, colonies: Sequence[Colony], detections: Detections2D,
                      cameras: Mapping[int, Camera], caster: RayCaster | None = None,
                      calibration: Mapping | None = None) -> list[dict]:
    """One {"confidence": float in [0, 1], "doubts": [{"code", "text"}, ...]} per colony (same order).

    colonies : one result whose detection_indices are rows of `detections` (N,); cameras : image id ->
    Camera of the images; caster : for occlusion of the projected facets. A colony without facets gets its
    evidence from its detections only."""
    if len(colonies) == 0:
        return []
    ev, contacts = colony_evidence(mesh, colonies, detections, cameras, caster)
    conf = confidence_from_evidence(ev, calibration)
    return [{"confidence": round(float(p), 4), "doubts": doubts_from_evidence(ev[k], colonies[k], contacts[k],
                                                                              colonies)}
            for k, p in enumerate(conf)]
