"""A job's result in a person's terms, for the web page's result page (`#/results/ID`): what the survey holds by
class (counts and areas in the survey's current units), how many views each colony rests on, the scale, and the
warnings a lab should check (same-class colonies that overlap, colonies seen in one image only). Every survey has
this, with or without annotations; the scoring (GET /reports/{job_id}) only where there is something to score."""
from __future__ import annotations

import datetime as dt
from collections import Counter, defaultdict
from typing import Literal

import numpy as np
from fastapi import APIRouter
from pydantic import BaseModel, Field
from sqlalchemy import select

from core.lifting.merge import same_class_overlaps
from core.units import scale_sentence, scale_value, units_name
from services.api.deps import JobId, ReadKey, SessionDep, load_job
from services.job_params import DEFAULT_TAU
from services.store.current import current_jobs
from services.store.models import Colony, EvaluationReport, Site, Survey

router = APIRouter(tags=["results"])

FEW_VIEWS = 2  # a colony seen in fewer images rests on one detection: its class and extent are unconfirmed
OVERLAP = 0.5  # same-class boxes overlapping by half the smaller one: one colony split, or two fused
LISTED = 50  # at most this many colonies in each warning's list (the counts are complete)


class ClassResult(BaseModel):
    class_name: str
    count: int
    planar_area: float = Field(description="total planar area (`units`^2)")
    surface_area: float = Field(description="total 3D surface area (`units`^2)")
    median_views: float | None = Field(description="median number of images a colony of the class was detected in")


class FewViews(BaseModel):
    id: int
    class_name: str
    n_views: int


class Overlap(BaseModel):
    a: int
    b: int
    class_name: str
    overlap: float = Field(description="intersection of the two boxes over the smaller one's volume (0-1)")


class JobResult(BaseModel):
    job_id: int
    kind: str
    state: str
    finished_at: dt.datetime | None
    method: str | None
    detections: str | None = Field(description="the detection set the job lifted")
    tau_merge: float | None = Field(description="the merge threshold used (null: the method has none, consensus)")
    survey_id: int
    survey_name: str
    survey_date: dt.date
    site_id: int
    site_name: str
    current: bool = Field(description="this job's colonies are the survey's current result (the inventory's)")
    units: Literal["m", "model"]
    metres_per_unit: float | None
    scale: str = Field(description="the scale and where it came from, in one sentence")
    n_colonies: int
    planar_area: float = Field(description="total planar area (`units`^2)")
    surface_area: float = Field(description="total 3D surface area (`units`^2)")
    classes: list[ClassResult]
    views: dict[str, int] = Field(description="number of colonies by the number of images they were detected in")
    few_views: list[FewViews] = Field(description=f"colonies seen in fewer than {FEW_VIEWS} images (first {LISTED})")
    n_few_views: int
    overlaps: list[Overlap] = Field(description=f"same-class colonies whose boxes overlap by >= {OVERLAP} of the "
                                                f"smaller one (first {LISTED})")
    n_overlaps: int
    has_report: bool = Field(description="the job was scored: GET /reports/{job_id}")
    warnings: list[str]


def _result(session, key, job_id: int) -> JobResult:
    job = load_job(session, key, job_id)
    survey = session.get(Survey, job.survey_id)
    site = session.get(Site, survey.site_id)
    mpu = survey.metres_per_unit
    rows = session.execute(
        select(Colony.id, Colony.class_id, Colony.class_name, Colony.planar_area, Colony.surface_area, Colony.n_views,
               Colony.xmin, Colony.ymin, Colony.zmin, Colony.xmax, Colony.ymax, Colony.zmax)
        .where(Colony.job_id == job.id).order_by(Colony.id)).all()
    area = lambda v: float(scale_value("planar_area", float(v or 0.0), mpu))  # noqa: E731 (areas scale by s^2)
    by_class: dict[str, list] = defaultdict(list)
    for r in rows:
        by_class[r.class_name].append(r)
    classes = [ClassResult(class_name=name, count=len(rs), planar_area=area(sum(r.planar_area or 0 for r in rs)),
                           surface_area=area(sum(r.surface_area or 0 for r in rs)),
                           median_views=(float(np.median([r.n_views for r in rs if r.n_views is not None]))
                                         if any(r.n_views is not None for r in rs) else None))
               for name, rs in sorted(by_class.items(), key=lambda kv: (-len(kv[1]), kv[0]))]
    views = Counter(r.n_views for r in rows if r.n_views is not None)
    few = [r for r in rows if r.n_views is not None and r.n_views < FEW_VIEWS]
    overlaps: list[Overlap] = []
    if rows:
        boxes = np.array([[r.xmin, r.ymin, r.zmin, r.xmax, r.ymax, r.zmax] for r in rows], dtype=np.float64)
        ii, jj, ratio = same_class_overlaps(boxes, np.array([r.class_id for r in rows]), OVERLAP)
        overlaps = [Overlap(a=rows[i].id, b=rows[j].id, class_name=rows[i].class_name, overlap=round(float(q), 3))
                    for i, j, q in zip(ii, jj, ratio)]
    params = job.params or {}
    method = params.get("method")
    warnings = []
    if mpu is None:
        warnings.append("The survey's scale is unknown: lengths and areas are in model units, not metres. Set "
                        "metres per mesh unit on the survey page; every figure converts at once, with no rerun.")
    if few:
        warnings.append(f"{len(few)} of {len(rows)} colonies were seen in only one image: their class and extent "
                        "rest on one detection. Check them on their colony pages.")
    if overlaps:
        warnings.append(f"{len(overlaps)} pairs of colonies of the same class overlap (their boxes share at least "
                        f"{OVERLAP:.0%} of the smaller one): one colony may have been split in two, or two neighbours "
                        "counted as one. Check them on their colony pages or in 3D.")
    has_report = session.scalar(select(EvaluationReport.id).where(EvaluationReport.job_id == job.id)) is not None
    return JobResult(
        job_id=job.id, kind=job.kind, state=job.state, finished_at=job.finished_at, method=method,
        detections=params.get("detections"),
        tau_merge=(float(params.get("tau_merge", DEFAULT_TAU)) if method in ("base", "refine1", "refine2") else None),
        survey_id=survey.id, survey_name=survey.name, survey_date=survey.date, site_id=site.id, site_name=site.name,
        current=current_jobs(session, [survey.id]).get(survey.id) == job.id, units=units_name(mpu),
        metres_per_unit=mpu, scale=scale_sentence(mpu, survey.metres_per_unit_source), n_colonies=len(rows),
        planar_area=area(sum(r.planar_area or 0 for r in rows)), surface_area=area(sum(r.surface_area or 0 for r in rows)),
        classes=classes, views={str(k): v for k, v in sorted(views.items())},
        few_views=[FewViews(id=r.id, class_name=r.class_name, n_views=r.n_views) for r in few[:LISTED]],
        n_few_views=len(few), overlaps=overlaps[:LISTED], n_overlaps=len(overlaps), has_report=has_report,
        warnings=warnings)


@router.get("/jobs/{job_id}/result", response_model=JobResult,
            summary="A job's result: colonies and areas by class, views per colony, scale and warnings")
def get_job_result(job_id: JobId, session: SessionDep, key: ReadKey) -> JobResult:
    return _result(session, key, job_id)
