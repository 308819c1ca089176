"""`probe`: an internal diagnostic kind (tests, bench): `steps` progress steps over `seconds`; `fail` raises."""
from __future__ import annotations

import time
from pathlib import Path

from core.errors import InputError
from services.job_params import ProbeParams
from services.store.models import Job
from services.worker import db
from services.worker.common import survey_site
from services.worker.kind_handlers import handles
from services.worker.progress import JobContext
from services.worker.results import finish_job


@handles("probe")
def run_probe(ctx: JobContext, job: Job, params: ProbeParams, scratch: Path) -> None:
    steps, seconds = params.steps, params.seconds
    prog = ctx.stage("probe", 0.0, 1.0)
    for i in range(steps):
        if seconds:
            time.sleep(seconds / steps)
        prog((i + 1) / steps, f"step {i + 1}/{steps}")
    if params.fail:
        raise InputError("params", "fail", params.fail)
    survey_id, site_id = survey_site(job)
    with db.session() as s:
        finish_job(s, job.id, ctx.token, survey_id=survey_id, site_id=site_id, message="probe finished")
