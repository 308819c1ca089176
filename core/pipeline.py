"""The lifting pipeline shared by `reeflift run`, `reeflift evaluate` and the worker:
lift -> merge -> refine (thesis methods) or consensus -> measure.
"""
from __future__ import annotations
# Deferred imports: each lifting method's modules (Open3D's raycaster, shapely's outlines, the
# review model) load when that method runs, so importing the pipeline's names costs nothing heavy.

from typing import Callable

import numpy as np

from core.boxes import Detections2D
from core.errors import Cancelled
from core.lifting.colony import Colony

METHODS = ("base", "refine1", "refine2", "consensus")


def _score(scores: np.ndarray, n_views: int) -> float:
    """Thesis methods' colony score: best detection score x support factor n/(n+1) over distinct views
    (the thesis gives no 3D score; this ranks well-supported boxes first without discarding singletons)."""
    return float(scores.max() * n_views / (n_views + 1.0))


def _colony_key(c: Colony) -> tuple:
    """Output order: score descending, ties by class, box and facet set (a total order on distinct colonies,
    so ids do not depend on the order the method found them in)."""
    faces = () if c.face_ids is None else tuple(c.face_ids.tolist())
    return (-c.score, c.class_id, tuple(c.box.tolist()), faces)


def _check_refinable(survey, dets: Detections2D, method: str) -> None:
    """refine1/refine2 select facets by their class label: refuse a mesh without labels, or detections none of
    whose classes any facet carries (the result would silently be the base boxes)."""
    from core.errors import InputError

    labels = survey.mesh.face_labels
    fix = "give the mesh per-facet class labels (PLY face property 'label' or labels.npy|txt|csv) or use " \
          "--method base or consensus"
    if labels is None:
        raise InputError(survey.root, "mesh labels", f"{method} needs mesh labels and this mesh has none: {fix}")
    if len(dets) and not np.isin(dets.class_ids, labels).any():
        classes = ", ".join(str(int(c)) for c in np.unique(dets.class_ids))
        raise InputError(survey.root, "mesh labels",
                         f"{method} needs mesh labels of the detected classes; no facet is labelled with "
                         f"class {classes}: {fix}")


def run_pipeline(survey, detections: Detections2D, method: str, tau_merge: float = 0.6, overlap: str | None = None,
                 progress: Callable[[float, str], None] | None = None,
                 should_cancel: Callable[[], bool] | None = None, measure: bool = True,
                 up=None, consensus_params=None, scope_image_ids=None, claims=None) -> list[Colony]:
    """Colonies from 2D detections on a survey.

    method: "base" (3D0), "refine1" (3D1), "refine2" (3D2) or "consensus"; tau_merge and overlap
    ("iou" default, or "ios") apply to the thesis methods. progress(fraction in [0, 1], stage name);
    should_cancel() is checked between stages and batches (raises Cancelled). `up` overrides the
    measurement up direction. scope_image_ids: images the detector ran on (consensus's view test).
    claims: consensus only, its step 1 done already (core/lifting/claim_parts.py combine_claims): (N, F) csr over
    the rows of `detections`; None: claimed here. refine1/refine2 raise `InputError` ("mesh labels") on a mesh without facet labels or when no facet
    carries a detected class; base and consensus run on any mesh (consensus claims facets by geometry for
    classes no facet carries). With `measure`, every colony with facets also gets `review` (confidence and
    doubts, core/review/confidence.py).
    """
    from core.lifting.lift import lift_base, survey_cameras
    from core.lifting.measure import estimate_up, measure_colonies

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (one of {', '.join(METHODS)})")
    prog = progress or (lambda f, s: None)
    cancel = should_cancel or (lambda: False)

    def check() -> None:
        if cancel():
            raise Cancelled()

    mesh, vocab = survey.mesh, survey.vocabulary
    cameras = survey_cameras(survey)
    keep = np.array([int(i) in cameras for i in detections.image_ids], dtype=bool)
    det_index = np.flatnonzero(keep)
    dets = detections.subset(det_index)
    if method in ("refine1", "refine2"):
        _check_refinable(survey, dets, method)
    caster = survey.caster

    def name(cid: int) -> str:
        try:
            return vocab.name(int(cid))
        except Exception:
            return str(cid)

    upv = estimate_up(survey.cameras.values(), override=up, camera_set_up=getattr(survey.cameras, "up", None))
    colonies: list[Colony] = []
    check()
    prog(0.0, "lift")
    if method == "consensus":
        from core.lifting.consensus import consensus_colonies

        found = consensus_colonies(mesh, caster, cameras, dets, consensus_params, scope_image_ids,
                                   progress=lambda f, s: prog(0.9 * f, s), should_cancel=cancel, up=upv,
                                   claims=None if claims is None else claims[det_index])
        for c in found:
            colonies.append(Colony(id=0, class_id=c.class_id, class_name=name(c.class_id), score=c.score,
                                   box=c.box, face_ids=c.face_ids, detection_indices=det_index[c.detection_indices],
                                   image_ids=np.unique(c.image_ids),
                                   measurements={"n_seen_views": c.n_seen, "n_detected_views": c.n_detected}))
    else:
        from core.lifting.merge import DEFAULT_OVERLAP, merge_boxes
        from core.lifting.refine import refine_box, up_axis_of

        base = lift_base(caster, cameras, dets)
        check()
        prog(0.3, "merge")
        valid = np.flatnonzero(base.valid)
        scale = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0])) or 1.0
        boxes, cls, groups = merge_boxes(base.boxes[valid], dets.class_ids[valid], tau_merge,
                                         overlap or DEFAULT_OVERLAP, scale=scale)
        check()
        prog(0.6, "refine" if method != "base" else "colonies")
        for k, (box, cid, g) in enumerate(zip(boxes, cls, groups)):
            members = valid[g]
            faces = None
            if method != "base":
                box, faces = refine_box(mesh, box, int(cid), largest_component=(method == "refine2"),
                                         up_axis=up_axis_of(upv))
            imgs = np.unique(dets.image_ids[members])
            colonies.append(Colony(id=k, class_id=int(cid), class_name=name(cid),
                                   score=_score(dets.scores[members], len(imgs)), box=box, face_ids=faces,
                                   detection_indices=det_index[members], image_ids=imgs))
            if k % 256 == 255:
                check()
    colonies.sort(key=_colony_key)
    for k, c in enumerate(colonies):
        c.id = k
    check()
    if measure:
        from core.lifting.outline import add_outlines

        prog(0.9, "measure")
        measure_colonies(mesh, colonies, upv)
        add_outlines(mesh, colonies, upv, survey.metres_per_unit)  # the scale sets the smallest hole kept
        from core.review.confidence import colony_confidence

        # the review queue's order and reasons (docs/review.md); detection_indices are rows of `detections`
        with_faces = [c for c in colonies if c.face_ids is not None and len(c.face_ids)]
        for c, r in zip(with_faces, colony_confidence(mesh, with_faces, detections, cameras, caster)):
            c.review = r
    prog(1.0, "done")
    return colonies
