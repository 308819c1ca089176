"""The one evaluation entry point: `reeflift evaluate` and the job worker (pipeline and evaluate jobs)
call `evaluate_survey` with the same arguments for the same request, so their figures agree.

Every report records its scope, at its top (`report["scope"]`, the first line of report.md) and in
every row: `lift_scope` ("test": only the evaluation images' detections were lifted, as the thesis did;
"all": every detection), the number of images whose detections were lifted, the number scored, and
the split the scored images came from.
"""
from __future__ import annotations
# Deferred imports: the Frustum PointNet rows (torch), the truth reference and the
# figures (matplotlib) load only when an evaluation asks for them.

import json
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from core.boxes import Detections2D
from core.evaluation.report import eval_image_ids, evaluate_colonies, markdown_report
from core.evaluation.thesis import thesis_tables
from core.evaluation.protocol import IN_SAMPLE_WARNING, evaluation_images
from core.pipeline import run_pipeline

METHODS = ("base", "refine1", "refine2", "consensus")
THESIS_TAUS = (0.4, 0.6, 0.8)


def evaluation_split(survey) -> str:
    """Where the scored images come from: "test", or "all" when the survey has no test split."""
    return "test" if survey.split.get("test") else "all"


def scope_of(survey, detections: Detections2D, lift_scope: str, image_ids: Sequence[int] | None = None) -> dict:
    """The scope fields every report and row carries."""
    if lift_scope not in ("test", "all"):
        raise ValueError(f"lift_scope must be 'test' or 'all', not {lift_scope!r}")
    scored = list(eval_image_ids(survey) if image_ids is None else image_ids)
    lifted_dets = detections.for_images(scored) if lift_scope == "test" else detections
    return {"lift_scope": lift_scope, "n_lifted_images": int(len(np.unique(lifted_dets.image_ids))),
            "n_eval_images": len(scored), "split": evaluation_split(survey)}


def scope_line(scope: dict) -> str:
    """One line a user reads first: what was lifted and what was scored."""
    lifted = "only the scored images' detections" if scope["lift_scope"] == "test" else "every image's detections"
    return (f"Scope: lift_scope {scope['lift_scope']} ({lifted} lifted: {scope['n_lifted_images']} images), "
            f"{scope['n_eval_images']} images scored (split: {scope['split']}).")


def _reference_markdown(ref: dict) -> str:
    keys = ("map_3d", "map_3d_allpoint", "map_3d_occl", "ap3d_iou25", "ap3d_iou50")
    cell = lambda k: f"{ref[k]:.2f} +- {ref[k + '_sd']:.2f}" if ref.get(k) is not None else "-"  # noqa: E731
    return "\n".join(["", f"## Truth reference (true colonies, random distinct scores, {ref['n_draws']} draws)", "",
                      "Not a ceiling: a method that ranks better than a random order can score above it.", "",
                      "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys),
                      "| " + " | ".join(cell(k) for k in keys) + " |", ""])


