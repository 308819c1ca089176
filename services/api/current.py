"""Each survey's *current* result: the one job whose colonies the inventory, the colony listings, the survey
comparison and the exports count. By default the survey's latest succeeded colony-producing job; `PUT
/surveys/{id}/current {"job_id": N}` picks another of its succeeded jobs (`{"job_id": null}`: back to the
default). Every listing's `?job_id=` still asks for one job's colonies instead."""
from __future__ import annotations

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse
from sqlalchemy import false, func, select
from sqlalchemy.orm import Session

from services.api.deps import DbDep, ReadKey, SessionDep, StoreDep, SurveyId, WriteKey, load_survey
from services.api.survey_geometry import class_lookup, survey_geometry, survey_vocabulary
from services.api.schemas import CurrentResult, CurrentResultChoice
from services.store.carry import carry_edits
from services.store.changes import recompute_tracks
from services.store.edits import edits_on
from services.store.current import (RESULT_KINDS, current_job_column, current_jobs,  # noqa: F401 (re-exported)
                                    reviewed_result)
from services.store.models import Colony, Job, Survey

router = APIRouter(tags=["surveys"])


def result_conditions(session: Session, scope: list[tuple[int, int | None]], job_id: int | None) -> list:
    """WHERE clauses for the colonies of the surveys in `scope` ((survey id, current job id) per survey): the
    current results' colonies, or `job_id`'s when asked for (nothing when that job is not of a survey in scope).

    Only job ids, no survey ids: a job's colonies all belong to its survey, so the job ids select the surveys too.
    (Both predicates together look far more selective to PostgreSQL's planner than they are, and it leaves the
    (sort key, id) index walk for a bitmap scan and a sort: 2-10x slower per page.)"""
    if job_id is not None:
        owner = session.scalar(select(Job.survey_id).where(Job.id == job_id))
        return reviewed_result([job_id]) if owner in {sid for sid, _ in scope} else [false()]
    return reviewed_result(j for _, j in scope)


def _current(session: Session, survey: Survey, carried: dict | None = None) -> CurrentResult:
    job_id = current_jobs(session, [survey.id])[survey.id]
    n = 0
    if job_id is not None:
        n = int(session.scalar(select(func.count()).select_from(Colony).where(*reviewed_result([job_id]))))
    return CurrentResult(survey_id=survey.id, job_id=job_id, chosen=survey.current_job_id is not None, n_colonies=n,
                         edits=edits_on(session, job_id) if job_id is not None else 0,
                         edits_carried=carried["carried"] if carried else None,
                         edits_not_carried=carried["not_carried"] if carried else None)


@router.get("/surveys/{survey_id}/current", response_model=CurrentResult, summary="The survey's current result")
async def get_current(survey_id: SurveyId, db: DbDep, key: ReadKey) -> CurrentResult:
    return await db.run(lambda session: _current(session, load_survey(session, key, survey_id)))


@router.put("/surveys/{survey_id}/current", response_model=CurrentResult,
            summary="Choose the survey's current result (a succeeded pipeline job of the survey)",
            responses={409: {"description": "the job has not succeeded, or the current result has reviewers' edits "
                                             "and `carry_edits` is not given (`edits`: how many)"},
                       422: {"description": "the job is not a colony-producing job of this survey"}})
def put_current(survey_id: SurveyId, body: CurrentResultChoice, session: SessionDep, store: StoreDep, key: WriteKey
                ) -> CurrentResult:
    survey = load_survey(session, key, survey_id)
    if body.job_id is not None:
        job = session.get(Job, body.job_id)
        if job is None or job.survey_id != survey.id:
            raise HTTPException(422, detail=[{"loc": ["body", "job_id"], "type": "value_error",
                                              "msg": f"job {body.job_id} is not a job of survey {survey.id}"}])
        if job.kind not in RESULT_KINDS:
            raise HTTPException(422, detail=[{"loc": ["body", "job_id"], "type": "value_error",
                                              "msg": f"job {job.id} is a {job.kind} job; it found no colonies "
                                                     f"(expected one of {list(RESULT_KINDS)})"}])
        if job.state != "succeeded":
            raise HTTPException(409, detail=f"job {job.id} is {job.state}; only a succeeded job can be the result")
    old = current_jobs(session, [survey.id])[survey.id]
    survey.current_job_id = body.job_id
    session.flush()
    new = current_jobs(session, [survey.id])[survey.id]
    carried = None
    n = edits_on(session, old) if old is not None and old != new else 0
    if n and body.carry_edits is None:
        session.rollback()
        return JSONResponse({"detail": f"survey {survey.id}'s current result (job {old}) has {n} reviewers' edits: "
                                       "say `carry_edits: true` to re-apply them to the new result, or false to "
                                       "leave them with the old one (it stays selectable)", "edits": n},
                            status_code=409)
    if n and body.carry_edits:
        carried = carry_edits(session, survey_id=survey.id, from_job=old, to_job=new,
                              geometry=lambda: survey_geometry(session, store, survey.id),
                              class_id_of=class_lookup(survey_vocabulary(session, store, survey.id)),
                              metres_per_unit=survey.metres_per_unit)
    recompute_tracks(session, survey.site_id)  # the pairs compared with the old result no longer count
    session.commit()
    return _current(session, survey, carried)
