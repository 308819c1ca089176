"""Progress, messages, heartbeat and cooperative cancellation of one running job, all in the database.

`JobContext` is what a task hands to core stages: `ctx.stage("lift", 0.3, 0.8)` returns a
`progress(fraction, message=None)` callable for that stage (mapped into the job's overall fraction);
`ctx.should_cancel` reads `jobs.cancel_requested` at most every `cancel_interval` seconds.

Writes are throttled (`min_interval`, default 0.5 s -> at most 2 per second), the fraction never goes
down, and every write is fenced by the execution token in `jobs.worker_id`: if another execution took
the job over (or it was cancelled / finished), the write matches no row and the context reports
`lost`, which makes `should_cancel()` true so the stale execution stops.

A heartbeat thread bumps `jobs.updated_at` every `heartbeat` seconds while the job runs; a job whose
heartbeat is older than REEFLIFT_JOB_STALE_SECONDS is re-queued by the reaper (services.worker.reaper).
"""
from __future__ import annotations

import datetime as dt
import threading
import time
from typing import Callable

from sqlalchemy import case, func, select, update

from core.errors import Cancelled
from services.store.models import Job, utcnow
from services.worker import db


class JobCancelled(Cancelled):
    """Raised by `ctx.check()` / progress callbacks when the job's cancellation was requested."""


class OwnershipLost(Exception):
    """Another execution owns the job now (redelivery after this one was presumed dead)."""


def stamp() -> str:
    return dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


class JobContext:
    def __init__(self, job_id: int, token: str, *, min_interval: float = 0.5, cancel_interval: float = 0.5,
                 heartbeat: float = 10.0, start_progress: float = 0.0):
        self.job_id = job_id
        self.token = token
        self.min_interval = min_interval
        self.cancel_interval = cancel_interval
        self.heartbeat_interval = heartbeat
        self._lock = threading.RLock()
        self._fraction = float(start_progress)
        self._written_fraction = float(start_progress)
        self._stage: str | None = None
        self._stage_dirty = False
        self._pending_log: list[str] = []
        self._last_write = 0.0
        self._last_cancel_check = 0.0
        self.cancel_seen = False
        self.lost = False
        self.stage_times: dict[str, float] = {}
        self._stage_started = time.perf_counter()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifecycle ----------------------------------------------------------------------------------
    def start_heartbeat(self) -> None:
        if self.heartbeat_interval > 0 and self._thread is None:
            self._thread = threading.Thread(target=self._beat, name=f"job-{self.job_id}-heartbeat", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self._close_stage()

    def __enter__(self) -> "JobContext":
        self.start_heartbeat()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_interval):
            try:
                self.flush(force=True)
            except Exception:  # a database hiccup must not kill the job; the next beat retries
                pass

    # -- writing ------------------------------------------------------------------------------------
    def flush(self, force: bool = False) -> None:
        with self._lock:
            now = time.monotonic()
            if not force and now - self._last_write < self.min_interval:
                return
            values: dict = {"updated_at": utcnow()}
            if self._fraction > self._written_fraction:
                values["progress"] = self._fraction
            if self._stage_dirty:
                values["stage"] = self._stage
            if self._pending_log:
                values["log"] = Job.log + "".join(self._pending_log)
            with db.session() as s:
                res = s.execute(update(Job).where(Job.id == self.job_id, Job.worker_id == self.token,
                                                  Job.state == "running").values(**values))
                s.commit()
            self._last_write = now
            if res.rowcount == 0:
                self.lost = True
                return
            self._written_fraction = max(self._written_fraction, self._fraction)
            self._stage_dirty = False
            self._pending_log.clear()

    def log(self, message: str, flush: bool = False) -> None:
        with self._lock:
            self._pending_log.append(f"{stamp()} {message.rstrip()}\n")
        if flush:
            self.flush(force=True)

    def set_progress(self, fraction: float, message: str | None = None) -> None:
        with self._lock:
            f = min(1.0, max(0.0, float(fraction)))
            if f > self._fraction:
                self._fraction = f
            if message:
                self._last_message = message
        self.flush()

    @property
    def fraction(self) -> float:
        return self._fraction

    def _close_stage(self) -> None:
        if self._stage is not None and self._stage not in self.stage_times:
            self.stage_times[self._stage] = time.perf_counter() - self._stage_started

    def rename_stage(self, name: str) -> None:
        """Call the current stage `name` from now on (sub-stages a core function reports), fraction unchanged."""
        self._close_stage()
        with self._lock:
            self._stage = name
            self._stage_dirty = True
            self._stage_started = time.perf_counter()
            self._pending_log.append(f"{stamp()} stage {name}\n")

    def resume_at(self, fraction: float) -> None:
        """Continue a job another execution context advanced (fan-out chunks) from its stored fraction."""
        with self._lock:
            self._fraction = max(self._fraction, float(fraction))
            self._written_fraction = max(self._written_fraction, self._fraction)

    def stage(self, name: str, start: float, end: float, check_cancel: bool = True) -> Callable:
        """Enter stage `name` spanning [start, end] of the overall fraction; returns its progress callable."""
        self.rename_stage(name)
        self.set_progress(start)
        self.flush(force=True)
        if check_cancel:
            self.check()
        span = max(0.0, end - start)

        def progress(fraction: float, message: str | None = None) -> None:
            self.set_progress(start + span * min(1.0, max(0.0, float(fraction))), message)
            if check_cancel:
                self.check()

        return progress

    # -- cancellation -------------------------------------------------------------------------------
    def should_cancel(self) -> bool:
        if self.cancel_seen or self.lost:
            return True
        now = time.monotonic()
        if now - self._last_cancel_check < self.cancel_interval:
            return False
        self._last_cancel_check = now
        with db.session() as s:
            row = s.execute(select(Job.cancel_requested, Job.state, Job.worker_id).where(Job.id == self.job_id)).first()
        if row is None or row.worker_id != self.token or row.state != "running":
            self.lost = True
            return True
        if row.cancel_requested:
            self.cancel_seen = True
            return True
        return False

    def check(self) -> None:
        if self.should_cancel():
            if self.lost and not self.cancel_seen:
                raise OwnershipLost(f"job {self.job_id}: another execution owns it now")
            raise JobCancelled(f"job {self.job_id} cancelled")


def add_chunk_progress(job_id: int, token: str, step: float, cap: float, line: str) -> None:
    """A fan-out chunk's share of the job's progress, added in SQL (whatever order chunks finish in), up to
    `cap`, never down (a pipeline that detected first is past a lift fan-out's cap already), with its log line;
    fenced by token."""
    with db.session() as s:
        least = func.min if s.bind.dialect.name == "sqlite" else func.least
        s.execute(update(Job).where(Job.id == job_id, Job.worker_id == token, Job.state == "running").values(
            progress=case((Job.progress >= cap, Job.progress), else_=least(Job.progress + step, cap)),
            updated_at=utcnow(), log=Job.log + f"{stamp()} {line}\n"))
        s.commit()
