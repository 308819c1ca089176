"""Surveys: list, get, update, delete (archived instead when it has finished jobs), summary, files."""
from __future__ import annotations

import datetime as dt
import functools

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse
from sqlalchemy import bindparam, delete, select
from sqlalchemy.orm import Session

from core.units import units_name, unknown_scale_warning
from services.api.changes import compare_problems, earlier_survey
from services.api.deps import INT32_MAX, DbDep, ReadKey, SessionDep, StoreDep, SurveyId, WriteKey, load_survey, survey_row
from services.api.pages import Cursor, Limit, Order, Page, id_key
from services.api.requirements import all_missing, survey_contents
from services.api.schemas import SurveyDeleted, SurveyFileOut, SurveyOut, SurveySummary, SurveyUpdate
from services.store.changes import recompute_tracks
from services.store.files import LocalFileStore
from services.store.models import FILE_KINDS, Job, Site, Survey, SurveyFile

router = APIRouter(tags=["surveys"])
SURVEYS = Order("surveys", [id_key(Survey.id)])
FILES = Order("files", [id_key(SurveyFile.id)])


def collect_blobs(session: Session, survey_ids) -> set[str]:
    return set(session.scalars(select(SurveyFile.sha256).where(SurveyFile.survey_id.in_(survey_ids)).distinct()))


def gc_blobs(session: Session, store: LocalFileStore, shas: set[str]) -> None:
    """Remove blobs no survey file references any more (content shared with other surveys stays)."""
    if not shas:
        return
    session.commit()  # the checks below must see rows committed by others meanwhile (a fresh snapshot)
    with store.guard(collect=True):
        for sha in shas:
            if session.scalar(select(SurveyFile.id).where(SurveyFile.sha256 == sha).limit(1)) is None:
                store.delete(sha)
        session.commit()


@functools.cache
def _surveys_stmt(site: bool, date_from: bool, date_to: bool, include_archived: bool, cursor: bool):
    """The survey list's statement for one combination of its filters, built once (bind parameters: lab,
    site_id, date_from, date_to)."""
    q = select(Survey.__table__).join(Site, Site.id == Survey.site_id).where(Site.lab_id == bindparam("lab"))
    if site:
        q = q.where(Survey.site_id == bindparam("site_id"))
    if date_from:
        q = q.where(Survey.date >= bindparam("date_from"))
    if date_to:
        q = q.where(Survey.date <= bindparam("date_to"))
    if not include_archived:
        q = q.where(Survey.archived.is_(False))
    return SURVEYS.statement(q, cursor)


@router.get("/surveys", response_model=Page[SurveyOut], summary="List the lab's surveys (by id)")
async def list_surveys(db: DbDep, key: ReadKey,
                       site_id: int | None = Query(None, ge=1, le=INT32_MAX),
                       date_from: dt.date | None = None, date_to: dt.date | None = None,
                       include_archived: bool = False,
                       limit: Limit = 100, cursor: Cursor = None) -> Page[SurveyOut]:
    stmt = _surveys_stmt(site_id is not None, date_from is not None, date_to is not None, include_archived,
                         cursor is not None)
    params = {"lab": key.lab_id, "site_id": site_id, "date_from": date_from, "date_to": date_to}

    def run(conn) -> Page[SurveyOut]:
        rows, nxt = SURVEYS.page_built(conn, stmt, params, cursor, limit)
        return Page[SurveyOut](items=[SurveyOut.model_validate(r) for r in rows], next_cursor=nxt)

    return await db.core(run)


@router.get("/surveys/{survey_id}", response_model=SurveyOut, summary="Get a survey")
async def get_survey(survey_id: SurveyId, db: DbDep, key: ReadKey) -> SurveyOut:
    return await db.core(lambda conn: SurveyOut.model_validate(survey_row(conn, key, survey_id)))


@router.patch("/surveys/{survey_id}", response_model=SurveyOut, summary="Update a survey (also un-archives)")
def update_survey(survey_id: SurveyId, body: SurveyUpdate, session: SessionDep, key: WriteKey) -> Survey:
    survey = load_survey(session, key, survey_id)
    changes = body.model_dump(exclude_unset=True)
    for k, v in changes.items():
        if v is None and k in ("name", "date", "archived"):
            continue
        setattr(survey, k, v)
        if k == "metres_per_unit":  # null clears the scale (back to unknown, model units)
            survey.metres_per_unit_source = "user" if v is not None else None
    if changes.keys() & {"archived", "date"}:  # the survey leaves, rejoins or moves in the site's chain
        session.flush()
        recompute_tracks(session, survey.site_id)
    session.commit()
    return survey


