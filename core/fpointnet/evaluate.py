"""Frustum PointNet rows for `reeflift evaluate` (the thesis's Table 4.2 comparison).

    from core.fpointnet.evaluate import fpointnet_rows
    rows += fpointnet_rows(survey, detections, detections_name, checkpoint_path, taus=(0.5,))

The network runs once per detection set; each tau_merge only re-merges. Rows are those of
core.evaluation.report.evaluate_colonies with method "fpointnet": the thesis protocol (projected boxes vs
annotated 2D boxes on the test images, 11-point AP per class at tau_IoU 0.25) and, where the survey has
truth, AP at true 3D IoU.
"""
from __future__ import annotations

from pathlib import Path

from core.boxes import Detections2D
from core.devices import resolve_device
from core.fpointnet.checkpoint import load_checkpoint
from core.fpointnet.predict import METHOD_NAME, mesh_scale, merge_frustum_boxes, predict_boxes
from core.evaluation.protocol import refuse_training_overlap
from core.evaluation.report import eval_image_ids, evaluate_colonies


def fpointnet_rows(survey, detections: Detections2D, detections_name: str, checkpoint_path: str | Path,
                   taus=(0.5,), lift_scope: str = "test", overlap: str | None = None, device: str | None = None,
                   seed: int = 0, return_colonies: bool = False, allow_in_sample: bool = False):
    """Report rows (one per tau_merge) for Frustum PointNet on `detections`.

    lift_scope "test": only the evaluation (test) images' detections are lifted, as the thesis and
    evaluate_survey do; "all": every detection. With return_colonies, returns (rows, {tau: colonies}).
    An evaluation image the checkpoint was trained on raises InputError unless allow_in_sample; the
    rows then carry in_sample True and n_train_overlap.
    """
    image_ids = eval_image_ids(survey)
    lift = detections.for_images(image_ids) if lift_scope == "test" else detections
    dev = resolve_device(device)
    model, meta, _ = load_checkpoint(checkpoint_path, dev)
    overlap_names = refuse_training_overlap(meta.train_images, [survey.images[i].file_name for i in image_ids],
                                            str(checkpoint_path), allow_in_sample)
    fb = predict_boxes(survey, lift, model, meta, seed=seed, device=dev)
    rows, cols_by_tau = [], {}
    for tau in taus:
        cols = merge_frustum_boxes(fb, survey.vocabulary, float(tau), overlap, scale=mesh_scale(survey))
        cols_by_tau[float(tau)] = cols
        rows.append(evaluate_colonies(survey, cols, detections_name, METHOD_NAME, float(tau), detections=detections,
                                      image_ids=image_ids,
                                      extra={"n_frustums": int(len(fb)), "checkpoint": str(checkpoint_path),
                                             "checkpoint_epoch": int(meta.epoch),
                                             "n_train_overlap": len(overlap_names),
                                             "in_sample": bool(overlap_names)}))
    return (rows, cols_by_tau) if return_colonies else rows
