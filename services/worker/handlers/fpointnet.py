"""`fpointnet`: Frustum PointNet colonies from a stored detection set and checkpoint."""
from __future__ import annotations

from pathlib import Path

from core.errors import InputError
from services.store.models import Job
from services.worker import db
from services.worker.common import checkpoint_file, lifts, load_detection_set, materialize, survey_site
from services.worker.handlers.pipeline import evaluate
from services.worker.progress import JobContext
from services.worker.results import finish_job


def run_fpointnet(ctx: JobContext, job: Job, scratch: Path) -> None:
    try:
        from core.fpointnet.predict import predict_colonies  # type: ignore[import-not-found]
    except ImportError as exc:
        raise InputError("kind", "fpointnet", f"core.fpointnet.predict is not available: {exc}") from exc
    ckpt = checkpoint_file(job, "fpointnet_checkpoint", "checkpoint", (job.params or {}).get("checkpoint"))
    _, survey = materialize(ctx, job, scratch)
    set_name = (job.params or {}).get("detections")
    dets, det_ids, _ = load_detection_set(job.survey_id, set_name, survey)
    p = ctx.stage("fpointnet", 0.15, 0.9)
    with db.store().materialize(ckpt.sha256, ".pt") as path:
        colonies = predict_colonies(survey, dets, path, progress=p, should_cancel=ctx.should_cancel)
    report = evaluate(ctx, survey, colonies, dets, set_name, "fpointnet", None)
    survey_id, site_id = survey_site(job)
    with db.session() as s:
        finish_job(s, job.id, ctx.token, survey_id=survey_id, site_id=site_id, colonies=colonies, method="fpointnet",
                   lifts=lifts(colonies, det_ids), report=report, message=f"finished: {len(colonies)} colonies")
