"""Reviewers' edits of a survey's current result (issue 28; the rules are services/store/edits.py's): make one
(`POST /surveys/{id}/edits`), list them (per survey, per colony), undo one. Write key to edit; read key 403;
another lab's survey, colony or edit 404."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, HTTPException
from fastapi import Path as PathParam
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session

from services.api.colonies import colony_fields
from services.api.deps import ColonyId, ReadKey, SessionDep, StoreDep, SurveyId, WriteKey, load_colony, load_survey
from services.api.edit_schemas import EditOut, EditPage, EditRequest
from services.api.pages import Cursor, Limit, Order, id_key
from services.api.survey_geometry import class_lookup, survey_geometry, survey_vocabulary
from services.store.changes import recompute_tracks
from services.store.current import current_jobs, mesh_newer_than
from services.store.edits import Conflict, FieldError, apply_edit, edits_page, public, undo_edit
from services.store.models import ColonyEdit, Lab, Survey

router = APIRouter(tags=["review"])
EditId = Annotated[int, PathParam(ge=1, le=2**31 - 1, description="Edit id")]
GEOMETRIC = ("merge", "split", "add", "reshape")
EDITS = Order("edits", [id_key(ColonyEdit.id, desc=True)])

def conflict(exc: Conflict) -> JSONResponse:
    return JSONResponse({"detail": exc.detail, **exc.extra}, status_code=409)


def field_error(exc: FieldError) -> HTTPException:
    return HTTPException(422, detail=[{"loc": exc.loc, "msg": exc.msg, "type": "value_error"}])


def edit_out(session: Session, edit: ColonyEdit, metres_per_unit: float | None) -> EditOut:
    lab = session.get(Lab, edit.lab_id)
    return EditOut(id=edit.id, kind=edit.kind, survey_id=edit.survey_id, job_id=edit.job_id, key_id=edit.key_id,
                   lab=lab.name if lab else None, created_at=edit.created_at, params=edit.params or {},
                   note=edit.note, before=[colony_fields(public(s), metres_per_unit) for s in edit.before],
                   after=[colony_fields(public(s), metres_per_unit) for s in edit.after], undone_at=edit.undone_at,
                   undone_by_key_id=edit.undone_by_key_id, carried_from_id=edit.carried_from_id)


@router.post("/surveys/{survey_id}/edits", response_model=EditOut, status_code=201,
             summary="Edit the survey's current result: confirm, reject, reclassify, merge, split, add, reshape",
             description="Each colony acted on is sent with the `version` the reviewer saw; a newer one answers 409 "
                         "with `newer_edit` (nothing is changed). Geometry is measured again by the pipeline's own "
                         "functions, in the survey's units. See docs/review.md.",
             responses={409: {"description": "a colony changed or was retired since (`newer_edit`), or the survey "
                                             "has no result / is archived"},
                        422: {"description": "a field is wrong (its `loc`)"}})
def post_edit(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: WriteKey,
              body: Annotated[EditRequest, Body()]):
    survey = load_survey(session, key, survey_id)
    if survey.archived:
        raise HTTPException(409, detail=f"survey {survey.id} is archived")
    job_id = current_jobs(session, [survey.id])[survey.id]
    if job_id is None:
        raise HTTPException(409, detail=f"survey {survey.id} has no result yet: run a pipeline job on it first")
    if body.kind in GEOMETRIC:
        mesh = mesh_newer_than(session, survey.id, job_id)
        if mesh is not None:
            raise HTTPException(409, detail=f"the mesh ({mesh.original_name}) was uploaded after job {job_id}, whose "
                                            "colonies index the facets of the mesh it ran on: rerun the pipeline")
    params = body.model_dump(mode="json", exclude={"note"}, exclude_none=True)
    mpu = survey.metres_per_unit
    try:
        edit = apply_edit(session, survey_id=survey.id, job_id=job_id, key_id=key.key_id, lab_id=key.lab_id,
                          kind=body.kind, params=params, note=body.note,
                          class_id_of=class_lookup(survey_vocabulary(session, store, survey.id)),
                          geometry=lambda: survey_geometry(session, store, survey.id), metres_per_unit=mpu)
        recompute_tracks(session, survey.site_id)  # a compare made before this edit no longer counts
        session.commit()
    except FieldError as e:
        session.rollback()
        raise field_error(e) from None
    except Conflict as e:
        session.rollback()
        return conflict(e)
    return edit_out(session, edit, mpu)


def _before(cursor: str | None) -> int | None:
    return None if cursor is None else EDITS.decode(cursor)[0]


def _page(session: Session, rows: list[ColonyEdit], next_before: int | None, mpu: float | None) -> EditPage:
    # edits_page (services/store/edits.py) cuts the page itself: it filters a colony's edits in Python
    return EditPage(items=[edit_out(session, e, mpu) for e in rows],
                    next_cursor=EDITS.encode(rows[-1]) if next_before is not None and rows else None)


@router.get("/surveys/{survey_id}/edits", response_model=EditPage, summary="The survey's edits, newest first")
def list_edits(survey_id: SurveyId, session: SessionDep, key: ReadKey, limit: Limit = 100,
               cursor: Cursor = None) -> EditPage:
    survey = load_survey(session, key, survey_id)
    rows, nxt = edits_page(session, survey.id, before_id=_before(cursor), limit=limit)
    return _page(session, rows, nxt, survey.metres_per_unit)


@router.get("/colonies/{colony_id}/history", response_model=EditPage,
            summary="The edits that acted on or made a colony, newest first")
def colony_history(colony_id: ColonyId, session: SessionDep, key: ReadKey, limit: Limit = 100,
                   cursor: Cursor = None) -> EditPage:
    colony = load_colony(session, key, colony_id)
    mpu = session.get(Survey, colony.survey_id).metres_per_unit
    rows, nxt = edits_page(session, colony.survey_id, colony_id=colony.id, before_id=_before(cursor), limit=limit)
    return _page(session, rows, nxt, mpu)


@router.post("/edits/{edit_id}/undo", response_model=EditOut, summary="Undo an edit",
             responses={409: {"description": "later edits depend on it (`dependants`), or it was undone already"}})
def undo(edit_id: EditId, session: SessionDep, key: WriteKey):
    edit = session.get(ColonyEdit, edit_id)
    if edit is None or edit.lab_id != key.lab_id:
        raise HTTPException(404, detail=f"edit {edit_id} not found")
    survey = load_survey(session, key, edit.survey_id)
    try:
        undo_edit(session, edit, key.key_id)
        recompute_tracks(session, survey.site_id)
        session.commit()
    except FieldError as e:
        session.rollback()
        raise field_error(e) from None
    except Conflict as e:
        session.rollback()
        return conflict(e)
    return edit_out(session, edit, survey.metres_per_unit)
