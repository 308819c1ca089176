"""Jobs: submit (202), get, list, cancel, retry. Jobs are rows; `jobs_dispatch.dispatch_job` is called after
the commit that creates or re-queues one."""
from __future__ import annotations

import functools

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import JSONResponse
from sqlalchemy import bindparam, select

from services.api import jobs_dispatch
from services.api.changes import check_compare
from services.api.deps import (INT32_MAX, DbDep, JobId, ReadKey, SessionDep, SurveyId, WriteKey, job_row, load_job,
                               load_survey)
from services.api.pages import Cursor, Limit, Order, id_key
from services.api.requirements import missing_for, survey_contents
from services.api.schemas import JobKind, JobOut, JobPage, JobState
from services.job_params import LiftParams, stored
from services.jobkinds import JobCreate
from services.store.current import RESULT_KINDS, current_jobs
from services.store.edits import edits_on
from services.store.models import Job, Site, Survey, SurveyFile, utcnow

router = APIRouter(tags=["jobs"])
JOBS = Order("jobs", [id_key(Job.id, desc=True)])

_CHECKPOINT_PARAM = {"detector": "detector_checkpoint", "checkpoint": "fpointnet_checkpoint"}


def _gap(field: str, msg: str, **extra) -> HTTPException:
    return HTTPException(422, detail=[{"loc": ["body", *field.split(".")], "msg": msg, "type": "value_error", **extra}])


def _check_file_ids(session, survey_id: int, params) -> None:
    """A checkpoint named by id must be that kind of file of this survey."""
    for param, kind in _CHECKPOINT_PARAM.items():
        ident = getattr(params, param, None)
        if ident is None:
            continue
        f = session.get(SurveyFile, ident)
        if f is None or f.survey_id != survey_id or f.kind != kind:
            raise _gap(f"params.{param}", f"survey {survey_id} has no {kind} file with id {ident}")


def _resolve_inputs(kind: str, params, contents, survey_id: int):
    """Fill the defaults that depend on the survey (the latest detection set) and refuse a job that
    cannot run. Returns the params to store."""
    if isinstance(params, LiftParams) and params.detections is None and params.detector is None:  # pipeline, evaluate
        if not contents.detection_sets:
            hint = (" (the survey has a detector checkpoint: pass its file id as `detector` to detect first)"
                    if contents.has("detector_checkpoint") else "")
            raise _gap("params.detections", f"survey {survey_id} has no detection set to lift; upload one or name "
                       f"a detector checkpoint (`detector`){hint}")
        params = params.model_copy(update={"detections": contents.detection_sets[-1]})  # the latest uploaded set
    if kind == "fpointnet" and params.detections is None:
        if not contents.detection_sets:
            raise _gap("params.detections", f"survey {survey_id} has no detection set for Frustum PointNet's proposals")
        params = params.model_copy(update={"detections": contents.detection_sets[-1]})
    detects = getattr(params, "runs_detector", False)
    if detects and not contents.has("detector_checkpoint"):
        raise _gap("params.detector", f"survey {survey_id} has no detector checkpoint")
    if detects and params.name is not None and params.name in contents.detection_sets:
        # job outputs never overwrite inputs (the upload route refuses a replacement the same way)
        raise HTTPException(409, detail=f"survey {survey_id} already has a detection set {params.name!r}; "
                                        "name the new set something else")
    return params, detects


def carry_choice(session, survey, body) -> dict | JSONResponse:
    """A result job replaces the current result: when that one has reviewers' edits the request must say what
    becomes of them (`carry_edits`), else 409 with how many would be left behind. Returns the job's columns."""
    if body.kind not in RESULT_KINDS:
        return {}
    old = current_jobs(session, [survey.id])[survey.id]
    n = edits_on(session, old) if old is not None else 0
    if n == 0:
        return {}
    choice = getattr(body, "carry_edits", None)
    if choice is None:
        return JSONResponse({"detail": f"survey {survey.id}'s current result (job {old}) has {n} reviewers' edits: "
                                       "say `carry_edits: true` to re-apply them to the new result, or false to "
                                       "leave them with the old one (it stays selectable)", "edits": n},
                            status_code=409)
    return {"carry_edits": bool(choice), "carry_from_job_id": old}


def _free_set_name(base: str, taken: list[str]) -> str:
    name, k = base, 1
    while name in taken:
        k += 1
        name = f"{base}-{k}"
    return name


@router.post("/surveys/{survey_id}/jobs", response_model=JobOut, status_code=202, summary="Submit a job",
             description="Checks the kind's typed params (unknown keys 422) and that the survey has what the job "
                         "needs (422 naming the gap), then queues the job.",
             responses={409: {"description": "the survey is archived, a detect job names an existing set, or the "
                                             "current result has reviewers' edits and `carry_edits` is not given"},
                        422: {"description": "bad params, or the survey lacks inputs the kind needs"}})
