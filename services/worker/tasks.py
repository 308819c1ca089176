"""Celery tasks. Thin: they take ids, claim the job (services.worker.claim), call the kind's handler
(services.worker.handlers), which calls core stages and writes results (docs/jobs.md).

`reeflift.run_job(job_id)` runs any job kind; `reeflift.detect_chunk` / `reeflift.detect_done` are the
detection fan-out (services.worker.fanout), `reeflift.lift_chunk` / `reeflift.lift_done` the lift's
(services.worker.lift_fanout, services.worker.lifting). Every worker also runs the reaper (services.worker.reaper).
"""
from __future__ import annotations

import json

from celery import signals
from pydantic import ValidationError

from services.jobkinds import parse_params
from services.worker import db
from services.worker.app import app, stale_seconds
from services.worker.claim import claim, mark_end, run_guarded
from services.worker.fanout import run_chunk, run_done
from services.worker.lift_fanout import drop_held, run_lift_chunk
from services.worker.lifting import run_lift_done
from services.worker.lifetime import die_with_parent
from services.worker.handlers import HANDLERS
from services.worker.materialize import job_scratch, remove_scratch
from services.worker.progress import JobContext
from services.worker.reaper import clean_scratch, start_reaper


@app.task(name="reeflift.run_job", bind=True, acks_late=True, ignore_result=True, max_retries=None)
def run_job(self, job_id: int) -> str:
    drop_held()  # a lift fan-out's survey, kept for its next chunk here, is not this job's
    status, token, job = claim(int(job_id), self.request.hostname)
    if status == "busy":
        raise self.retry(countdown=max(1.0, min(30.0, stale_seconds() / 2)))
    if status == "done":
        return "noop"
    handler = HANDLERS.get(job.kind)
    if handler is None:
        mark_end(job.id, token, "failed", error=f"unknown job kind {job.kind!r}")
        return "failed"
    try:
        params = parse_params(job.kind, job.params)
    except ValidationError as exc:  # a row written around the API, or by an older version
        mark_end(job.id, token, "failed", error="input error: params: " + "; ".join(
            f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors()))
        return "failed"
    scratch = job_scratch(db.store().root, job.id)
    fanned_out = False

    def body(ctx: JobContext) -> None:
        nonlocal fanned_out
        ctx.log(f"{job.kind} job, params {json.dumps(job.params or {}, sort_keys=True)}")
        fanned_out = handler(ctx, job, params, scratch) == "fanout"

    def cleanup() -> None:
        if not fanned_out:  # the chunks and detect_done still need the survey folder
            remove_scratch(scratch)

    outcome = run_guarded(job.id, token, body, cleanup=cleanup)
    return "fanout" if fanned_out and outcome == "succeeded" else outcome


@app.task(name="reeflift.detect_chunk", bind=True, acks_late=True, ignore_result=False)
def detect_chunk(self, job_id: int, token: str, index: int, n_chunks: int, names: list[str], set_name: str,
                 then: str) -> dict:
    drop_held()
    return run_chunk(job_id, token, index, n_chunks, names, set_name, then)


@app.task(name="reeflift.detect_done", bind=True, acks_late=True, ignore_result=True)
def detect_done(self, job_id: int, token: str, set_name: str, then: str) -> str:
    drop_held()
    return run_done(job_id, token, set_name, then)


@app.task(name="reeflift.lift_chunk", bind=True, acks_late=True, ignore_result=False)
def lift_chunk(self, job_id: int, token: str, index: int, n_chunks: int, image_ids: list[int], set_name: str) -> dict:
    return run_lift_chunk(job_id, token, index, n_chunks, image_ids, set_name)


@app.task(name="reeflift.lift_done", bind=True, acks_late=True, ignore_result=True)
def lift_done(self, job_id: int, token: str, set_name: str, n_chunks: int) -> str:
    return run_lift_done(job_id, token, set_name, n_chunks)


@signals.worker_ready.connect
def _start_reaper(sender=None, **_):
    clean_scratch()  # what killed jobs left behind
    start_reaper()


@signals.worker_process_init.connect
def _fresh_engine(**_):
    die_with_parent()  # a pool process whose worker was SIGKILLed must not run on, orphaned
    db.engine()  # per-child engine (inherited connections are never reused)