@router.delete("/surveys/{survey_id}", response_model=SurveyDeleted, summary="Delete a survey",
               description="A survey with finished (succeeded or failed) jobs is archived, not destroyed. "
                           "Queued or running jobs answer 409: cancel them first.",
               responses={409: {"description": "the survey has queued or running jobs"}})
def delete_survey(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: WriteKey) -> SurveyDeleted:
    survey = load_survey(session, key, survey_id)
    states = set(session.scalars(select(Job.state).where(Job.survey_id == survey.id).distinct()))
    if states & {"queued", "running"}:
        raise HTTPException(409, detail="the survey has queued or running jobs; cancel them first")
    if states & {"succeeded", "failed"}:
        survey.archived = True
        session.flush()
        recompute_tracks(session, survey.site_id)
        session.commit()
        return SurveyDeleted(id=survey.id, deleted=False, archived=True)
    shas = collect_blobs(session, [survey.id])
    session.execute(delete(Survey).where(Survey.id == survey.id))
    session.commit()
    gc_blobs(session, store, shas)
    return SurveyDeleted(id=survey_id, deleted=True, archived=False)


@router.get("/surveys/{survey_id}/summary", response_model=SurveySummary,
            summary="What the survey has, what each job kind still needs, validation warnings")
def survey_summary(survey_id: SurveyId, session: SessionDep, key: ReadKey) -> SurveySummary:
    survey = load_survey(session, key, survey_id)
    c = survey_contents(session, survey.id)
    missing = all_missing(c)
    earlier = earlier_survey(session, survey)
    if earlier is None:
        missing["compare"].append(f"an earlier survey of site {survey.site_id} (none before {survey.date}) to "
                                  "compare with")
    else:
        missing["compare"] += [why for _, why in compare_problems(session, earlier, survey)[0]]
    warnings = list(c.warnings)
    if survey.metres_per_unit is None:
        warnings.append(unknown_scale_warning(f"survey {survey.id}"))
    return SurveySummary(
        survey_id=survey.id, present={k: c.counts.get(k, 0) for k in FILE_KINDS}, mesh_has_labels=c.mesh_has_labels,
        n_faces=c.n_faces, detection_sets=c.detection_sets, metres_per_unit=survey.metres_per_unit,
        metres_per_unit_source=survey.metres_per_unit_source, units=units_name(survey.metres_per_unit),
        missing=missing, ready={k: not v for k, v in missing.items()}, warnings=warnings,
        compare_from=earlier.id if earlier is not None else None)


@router.get("/surveys/{survey_id}/files", response_model=Page[SurveyFileOut],
            summary="The survey's uploaded files (in upload order)")
def list_files(survey_id: SurveyId, session: SessionDep, key: ReadKey,
               kind: str | None = Query(None, max_length=32),
               limit: Limit = 100, cursor: Cursor = None) -> Page[SurveyFileOut]:
    survey = load_survey(session, key, survey_id)
    q = select(SurveyFile).where(SurveyFile.survey_id == survey.id)
    if kind is not None:
        q = q.where(SurveyFile.kind == kind.replace("\x00", ""))
    rows, nxt = FILES.page(session, q, cursor, limit)
    return Page[SurveyFileOut](items=[SurveyFileOut.model_validate(r) for r in rows], next_cursor=nxt)


@router.get("/surveys/{survey_id}/files/{file_id}/content", summary="Download an uploaded file",
            response_class=FileResponse, responses={200: {"content": {"application/octet-stream": {}}}})
def file_content(survey_id: SurveyId, file_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey):
    survey = load_survey(session, key, survey_id)
    f = session.get(SurveyFile, file_id)
    if f is None or f.survey_id != survey.id or not store.exists(f.sha256):
        raise HTTPException(404, detail=f"file {file_id} not found")
    return FileResponse(store.local_path(f.sha256), filename=f.original_name.replace("/", "_"),
                        media_type="application/octet-stream")
