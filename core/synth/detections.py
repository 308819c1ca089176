"""Simulated 2D detectors on a synthetic survey: `simulate_detections(survey_or_dir, profile, seed)`.

Profiles:
- `oracle`: the annotation boxes, score 1 (2D mAP 100).
- `noisy`: a generic imperfect detector.
- `thesis-retinanet`, `thesis-faster-rcnn`: per-class difficulty calibrated so that the 2D AP per class
  (IoU 0.5, 11-point, `core.evaluation.ap.evaluate_2d`) on the `standard` preset's test images comes
  within a few points of the thesis's Table 3.3 AP_2D rows.

Error model, per image: same-class neighbours whose boxes touch are boxed as one (union box); a colony
whose box spans much of the image is split into 2-3 boxes; each remaining colony is missed with the
class's miss rate, otherwise boxed with edge jitter and, sometimes, a similar class; false positives on the
substrate at the class's rate with class-typical box sizes. True positives score higher on average than
false positives (Beta distributions that overlap). Every draw has a fixed count per image, so with the same
seed, raising a rate only adds errors (common random numbers make the calibration monotone).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from core.boxes import Detections2D
from core.evaluation.thesis import ap2d_per_class
from core.synth.labels import SIMILAR

N_CLASSES = 7
_FP_POOL = 8          # candidate false positives per class and image (rate <= _FP_POOL)


@dataclass(frozen=True)
class Profile:
    """Per-class (7,) error rates of a simulated detector; `difficulty` (7,) in [0, 2] sets miss rate,
    false-positive rate and jitter through `rates()` unless explicit tuples are given."""

    difficulty: tuple[float, ...] = (0.3,) * N_CLASSES
    confusion: float = 0.04        # probability a detection takes a similar class
    merge_prob: float = 0.35       # same-class neighbours with touching boxes boxed as one
    split_prob: float = 0.35       # boxes over `split_size` of the image split into 2-3 boxes
    split_size: float = 0.55
    tp_beta: tuple[float, float] = (5.0, 2.0)
    fp_beta: tuple[float, float] = (2.0, 3.5)

    def rates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(miss (7,), false positives per image (7,), relative edge jitter (7,))."""
        d = np.clip(np.asarray(self.difficulty, float), 0, 2)
        return np.minimum(0.02 + 0.55 * d, 0.95), np.minimum(0.01 + 0.9 * d ** 1.5, _FP_POOL), 0.025 + 0.11 * d


# Calibrated per-class difficulty (Vocabulary.default() order). Found by `calibrate()` (run as
# `python -m core.synth.detections DIR`): bisection of each class's difficulty on [0, 2], 14 steps,
# common random numbers, 3 rounds, until its AP_2D on the test images of
# `reeflift synth --preset standard --seed 0` (detections seed 0) matched the thesis's Table 3.3 row.
THESIS_RETINANET = (0.081, 0.442, 0.254, 0.291, 0.443, 0.669, 0.323)
THESIS_FASTER_RCNN = (0.117, 1.815, 0.0, 0.501, 0.466, 0.745, 0.318)
THESIS_AP2D = {name: ap2d_per_class(name) for name in ("thesis-retinanet", "thesis-faster-rcnn")}

PROFILES: dict[str, Profile | None] = {
    "oracle": None,
    "noisy": Profile(),
    "thesis-retinanet": Profile(difficulty=THESIS_RETINANET),
    "thesis-faster-rcnn": Profile(difficulty=THESIS_FASTER_RCNN),
}


def _profile(profile: str | Profile | None) -> Profile | None:
    if isinstance(profile, Profile) or profile is None:
        return profile
    if profile not in PROFILES:
        raise KeyError(f"unknown detector profile {profile!r} (choose from {', '.join(PROFILES)})")
    return PROFILES[profile]


def _load(survey_or_dir):
    """(annotations CocoDataset, split dict) of a survey object or folder (the mesh is not needed)."""
    if isinstance(survey_or_dir, (str, Path)):
        from core.io.coco import read_coco

        root = Path(survey_or_dir)
        ann = read_coco(root / "annotations.json")
        split = json.loads((root / "split.json").read_text()) if (root / "split.json").exists() else {}
        return ann, split
    return survey_or_dir.annotations, getattr(survey_or_dir, "split", {})


