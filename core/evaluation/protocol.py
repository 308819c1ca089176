"""The thesis's evaluation protocol (section 3.6) and its occlusion-aware variant.

Every predicted colony is projected into every test image; the projections are scored like 2D
detections (per image, per class, greedy by score, TP at IoU >= tau_IoU = 0.25) against the annotated
2D boxes, giving precision/recall per class, 11-point AP (the thesis's) and all-point AP.

Which projections count for an image: a colony counts when its projection has positive area inside the
image after clipping the box to the camera's near plane (part of it in front of the camera), clipping
to the image frame. The box's 12 edges are clipped to the near plane and sampled (9 points each) before
projecting through the distorted camera, since a straight edge projects to a curve. In the
occlusion-aware variant a colony with facets counts where at least `min_pixels` of its facets are
visible in the test image's face-id render; its projected box is the bbox of those pixels. Colonies
without facets fall back to the box projection.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.boxes import Detections2D
from core.evaluation.ap import class_curves_2d, mean_ap
from core.evaluation.projection import box_reach, clip_to_image, facet_boxes, render_of, visible_faces
from core.errors import InputError


def visible_boxes(survey, image_id: int, face_sets: list[np.ndarray | None], min_pixels: int = 2,
                  step: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bounding boxes of the visible pixels of each facet set in a test image.

    Returns xyxy (M, 4) and valid (M,) bool (at least `min_pixels` render pixels; False for None sets).
    """
    k, col = _colony_facets(face_sets, survey.mesh.n_faces)
    r = render_of(survey, image_id, step)
    xy, _, reach, slope_box = r.box_reach(facet_boxes(survey.mesh, len(face_sets), k, col)[np.unique(k)])
    return _visible_boxes(survey, image_id, len(face_sets), k, col, min_pixels, step,
                          r.reach_mask(xy, reach, slope_box))


