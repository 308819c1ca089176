"""`detect`: run a stored detector checkpoint over the survey's images into a new detection set."""
from __future__ import annotations

from pathlib import Path

from services.job_params import DetectParams
from services.store.models import Job
from services.worker.fanout import start_detection
from services.worker.kind_handlers import handles
from services.worker.progress import JobContext


@handles("detect")
def run_detect(ctx: JobContext, job: Job, params: DetectParams, scratch: Path):
    return start_detection(ctx, job, params, scratch, then="detect")
