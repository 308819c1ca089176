"""Change over time: the checks a compare job gets at submission, `GET /sites/{id}/changes` (one pair's
transitions) and the inventory's steps between consecutive surveys (births, deaths, net change).

A compare job is submitted on the LATER survey with `from_survey` naming the earlier one of the same site
(services/job_params.py CompareParams); its transitions are `colony_transitions` rows in the earlier
survey's mesh units, converted here with that survey's scale (core/units.py)."""
from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query
from sqlalchemy import and_, func, or_, select
from sqlalchemy.orm import Session

from core.units import scale_value, units_name
from services.api.deps import INT32_MAX, ReadKey, SessionDep, SiteId, load_site, load_survey
from services.api.requirements import missing_for, survey_contents
from services.api.schemas import ChangeRegistration, InventoryStep, SiteChanges, SurveyInventory, TransitionOut
from services.job_params import CompareParams
from services.store.changes import latest_compare, transitions_of
from services.store.current import RESULT_KINDS, current_jobs, mesh_newer_than, reviewed_result
from services.store.models import Colony, EvaluationReport, Job, Survey

router = APIRouter(tags=["colonies"])


def _gap(field: str, msg: str) -> HTTPException:
    return HTTPException(422, detail=[{"loc": ["body", *field.split(".")], "msg": msg, "type": "value_error"}])


def facets_problem(session: Session, survey_id: int, job_id: int) -> str | None:
    """Why the colonies of result `job_id` cannot be compared (None: every colony has its facets)."""
    job = session.get(Job, job_id)
    method = (job.params or {}).get("method", "?") if job is not None else "?"
    rows = session.execute(select(Colony.n_faces, func.count()).where(*reviewed_result([job_id]),
                                                                      Colony.face_ids.is_(None))
                           .group_by(Colony.n_faces)).all()
    if not rows:
        return None
    if any(n for n, _ in rows):  # facets counted but not kept: written before migration 0006
        return (f"survey {survey_id}'s current result (job {job_id}) has colonies stored before facets were kept: "
                "rerun its pipeline job")
    return (f"survey {survey_id}'s current result (job {job_id}) has box-only colonies (method {method}): rerun "
            "its pipeline job with method consensus, refine1 or refine2")


def mesh_problem(session: Session, survey_id: int, job_id: int) -> str | None:
    """Why result `job_id`'s facet ids do not index survey `survey_id`'s stored mesh (None: they do)."""
    mesh = mesh_newer_than(session, survey_id, job_id)
    if mesh is None:
        return None
    return (f"survey {survey_id}'s mesh ({mesh.original_name}) was uploaded after job {job_id}, whose colonies "
            "index the facets of the mesh it ran on: rerun the pipeline job on the current mesh")


def _result_job(session: Session, survey: Survey, given: int | None, current: int | None) -> tuple[int | None, str]:
    """(the result job a compare of `survey` would read, "") or (None, why there is none)."""
    if given is None:
        if current is None:
            return None, f"survey {survey.id} has no result yet: run a pipeline job on it first"
        return current, ""
    job = session.get(Job, given)
    if job is None or job.survey_id != survey.id or job.kind not in RESULT_KINDS or job.state != "succeeded":
        return None, f"job {given} is not a succeeded pipeline (or fpointnet) job of survey {survey.id}"
    return given, ""