def evaluate_survey(survey, detection_sets: dict[str, Detections2D], out_dir, methods: Sequence[str] = METHODS,
                    taus: Sequence[float] = THESIS_TAUS, overlap: str | None = None, lift_scope: str = "test",
                    plots: bool = True, n_overlays: int = 3, progress: Callable[[str], None] | None = None,
                    reference: bool = True, in_sample: bool = False, consensus_params=None,
                    fpointnet_checkpoint: str | Path | None = None, fpointnet_taus: Sequence[float] = (0.5,),
                    extra_rows: Sequence[dict] = (), should_cancel: Callable[[], bool] | None = None) -> dict:
    """Run every method x tau on every detection set; write report.json, report.md and PNGs to out_dir.

    lift_scope "test": lift only the detections of the evaluation (test) images, as the thesis did;
    "all": lift every detection. Images scored: the survey's test split; without one the evaluation refuses
    (InputError naming split.json) unless `in_sample`, when every image is scored and the report and each row
    say `in_sample: true` (and report.md warns at its top). reference: add the truth reference row (the true
    colonies with random distinct scores, mean and sd over draws; synthetic surveys). fpointnet_checkpoint: add Frustum
    PointNet rows (method "fpointnet", one per tau in fpointnet_taus; the thesis merged at 0.5).
    consensus_params: core.lifting.consensus.ConsensusParams (None: defaults). extra_rows: rows scored
    elsewhere (e.g. the worker's whole-survey row), each naming its own scope, appended as they are.
    Returns the report dict (as written to report.json)."""
    image_ids, in_sample = evaluation_images(survey, in_sample)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, timings, curves, overlay_sets = [], {}, {}, {}
    scopes = {}
    for name, dets in detection_sets.items():
        scope = scope_of(survey, dets, lift_scope, image_ids)
        scopes[name] = scope
        lift_dets = dets.for_images(image_ids) if lift_scope == "test" else dets
        view_scope = image_ids if lift_scope == "test" else None
        for method in methods:
            for tau in (taus if method != "consensus" else (None,)):
                t0 = time.perf_counter()
                cols = run_pipeline(survey, lift_dets, method, tau if tau is not None else 0.6, overlap=overlap,
                                    scope_image_ids=view_scope, measure=False, consensus_params=consensus_params,
                                    should_cancel=should_cancel)
                timings[f"{name} {method} {tau}"] = time.perf_counter() - t0
                row = evaluate_colonies(survey, cols, name, method, tau, detections=dets, image_ids=image_ids,
                                        keep_curves=plots, extra=dict(scope))
                curves[(name, method, tau)] = row.pop("_curves", None)
                overlay_sets[(name, method, tau)] = cols
                rows.append(row)
                if progress:
                    progress(f"{name} {method} tau={tau}: mAP_3D {row.get('map_3d')}")
        if fpointnet_checkpoint is not None:
            from core.fpointnet.evaluate import fpointnet_rows

            t0 = time.perf_counter()
            fp_rows = fpointnet_rows(survey, dets, name, fpointnet_checkpoint, taus=fpointnet_taus,
                                     lift_scope=lift_scope, overlap=overlap, allow_in_sample=in_sample)
            for r in fp_rows:
                r.update(scope)
            timings[f"{name} fpointnet"] = time.perf_counter() - t0
            rows += fp_rows
            if progress:
                progress(f"{name} fpointnet: mAP_3D {[r.get('map_3d') for r in fp_rows]}")
    reference_md = ""
    if reference and survey.truth is not None and survey.annotations is not None:
        from core.evaluation.truth3d import truth_reference

        ref = truth_reference(survey, image_ids)
        ref.update({"lift_scope": "none (true colonies)", "n_lifted_images": 0, "n_eval_images": len(image_ids),
                    "split": evaluation_split(survey)})
        rows.append(ref)
        reference_md = _reference_markdown(ref)
    rows += [dict(r) for r in extra_rows]
    for row in rows:
        row["in_sample"] = bool(in_sample)
    thesis = thesis_tables()
    class_names = list(survey.vocabulary.names)
    first = next(iter(scopes.values()), {"lift_scope": lift_scope, "n_lifted_images": 0,
                                         "n_eval_images": len(image_ids), "split": evaluation_split(survey)})
    scope = dict(first, line=scope_line(first))
    report = {"scope": scope, "survey": str(survey.root), "n_eval_images": len(image_ids), "lift_scope": lift_scope,
              "in_sample": bool(in_sample), "rows": rows, "thesis_tables": "core/evaluation/thesis_tables.json"}
    (out_dir / "report.json").write_text(json.dumps(report, indent=1))
    md = markdown_report(rows, thesis, class_names, timings, scope=scope) + reference_md
    (out_dir / "report.md").write_text((f"> {IN_SAMPLE_WARNING}\n\n" if in_sample else "") + md)
    if plots:
        from core.evaluation.plots import overlay_figures, pr_curve_figures

        pr_curve_figures(curves, survey, out_dir)
        overlay_figures(survey, detection_sets, overlay_sets, image_ids, out_dir, n_overlays)
    return report
