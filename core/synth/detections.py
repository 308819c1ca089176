"""Simulated 2D detectors on a synthetic survey: `simulate_detections(survey_or_dir, profile, seed)`.

Profiles:
- `oracle`: the annotation boxes, score 1 (2D mAP 100).
- `noisy`: a generic imperfect detector (per-image errors only, none of the realistic ones below).
- `thesis-retinanet`, `thesis-faster-rcnn`: realistic errors, per-class difficulty calibrated so that the 2D
  AP per class (IoU 0.5, 11-point, `core.evaluation.ap.evaluate_2d`) on the tuning survey's test images comes
  within a few points of the thesis's Table 3.3 AP_2D rows. (The thesis profiles with per-image errors only,
  kept for comparison, are bench/detector_errors.py's.)

Per-image errors: same-class neighbours whose boxes touch are boxed as one (union box);
a colony whose box spans much of the image is split into 2-3 boxes; each remaining colony is missed with
the class's miss rate, otherwise boxed with edge jitter and, sometimes, a similar class; false positives
on the substrate at the class's rate with class-typical box sizes. True positives score higher on average
than false positives (Beta distributions that overlap). Every draw has a fixed count per image, so with
the same seed, raising a rate only adds errors (common random numbers make the calibration monotone).

Realistic errors add what a real detector does across the views of one survey:
- a share (`persistent_share`) of each class's false positives comes from look-alike patches
  (`truth/distractors.json`: a sponge, a shadow, a rubble pile), each taken for one class and fired on
  in many of the views that show it, with a confident score of its own;
- loose boxes: each side pushed out into the background by |N(0, loose)| of the box size;
- large colonies fragmented into 2-3 boxes (as with per-image errors);
- colonies cut by the image border are missed more often and boxed short of the border;
- a share of colonies (`colony_confusion`) is taken for one similar class in most of their views.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from core.boxes import Detections2D
from core.errors import InputError
from core.evaluation.ap import evaluate_2d
from core.evaluation.thesis import ap2d_per_class
from core.io.coco import CocoDataset, read_coco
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
    # -- realistic errors (all off: per-image errors only) ----------------------------------------------
    persistent_share: float = 0.0  # share of false positives on look-alike patches, persistent across views
    patch_fire: float = 0.9        # most views of a patch in which its false positive fires
    patch_beta: tuple[float, float] = (4.0, 3.0)  # a patch's score (confident), times U(0.85, 1) per view
    loose: float = 0.0             # std of each side's outward push, relative to the box size
    border_miss: float = 1.0       # miss-rate factor of colonies cut by the image border
    border_cut: float = 0.0        # probability a border-cut colony's box stops short of the border
    border_cut_frac: tuple[float, float] = (0.1, 0.35)  # by this share of its size
    colony_confusion: float = 0.0  # share of colonies taken for one similar class ...
    colony_confusion_view: float = 0.75  # ... in this share of their views

    def rates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(miss (7,), false positives per image (7,), relative edge jitter (7,))."""
        d = np.clip(np.asarray(self.difficulty, float), 0, 2)
        return np.minimum(0.02 + 0.55 * d, 0.95), np.minimum(0.01 + 0.9 * d ** 1.5, _FP_POOL), 0.025 + 0.11 * d


THESIS_AP2D = {name: ap2d_per_class(name) for name in ("thesis-retinanet", "thesis-faster-rcnn")}

# What a real detector does beyond per-image errors; magnitudes are model choices (no published rates
# of box fragmentation, look-alike or per-colony confusion were found: docs/synth.md).
# Fragmenting large colonies (split_prob, split_size) is a per-image error: more of it caps A. palmata's AP
# below the thesis's 87 at any difficulty.
REALISTIC = dict(persistent_share=0.5, loose=0.08, border_miss=1.5, border_cut=0.5, colony_confusion=0.08)
# Calibrated per-class difficulty (Vocabulary.default() order) of the thesis profiles: `bench/calibrate_detectors.py` on the
# test split of `reeflift synth --preset small --seed 0` (the tuning seed; detections seed 0), then a
# search of single classes for the smallest largest miss (tests/test_detector_calibration.py).
THESIS_RETINANET_REALISTIC = (0.0, 0.23, 0.38, 0.2, 0.21, 0.3, 0.02)
THESIS_FASTER_RCNN_REALISTIC = (0.09, 0.76, 0.2, 0.44, 0.34, 0.46, 0.06)

