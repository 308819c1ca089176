"""Colony inventory: filtered, sorted, keyset-paginated listing across sites and surveys; one colony with its
supporting detections; per-site inventory and the comparison of two surveys of a site."""
from __future__ import annotations

import datetime as dt
import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Literal

from fastapi import APIRouter, Depends, HTTPException, Query
from sqlalchemy import Select, false, func, select

from services.api.changes import inventory_steps
from services.api.current import current_job_column, current_jobs, result_conditions, reviewed_result
from services.api.deps import INT32_MAX, ColonyId, ReadKey, SessionDep, SiteId, load_colony, load_site, load_survey
from services.api.pages import Cursor, Key, Limit, Order, id_key
from services.api.schemas import (
    ClassChange,
    ClassTotals,
    ColonyDetail,
    ColonyOut,
    ColonyPage,
    Method,
    SiteInventory,
    SupportingDetection,
    SurveyComparison,
    SurveyInventory,
)
from core.units import scale_fields, scale_value, units_name, unknown_scale_warning
from services.store.models import Colony, Detection, DetectionLift, Job, Site, Survey

router = APIRouter(tags=["colonies"])

SortKey = Literal["id", "score", "planar_area", "surface_area", "height"]
SORT_COLUMNS = {"id": Colony.id, "score": Colony.score, "planar_area": Colony.planar_area,
                "surface_area": Colony.surface_area, "height": Colony.height}


def field_error(loc: list, msg: str) -> HTTPException:
    return HTTPException(422, detail=[{"loc": loc, "msg": msg, "type": "value_error"}])


def _no_nul(value: str | None, name: str) -> str | None:
    if value is not None and "\x00" in value:
        raise field_error(["query", name], "NUL characters are not allowed")
    return value


@dataclass
class ColonyFilters:
    site_id: int | None = None
    survey_id: int | None = None
    job_id: int | None = None
    method: str | None = None
    date_from: dt.date | None = None
    date_to: dt.date | None = None
    class_name: list[str] | None = None
    min_score: float | None = None
    max_score: float | None = None
    min_planar_area: float | None = None
    max_planar_area: float | None = None
    min_surface_area: float | None = None
    max_surface_area: float | None = None
    min_height: float | None = None
    max_height: float | None = None
    bbox: tuple[float, float, float, float] | None = None
    include_archived: bool = False


def _fq(description: str):
    return Query(None, allow_inf_nan=False, description=description)


def colony_filters(
    site_id: int | None = Query(None, ge=1, le=INT32_MAX, description="only this site"),
    survey_id: int | None = Query(None, ge=1, le=INT32_MAX, description="only this survey"),
    job_id: int | None = Query(None, ge=1, le=INT32_MAX, description="only colonies this job produced (default: "
                               "each survey's current result)"),
    method: Method | None = Query(None, description="only colonies of this method"),
    date_from: dt.date | None = Query(None, description="surveys on or after this date"),
    date_to: dt.date | None = Query(None, description="surveys on or before this date"),
    class_name: list[str] | None = Query(None, max_length=200, description="class name (repeat for several)"),
    min_score: float | None = _fq("score >= this"),
    max_score: float | None = _fq("score <= this"),
    min_planar_area: float | None = _fq("planar area >= this (site units^2)"),
    max_planar_area: float | None = _fq("planar area <= this"),
    min_surface_area: float | None = _fq("surface area >= this"),
    max_surface_area: float | None = _fq("surface area <= this"),
    min_height: float | None = _fq("height >= this"),
    max_height: float | None = _fq("height <= this"),
    bbox: str | None = Query(None, max_length=200, description="world box `xmin,ymin,xmax,ymax`: colonies whose "
                             "world box overlaps it (top-down)", examples=["0,0,10,10"]),
    include_archived: bool = Query(False, description="include colonies of archived surveys"),
) -> ColonyFilters:
    box = None
    if bbox is not None:
        try:
            parts = [float(p) for p in bbox.split(",")]
        except ValueError:
            raise field_error(["query", "bbox"], "expected four numbers xmin,ymin,xmax,ymax") from None
        if len(parts) != 4 or not all(math.isfinite(p) for p in parts):
            raise field_error(["query", "bbox"], "expected four finite numbers xmin,ymin,xmax,ymax")
        if parts[0] > parts[2] or parts[1] > parts[3]:
            raise field_error(["query", "bbox"], "xmin > xmax or ymin > ymax")
        box = tuple(parts)
    if class_name:
        for c in class_name:
            _no_nul(c, "class_name")
    return ColonyFilters(site_id, survey_id, job_id, method, date_from, date_to, class_name or None, min_score,
                         max_score, min_planar_area, max_planar_area, min_surface_area, max_surface_area,
                         min_height, max_height, box, include_archived)