def image_ids_of(ann, split: dict, which: str | None) -> list[int]:
    if which is None or which == "all":
        return sorted(int(im["id"]) for im in ann.images)
    names = set(split[which])
    return sorted(int(im["id"]) for im in ann.images if im["file_name"] in names)


def _clip(b: np.ndarray, w: float, h: float) -> np.ndarray:
    b = b.copy()
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
    return b


def simulate_detections(survey_or_dir, profile: str | Profile | None, seed: int = 0, split: str | None = None,
                        image_ids=None) -> Detections2D:
    """COCO-style detections for the survey's images (all, a split's, or `image_ids`).

    survey_or_dir: a survey folder or an object with `.annotations` (CocoDataset with colony_id) and `.split`.
    Returns Detections2D (image_ids (N,), class_ids (N,), boxes (N, 4) xyxy px, scores (N,)).
    """
    ann, sp = _load(survey_or_dir)
    prof = _profile(profile)
    ids = image_ids_of(ann, sp, split) if image_ids is None else sorted(int(i) for i in image_ids)
    gt = ann.boxes_for(ids)
    if prof is None:
        return gt
    images = ann.image_by_id()
    # class-typical box sizes for false positives: log-normal around each class's median (all images)
    allb = ann.boxes_for()
    wh = allb.boxes[:, 2:] - allb.boxes[:, :2]
    med = np.array([np.median(wh[allb.class_ids == c], axis=0) if np.any(allb.class_ids == c) else (60.0, 60.0)
                    for c in range(1, N_CLASSES + 1)])
    miss, fp_rate, jitter = prof.rates()
    out = []
    for image_id in ids:
        im = images[image_id]
        W, H = float(im["width"]), float(im["height"])
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7001, int(image_id)]))
        sel = gt.image_ids == image_id
        boxes, cls = gt.boxes[sel], gt.class_ids[sel]
        n = len(boxes)
        u = rng.uniform(0, 1, (n, 6))
        z = rng.standard_normal((n, 3, 4))
        s_tp = rng.beta(*prof.tp_beta, (n, 3))
        u_fp = rng.uniform(0, 1, (N_CLASSES, _FP_POOL, 6))
        s_fp = rng.beta(*prof.fp_beta, (N_CLASSES, _FP_POOL))
        used = np.zeros(n, bool)
        det_b, det_c, det_s = [], [], []

        def emit(box, c, score):
            det_b.append(box); det_c.append(c); det_s.append(score)

        # 1. touching same-class neighbours boxed as one
        order = np.argsort(-(boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), kind="stable")
        for a in order:
            if used[a] or u[a, 0] >= prof.merge_prob:
                continue
            for b in order:
                if b == a or used[b] or cls[b] != cls[a]:
                    continue
                gap = max(boxes[a, 0], boxes[b, 0]) - min(boxes[a, 2], boxes[b, 2]), \
                    max(boxes[a, 1], boxes[b, 1]) - min(boxes[a, 3], boxes[b, 3])
                if max(gap) <= 2.0:
                    ub = np.concatenate([np.minimum(boxes[a, :2], boxes[b, :2]), np.maximum(boxes[a, 2:], boxes[b, 2:])])
                    emit(ub, cls[a], s_tp[a, 0])
                    used[a] = used[b] = True
                    break
        # 2. large colonies split into several boxes
        for i in range(n):
            if used[i]:
                continue
            bw, bh = boxes[i, 2] - boxes[i, 0], boxes[i, 3] - boxes[i, 1]
            if max(bw / W, bh / H) > prof.split_size and u[i, 1] < prof.split_prob:
                k = 2 + int(u[i, 2] < 0.4)
                horiz = bw / W >= bh / H
                edges = np.sort(np.r_[0.0, np.clip(np.linspace(0, 1, k + 1)[1:-1] + 0.08 * z[i, 2, :k - 1], 0.1, 0.9), 1.0])
                for j in range(k):
                    b = boxes[i].copy()
                    if horiz:
                        b[0], b[2] = boxes[i, 0] + bw * edges[j], boxes[i, 0] + bw * edges[j + 1]
                    else:
                        b[1], b[3] = boxes[i, 1] + bh * edges[j], boxes[i, 1] + bh * edges[j + 1]
                    emit(b, cls[i], s_tp[i, min(j, 2)] * 0.9)
                used[i] = True
        # 3. the rest: missed, or boxed with jitter (and sometimes the wrong class)
        for i in range(n):
            if used[i]:
                continue
            c = int(cls[i])
            if u[i, 3] < miss[c - 1]:
                continue
            bw, bh = boxes[i, 2] - boxes[i, 0], boxes[i, 3] - boxes[i, 1]
            j = jitter[c - 1]
            b = boxes[i] + z[i, 0] * j * np.array([bw, bh, bw, bh])
            if u[i, 4] < prof.confusion and SIMILAR.get(c):
                sim = SIMILAR[c]
                c = sim[int(u[i, 5] * len(sim)) % len(sim)]
            # worse boxes score lower: a realistic (noisy) link between localisation and confidence
            emit(b, c, s_tp[i, 0] * (1.0 - 0.4 * min(1.0, float(np.abs(z[i, 0]).mean()) * j / 0.1)))
        # 4. false positives on the substrate
        for ci in range(N_CLASSES):
            k = int(np.sum(u_fp[ci, :, 0] < fp_rate[ci] / _FP_POOL))
            for q in np.flatnonzero(u_fp[ci, :, 0] < fp_rate[ci] / _FP_POOL)[:k]:
                sz = med[ci] * np.exp(0.5 * (u_fp[ci, q, 1:3] - 0.5) * 2)
                cx, cy = u_fp[ci, q, 3] * W, u_fp[ci, q, 4] * H
                emit(np.array([cx - sz[0] / 2, cy - sz[1] / 2, cx + sz[0] / 2, cy + sz[1] / 2]), ci + 1, s_fp[ci, q])
        if det_b:
            bb = _clip(np.array(det_b, float), W, H)
            ok = ((bb[:, 2] - bb[:, 0]) >= 1) & ((bb[:, 3] - bb[:, 1]) >= 1)
            out.append(Detections2D(np.full(ok.sum(), image_id), np.array(det_c)[ok], bb[ok], np.array(det_s)[ok]))
    return Detections2D.concatenate(out) if out else Detections2D.empty()