def compare_problems(session: Session, earlier: Survey, survey: Survey, from_job: int | None = None,
                     to_job: int | None = None) -> tuple[list[tuple[str, str]], dict[str, int]]:
    """Why a compare job of `earlier` -> `survey` cannot run: (params field, reason) pairs, [] when it can;
    and the result jobs it would compare ({"from_job": id, "to_job": id}, each survey's current result unless
    given). Shared by job submission (check_compare) and the survey summary (`ready.compare`)."""
    if earlier.id == survey.id:
        return [("params.from_survey", f"survey {survey.id} cannot be compared with itself")], {}
    if earlier.site_id != survey.site_id:
        return [("params.from_survey", f"survey {earlier.id} is of site {earlier.site_id}, survey {survey.id} of "
                 f"site {survey.site_id}: compare two surveys of one site")], {}
    if (earlier.date, earlier.id) >= (survey.date, survey.id):
        return [("params.from_survey", f"survey {earlier.id} ({earlier.date}) is not earlier than survey "
                 f"{survey.id} ({survey.date}): submit the job on the later survey, naming the earlier")], {}
    problems = []
    if earlier.archived:  # the site's chain skips it: a compare with it would never count (track ids, inventory)
        problems.append(("params.from_survey", f"survey {earlier.id} is archived: un-archive it (PATCH "
                         f"/surveys/{earlier.id} {{\"archived\": false}}) or compare with another survey"))
    gaps = missing_for("compare", survey_contents(session, earlier.id))
    if gaps:
        problems.append(("params.from_survey", f"survey {earlier.id} lacks what a compare job needs: {', '.join(gaps)}"))
    current = current_jobs(session, [earlier.id, survey.id])
    jobs = {}
    for field, s, given in (("from_job", earlier, from_job), ("to_job", survey, to_job)):
        job, why = _result_job(session, s, given, current[s.id])
        why = why or facets_problem(session, s.id, job) or mesh_problem(session, s.id, job)
        if why:
            problems.append((f"params.{field}", why))
        else:
            jobs[field] = job
    return problems, jobs


def earlier_survey(session: Session, survey: Survey) -> Survey | None:
    """The survey just before `survey` at its site (not archived; by date, then id): the one its site's
    history compares it with (services/store/changes.py site_chain orders the same way)."""
    before = or_(Survey.date < survey.date, and_(Survey.date == survey.date, Survey.id < survey.id))
    return session.scalar(select(Survey).where(Survey.site_id == survey.site_id, Survey.archived.is_(False), before)
                          .order_by(Survey.date.desc(), Survey.id.desc()).limit(1))


def check_compare(session: Session, key, survey: Survey, params: CompareParams) -> CompareParams:
    """Refuse a compare job that cannot run (422 naming the survey and why, the first reason); returns the
    params with `from_job` / `to_job` filled in with each survey's current result."""
    try:
        earlier = load_survey(session, key, params.from_survey)
    except HTTPException:
        raise _gap("params.from_survey", f"no survey {params.from_survey} in this lab") from None
    problems, jobs = compare_problems(session, earlier, survey, params.from_job, params.to_job)
    if problems:
        raise _gap(*problems[0])
    return params.model_copy(update=jobs)


def _area(v, mpu):
    return scale_value("surface_area", v, mpu)


def _length(v, mpu):
    return scale_value("perimeter", v, mpu)  # any length field: power 1


@router.get("/sites/{site_id}/changes", response_model=SiteChanges,
            summary="What happened to each colony between two surveys of a site (the latest compare job)",
            description="The transitions (same, grow, shrink, born, dead, fission, fusion) of the latest succeeded "
                        "compare job of the pair, areas in the earlier survey's units. 404 when none exists: submit "
                        "a `compare` job on the later survey with `from_survey` = the earlier.",
            responses={404: {"description": "no succeeded compare job of this pair"}})
