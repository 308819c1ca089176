"""Each survey's *current* result as a query: its chosen job (`surveys.current_job_id`) or else its latest
succeeded colony-producing job. Shared by the API (listings, inventory, exports) and the worker (compare
jobs, track ids); services/api/current.py has the routes that show and choose it."""
from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.jobkinds import KINDS
from services.store.models import Colony, Job, Survey
from services.store.models import SurveyFile

# The job kinds that write colonies (the 2D->3D pipeline, and the Frustum PointNet pipeline).
RESULT_KINDS = tuple(name for name, kind in KINDS.items() if kind.result)


def reviewed_result(job_ids) -> list:
    """WHERE clauses for the *reviewed result* of result jobs `job_ids`: their colonies that no reviewer's edit
    retired (rejected, merged or split away; services/store/edits.py). Everything that counts colonies uses it."""
    ids = sorted({int(j) for j in job_ids if j is not None})
    if not ids:
        from sqlalchemy import false

        return [false()]
    return [Colony.job_id == ids[0] if len(ids) == 1 else Colony.job_id.in_(ids), Colony.retired_by_edit_id.is_(None)]


def latest_result_job():
    """A correlated scalar subquery: the id of `Survey`'s latest succeeded colony-producing job (NULL: none)."""
    return (select(func.max(Job.id))
            .where(Job.survey_id == Survey.id, Job.kind.in_(RESULT_KINDS), Job.state == "succeeded")
            .correlate(Survey).scalar_subquery())


def current_job_column():
    """The current result's job id as a column of a query over `Survey`."""
    return func.coalesce(Survey.current_job_id, latest_result_job())


def current_jobs(session: Session, survey_ids: list[int]) -> dict[int, int | None]:
    """survey id -> the job id of its current result (None: the survey has no result yet)."""
    if not survey_ids:
        return {}
    rows = session.execute(select(Survey.id, current_job_column()).where(Survey.id.in_(survey_ids)))
    return {sid: jid for sid, jid in rows}


def mesh_newer_than(session: Session, survey_id: int, job_id: int):
    """The survey's latest mesh upload when it was stored after result job `job_id` was created (the job's
    colonies then index the facets of a mesh the survey no longer has), else None."""
    import datetime as dt

    def utc(t):
        return t if t.tzinfo is not None else t.replace(tzinfo=dt.timezone.utc)

    mesh = session.scalar(select(SurveyFile).where(SurveyFile.survey_id == survey_id, SurveyFile.kind == "mesh")
                          .order_by(SurveyFile.id.desc()).limit(1))
    job = session.get(Job, job_id)
    if mesh is None or job is None or mesh.created_at is None or job.created_at is None:
        return None
    return mesh if utc(mesh.created_at) > utc(job.created_at) else None