PROFILES: dict[str, Profile | None] = {
    "oracle": None,
    "noisy": Profile(),
    "thesis-retinanet": Profile(difficulty=THESIS_RETINANET_REALISTIC, **REALISTIC),
    "thesis-faster-rcnn": Profile(difficulty=THESIS_FASTER_RCNN_REALISTIC, **REALISTIC),
}
def _profile(profile: str | Profile | None) -> Profile | None:
    """A profile by name (PROFILES), or the Profile (None: the oracle) given."""
    if isinstance(profile, Profile) or profile is None:
        return profile
    if profile not in PROFILES:
        raise KeyError(f"unknown detector profile {profile!r} (choose from {', '.join(PROFILES)})")
    return PROFILES[profile]


def _load(survey_or_dir):
    """(annotations CocoDataset, split dict, distractors dict or None) of a survey object or folder (the
    mesh is not needed)."""
    if isinstance(survey_or_dir, _Holder):
        return survey_or_dir.annotations, survey_or_dir.split, survey_or_dir.distractors
    if isinstance(survey_or_dir, (str, Path)):
        root = Path(survey_or_dir)
        ann = read_coco(root / "annotations.json")
        split = json.loads((root / "split.json").read_text()) if (root / "split.json").exists() else {}
        return ann, split, load_distractors(root)
    root = getattr(survey_or_dir, "root", None)
    return survey_or_dir.annotations, getattr(survey_or_dir, "split", {}), load_distractors(root) if root else None


def load_distractors(root) -> dict | None:
    """truth/distractors.json of a synthetic survey, or None when it has none."""
    path = Path(root) / "truth" / "distractors.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as exc:
        raise InputError(path, "distractors", f"not JSON: {exc}") from exc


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


def _patch_plan(prof: Profile, distractors: dict, fp_rate: np.ndarray, n_images: int, seed: int
                ) -> tuple[dict[int, tuple[int, float, float]], np.ndarray]:
    """Per look-alike patch (class it is taken for, per-view firing probability, score), and the (7,)
    false-positive rate per image left to independent draws (the share the patches cannot carry)."""
    patches = distractors.get("patches", [])
    if all("n_views" in p for p in patches):
        views = {int(p["id"]): int(p["n_views"]) for p in patches}
    else:  # files without the count: the boxes of every image are there
        counts = np.bincount([int(b["patch_id"]) for b in distractors.get("boxes", [])], minlength=len(patches))
        views = {int(p["id"]): int(counts[int(p["id"])]) for p in patches}
    p_cls = fp_rate / max(fp_rate.sum(), 1e-12)
    cls, score = {}, {}
    for p in patches:
        pid = int(p["id"])
        r = np.random.default_rng(np.random.SeedSequence([int(seed), 7003, pid]))
        u, b = r.uniform(), r.beta(*prof.patch_beta)
        cls[pid] = int(min(np.searchsorted(np.cumsum(p_cls), u, side="right"), N_CLASSES - 1)) + 1
        score[pid] = float(b)
    views_c = np.zeros(N_CLASSES)
    for pid, c in cls.items():
        views_c[c - 1] += views.get(pid, 0)
    want = prof.persistent_share * fp_rate * n_images  # persistent false positives per class, whole survey
    q = np.where(views_c > 0, np.minimum(prof.patch_fire, want / np.maximum(views_c, 1)), 0.0)
    independent = fp_rate - q * views_c / max(n_images, 1)
    return {pid: (cls[pid], float(q[cls[pid] - 1]), score[pid]) for pid in cls}, np.maximum(independent, 0.0)


