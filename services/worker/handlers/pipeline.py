"""`pipeline`: lift a stored detection set (or detect first, with `detector`) into colonies, store them,
and score them when the survey has annotations or truth."""
from __future__ import annotations

import logging
from pathlib import Path

from core.errors import InputError
from services.store.models import Job
from services.worker import db
from services.worker.common import (
    lifts, load_detection_set, materialize, pipeline_progress, survey_site,
)
from services.worker.progress import JobContext
from services.worker.results import Report, finish_job

log = logging.getLogger("reeflift.worker")

DEFAULT_METHOD = "consensus"
DEFAULT_TAU = 0.6


def method_params(job: Job) -> tuple[str, float]:
    p = job.params or {}
    method = p.get("method") or DEFAULT_METHOD
    tau = float(p.get("tau_merge") if p.get("tau_merge") is not None else DEFAULT_TAU)
    return method, tau


def run_pipeline_job(ctx: JobContext, job: Job, scratch: Path, *, store_colonies: bool = True):
    params = job.params or {}
    if params.get("detector") is not None and params.get("detections") is None:
        from services.worker.fanout import start_detection

        return start_detection(ctx, job, scratch, then="pipeline")
    set_name = params.get("detections")
    if set_name is None:
        raise InputError("params", "detections", "name a detection set (`detections`) or a detector checkpoint (`detector`)")
    _, survey = materialize(ctx, job, scratch)
    return lift_and_store(ctx, job, survey, set_name, store_colonies=store_colonies)


def evaluate(ctx: JobContext, survey, colonies, dets, set_name: str, method: str, tau) -> Report | None:
    if survey.annotations is None and survey.truth is None:
        return None
    ctx.stage("evaluate", 0.92, 0.98)
    from core.evaluation.report import evaluate_colonies

    row = evaluate_colonies(survey, colonies, set_name, method, tau, detections=dets)
    m = row.get("map_3d")
    counts = {k: row.get(k) for k in ("n_pred", "n_true", "n_eval_images") if row.get(k) is not None}
    return Report(method=method, tau_values=[tau] if tau is not None else [], report={"rows": [row]},
                  map=m, counts=counts)


def lift_and_store(ctx: JobContext, job: Job, survey, set_name: str, *, store_colonies: bool = True):
    from core.pipeline import run_pipeline

    method, tau = method_params(job)
    ctx.stage("load_detections", max(ctx.fraction, 0.1), 0.15)
    dets, det_ids, unmatched = load_detection_set(job.survey_id, set_name, survey)
    if unmatched:
        ctx.log(f"warning: {unmatched} detections name images the survey does not have; ignored")
    ctx.log(f"{len(dets)} detections of set {set_name!r}; method {method}, tau_merge {tau}")
    if len(dets) == 0 and not (job.params or {}).get("allow_empty", True):
        raise InputError("detections", set_name, "the detection set is empty")
    colonies = run_pipeline(survey, dets, method, tau, progress=pipeline_progress(ctx, 0.15, 0.9),
                            should_cancel=ctx.should_cancel)
    ctx.check()
    report = evaluate(ctx, survey, colonies, dets, set_name, method, tau)
    ctx.check()
    ctx.stage("store", 0.98, 1.0)
    survey_id, site_id = survey_site(job)
    with db.session() as s:
        counts = finish_job(s, job.id, ctx.token, survey_id=survey_id, site_id=site_id,
                            colonies=colonies if store_colonies else None, method=method,
                            lifts=lifts(colonies, det_ids) if store_colonies else None, report=report,
                            message=f"finished: {len(colonies)} colonies"
                                    + (f", mAP3D {report.map}" if report is not None and report.map is not None else ""))
    log.info("job %s: %s", job.id, counts)
    return counts
