"""The review queue (issue 28): the colonies of a survey's reviewed result, most doubtful first, with why each is
in doubt (core/review/confidence.py's `doubts`) and the review's progress."""
from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Query
from sqlalchemy import func, select

from services.api.colonies import colony_out
from services.api.current import current_jobs
from services.api.deps import ReadKey, SessionDep, SurveyId, load_survey
from services.api.edit_schemas import ReviewPage, ReviewProgress
from services.api.pages import Cursor, Key, Limit, Order, id_key
from services.store.current import reviewed_result
from services.store.edits import review_progress
from services.store.models import Colony

router = APIRouter(tags=["review"])

# A colony with no confidence (a result stored before confidences were, or made by a reviewer) sorts after every
# scored one.
_NO_CONFIDENCE = 2.0


def _order(order: str) -> Order:
    if order == "confidence":
        by = Key(func.coalesce(Colony.confidence, _NO_CONFIDENCE),
                 lambda r: r.confidence if r.confidence is not None else _NO_CONFIDENCE)
    elif order == "largest":
        by = Key(Colony.planar_area, lambda r: r.planar_area, desc=True)
    else:
        return Order("review?order=id", [id_key(Colony.id)])
    return Order(f"review?order={order}", [by, id_key(Colony.id)])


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
                 limit: Limit = 100, cursor: Cursor = None) -> ReviewPage:
    survey = load_survey(session, key, survey_id)
    by = _order(order)
    if cursor is not None:
        by.decode(cursor)  # a bad cursor is the caller's mistake even when there is nothing to page through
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
    rows, nxt = by.page(session, q, cursor, limit)
    return ReviewPage(items=[colony_out(r, mpu) for r in rows], next_cursor=nxt,
                      progress=ReviewProgress(**review_progress(session, job_id)))
