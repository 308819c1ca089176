"""`evaluate`: score a method on the survey's annotations like `reeflift evaluate`; writes the report only."""
from __future__ import annotations

from pathlib import Path

from services.job_params import EvaluateParams
from services.store.models import Job
from services.worker.handlers.pipeline import run_pipeline_job
from services.worker.kind_handlers import handles
from services.worker.progress import JobContext


@handles("evaluate")
def run_evaluate(ctx: JobContext, job: Job, params: EvaluateParams, scratch: Path):
    return run_pipeline_job(ctx, job, params, scratch)
