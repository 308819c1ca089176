"""The reaper: every worker runs a thread that re-queues running jobs whose heartbeat is stale (their
worker died) and fails those past their hard time limit or recovered too often."""
from __future__ import annotations

import logging
import re
import threading
import time
from pathlib import Path

from sqlalchemy import select, update

from services.settings import get_settings
from services.store.models import Job, utcnow
from services.worker import db
from services.worker.app import enqueue, stale_seconds, time_limits
from services.worker.claim import age_s
from services.worker.lift_fanout import STAGE as LIFT_FANOUT_STAGE
from services.worker.materialize import remove_scratch, scratch_root
from services.worker.progress import stamp

log = logging.getLogger("reeflift.worker")
_SCRATCH = re.compile(r"job-(\d+)(?:-|$)")
# a fan-out's chunks may wait behind other work with no heartbeat of their own yet: 10 x the stale time
FANOUT_STAGES = ("detect", LIFT_FANOUT_STAGE)


def reap_stale_jobs(max_recoveries: int = 3) -> list[int]:
    """Re-queue running jobs whose heartbeat is stale (their worker died); fail those past their hard
    time limit or recovered `max_recoveries` times already. Safe to run on every worker at once
    (compare-and-swap on the job row). Returns the re-queued job ids."""

    stale = stale_seconds()
    now = utcnow()
    requeued: list[int] = []
    limits = time_limits()
    with db.session() as s:
        rows = s.execute(select(Job.id, Job.kind, Job.params, Job.worker_id, Job.stage, Job.updated_at, Job.started_at,
                                Job.recoveries).where(Job.state == "running")).all()
        for r in rows:
            age = age_s(r.updated_at, now)
            limit = stale * (10 if r.stage in FANOUT_STAGES else 1)
            if age < limit:
                continue
            hard = limits.get(r.kind, limits["pipeline"])[1]
            ran = age_s(r.started_at, now) if r.started_at else 0
            recoveries = r.recoveries or 0
            cond = [Job.id == r.id, Job.state == "running", Job.worker_id == r.worker_id]
            if ran > hard or recoveries >= max_recoveries:
                why = (f"time limit of {hard} s exceeded" if ran > hard
                       else f"worker lost {recoveries + 1} times (last {r.worker_id})")
                s.execute(update(Job).where(*cond).values(
                    state="failed", error=why, finished_at=now, updated_at=now, log=Job.log + f"{stamp()} failed: {why}\n"))
                s.commit()
                continue
            res = s.execute(update(Job).where(*cond).values(
                state="queued", worker_id=None, updated_at=now, recoveries=Job.recoveries + 1,
                log=Job.log + f"{stamp()} re-queued: worker lost (no heartbeat for {age:.0f} s from {r.worker_id})\n"))
            s.commit()
            if res.rowcount == 1:
                requeued.append(r.id)
                try:
                    enqueue(r.id, r.kind, r.params)
                except Exception as exc:  # noqa: BLE001
                    log.error("reaper: could not re-queue job %s: %s", r.id, exc)
    clean_scratch()
    return requeued


def clean_scratch() -> list[Path]:
    """Remove the scratch folders (survey folders, checkpoint links, reports in the making) of jobs that
    are not running, and store temporaries older than the longest hard time limit (no writer lives that
    long). Run at worker start and after every reaper pass. Returns what was removed."""
    store = db.store()
    root = scratch_root(store.root)
    removed: list[Path] = []
    if root.is_dir():
        by_job: dict[int, list[Path]] = {}
        for p in root.iterdir():
            m = _SCRATCH.match(p.name)
            if m:
                by_job.setdefault(int(m.group(1)), []).append(p)
        if by_job:
            with db.session() as s:
                running = set(s.scalars(select(Job.id).where(Job.id.in_(list(by_job)), Job.state == "running")))
            for job_id, paths in by_job.items():
                if job_id not in running:
                    for p in paths:
                        remove_scratch(p) if p.is_dir() else p.unlink(missing_ok=True)
                        removed.append(p)
    horizon = time.time() - max(h for _, h in time_limits().values()) - 3600
    for p in store.tmp.iterdir() if store.tmp.is_dir() else ():
        try:
            if p.stat().st_mtime < horizon:
                remove_scratch(p) if p.is_dir() else p.unlink(missing_ok=True)
                removed.append(p)
        except FileNotFoundError:
            pass
    if removed:
        log.info("scratch: removed %d leftover(s) of finished or lost jobs", len(removed))
    return removed


_started = threading.Event()


def _loop(interval: float) -> None:
    while True:
        time.sleep(interval)
        try:
            ids = reap_stale_jobs()
            if ids:
                log.warning("reaper: re-queued stale jobs %s", ids)
        except Exception as exc:  # noqa: BLE001
            log.error("reaper: %s", exc)


def start_reaper() -> None:
    """Start the reaper thread once per worker process (REEFLIFT_REAPER=0 turns it off)."""
    if not get_settings().reaper or _started.is_set():
        return
    _started.set()
    interval = max(1.0, stale_seconds() / 3)
    threading.Thread(target=_loop, args=(interval,), name="reeflift-reaper", daemon=True).start()