Filters = Depends(colony_filters)


def colony_conditions(f: ColonyFilters, lab_id: int, session) -> list:
    """WHERE clauses for the filters. The lab/site/date/archive filters are resolved to the surveys in scope and
    their current results' job ids first (a small query), so the planner sees literal job ids and can walk the
    (sort key, id) indexes. Only the current result's colonies of each survey count unless `job_id` asks."""
    surveys = (select(Survey.id, current_job_column()).join(Site, Site.id == Survey.site_id)
               .where(Site.lab_id == lab_id))
    if f.site_id is not None:
        surveys = surveys.where(Survey.site_id == f.site_id)
    if f.survey_id is not None:
        surveys = surveys.where(Survey.id == f.survey_id)
    if f.date_from is not None:
        surveys = surveys.where(Survey.date >= f.date_from)
    if f.date_to is not None:
        surveys = surveys.where(Survey.date <= f.date_to)
    if not f.include_archived:
        surveys = surveys.where(Survey.archived.is_(False))
    scope = [tuple(r) for r in session.execute(surveys)]
    if not scope:
        return [false()]
    conds = result_conditions(session, scope, f.job_id)  # selects the surveys too
    if f.method is not None:
        conds.append(Colony.method == f.method)
    if f.class_name:
        conds.append(Colony.class_name == f.class_name[0] if len(f.class_name) == 1 else Colony.class_name.in_(f.class_name))
    for lo, hi, col in ((f.min_score, f.max_score, Colony.score),
                        (f.min_planar_area, f.max_planar_area, Colony.planar_area),
                        (f.min_surface_area, f.max_surface_area, Colony.surface_area),
                        (f.min_height, f.max_height, Colony.height)):
        if lo is not None:
            conds.append(col >= lo)
        if hi is not None:
            conds.append(col <= hi)
    if f.bbox is not None:
        x0, y0, x1, y1 = f.bbox
        conds += [Colony.xmax >= x0, Colony.xmin <= x1, Colony.ymax >= y0, Colony.ymin <= y1]
    return conds


def filtered_colonies(f: ColonyFilters, lab_id: int, session) -> Select:
    return select(Colony).where(*colony_conditions(f, lab_id, session))


# ------------------------------------------------------------------------------------------ units
def survey_scales(session, survey_ids) -> dict[int, float | None]:
    """survey id -> its current metres_per_unit (None = unknown)."""
    ids = sorted(set(int(i) for i in survey_ids))
    out: dict[int, float | None] = {}
    for i in range(0, len(ids), 500):
        out.update(session.execute(select(Survey.id, Survey.metres_per_unit)
                                   .where(Survey.id.in_(ids[i:i + 500]))).all())
    return out


def colony_fields(row: Colony, metres_per_unit: float | None) -> dict:
    """A stored colony (mesh units) as output fields in its survey's current units (core/units.py)."""
    out = scale_fields(ColonyOut.model_validate(row).model_dump(exclude={"units", "metres_per_unit"}), metres_per_unit)
    out["metres_per_unit"] = metres_per_unit
    return out


def colony_out(row: Colony, metres_per_unit: float | None) -> ColonyOut:
    return ColonyOut(**colony_fields(row, metres_per_unit))


def colony_order(sort: str, order: str) -> Order:
    desc = order == "desc"
    by = [] if sort == "id" else [Key(SORT_COLUMNS[sort], lambda r: getattr(r, sort), desc)]
    return Order(f"colonies?sort={sort}&order={order}", [*by, id_key(Colony.id, desc)])


@router.get("/colonies", response_model=ColonyPage, summary="List colonies across the lab's sites and surveys",
            description="Keyset pagination: pass `next_cursor` back as `cursor` (with the same sort and order) "
                        "until it is null. Pages stay consistent while colonies are added.")
