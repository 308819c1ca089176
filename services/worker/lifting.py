"""Lifting a stored detection set into colonies and storing them, for `pipeline` and `evaluate` jobs (and a
pipeline's detection fan-out, services/worker/fanout.py, once its detections are in).

A pipeline job keeps the colonies of every image's detections (the inventory a lab wants). When the survey
has annotations it also scores the thesis protocol exactly as `reeflift evaluate` does, by calling
core.evaluation.evaluate.evaluate_survey with the same arguments (lift_scope "test": the test images'
detections lifted, merged and projected into the test images), so the two figures agree; the whole-survey
colonies are scored too, in a row named as such. An evaluate job writes the report only.
The report's report.md and PNGs are kept under STORAGE/reports/job-<id>/. A consensus pipeline over a large
set fans its claims out over workers first (services/worker/lift_fanout.py); `run_lift_done` goes on from there.
"""
from __future__ import annotations
# Deferred imports: the pipeline and the evaluation (Open3D, shapely) load with the first
# job that lifts, so a worker starts light.

import logging
import shutil
from pathlib import Path
from typing import Callable

import numpy as np

from core.evaluation.plots import load_matplotlib
from services.job_params import EvaluateParams, LiftParams, PipelineParams, consensus_params
from services.store.carry import carry_edits
from services.store.changes import recompute_tracks
from services.store.edits import Geometry, class_lookup
from services.store.models import Job
from services.store.models import Survey as SurveyRow
from services.worker import db
from services.worker.claim import run_fan_in
from services.worker.common import lifts, load_detection_set, materialize, pipeline_progress, survey_site
from services.worker.lift_fanout import STAGE as LIFT_FANOUT_STAGE
from services.worker.lift_fanout import drop_held, fingerprint, held_survey, lift_chunks, read_parts, start_lift_fanout
from services.worker.materialize import Materialized, job_scratch
from services.worker.progress import JobContext
from services.worker.results import Report, finish_job

log = logging.getLogger("reeflift.worker")

load_matplotlib()  # at worker start (this module is loaded with the tasks), not in the first job's `evaluate` stage

WHOLE_SURVEY = "whole survey (every image's detections lifted)"


def report_dir(job_id: int) -> Path:
    return Path(db.store().root) / "reports" / f"job-{job_id}"


def _stored_report(job: Job, out: Path, report: dict, method: str, tau: float | None) -> Report:
    """Move report.md and the PNGs where the API serves them from; the thesis-protocol row's figures."""
    dest = report_dir(job.id)
    shutil.rmtree(dest, ignore_errors=True)
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(out, dest)
    root = Path(db.store().root)
    md = dest / "report.md"
    pngs = sorted(str(p.relative_to(root)) for p in dest.glob("*.png"))
    main = next((r for r in report["rows"] if r.get("method") == method and r.get("lift_scope") == report["lift_scope"]),
                None)
    counts = {k: main.get(k) for k in ("n_pred", "n_true", "n_eval_images", "n_lifted_images")
              if main is not None and main.get(k) is not None}
    return Report(method=method, tau_values=[tau] if tau is not None else [], report=report,
                  map=main.get("map_3d") if main else None, counts=counts,
                  md_path=str(md.relative_to(root)) if md.is_file() else None, png_paths=pngs)


