"""`pipeline` and `evaluate`: lift a stored detection set (or detect first, with `detector`) into colonies
(services/worker/lifting.py)."""
from __future__ import annotations

from pathlib import Path

from core.errors import InputError
from services.job_params import LiftParams
from services.store.models import Job
from services.worker.common import materialize
from services.worker.fanout import start_detection
from services.worker.kind_handlers import handles
from services.worker.lifting import lift_and_store
from services.worker.progress import JobContext


@handles("pipeline")
def run_pipeline_job(ctx: JobContext, job: Job, params: LiftParams, scratch: Path):
    if params.runs_detector:
        return start_detection(ctx, job, params, scratch, then="pipeline")
    if params.detections is None:
        raise InputError("params", "detections", "name a detection set (`detections`) or a detector checkpoint (`detector`)")
    m, survey = materialize(ctx, job, scratch)
    return lift_and_store(ctx, job, params, survey, params.detections, m=m)
