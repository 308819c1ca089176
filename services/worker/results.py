"""Writing a job's results: colonies, detection lifts and the evaluation report, in ONE transaction that
also marks the job succeeded.

The transaction first updates the job row fenced by the execution token (`worker_id`) -- on PostgreSQL
this also locks the row -- then deletes whatever an earlier execution of the same job wrote, inserts the
new rows and commits. A job that ran twice (redelivery) therefore ends with exactly one set of results,
and a cancelled or superseded execution writes nothing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from sqlalchemy import delete, insert, update
from sqlalchemy.orm import Session

from services.store.changes import recompute_tracks
from services.store.faces import encode_face_ids
from services.store.models import Colony, Detection, DetectionLift, EvaluationReport, Job, utcnow
from services.worker.db import store
from services.worker.materialize import job_scratch, remove_scratch
from services.worker.progress import OwnershipLost, stamp

# Colony column <- accepted measurement keys (first present wins).
_MEASURES = {
    "surface_area": ("surface_area", "area_3d", "surface"),
    "planar_area": ("planar_area", "area_2d", "planar"),
    "height": ("height",),
    "max_diameter": ("max_diameter", "diameter"),
    "perpendicular_width": ("perpendicular_width", "width"),
    "hemi_ellipsoid_volume": ("hemi_ellipsoid_volume", "hemiellipsoid_volume"),
    "convex_hull_volume": ("convex_hull_volume", "hull_volume"),
    "rugosity": ("rugosity",),
    "n_faces": ("n_faces",),
    "footprint": ("footprint", "footprint_ring"),
    "outline": ("outline",),
    "outline_area": ("outline_area",),
    "perimeter": ("perimeter",),
}
_NOT_NULL = {"surface_area", "planar_area", "height"}


@dataclass
class Report:
    method: str
    tau_values: list = field(default_factory=list)
    report: dict = field(default_factory=dict)
    map: float | None = None
    counts: dict = field(default_factory=dict)
    md_path: str | None = None
    png_paths: list = field(default_factory=list)


def _num(v: Any) -> float | None:
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def colony_row(c, *, survey_id: int, site_id: int, job_id: int, method: str) -> dict:
    """A core Colony -> column values of services.store.models.Colony."""
    box = np.asarray(c.box, dtype=np.float64).reshape(6)
    m = dict(getattr(c, "measurements", {}) or {})
    row: dict = {
        "survey_id": survey_id, "site_id": site_id, "job_id": job_id, "method": method,
        "class_id": int(c.class_id), "class_name": str(c.class_name)[:200], "score": _num(c.score) or 0.0,
        "xmin": float(box[0]), "ymin": float(box[1]), "zmin": float(box[2]),
        "xmax": float(box[3]), "ymax": float(box[4]), "zmax": float(box[5]),
        "cx": float((box[0] + box[3]) / 2), "cy": float((box[1] + box[4]) / 2), "cz": float((box[2] + box[5]) / 2),
        "n_views": int(len(np.unique(np.asarray(c.image_ids)))) if getattr(c, "image_ids", None) is not None else None,
        "face_ids": encode_face_ids(getattr(c, "face_ids", None)),
    }
    for col, keys in _MEASURES.items():
        val = next((m[k] for k in keys if k in m), None)
        if col in ("footprint", "outline"):
            row[col] = _plain(val) if val is not None else None
        elif col == "n_faces":
            if val is None and getattr(c, "face_ids", None) is not None:
                val = len(c.face_ids)
            row[col] = int(val) if val is not None else None
        else:
            v = _num(val)
            row[col] = (v if v is not None else 0.0) if col in _NOT_NULL else v
    if row["height"] == 0.0 and "height" not in m:
        row["height"] = float(box[5] - box[2])
    return row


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
               message: str = "finished") -> dict:
    """Replace the job's results and mark it succeeded, atomically. Returns counts written.

    colonies: core Colony objects (None: leave the job's colonies alone). Writing colonies also recomputes
        the site's track ids (services/store/changes.py recompute_tracks) in the same transaction.
    lifts: (detection row id, index into `colonies` or None) per detection supporting a colony.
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
