"""Writing a job's results: colonies, detection lifts and the evaluation report, in ONE transaction that
also marks the job succeeded.

The transaction first updates the job row fenced by the execution token (`worker_id`) -- on PostgreSQL
this also locks the row -- then deletes whatever an earlier execution of the same job wrote, inserts the
new rows and commits. A job that ran twice (redelivery) therefore ends with exactly one set of results,
and a cancelled or superseded execution writes nothing.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

from sqlalchemy import delete, insert, update
from sqlalchemy.orm import Session

from services.store.changes import recompute_tracks
from services.store.colony_rows import _num, _plain, colony_row  # noqa: F401 (re-exported)
from services.store.models import Colony, Detection, DetectionLift, EvaluationReport, Job, utcnow
from services.worker.db import store
from services.worker.materialize import job_scratch, remove_scratch
from services.worker.progress import OwnershipLost, stamp


@dataclass
class Report:
    method: str
    tau_values: list = field(default_factory=list)
    report: dict = field(default_factory=dict)
    map: float | None = None
    counts: dict = field(default_factory=dict)
    md_path: str | None = None
    png_paths: list = field(default_factory=list)


def mark_succeeded(session: Session, job_id: int, token: str, message: str) -> None:
    """The fence every result transaction opens with: the job becomes succeeded only while this execution
    (`token`) still owns it running and uncancelled (on PostgreSQL the row stays locked until commit).
    Raises OwnershipLost otherwise; the caller rolls back."""
    res = session.execute(
        update(Job).where(Job.id == job_id, Job.worker_id == token, Job.state == "running",
                          Job.cancel_requested.is_(False))
        .values(state="succeeded", progress=1.0, stage="done", finished_at=utcnow(), updated_at=utcnow(),
                error=None, traceback=None, log=Job.log + f"{stamp()} {message}\n"))
    if res.rowcount != 1:
        raise OwnershipLost(f"job {job_id}: not running under this execution any more")


def write_report(session: Session, job_id: int, survey_id: int, report: Report) -> None:
    """Replace the job's evaluation report row (inside the caller's transaction)."""
    session.execute(delete(EvaluationReport).where(EvaluationReport.job_id == job_id))
    session.add(EvaluationReport(job_id=job_id, survey_id=survey_id, method=report.method,
                                 tau_values=_plain(report.tau_values), report=_plain(report.report),
                                 map=_num(report.map), counts=_plain(report.counts),
                                 md_path=report.md_path, png_paths=list(report.png_paths)))


def finish_job(session: Session, job_id: int, token: str, *, survey_id: int, site_id: int,
               colonies: Sequence | None = None, method: str | None = None,
               lifts: Sequence[tuple[int, int | None]] | None = None,
               report: Report | None = None, detections: tuple[str, list[dict]] | None = None,
               message: str = "finished", settle: Callable[[Session], str | None] | None = None) -> dict:
    """Replace the job's results and mark it succeeded, atomically. Returns counts written.

    colonies: core Colony objects (None: leave the job's colonies alone). Writing colonies also recomputes
        the site's track ids (services/store/changes.py recompute_tracks) in the same transaction.
    lifts: (detection row id, index into `colonies` or None) per detection supporting a colony.
    settle(session) -> log line: run after the colonies are written, before the commit (pipeline jobs carry the
        replaced result's edits: services/worker/handlers/pipeline.py settle_edits).
    detections: (set_name, rows) to replace a detection set's rows (detect jobs); rows carry
        image_name, class_id, class_name, x0, y0, x1, y1, score.
    Raises OwnershipLost when the job is no longer this execution's (nothing written).
    """
    counts: dict = {}
    try:
        mark_succeeded(session, job_id, token, message)
        if colonies is not None:
            session.execute(delete(DetectionLift).where(DetectionLift.job_id == job_id))
            session.execute(delete(Colony).where(Colony.job_id == job_id))
            objs = [Colony(**colony_row(c, survey_id=survey_id, site_id=site_id, job_id=job_id,
                                        method=method or "unknown")) for c in colonies]
            session.add_all(objs)
            session.flush()
            counts["colonies"] = len(objs)
            if lifts:
                batch = []
                for det_id, ci in lifts:
                    batch.append({"detection_id": int(det_id), "job_id": job_id,
                                  "colony_id": objs[ci].id if ci is not None and 0 <= ci < len(objs) else None})
                for i in range(0, len(batch), 5000):
                    session.execute(insert(DetectionLift), batch[i:i + 5000])
                counts["lifts"] = len(batch)
            session.flush()
            recompute_tracks(session, site_id)  # a new result may be the survey's current one now
            if settle is not None:  # what becomes of the replaced result's reviewers' edits, in this transaction
                note = settle(session)
                if note:
                    session.execute(update(Job).where(Job.id == job_id).values(log=Job.log + f"{stamp()} {note}\n"))
        if report is not None:
            write_report(session, job_id, survey_id, report)
            counts["report"] = 1
        if detections is not None:
            set_name, rows = detections
            session.execute(delete(Detection).where(Detection.survey_id == survey_id, Detection.set_name == set_name))
            batch = [{"survey_id": survey_id, "set_name": set_name, **r} for r in rows]
            for i in range(0, len(batch), 5000):
                session.execute(insert(Detection), batch[i:i + 5000])
            counts["detections"] = len(batch)
        # "succeeded" is seen only once the job's scratch folder is gone (the state implies the clean-up)
        remove_scratch(job_scratch(store().root, job_id))
        session.commit()
    except BaseException:
        session.rollback()
        raise
    return counts