def simulate_detections(survey_or_dir, profile: str | Profile | None, seed: int = 0, split: str | None = None,
                        image_ids=None) -> Detections2D:
    """COCO-style detections for the survey's images (all, a split's, or `image_ids`).

    survey_or_dir: a survey folder or an object with `.annotations` (CocoDataset with colony_id), `.split`
    and `.root` (for truth/distractors.json).
    Returns Detections2D (image_ids (N,), class_ids (N,), boxes (N, 4) xyxy px, scores (N,)).
    """
    ann, sp, distractors = _load(survey_or_dir)
    prof = _profile(profile)
    ids = image_ids_of(ann, sp, split) if image_ids is None else sorted(int(i) for i in image_ids)
    gt = ann.boxes_for(ids)
    if prof is None:
        return gt
    gt_colony = ann.colony_ids(ids)
    images = ann.image_by_id()
    # class-typical box sizes for false positives: log-normal around each class's median (all images)
    if distractors is not None and distractors.get("class_box_median"):
        cm = distractors["class_box_median"]
        med = np.array([cm.get(str(c), (60.0, 60.0)) for c in range(1, N_CLASSES + 1)], dtype=np.float64)
    else:
        allb = ann.boxes_for()
        wh = allb.boxes[:, 2:] - allb.boxes[:, :2]
        med = np.array([np.median(wh[allb.class_ids == c], axis=0) if np.any(allb.class_ids == c) else (60.0, 60.0)
                        for c in range(1, N_CLASSES + 1)])
    miss, fp_rate, jitter = prof.rates()
    patch_boxes: dict[int, list] = {}
    plan: dict = {}
    if prof.persistent_share > 0:
        if distractors is None:
            root = getattr(survey_or_dir, "root", survey_or_dir)
            raise InputError(Path(str(root)) / "truth" / "distractors.json", "distractors",
                             "realistic detector errors need the look-alike patches of a synthetic survey "
                             "(regenerate it with `reeflift synth`, or use the profile 'noisy')")
        plan, fp_rate = _patch_plan(prof, distractors, fp_rate, int(distractors.get("n_images", len(images))), seed)
        for b in distractors.get("boxes", []):
            patch_boxes.setdefault(int(b["image_id"]), []).append(b)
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
        # realistic errors draw after the per-image errors' draws, which stay as they were
        u2 = rng.uniform(0, 1, (n, 4))
        z2 = np.abs(rng.standard_normal((n, 4)))
        pboxes = patch_boxes.get(int(image_id), [])
        u_p = rng.uniform(0, 1, (len(pboxes), 2))
        z_p = rng.standard_normal((len(pboxes), 4))
        col_ids = gt_colony[sel]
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
            at_border = np.array([boxes[i, 0] <= 1, boxes[i, 1] <= 1, boxes[i, 2] >= W - 1, boxes[i, 3] >= H - 1])
            m = miss[c - 1] * (prof.border_miss if at_border.any() else 1.0)
            if u[i, 3] < min(m, 0.95):
                continue
            bw, bh = boxes[i, 2] - boxes[i, 0], boxes[i, 3] - boxes[i, 1]
            size = np.array([bw, bh, bw, bh])
            j = jitter[c - 1]
            b = boxes[i] + z[i, 0] * j * size
            if prof.loose > 0:  # sides pushed out into the background
                b = b + np.array([-1, -1, 1, 1]) * z2[i] * prof.loose * size
            if at_border.any() and u2[i, 0] < prof.border_cut:  # stops short of the border
                frac = prof.border_cut_frac[0] + (prof.border_cut_frac[1] - prof.border_cut_frac[0]) * u2[i, 1]
                for side in np.flatnonzero(at_border):
                    b[side] += (1 if side < 2 else -1) * frac * size[side]
            confused = _colony_confusion(prof, seed, int(col_ids[i]), c)
            if confused and u2[i, 2] < prof.colony_confusion_view:
                c = confused
            elif u[i, 4] < prof.confusion and SIMILAR.get(c):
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
        # 5. look-alike patches: the class each is taken for, in most of the views that show it
        for k, pb in enumerate(pboxes):
            c, q, score = plan.get(int(pb["patch_id"]), (0, 0.0, 0.0))
            if c == 0 or u_p[k, 0] >= q:
                continue
            x, y, w, h = pb["bbox"]
            j = jitter[c - 1]
            b = np.array([x, y, x + w, y + h], float) + z_p[k] * j * np.array([w, h, w, h])
            emit(b, c, score * (0.85 + 0.15 * u_p[k, 1]))
        if det_b:
            bb = _clip(np.array(det_b, float), W, H)
            ok = ((bb[:, 2] - bb[:, 0]) >= 1) & ((bb[:, 3] - bb[:, 1]) >= 1)
            out.append(Detections2D(np.full(ok.sum(), image_id), np.array(det_c)[ok], bb[ok], np.array(det_s)[ok]))
    return Detections2D.concatenate(out) if out else Detections2D.empty()