def list_colonies(session: SessionDep, key: ReadKey, f: ColonyFilters = Filters,
                  sort: SortKey = Query("id", description="sort key"),
                  order: Literal["asc", "desc"] = Query("asc"),
                  limit: Limit = 100, cursor: Cursor = None) -> ColonyPage:
    rows, nxt = colony_order(sort, order).page(session, filtered_colonies(f, key.lab_id, session), cursor, limit)
    scales = survey_scales(session, {r.survey_id for r in rows})
    return ColonyPage(items=[colony_out(r, scales.get(r.survey_id)) for r in rows], next_cursor=nxt)


@router.get("/colonies/{colony_id}", response_model=ColonyDetail,
            summary="One colony, with its supporting detections and image-crop coordinates")
def get_colony(colony_id: ColonyId, session: SessionDep, key: ReadKey) -> ColonyDetail:
    colony = load_colony(session, key, colony_id)
    mpu = survey_scales(session, [colony.survey_id]).get(colony.survey_id)
    rows = session.execute(
        select(Detection, DetectionLift).join(DetectionLift, DetectionLift.detection_id == Detection.id)
        .where(DetectionLift.colony_id == colony.id).order_by(Detection.score.desc(), Detection.id)
    ).all()
    dets = [SupportingDetection(
        detection_id=d.id, set_name=d.set_name, image_name=d.image_name, class_id=d.class_id, class_name=d.class_name,
        score=d.score, bbox=[d.x0, d.y0, d.x1, d.y1],
        crop=[max(0, math.floor(d.x0)), max(0, math.floor(d.y0)), max(0, math.ceil(d.x1)), max(0, math.ceil(d.y1))],
        lift_job_id=lift.job_id)
        for d, lift in rows]
    return ColonyDetail(**colony_fields(colony, mpu), detections=dets)


# ------------------------------------------------------------------------------------- inventory
def _class_totals(session, survey_ids: list[int], method: str | None, job_ids: dict[int, int | None]):
    """Per survey, per class: (count, planar area, surface area) of the colonies of `job_ids[survey]` (a survey
    whose job is None counts nothing)."""
    jobs = sorted({j for j in job_ids.values() if j is not None})
    if not jobs:
        return {}
    q = (select(Colony.survey_id, Colony.class_name, func.count(), func.coalesce(func.sum(Colony.planar_area), 0.0),
                func.coalesce(func.sum(Colony.surface_area), 0.0))
         .where(Colony.survey_id.in_(survey_ids), *reviewed_result(jobs)).group_by(Colony.survey_id, Colony.class_name))
    if method is not None:
        q = q.where(Colony.method == method)
    out: dict[int, dict[str, tuple[int, float, float]]] = defaultdict(dict)
    for sid, cname, n, pa, sa in session.execute(q):
        out[sid][cname] = (int(n), float(pa), float(sa))
    return out


@router.get("/sites/{site_id}/inventory", response_model=SiteInventory,
            summary="Per-site inventory: colony counts and total planar/surface area per class per survey",
            description="Counts the colonies of each survey's current result (`GET /surveys/{id}/current`); "
                        "`job_id` counts that job's colonies instead (for its survey; the others count nothing).")
def site_inventory(site_id: SiteId, session: SessionDep, key: ReadKey, method: Method | None = None,
                   job_id: int | None = Query(None, ge=1, le=INT32_MAX, description="count this job's colonies"),
                   include_archived: bool = False) -> SiteInventory:
    site = load_site(session, key, site_id)
    q = select(Survey).where(Survey.site_id == site.id)
    if not include_archived:
        q = q.where(Survey.archived.is_(False))
    surveys = list(session.scalars(q.order_by(Survey.date, Survey.id)))
    ids = [s.id for s in surveys]
    jobs = current_jobs(session, ids) if job_id is None else {sid: job_id for sid in ids}
    totals = _class_totals(session, ids, method, jobs) if surveys else {}
    items = []
    for s in surveys:
        cls = _scaled_totals(totals.get(s.id, {}), s.metres_per_unit)
        classes = [ClassTotals(class_name=c, count=n, planar_area=pa, surface_area=sa)
                   for c, (n, pa, sa) in sorted(cls.items())]
        items.append(SurveyInventory(survey_id=s.id, name=s.name, date=s.date, archived=s.archived,
                                     count=sum(c.count for c in classes),
                                     planar_area=sum(c.planar_area for c in classes),
                                     surface_area=sum(c.surface_area for c in classes),
                                     units=units_name(s.metres_per_unit), classes=classes))
    return SiteInventory(site_id=site.id, surveys=items, changes=inventory_steps(session, items, jobs, method))


