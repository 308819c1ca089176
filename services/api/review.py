"""The review queue (issue 28): the colonies of a survey's reviewed result, most doubtful first, with why each is
in doubt (core/review/confidence.py's `doubts`) and the review's progress."""
from __future__ import annotations

import base64
import json
import math
from typing import Literal

from fastapi import APIRouter, HTTPException, Query
from sqlalchemy import and_, func, or_, select

from services.api.colonies import colony_out
from services.api.current import current_jobs
from services.api.deps import ReadKey, SessionDep, SurveyId, load_survey
from services.api.edit_schemas import ReviewPage, ReviewProgress
from services.store.current import reviewed_result
from services.store.edits import review_progress
from services.store.models import Colony

router = APIRouter(tags=["review"])

# A colony with no confidence (a result stored before confidences were, or made by a reviewer) sorts after every
# scored one.
_NO_CONFIDENCE = 2.0


def _bad_cursor() -> HTTPException:
    return HTTPException(422, detail=[{"loc": ["query", "cursor"], "msg": "not a cursor from this API (or made for "
                                       "another order)", "type": "value_error"}])


def _encode(order: str, value: float, ident: int) -> str:
    return base64.urlsafe_b64encode(json.dumps([order, value, ident]).encode()).decode().rstrip("=")


def _decode(cursor: str, order: str) -> tuple[float, int]:
    try:
        o, v, i = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)))
        if o != order or not isinstance(i, int) or isinstance(v, bool) or not math.isfinite(float(v)):
            raise ValueError
        return float(v), i
    except Exception:
        raise _bad_cursor() from None


@router.get("/surveys/{survey_id}/review", response_model=ReviewPage,
            summary="The review queue: the survey's colonies to look at, most doubtful first",
            description="`order=confidence`: lowest confidence first (ties by id); `largest`: planar area, largest "
                        "first; `id`. `status=unreviewed` (default) leaves out colonies a reviewer confirmed or "
                        "edited. `min_area` is a planar area in the survey's units (m^2 when its scale is known).")
def review_queue(survey_id: SurveyId, session: SessionDep, key: ReadKey,
                 order: Literal["confidence", "largest", "id"] = "confidence",
                 status: Literal["unreviewed", "all"] = "unreviewed",
                 class_name: str | None = Query(None, max_length=200),
                 min_area: float | None = Query(None, ge=0, allow_inf_nan=False),
                 limit: int = Query(50, ge=1, le=500),
                 cursor: str | None = Query(None, max_length=200)) -> ReviewPage:
    survey = load_survey(session, key, survey_id)
    job_id = current_jobs(session, [survey.id])[survey.id]
    if job_id is None:
        return ReviewPage(items=[], next_cursor=None, progress=ReviewProgress(reviewed=0, total=0))
    mpu = survey.metres_per_unit
    q = select(Colony).where(*reviewed_result([job_id]))
    if status == "unreviewed":
        q = q.where(Colony.review_status == "unreviewed")
    if class_name is not None:
        q = q.where(Colony.class_name == class_name)
    if min_area is not None:
        q = q.where(Colony.planar_area >= (min_area / mpu**2 if mpu else min_area))
    if order == "confidence":
        col, desc = func.coalesce(Colony.confidence, _NO_CONFIDENCE), False
    elif order == "largest":
        col, desc = Colony.planar_area, True
    else:
        col, desc = Colony.id, False
    if cursor is not None:
        v, i = _decode(cursor, order)
        past = col < v if desc else col > v
        q = q.where(Colony.id > i if order == "id" else or_(past, and_(col == v, Colony.id > i)))
    q = q.order_by(col.desc() if desc else col.asc(), Colony.id.asc()).limit(limit + 1)
    rows = list(session.scalars(q))
    nxt = None
    if len(rows) > limit:
        rows = rows[:limit]
        last = rows[-1]
        value = {"confidence": last.confidence if last.confidence is not None else _NO_CONFIDENCE,
                 "largest": last.planar_area, "id": last.id}[order]
        nxt = _encode(order, value, last.id)
    return ReviewPage(items=[colony_out(r, mpu) for r in rows], next_cursor=nxt,
                      progress=ReviewProgress(**review_progress(session, job_id)))
