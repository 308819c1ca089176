"""Claiming a job and fencing its writes.

Claiming is a compare-and-swap on the job row (state, worker_id): the winner writes a fresh execution
token into `worker_id`, and every later write of the execution (progress, results, final state) is
fenced by that token. So:

- a job that already succeeded / failed / was cancelled is acknowledged without work;
- a job with `cancel_requested` is marked cancelled;
- a redelivered message whose job is `running` with a fresh heartbeat (another execution is alive)
  is retried later (it takes over once the heartbeat is stale, or finds the job finished);
- a job whose worker died (heartbeat older than REEFLIFT_JOB_STALE_SECONDS) is taken over: by the
  broker's redelivery (acks_late) or by the reaper thread every worker runs (services.worker.reaper).
"""
from __future__ import annotations

import datetime as dt
import logging
import os
import socket
import traceback
import uuid
from pathlib import Path
from typing import Callable

from celery.exceptions import SoftTimeLimitExceeded
from sqlalchemy import update

from core.errors import Cancelled, InputError
from services.jobkinds import parse_params
from services.store.files import without_paths_under
from services.store.models import Job, utcnow
from services.worker import db
from services.worker.app import stale_seconds
from services.worker.materialize import job_scratch, remove_scratch
from services.worker.progress import JobContext, OwnershipLost, stamp

log = logging.getLogger("reeflift.worker")

FINISHED = ("succeeded", "failed", "cancelled")


def aware(t: dt.datetime | None) -> dt.datetime | None:
    """SQLite hands back naive datetimes; every stored time is UTC."""
    if t is not None and t.tzinfo is None:
        return t.replace(tzinfo=dt.timezone.utc)
    return t


def age_s(t: dt.datetime | None, now: dt.datetime | None = None) -> float:
    return ((now or utcnow()) - aware(t)).total_seconds() if t is not None else 1e9


def new_token(hostname: str | None) -> str:
    return f"{hostname or socket.gethostname()}/{os.getpid()}/{uuid.uuid4().hex[:8]}"[:200]


def claim(job_id: int, hostname: str | None = None) -> tuple[str, str | None, Job | None]:
    """("run", token, job) when this execution now owns the job; ("done", None, job) when there is
    nothing to do; ("busy", None, job) when another live execution holds it."""
    with db.session() as s:
        job = s.get(Job, job_id)
        if job is None:
            return "done", None, None
        if job.state in FINISHED:
            return "done", None, job
        if job.cancel_requested:
            s.execute(update(Job).where(Job.id == job_id, Job.state.notin_(FINISHED)).values(
                state="cancelled", finished_at=utcnow(), updated_at=utcnow(),
                log=Job.log + f"{stamp()} cancelled before it started\n"))
            s.commit()
            return "done", None, job
        redelivered = job.state == "running"
        if redelivered and age_s(job.updated_at) < stale_seconds():
            return "busy", None, job
        token = new_token(hostname)
        cond = [Job.id == job_id, Job.state == job.state, Job.cancel_requested.is_(False)]
        cond.append(Job.worker_id.is_(None) if job.worker_id is None else Job.worker_id == job.worker_id)
        note = (f"worker {job.worker_id} lost; resumed by {token}" if redelivered else f"started on {token}")
        values = dict(state="running", worker_id=token, updated_at=utcnow(), log=Job.log + f"{stamp()} {note}\n")
        if job.started_at is None:
            values["started_at"] = utcnow()
        else:  # an execution was lost (re-queued by the reaper, or redelivered): a new one, the first start kept
            values["attempts"] = Job.attempts + 1
        if redelivered:
            values["stage"] = "restarting"
            values["recoveries"] = Job.recoveries + 1
        res = s.execute(update(Job).where(*cond).values(**values))
        s.commit()
        if res.rowcount != 1:
            return "busy", None, job
        s.refresh(job)
        s.expunge(job)
        return "run", token, job


def mark_end(job_id: int, token: str, state: str, error: str | None = None, tb: str | None = None,
             message: str | None = None) -> bool:
    """Final state of a failed or cancelled execution, fenced by its token. True when it was written."""
    values = dict(state=state, finished_at=utcnow(), updated_at=utcnow())
    if error is not None:
        values["error"] = error[:10000]
    if tb is not None:
        values["traceback"] = tb[-50000:]
    text = message or (f"{state}: {error}" if error else state)
    values["log"] = Job.log + f"{stamp()} {text}\n" + (tb if tb else "")
    with db.session() as s:
        res = s.execute(update(Job).where(Job.id == job_id, Job.worker_id == token, Job.state == "running")
                        .values(**values))
        s.commit()
    return res.rowcount == 1


def is_cancel(exc: BaseException) -> bool:
    return isinstance(exc, Cancelled)


def error_text(exc: BaseException) -> str:
    """The job's `error`: what went wrong, naming files by their own names (a stored file's copy in the job's
    scratch folder is named after its kind and id), never by a path on the server."""
    if isinstance(exc, InputError):
        return public(f"input error: {exc}")
    if isinstance(exc, SoftTimeLimitExceeded):
        return "time limit exceeded"
    msg = str(exc) or repr(exc)
    return public(f"{type(exc).__name__}: {msg}")


