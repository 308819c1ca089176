"""Hook called after the commit that creates or retries a job: enqueue `reeflift.run_job(job_id)` on the
kind's queue (services/worker). The worker reads everything else from the job row.

If the broker cannot be reached the job is marked `failed` with a readable error (retry re-dispatches),
so a job never sits `queued` with no message behind it.
"""
from __future__ import annotations
# Deferred imports: the worker's Celery app and its database helpers load on the first
# dispatch, so an API that never submits a job (tests, read-only deployments) starts without Celery.

import logging

log = logging.getLogger("reeflift.api")


def dispatch_job(job_id: int) -> None:
    from sqlalchemy import select, update

    from services.store.models import Job, utcnow
    from services.worker import db
    from services.worker.app import enqueue

    with db.session() as s:
        row = s.execute(select(Job.kind, Job.params).where(Job.id == job_id)).first()
    if row is None:
        return
    try:
        enqueue(job_id, row.kind, row.params)
    except Exception as exc:  # noqa: BLE001 - the broker is down: say so in the job
        log.error("could not enqueue job %s: %s", job_id, exc)
        with db.session() as s:
            s.execute(update(Job).where(Job.id == job_id, Job.state == "queued").values(
                state="failed", error=f"could not reach the job queue: {exc}"[:2000], finished_at=utcnow(),
                log=Job.log + f"could not reach the job queue: {exc}\n"))
            s.commit()