def _scaled_totals(cls: dict[str, tuple[int, float, float]], metres_per_unit: float | None):
    """Per-class (count, planar area, surface area) sums in the survey's output units."""
    return {c: (n, scale_value("planar_area", pa, metres_per_unit), scale_value("surface_area", sa, metres_per_unit))
            for c, (n, pa, sa) in cls.items()}


def _change(name: str, a: tuple[int, float, float], b: tuple[int, float, float], years: float) -> ClassChange:
    d_pa = b[1] - a[1]
    return ClassChange(class_name=name, count_a=a[0], count_b=b[0], count_change=b[0] - a[0],
                       planar_area_a=a[1], planar_area_b=b[1], planar_area_change=d_pa,
                       planar_area_change_pct=(100.0 * d_pa / a[1]) if a[1] > 0 else None,
                       surface_area_a=a[2], surface_area_b=b[2], surface_area_change=b[2] - a[2],
                       planar_area_change_per_year=(d_pa / years) if years > 0 else None)


@router.get("/sites/{site_id}/compare", response_model=SurveyComparison,
            summary="Compare two surveys of one site: counts and areas per class, and their change (b - a)")
def compare_surveys(site_id: SiteId, session: SessionDep, key: ReadKey,
                    survey_a: int = Query(..., ge=1, le=INT32_MAX, description="the earlier survey"),
                    survey_b: int = Query(..., ge=1, le=INT32_MAX, description="the later survey"),
                    method: Method | None = None,
                    job_a: int | None = Query(None, ge=1, le=INT32_MAX,
                                              description="a job of survey_a (default: its current result)"),
                    job_b: int | None = Query(None, ge=1, le=INT32_MAX,
                                              description="a job of survey_b (default: its current result)"),
                    ) -> SurveyComparison:
    site = load_site(session, key, site_id)
    sa, sb = load_survey(session, key, survey_a), load_survey(session, key, survey_b)
    for name, s in (("survey_a", sa), ("survey_b", sb)):
        if s.site_id != site.id:
            raise field_error(["query", name], f"survey {s.id} is not a survey of site {site.id}")
    current = current_jobs(session, [sa.id, sb.id])
    sides = []  # a survey may be compared with itself: two jobs (methods) of one survey
    for name, s, job_id in (("job_a", sa, job_a), ("job_b", sb, job_b)):
        if job_id is not None and session.scalar(select(Job.id).where(Job.id == job_id, Job.survey_id == s.id)) is None:
            raise field_error(["query", name], f"job {job_id} is not a job of survey {s.id}")
        job = job_id if job_id is not None else current[s.id]
        sides.append(_class_totals(session, [s.id], method, {s.id: job}).get(s.id, {}))
    # Metres only when both scales are known; otherwise both in model units, which compare only when
    # the two surveys share one frame and scale (said in `warnings`).
    both = sa.metres_per_unit is not None and sb.metres_per_unit is not None
    ta = _scaled_totals(sides[0], sa.metres_per_unit if both else None)
    tb = _scaled_totals(sides[1], sb.metres_per_unit if both else None)
    warnings = [] if both else [unknown_scale_warning(f"survey {s.id}") for s in (sa, sb) if s.metres_per_unit is None]
    if not both and (sa.metres_per_unit is not None or sb.metres_per_unit is not None):
        warnings.append("one survey has a scale and the other not: both are compared in model units")
    years = (sb.date - sa.date).days / 365.25
    zero = (0, 0.0, 0.0)
    classes = [_change(c, ta.get(c, zero), tb.get(c, zero), years) for c in sorted(set(ta) | set(tb))]
    tot = lambda t: (sum(v[0] for v in t.values()), sum(v[1] for v in t.values()), sum(v[2] for v in t.values()))  # noqa: E731
    return SurveyComparison(site_id=site.id, survey_a=sa.id, survey_b=sb.id, date_a=sa.date, date_b=sb.date,
                            years=years, units="m" if both else "model", warnings=warnings, classes=classes,
                            total=_change("all", tot(ta), tot(tb), years))
