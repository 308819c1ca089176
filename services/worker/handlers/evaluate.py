"""`evaluate`: score a method on the survey's annotations; writes the report only (no colonies)."""
from __future__ import annotations

from pathlib import Path

from services.store.models import Job
from services.worker.handlers.pipeline import run_pipeline_job
from services.worker.progress import JobContext


def run_evaluate(ctx: JobContext, job: Job, scratch: Path):
    return run_pipeline_job(ctx, job, scratch, store_colonies=False)
