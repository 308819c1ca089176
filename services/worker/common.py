"""What several job handlers share: the survey folder, stored detection sets, checkpoints, results."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from sqlalchemy import delete, select

from core.errors import InputError
from services.store.models import Detection, Job, Survey, SurveyFile
from services.worker import db
from services.worker.materialize import load_materialized, materialize_survey
from services.worker.progress import JobContext
from services.worker.results import finish_job
from core.io.detections import check_stored_detections


def survey_site(job: Job) -> tuple[int, int]:
    """(survey id, site id) of the job; InputError when the survey is gone."""
    with db.session() as s:
        site_id = s.scalar(select(Survey.site_id).where(Survey.id == job.survey_id))
    if site_id is None:
        raise InputError("survey", str(job.survey_id), "the survey no longer exists")
    return job.survey_id, site_id


def materialize(ctx: JobContext, job: Job, scratch: Path, load: bool = True):
    """(Materialized folder, loaded core Survey or None) of the job's survey under `scratch`."""
    p = ctx.stage("materialize", ctx.fraction, ctx.fraction + 0.05)
    with db.session() as s:
        m = materialize_survey(s, db.store(), job.survey_id, scratch / "survey")
    ctx.log(f"survey folder: {len(m.images)} images")  # no server path in what users read
    if not load:
        return m, None
    survey = load_materialized(m)
    for w in survey.warnings[:20]:
        ctx.log(f"warning: {w}")
    p(1.0)
    return m, survey


def load_detection_set(survey_id: int, set_name: str, survey):
    """(Detections2D, detection row ids (N,), 0) of a stored detection set, checked against the loaded survey
    like a file (core.io.detections.check_stored_detections): an image or class the survey lacks, a box outside
    its image, or a set that leaves nothing to lift fails the job with an InputError naming the set, instead of
    rows being dropped and the job "succeeding" with fewer colonies.

    Rows are read in a canonical order (image name, score descending, box, class) so that the set, not the
    order in which its rows were written (fan-out chunks finish in any order), decides the result."""
    with db.session() as s:
        rows = s.execute(select(Detection.id, Detection.image_name, Detection.class_id, Detection.x0, Detection.y0,
                                Detection.x1, Detection.y1, Detection.score)
                         .where(Detection.survey_id == survey_id, Detection.set_name == set_name)
                         .order_by(Detection.image_name, Detection.score.desc(), Detection.x0, Detection.y0,
                                   Detection.x1, Detection.y1, Detection.class_id, Detection.id)).all()
    dets = check_stored_detections([r.image_name for r in rows], [r.class_id for r in rows],
                                   np.array([(r.x0, r.y0, r.x1, r.y1) for r in rows], dtype=np.float64).reshape(-1, 4),
                                   np.array([r.score for r in rows], dtype=np.float64), survey,
                                   f"detection set {set_name!r}")
    return dets, np.array([r.id for r in rows], dtype=np.int64), 0


def pipeline_progress(ctx: JobContext, start: float, end: float):
    """progress(fraction, stage) for core.pipeline: its stage names become the job's stage."""
    sub = ctx.stage("lift", start, end)
    state = {"stage": "lift"}

    def progress(fraction: float, message: str | None = None) -> None:
        name = (message or "").split(" ")[0] if message else None
        # "done" ends core's lifting only: the job goes on (evaluate, store), so it is no stage name of the job
        if name and name != state["stage"] and name.isidentifier() and len(name) < 40 and name != "done":
            state["stage"] = name
            ctx.rename_stage(name)
        sub(fraction, message)

    return progress


def lifts(colonies, det_ids: np.ndarray) -> list[tuple[int, int]]:
    """(detection row id, colony index) for every detection that supports a colony."""
    out = []
    for ci, c in enumerate(colonies):
        for di in np.asarray(c.detection_indices, dtype=np.int64):
            if 0 <= di < len(det_ids):
                out.append((int(det_ids[di]), ci))
    return out


def checkpoint_file(job: Job, kind: str, param: str, ident) -> SurveyFile:
    """The survey's `kind` file with id `ident` (None: the latest one); `param` names it in errors."""
    with db.session() as s:
        q = select(SurveyFile).where(SurveyFile.survey_id == job.survey_id, SurveyFile.kind == kind)
        if ident is not None:
            try:
                q = q.where(SurveyFile.id == int(ident))
            except (TypeError, ValueError):
                raise InputError("params", param, f"not a file id: {ident!r}") from None
        f = s.scalars(q.order_by(SurveyFile.id.desc()).limit(1)).first()
    if f is None:
        raise InputError("params", param, f"the survey has no {kind} file" + (f" with id {ident}" if ident else ""))
    return f


def store_checkpoint(ctx: JobContext, job: Job, path: Path, kind: str) -> None:
    """Store a trained checkpoint as the survey's `kind` file and finish the job."""
    ctx.check()
    store = db.store()
    survey_id, site_id = survey_site(job)
    with store.guard(), db.session() as s:  # the blob stays until the row naming it is committed
        sha, size = store.put_file(path, path.name)
        s.execute(delete(SurveyFile).where(SurveyFile.survey_id == job.survey_id, SurveyFile.kind == kind))
        s.add(SurveyFile(survey_id=job.survey_id, kind=kind, name=kind, original_name=f"job{job.id}-{path.name}",
                         sha256=sha, size=size, warnings=[], meta={"job_id": job.id}))
        finish_job(s, job.id, ctx.token, survey_id=survey_id, site_id=site_id,
                   message=f"finished: {kind} stored ({size} bytes)")