def site_changes(site_id: SiteId, session: SessionDep, key: ReadKey,
                 from_: int = Query(..., alias="from", ge=1, le=INT32_MAX, description="the earlier survey's id"),
                 to: int = Query(..., ge=1, le=INT32_MAX, description="the later survey's id")) -> SiteChanges:
    site = load_site(session, key, site_id)
    sa, sb = load_survey(session, key, from_), load_survey(session, key, to)
    for name, s in (("from", sa), ("to", sb)):
        if s.site_id != site.id:
            raise HTTPException(422, detail=[{"loc": ["query", name], "type": "value_error",
                                              "msg": f"survey {s.id} is not a survey of site {site.id}"}])
    pc = latest_compare(session, sa.id, sb.id)
    if pc is None and (sa.date, sa.id) >= (sb.date, sb.id):  # no compare job can have this pair: not "submit one"
        raise HTTPException(422, detail=[{"loc": ["query", "from"], "type": "value_error",
                                          "msg": f"survey {sa.id} ({sa.date}) is not earlier than survey {sb.id} "
                                                 f"({sb.date}): `from` names the earlier survey, `to` the later"}])
    if pc is None:
        raise HTTPException(404, detail=f"no succeeded compare job of surveys {sa.id} -> {sb.id}: submit one with "
                                        f"POST /surveys/{sb.id}/jobs {{\"kind\": \"compare\", \"params\": "
                                        f"{{\"from_survey\": {sa.id}}}}}")
    mpu = sa.metres_per_unit
    rep = session.scalar(select(EvaluationReport.report).where(EvaluationReport.job_id == pc.job.id)) or {}
    reg = rep.get("registration", {})
    current = current_jobs(session, [sa.id, sb.id])
    is_current = pc.is_current(current, sa.id, sb.id)
    warnings = [] if is_current else [f"the compared results (jobs {pc.from_job}, {pc.to_job}) are no longer both "
                                      "surveys' current results: submit a new compare job"]
    warnings += [w for w in (mesh_problem(session, sa.id, pc.from_job) if pc.from_job else None,
                             mesh_problem(session, sb.id, pc.to_job) if pc.to_job else None) if w]
    if mpu is None:
        warnings.append(f"survey {sa.id}'s scale is unknown: areas and residuals are in its mesh units")
    out = []
    for t in transitions_of(session, pc.job.id):
        detail = dict(t.detail or {})
        for k in ("areas_a", "areas_b"):
            if k in detail:
                detail[k] = _area(detail[k], mpu)
        out.append(TransitionOut(id=t.id, type=t.type, class_name=t.class_name, colonies_a=t.colonies_a,
                                 colonies_b=t.colonies_b, area_a=_area(t.area_a, mpu), area_b=_area(t.area_b, mpu),
                                 area_change=_area(t.area_b - t.area_a, mpu), detail=detail))
    return SiteChanges(
        site_id=site.id, from_survey=sa.id, to_survey=sb.id, job_id=pc.job.id, from_job=pc.from_job,
        to_job=pc.to_job, current=is_current, method=(pc.job.params or {}).get("method", "surface"),
        units=units_name(mpu), counts=rep.get("counts", {}), transitions=out, warnings=warnings,
        registration=ChangeRegistration(
            **{k: _length(reg.get(k), mpu) for k in ("residual_rms", "residual_median", "residual_p90")},
            scale=reg.get("scale"), transform=reg.get("transform"), method=reg.get("method"),
            note=reg.get("method_note"),
            marker_rms=_length((reg.get("markers") or {}).get("rms"), mpu),
            markers_dropped=(reg.get("markers") or {}).get("dropped")))


def inventory_steps(session: Session, items: list[SurveyInventory], jobs: dict[int, int | None],
                    method: str | None) -> list[InventoryStep]:
    """Births, deaths and net change between consecutive surveys of an inventory (oldest first). Births and
    deaths come only from a compare job of the pair that compared the colonies this inventory counts;
    otherwise they are null with a note saying why. Net change is the difference of the two totals."""
    steps = []
    for a, b in zip(items, items[1:]):
        notes = []
        same_units = a.units == b.units
        if not same_units:
            notes.append("one survey has a scale and the other not: area changes are null")
        elif a.units == "model":
            notes.append("areas in model units: they compare only if both meshes share one scale")
        pc = latest_compare(session, a.survey_id, b.survey_id)
        compared: dict = {"compared": False}
        if pc is None:
            notes.append("not compared: submit a compare job for births and deaths")
        elif not pc.is_current(jobs, a.survey_id, b.survey_id):
            notes.append(f"not compared: compare job {pc.job.id} compared other results than the ones counted here")
        elif method is not None:
            notes.append("births and deaths are not given for one method's colonies (the method filter)")
        else:
            kinds: dict[str, int] = {}
            births = deaths = 0
            for t in transitions_of(session, pc.job.id):
                kinds[t.type] = kinds.get(t.type, 0) + 1
                births += len(t.colonies_b) if t.type == "born" else 0
                deaths += len(t.colonies_a) if t.type == "dead" else 0
            compared = {"compared": True, "compare_job_id": pc.job.id, "births": births, "deaths": deaths,
                        "transitions": kinds}
        step = InventoryStep(from_survey=a.survey_id, to_survey=b.survey_id, count_change=b.count - a.count,
                             planar_area_change=(b.planar_area - a.planar_area) if same_units else None,
                             surface_area_change=(b.surface_area - a.surface_area) if same_units else None,
                             units=a.units if same_units else None, notes=notes, **compared)
        steps.append(step)
    return steps