def ap_table(survey_or_dir, profile: str | Profile | None, seed: int = 0, split: str | None = "test") -> dict:
    """2D AP per class (IoU 0.5, 11-point) of a simulated profile on a split: {'map', 'ap': {class: AP}}."""
    from core.evaluation.ap import evaluate_2d

    ann, sp = _load(survey_or_dir)
    ids = image_ids_of(ann, sp, split)
    dets = simulate_detections(_Holder(ann, sp), profile, seed, image_ids=ids)
    res = evaluate_2d(dets, ann.boxes_for(ids), range(1, N_CLASSES + 1), 0.5, "11point")
    return {"map": res["map"], "ap": res["ap"]}


@dataclass
class _Holder:
    annotations: object
    split: dict


def calibrate(survey_or_dir, target_ap, seed: int = 0, split: str = "test", rounds: int = 3, steps: int = 14,
              base: Profile | None = None) -> tuple[float, ...]:
    """Per-class difficulty (7,) such that each class's AP_2D on `split` matches target_ap (7,) (0-100).

    Bisection per class on [0, 2] with the other classes held, repeated `rounds` times (class confusion
    couples the classes weakly)."""
    ann, sp = _load(survey_or_dir)
    holder = _Holder(ann, sp)
    base = base or Profile()
    d = np.full(N_CLASSES, 0.4)
    for _ in range(rounds):
        for c in range(N_CLASSES):
            lo, hi = 0.0, 2.0
            for _ in range(steps):
                mid = 0.5 * (lo + hi)
                d[c] = mid
                ap = ap_table(holder, replace(base, difficulty=tuple(d)), seed, split)["ap"][c + 1]
                if not np.isfinite(ap):
                    break
                if ap > target_ap[c]:
                    lo = mid
                else:
                    hi = mid
            d[c] = round(0.5 * (lo + hi), 3)
    return tuple(float(v) for v in d)


if __name__ == "__main__":  # python -m core.synth.detections DIR: calibrate the thesis profiles
    import sys

    root = sys.argv[1]
    for name, target in THESIS_AP2D.items():
        d = calibrate(root, target)
        tab = ap_table(root, Profile(difficulty=d))
        print(name, d, {k: round(v, 2) for k, v in tab["ap"].items()}, round(tab["map"], 2))