def _colony_confusion(prof: Profile, seed: int, colony_id: int, class_id: int) -> int:
    """The similar class a colony is persistently taken for (0: none), the same in every view."""
    if prof.colony_confusion <= 0 or colony_id < 0 or not SIMILAR.get(class_id):
        return 0
    r = np.random.default_rng(np.random.SeedSequence([int(seed), 7004, int(colony_id)]))
    u = r.uniform(0, 1, 2)
    if u[0] >= prof.colony_confusion:
        return 0
    sim = SIMILAR[class_id]
    return int(sim[int(u[1] * len(sim)) % len(sim)])


def ap_table(survey_or_dir, profile: str | Profile | None, seed: int = 0, split: str | None = "test") -> dict:
    """2D AP per class (IoU 0.5, 11-point) of a simulated profile on a split: {'map', 'ap': {class: AP}}."""
    ann, sp, dis = _load(survey_or_dir)
    ids = image_ids_of(ann, sp, split)
    dets = simulate_detections(_Holder(ann, sp, dis), profile, seed, image_ids=ids)
    res = evaluate_2d(dets, ann.boxes_for(ids), range(1, N_CLASSES + 1), 0.5, "11point")
    return {"map": res["map"], "ap": res["ap"]}


@dataclass
class _Holder:
    annotations: object
    split: dict
    distractors: dict | None = None


def calibration_fixture(survey_dir, split: str = "test") -> dict:
    """What simulating detections on one split needs, without the rest of the survey: the split's images
    and annotations, the split, and the distractors (their boxes in those images; per-patch view counts,
    image count and class box medians of the whole survey). Plain JSON; `fixture_holder` reads it back."""
    ann, sp, dis = _load(survey_dir)
    ids = set(image_ids_of(ann, sp, split))
    if dis is None:
        dis = {"patches": [], "boxes": [], "class_box_median": {}}
    counts = np.bincount([int(b["patch_id"]) for b in dis["boxes"]], minlength=len(dis["patches"]))
    med = dis.get("class_box_median") or {}
    if not med:
        allb = ann.boxes_for()
        wh = allb.boxes[:, 2:] - allb.boxes[:, :2]
        med = {str(c): np.median(wh[allb.class_ids == c], axis=0).tolist() for c in np.unique(allb.class_ids)}
    return {
        "images": [im for im in ann.images if int(im["id"]) in ids],
        "categories": ann.categories,
        "annotations": [a for a in ann.annotations if int(a["image_id"]) in ids],
        "split": {split: list(sp[split])},
        "distractors": {"patches": [{**p, "n_views": int(p.get("n_views", counts[int(p["id"])]))} for p in dis["patches"]],
                        "boxes": [b for b in dis["boxes"] if int(b["image_id"]) in ids],
                        "class_box_median": med, "n_images": int(dis.get("n_images", len(ann.images)))},
    }


def fixture_holder(fixture: dict) -> "_Holder":
    """A survey stand-in for simulate_detections / ap_table from a `calibration_fixture` dict."""
    ann = CocoDataset(images=fixture["images"], categories=fixture["categories"], annotations=fixture["annotations"])
    return _Holder(ann, fixture["split"], fixture["distractors"])


def calibrate(survey_or_dir, target_ap, seed: int = 0, split: str = "test", rounds: int = 2, grid: int = 41,
              base: Profile | None = None) -> tuple[float, ...]:
    """Per-class difficulty (7,) such that each class's AP_2D on `split` comes closest to target_ap (7,) (0-100).

    Per class, with the other classes held: the best of `grid` difficulties on [0, 2], then the best of 11
    within +-0.05 of it; repeated `rounds` times (class confusion couples the classes weakly). A search,
    not a bisection: with few colonies per class the AP is not monotone in the difficulty."""
    ann, sp, dis = _load(survey_or_dir)
    holder = _Holder(ann, sp, dis)
    base = base or Profile()
    d = np.full(N_CLASSES, 0.4)

    def err(c: int, v: float) -> float:
        d[c] = v
        ap = ap_table(holder, replace(base, difficulty=tuple(d)), seed, split)["ap"][c + 1]
        return abs(ap - target_ap[c]) if np.isfinite(ap) else np.inf

    for _ in range(rounds):
        for c in range(N_CLASSES):
            coarse = np.linspace(0.0, 2.0, grid)
            best = coarse[int(np.argmin([err(c, v) for v in coarse]))]
            fine = np.clip(best + np.linspace(-0.05, 0.05, 11), 0.0, 2.0)
            d[c] = round(float(fine[int(np.argmin([err(c, v) for v in fine]))]), 4)
    return tuple(float(v) for v in d)