def submit_job(survey_id: SurveyId, body: JobCreate, session: SessionDep, key: WriteKey) -> Job:
    survey = load_survey(session, key, survey_id)
    if survey.archived:
        raise HTTPException(409, detail=f"survey {survey_id} is archived")
    kind, params = body.kind, body.params
    contents = survey_contents(session, survey.id)
    name = getattr(params, "detections", None)
    if name is not None and name not in contents.detection_sets:
        raise _gap("params.detections", f"the survey has no detection set {name!r}",
                   available=contents.detection_sets)
    gaps = missing_for(kind, contents, name, method=getattr(params, "method", None))
    if gaps:
        raise _gap("kind", f"survey {survey.id} lacks what a {kind} job needs: {', '.join(gaps)}", missing=gaps)
    if kind == "evaluate" and not contents.has("split") and not params.in_sample:
        raise _gap("params.in_sample", f"survey {survey.id} has no split: an evaluation would score the images "
                   "detectors trained on; upload split.json, or pass in_sample: true to score every image "
                   "(the report is then marked in-sample)")
    _check_file_ids(session, survey.id, params)
    if kind == "compare":
        params = check_compare(session, key, survey, params)
    params, detects = _resolve_inputs(kind, params, contents, survey.id)
    carry = carry_choice(session, survey, body)
    if isinstance(carry, JSONResponse):
        return carry
    job = Job(survey_id=survey.id, kind=kind, params=stored(params), state="queued", progress=0.0, log="", attempts=1,
              **carry)
    session.add(job)
    session.flush()
    if detects and params.name is None:
        job.params = stored(params.model_copy(update={
            "name": _free_set_name(f"job{job.id}-detector", contents.detection_sets)}))
    session.commit()
    jobs_dispatch.dispatch_job(job.id)
    return job


@router.get("/jobs/{job_id}", response_model=JobOut, summary="Job status")
async def get_job(job_id: JobId, db: DbDep, key: ReadKey) -> JobOut:
    return await db.core(lambda conn: JobOut.model_validate(job_row(conn, key, job_id)))


@functools.cache
def _jobs_stmt(survey: bool, state: bool, kind: bool, cursor: bool):
    """The job list's statement for one combination of its filters, built once (bind parameters: lab, survey_id,
    state, kind)."""
    q = (select(Job.__table__).join(Survey, Survey.id == Job.survey_id).join(Site, Site.id == Survey.site_id)
         .where(Site.lab_id == bindparam("lab")))
    if survey:
        q = q.where(Job.survey_id == bindparam("survey_id"))
    if state:
        q = q.where(Job.state == bindparam("state"))
    if kind:
        q = q.where(Job.kind == bindparam("kind"))
    return JOBS.statement(q, cursor)


@router.get("/jobs", response_model=JobPage, summary="List jobs (newest first)")
async def list_jobs(db: DbDep, key: ReadKey,
                    survey_id: int | None = Query(None, ge=1, le=INT32_MAX),
                    state: JobState | None = None, kind: JobKind | None = None,
                    limit: Limit = 100, cursor: Cursor = None) -> JobPage:
    stmt = _jobs_stmt(survey_id is not None, state is not None, kind is not None, cursor is not None)
    params = {"lab": key.lab_id, "survey_id": survey_id, "state": state, "kind": kind}

    def run(conn) -> JobPage:
        rows, nxt = JOBS.page_built(conn, stmt, params, cursor, limit)
        return JobPage(items=[JobOut.model_validate(r) for r in rows], next_cursor=nxt)

    return await db.core(run)


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, summary="Cancel a job",
             description="A queued job goes straight to `cancelled`; a running one gets `cancel_requested` "
                         "(the worker stops at its next checkpoint). Finished jobs answer 409.",
             responses={409: {"description": "the job has finished"}})
def cancel_job(job_id: JobId, session: SessionDep, key: WriteKey) -> Job:
    job = load_job(session, key, job_id)
    if job.state in ("succeeded", "failed", "cancelled"):
        raise HTTPException(409, detail=f"job {job_id} is {job.state}")
    job.cancel_requested = True
    if job.state == "queued":
        job.state = "cancelled"
        job.finished_at = utcnow()
    session.commit()
    return job


@router.post("/jobs/{job_id}/retry", response_model=JobOut, status_code=202, summary="Retry a failed or cancelled job",
             description="The same job row, a new attempt: `attempts` + 1, state `queued`, error cleared.",
             responses={409: {"description": "the job is not failed or cancelled"}})
def retry_job(job_id: JobId, session: SessionDep, key: WriteKey) -> Job:
    job = load_job(session, key, job_id)
    if job.state not in ("failed", "cancelled"):
        raise HTTPException(409, detail=f"only failed or cancelled jobs can be retried; job {job_id} is {job.state}")
    survey = session.get(Survey, job.survey_id)
    if survey is not None and survey.archived:
        raise HTTPException(409, detail=f"survey {survey.id} is archived")
    job.state = "queued"
    job.attempts = (job.attempts or 0) + 1
    job.recoveries = 0
    job.cancel_requested = False
    job.error = None
    job.traceback = None
    job.stage = None
    job.progress = 0.0
    job.started_at = None
    job.finished_at = None
    job.worker_id = None
    job.log = (job.log or "") + f"\n--- attempt {job.attempts} ---\n"
    session.commit()
    jobs_dispatch.dispatch_job(job.id)
    return job