def _colony_facets(face_sets: list[np.ndarray | None], n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Distinct (colony index, facet id) pairs of `face_sets`, sorted by colony: (P,), (P,) int64."""
    rows = [np.full(len(fs), k) for k, fs in enumerate(face_sets) if fs is not None]
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    f = np.int64(n_faces)
    pairs = np.unique(np.concatenate(rows).astype(np.int64) * f
                      + np.concatenate([np.asarray(fs, dtype=np.int64) for fs in face_sets if fs is not None]))
    return np.divmod(pairs, f)


def _visible_boxes(survey, image_id: int, m: int, k: np.ndarray, col: np.ndarray, min_pixels: int = 2,
                   step: int | None = None, need: np.ndarray | None = None,
                   lut: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """visible_boxes of m facet sets given as their (colony, facet) pairs (`_colony_facets`); need: render
    pixels outside which none of their facets can show (`Render.reach_mask`; None: the whole image).
    lut: (F,) int32 all -1, scratch kept between images (left all -1; None: made here)."""
    step = render_of(survey, image_id, step).step
    faces, cnt, fx0, fy0, fx1, fy1 = visible_faces(survey, image_id, step, need)
    out = np.zeros((m, 4))
    valid = np.zeros(m, dtype=bool)
    if len(k) == 0 or len(faces) == 0:
        return out, valid
    lut = np.full(survey.mesh.n_faces, -1, dtype=np.int32) if lut is None else lut
    lut[faces] = np.arange(len(faces), dtype=np.int32)
    pos = lut[col]  # where each pair's facet is in `faces`, -1 where it is not seen
    lut[faces] = -1
    seen = pos >= 0
    k, pos = k[seen], pos[seen]
    if len(k) == 0:
        return out, valid
    n = np.bincount(k, weights=cnt[pos], minlength=m)
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    who = k[start]
    box = np.stack([np.minimum.reduceat(fx0[pos], start), np.minimum.reduceat(fy0[pos], start),
                    np.maximum.reduceat(fx1[pos], start) + 1, np.maximum.reduceat(fy1[pos], start) + 1], axis=1)
    valid = n >= min_pixels
    cam = survey.camera(image_id)
    out[who] = box.astype(np.float64) * step
    out[~valid] = 0.0
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, cam.width)
    out[:, [1, 3]] = out[:, [1, 3]].clip(0, cam.height)
    return out, valid


def project_colony_modes(survey, colonies, image_ids, modes=(False, True)) -> dict:
    """{occlusion_aware: (Detections2D, (K,) colony index)} for each mode in `modes`, projecting every
    colony's box once per image for all of them (see `project_colonies`). The occlusion-aware mode casts a
    test image's render only where some colony's facets can show (core/evaluation/projection.py)."""
    boxes = np.array([c.box for c in colonies]).reshape(-1, 6)
    cls = np.array([c.class_id for c in colonies], dtype=np.int64)
    scores = np.array([c.score for c in colonies], dtype=np.float64)
    has_faces = np.array([c.face_ids is not None and len(c.face_ids) > 0 for c in colonies], dtype=bool)
    pairs = _colony_facets([c.face_ids if h else None for c, h in zip(colonies, has_faces)], survey.mesh.n_faces)
    occl = True in modes and has_faces.any()
    fboxes = facet_boxes(survey.mesh, len(colonies), *pairs)[has_faces] if occl else None
    own = occl and np.array_equal(fboxes, boxes[has_faces])  # each colony's box is its facets' (consensus)
    parts = {mode: ([], []) for mode in modes}
    lut = np.full(survey.mesh.n_faces, -1, dtype=np.int32) if occl else None
    for image_id in image_ids:
        cam = survey.camera(image_id)
        render = render_of(survey, image_id) if occl else None
        raw, some, reach, slope_box = render.box_reach(boxes) if occl else box_reach(cam, boxes)
        xy, ok = clip_to_image(cam, raw, some)
        for mode in modes:
            mxy, mok = xy, ok
            if mode and occl:
                if own:
                    need = render.reach_mask(raw[has_faces], reach[has_faces], slope_box[has_faces])
                else:
                    fxy, _, freach, fslope = render.box_reach(fboxes)
                    need = render.reach_mask(fxy, freach, fslope)
                vxy, vok = _visible_boxes(survey, image_id, len(colonies), *pairs, need=need, lut=lut)
                mxy = np.where(has_faces[:, None], vxy, xy)
                mok = np.where(has_faces, vok, ok)
            idx = np.flatnonzero(mok)
            parts[mode][0].append(Detections2D(np.full(len(idx), int(image_id)), cls[idx], mxy[idx], scores[idx]))
            parts[mode][1].append(idx)
    return {mode: (Detections2D.concatenate(d), np.concatenate(o) if o else np.zeros(0, np.int64))
            for mode, (d, o) in parts.items()}


def project_colonies(survey, colonies, image_ids, occlusion_aware: bool = False) -> tuple[Detections2D, np.ndarray]:
    """Projected colonies as 2D detections in every image of `image_ids` (score = colony score).

    Returns the detections and (K,) colony index of each."""
    return project_colony_modes(survey, colonies, image_ids, (bool(occlusion_aware),))[bool(occlusion_aware)]


@dataclass
class ProtocolResult:
    """map / ap in percent, for 11-point ("map", "ap") and all-point ("map_all", "ap_all"); curves by class."""

    map: float
    ap: dict
    map_all: float
    ap_all: dict
    curves: dict
    n_projected: int


def evaluate_protocol(survey, colonies, image_ids, class_ids, iou_threshold: float = 0.25,
                      occlusion_aware: bool = False, projected: Detections2D | None = None) -> ProtocolResult:
    """Score colonies by the thesis protocol on `image_ids` against the survey's 2D annotations.
    projected: the colonies' projections when already made (`project_colony_modes`)."""
    gt = survey.annotations.boxes_for(image_ids) if survey.annotations is not None else Detections2D.empty()
    pred = project_colonies(survey, colonies, image_ids, occlusion_aware)[0] if projected is None else projected
    curves = class_curves_2d(pred, gt, iou_threshold, class_ids)
    m11, ap11 = mean_ap(curves, "11point")
    mall, apall = mean_ap(curves, "all")
    pct = lambda d: {c: 100 * v for c, v in d.items()}
    return ProtocolResult(100 * m11, pct(ap11), 100 * mall, pct(apall), curves, len(pred))


IN_SAMPLE_WARNING = ("**In-sample scores.** This survey has no test split: every image was scored, including "
                     "any a detector or Frustum PointNet was trained on. These figures are not held-out "
                     "accuracy.")


def evaluation_images(survey, in_sample: bool = False) -> tuple[list[int], bool]:
    """The images an evaluation scores and whether that is in-sample: (image ids, in_sample).

    The survey's test split when it has one (in_sample False). Without one, scoring all images would
    score what a detector trained on: that raises InputError naming split.json unless `in_sample` is
    True, in which case every image is scored and the result is flagged in-sample."""
    if survey.split.get("test"):
        return survey.image_ids("test"), False
    if not in_sample:
        raise InputError(survey.root / "split.json", "test",
                         "no test split: scoring all images would score training images; upload a split "
                         "or pass --in-sample to score them anyway (the report is then marked in-sample)")
    return survey.image_ids(), True


def refuse_training_overlap(train_images, eval_image_names, source: str, allow: bool = False) -> list[str]:
    """Names of evaluation images a model was trained on; raises InputError when there are some and
    `allow` is False. train_images: the image file names a checkpoint records (None: unknown, no check)."""
    if train_images is None:
        return []
    stem = lambda n: str(n).rsplit("/", 1)[-1].rsplit(".", 1)[0]
    trained = {stem(n) for n in train_images}
    overlap = sorted(n for n in eval_image_names if stem(n) in trained)
    if overlap and not allow:
        raise InputError(source, "train_images",
                         f"{len(overlap)} evaluation image(s) were used in training (e.g. {overlap[0]}); "
                         "pass --in-sample to score them anyway")
    return overlap