def public(text: str) -> str:
    return without_paths_under(text, db.store().root)


def heartbeat_s() -> float:
    return max(0.5, min(10.0, stale_seconds() / 4))


def new_context(job_id: int, token: str) -> JobContext:
    return JobContext(job_id, token, heartbeat=heartbeat_s())


def run_guarded(job_id: int, token: str, fn: Callable[[JobContext], None], *, ctx: JobContext | None = None,
                cleanup: Callable[[], None] | None = None) -> str:
    """Run fn(ctx) and turn its outcome into the job's final state (fenced by token): "succeeded",
    "failed", "cancelled" or "lost" (another execution owns the job; nothing written)."""
    ctx = ctx or new_context(job_id, token)
    outcome = "succeeded"
    try:
        with ctx:
            fn(ctx)
    except OwnershipLost as exc:
        log.warning("job %s: %s", job_id, exc)
        outcome = "lost"
    except BaseException as exc:  # noqa: BLE001 - every failure must land in the job row
        if is_cancel(exc) or ctx.cancel_seen or (ctx.should_cancel() and not ctx.lost):
            ctx.flush(force=True)
            mark_end(job_id, token, "cancelled", message="cancelled")
            outcome = "cancelled"
        elif ctx.lost:
            outcome = "lost"
        else:
            ctx.flush(force=True)
            mark_end(job_id, token, "failed", error=error_text(exc), tb=public(traceback.format_exc()))
            outcome = "failed"
            if not isinstance(exc, Exception):
                raise
    finally:
        if cleanup is not None:
            cleanup()
    return outcome


def fenced_job(job_id: int, token: str) -> Job | None:
    """The job (detached) while execution `token` owns it and it runs; None otherwise: a fan-out task of a
    superseded, cancelled or finished execution does nothing."""
    with db.session() as s:
        job = s.get(Job, job_id)
        if job is None or job.worker_id != token or job.state != "running":
            return None
        s.expunge(job)
    return job


def run_fenced_chunk(job_id: int, token: str, index: int, what: str, fn: Callable[[JobContext, Job, Path], dict]) -> dict:
    """One task of a fan-out (`what`, e.g. "lift chunk 2/5"): fn(ctx, job, scratch) in a scratch folder of its own
    (removed after), fenced by token. A cancellation marks the job cancelled, an error fails it with `what` in
    the error; the other chunks then find the job no longer theirs and skip, and the chord's last task does
    nothing. Returns fn's dict with "index", or {"index", "skipped"} / {"index", "failed"}."""
    job = fenced_job(job_id, token)
    if job is None:
        return {"index": index, "skipped": True}
    ctx = new_context(job_id, token)
    scratch = job_scratch(db.store().root, job_id).with_name(f"job-{job_id}-chunk-{index}-{uuid.uuid4().hex[:6]}")
    try:
        with ctx:
            ctx.check()  # a cancellation requested while the chunk was queued: before loading anything
            out = fn(ctx, job, scratch)
    except OwnershipLost:
        return {"index": index, "skipped": True}
    except BaseException as exc:  # noqa: BLE001 - every failure must land in the job row
        if is_cancel(exc) or ctx.cancel_seen:
            mark_end(job_id, token, "cancelled", message=f"cancelled during {what}")
        elif not ctx.lost:
            mark_end(job_id, token, "failed", error=f"{what}: {error_text(exc)}", tb=public(traceback.format_exc()))
        if not isinstance(exc, Exception):
            raise
        return {"index": index, "failed": True}
    finally:
        remove_scratch(scratch)
    return {**out, "index": index}


def run_fan_in(job_id: int, token: str, what: str, stage: str,
               fn: Callable[[JobContext, Job, object, Path], str | None]) -> str:
    """The last task of a fan-out (the chord's callback): fn(ctx, job, params, scratch) goes on with the job from
    the progress its chunks reached, under run_guarded. The job's scratch folder is removed after, unless fn
    returns "fanout" (the job fanned out again: a pipeline's lift after its detection).

    It runs once per execution: it takes the job over from the fan-out's `stage` with a compare-and-swap, so a
    second delivery of it (Redis redelivers a message that stays unacknowledged past the visibility timeout,
    with the same token) does nothing. If the worker running it dies, the job's heartbeat goes stale and the
    reaper re-queues the job (a new execution)."""
    job = fenced_job(job_id, token)
    if job is None:
        return "noop"
    with db.session() as s:
        res = s.execute(update(Job).where(Job.id == job_id, Job.worker_id == token, Job.state == "running",
                                          Job.stage == stage).values(stage="fan_in", updated_at=utcnow()))
        s.commit()
    if res.rowcount != 1:
        log.info("job %s: %s: the fan-in of this execution runs already", job_id, what)
        return "noop"
    scratch = job_scratch(db.store().root, job_id)
    params = parse_params(job.kind, job.params)
    fanned_out = False

    def body(ctx: JobContext) -> None:
        nonlocal fanned_out
        ctx.resume_at(job.progress or 0.0)
        ctx.log(f"{what} done")
        fanned_out = fn(ctx, job, params, scratch) == "fanout"

    def cleanup() -> None:
        if not fanned_out:
            remove_scratch(scratch)

    return run_guarded(job_id, token, body, cleanup=cleanup)
