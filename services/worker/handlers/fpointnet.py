"""`fpointnet`: Frustum PointNet colonies from a stored detection set and checkpoint."""
from __future__ import annotations
# Deferred imports: scoring loads only for surveys with annotations or truth; the model (torch, ~3 s of CPU)
# with the first fpointnet job, so every worker starts light.

from pathlib import Path

from core.errors import InputError
from services.job_params import FpointnetParams
from services.store.models import Job
from services.worker import db
from services.worker.common import checkpoint_file, lifts, load_detection_set, materialize, survey_site
from services.worker.kind_handlers import handles
from services.worker.lifting import settle_edits
from services.worker.progress import JobContext
from services.worker.results import Report, finish_job


@handles("fpointnet")
def run_fpointnet(ctx: JobContext, job: Job, params: FpointnetParams, scratch: Path) -> None:
    ckpt = checkpoint_file(job, "fpointnet_checkpoint", "checkpoint", params.checkpoint)
    _, survey = materialize(ctx, job, scratch)
    set_name = params.detections
    if set_name is None:
        raise InputError("params", "detections", "name the detection set whose boxes are the proposals")
    dets, det_ids, _ = load_detection_set(job.survey_id, set_name, survey)
    p = ctx.stage("fpointnet", 0.15, 0.9)
    from core.fpointnet.predict import predict_colonies

    with db.store().materialize(ckpt.sha256, ".pt") as path:
        colonies = predict_colonies(survey, dets, path, progress=p, should_cancel=ctx.should_cancel)
    report = None
    if survey.annotations is not None or survey.truth is not None:
        from core.evaluation.evaluate import scope_of
        from core.evaluation.report import evaluate_colonies

        ctx.stage("evaluate", 0.9, 0.98)
        row = evaluate_colonies(survey, colonies, set_name, "fpointnet", None, detections=dets,
                                extra=scope_of(survey, dets, "all"))
        counts = {k: row.get(k) for k in ("n_pred", "n_true", "n_eval_images") if row.get(k) is not None}
        report = Report(method="fpointnet", report={"rows": [row]}, map=row.get("map_3d"), counts=counts)
    survey_id, site_id = survey_site(job)
    with db.session() as s:
        finish_job(s, job.id, ctx.token, survey_id=survey_id, site_id=site_id, colonies=colonies, method="fpointnet",
                   lifts=lifts(colonies, det_ids), report=report, message=f"finished: {len(colonies)} colonies",
                   settle=lambda session: settle_edits(session, job.id, survey))