def lift_and_store(ctx: JobContext, job: Job, params: LiftParams, survey, set_name: str,
                   claims: Callable[[np.ndarray], object] | None = None, m: Materialized | None = None):
    """Lift the set, score it, store the colonies and finish the job; or, for a consensus pipeline over a large
    set, fan the claims out (services/worker/lift_fanout.py) and return "fanout". claims(detection row ids)
    -> (N, F) csr: the fan-out's combined claims (run_lift_done). m: the survey's folder, for a fan-out to keep
    the loaded survey in this worker process for its chunks."""
    from core.evaluation.evaluate import evaluate_survey, scope_of
    from core.evaluation.report import evaluate_colonies
    from core.pipeline import run_pipeline

    method, tau = params.method, params.tau_merge
    row_tau = tau if method != "consensus" else None
    cparams = consensus_params(params.consensus)
    is_pipeline = isinstance(params, PipelineParams)
    ctx.stage("load_detections", max(ctx.fraction, 0.1), 0.15)
    dets, det_ids, unmatched = load_detection_set(job.survey_id, set_name, survey)
    if unmatched:
        ctx.log(f"warning: {unmatched} detections name images the survey does not have; ignored")
    ctx.log(f"{len(dets)} detections of set {set_name!r}; method {method}"
            + (f", tau_merge {tau}" if row_tau is not None else " (no merge threshold)"))
    colonies, extra_rows, combined = None, [], None
    if is_pipeline and method == "consensus":
        if claims is not None:
            combined = claims(det_ids)
        elif (chunks := lift_chunks(dets)) is not None:
            return start_lift_fanout(ctx, job, set_name, dets, det_ids, chunks, m, survey)
    if is_pipeline:
        colonies = run_pipeline(survey, dets, method, tau, overlap=params.overlap, consensus_params=cparams,
                                progress=pipeline_progress(ctx, 0.15, 0.7), should_cancel=ctx.should_cancel,
                                claims=combined)
        ctx.check()
        if survey.annotations is not None or survey.truth is not None:
            ctx.stage("score whole survey", 0.7, 0.7)  # its own line in the job log (it was counted in "done")
            whole = evaluate_colonies(survey, colonies, set_name, method, row_tau, detections=dets,
                                      extra=dict(scope_of(survey, dets, "all"), protocol=WHOLE_SURVEY))
            extra_rows.append(whole)
    report = None
    if survey.annotations is not None and not survey.split.get("test") and not params.in_sample:
        # scoring every image would score what detectors trained on: only on request (params.in_sample)
        ctx.log("not scored: the survey has no test split (upload split.json, or submit with in_sample: true "
                "to score every image, marked in-sample)")
    elif survey.annotations is not None:
        lift_scope = params.lift_scope if isinstance(params, EvaluateParams) else "test"
        plots = params.plots if isinstance(params, EvaluateParams) else True
        ctx.stage("evaluate", 0.7 if is_pipeline else 0.15, 0.97)
        out = job_scratch(db.store().root, job.id) / "report"
        rep = evaluate_survey(survey, {set_name: dets}, out, methods=(method,), taus=(tau,), overlap=params.overlap,
                              lift_scope=lift_scope, plots=plots, consensus_params=cparams, extra_rows=extra_rows,
                              in_sample=params.in_sample, should_cancel=ctx.should_cancel)
        report = _stored_report(job, out, rep, method, row_tau)
    elif extra_rows:  # truth without annotations: the whole-survey true-3D row only
        report = Report(method=method, tau_values=[row_tau] if row_tau is not None else [],
                        report={"rows": extra_rows, "scope": dict(extra_rows[0], line=WHOLE_SURVEY)},
                        map=None, counts={"n_pred": extra_rows[0].get("n_pred")})
    ctx.check()
    ctx.stage("store", 0.98, 1.0)
    survey_id, site_id = survey_site(job)
    with db.session() as s:
        counts = finish_job(s, job.id, ctx.token, survey_id=survey_id, site_id=site_id, colonies=colonies,
                            method=method, lifts=lifts(colonies, det_ids) if colonies is not None else None,
                            report=report, settle=(lambda session: settle_edits(session, job.id, survey)) if is_pipeline else None,
                            message=(f"finished: {len(colonies)} colonies" if colonies is not None else "finished")
                                    + (f", thesis-protocol mAP_3D {report.map}" if report is not None and report.map is not None else ""))
    log.info("job %s: %s", job.id, counts)
    return counts


def run_lift_done(job_id: int, token: str, set_name: str, n_chunks: int) -> str:
    """After every lift chunk: combine their claims and lift, score and store as the unsplit job does."""
    from core.lifting.claim_parts import combine_claims

    def body(ctx: JobContext, job: Job, params, scratch: Path) -> None:
        held = held_survey(job_id, token, set_name)
        if held is not None:
            m, survey = held.m, held.survey
            ctx.log("survey: the one this worker process loaded for the lift chunks")
        else:
            m, survey = materialize(ctx, job, scratch)
        n_faces = survey.mesh.n_faces

        def claims(det_ids: np.ndarray):
            parts = read_parts(job_id, token, n_chunks, fingerprint(m, det_ids, n_faces))
            return combine_claims(parts, len(det_ids), n_faces)

        lift_and_store(ctx, job, params, survey, set_name, claims=claims)

    try:
        return run_fan_in(job_id, token, "lift chunks", LIFT_FANOUT_STAGE, body)
    finally:
        drop_held()


def settle_edits(session, job_id: int, survey) -> str | None:
    """Inside the result's transaction (services/worker/results.py finish_job), for a result job submitted while
    the current result had reviewers' edits: the new result becomes current and, with `carry_edits` true, the edits
    are re-applied to it (services/store/carry.py). Returns the job log's line, None when there was nothing to do.
    A failure while carrying rolls back to before it: the result stands, the edits stay with the old one."""
    from core.lifting.measure import estimate_up

    job = session.get(Job, job_id)
    if job is None or job.carry_edits is None or job.carry_from_job_id is None:
        return None
    sv = session.get(SurveyRow, job.survey_id)
    if sv.current_job_id is not None:  # a chosen result: the new one replaces it, as the request asked
        sv.current_job_id = job.id
    if not job.carry_edits:
        line = f"edits of job {job.carry_from_job_id} left with that result (carry_edits false)"
    else:
        up = estimate_up(survey.cameras.values(), camera_set_up=getattr(survey.cameras, "up", None))
        geo = Geometry(mesh=survey.mesh, up=up, survey=survey)
        try:
            with session.begin_nested():
                res = carry_edits(session, survey_id=job.survey_id, from_job=job.carry_from_job_id, to_job=job.id,
                                  geometry=lambda: geo, class_id_of=class_lookup(survey.vocabulary),
                                  metres_per_unit=sv.metres_per_unit)
        except Exception as exc:  # noqa: BLE001 - the result stands; the edits stay with the old one
            log.exception("job %s: carrying edits failed", job_id)
            res = {"carried": [], "not_carried": [], "error": f"{type(exc).__name__}: {exc}"}
        line = (f"edits of job {job.carry_from_job_id}: {len(res['carried'])} carried over"
                + (f"; not carried: {res['not_carried']}" if res["not_carried"] else "")
                + (f"; carrying failed: {res['error']}" if res.get("error") else ""))
    session.flush()
    recompute_tracks(session, sv.site_id)
    return line
