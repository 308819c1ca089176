"""`compare`: what happened to each colony between two surveys of a site (core.change.compare).

The job runs on the later survey; `from_survey` is the earlier one, `from_job` / `to_job` the result jobs
whose colonies are compared (the API fills them in with each survey's current result at submission).
Both surveys are materialized, their stored colonies rebuilt as core Colony objects (id = colonies.id,
facets decoded), compared, and the transitions, a report (registration, counts) and the site's track
ids written with the job's success in one transaction (services/worker/compare_results.py).
"""
from __future__ import annotations
# Deferred imports: the comparison (Open3D registration) loads with the first
# compare job, so every worker starts light.

from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import undefer

from core.errors import InputError
from services.job_params import CompareParams
from services.store.current import RESULT_KINDS, current_jobs, mesh_newer_than, reviewed_result
from services.store.faces import core_colony, decode_face_ids
from services.store.models import Colony as ColonyRow
from services.store.models import Job, Survey
from services.worker import db
from services.worker.compare_results import finish_compare
from services.worker.kind_handlers import handles
from services.worker.materialize import load_materialized, materialize_survey
from services.worker.progress import JobContext
from services.worker.results import Report


def _colonies(survey_id: int, job_id: int, n_faces: int) -> list:
    """The job's stored colonies as core Colony objects (mesh units, facets decoded); InputError naming the
    survey and job when one has no facets or names facets the survey's mesh does not have."""
    with db.session() as s:  # the job's reviewed colonies (services/store/current.py)
        rows = list(s.scalars(select(ColonyRow).options(undefer(ColonyRow.face_ids))
                              .where(*reviewed_result([job_id])).order_by(ColonyRow.id)))
    out = []
    for r in rows:
        faces = decode_face_ids(r.face_ids)
        if faces is None:
            raise InputError(f"survey {survey_id}", "colonies", f"colony {r.id} of job {job_id} has no facets "
                             "(box-only, or stored before facets were kept): rerun its pipeline job")
        if len(faces) and faces[-1] >= n_faces:
            raise InputError(f"survey {survey_id}", "mesh", f"colony {r.id} of job {job_id} names facet "
                             f"{int(faces[-1])} but the mesh has {n_faces}: the mesh changed since; rerun the pipeline")
        out.append(core_colony(r, faces))
    return out


def _sides(job: Job, params: CompareParams) -> tuple[int, int, int, int, int]:
    """(site id, survey a, survey b, job a, job b), checked again here: the rows may have changed since
    submission (a survey deleted, a params row written around the API)."""
    a, b = params.from_survey, job.survey_id
    with db.session() as s:
        sa, sb = s.get(Survey, a), s.get(Survey, b)
        if sa is None or sb is None:
            raise InputError("params", "from_survey", f"survey {a if sa is None else b} no longer exists")
        if sa.site_id != sb.site_id:
            raise InputError("params", "from_survey", f"survey {a} is not a survey of survey {b}'s site")
        current = current_jobs(s, [a, b])
        ja = params.from_job if params.from_job is not None else current[a]
        jb = params.to_job if params.to_job is not None else current[b]
        for sid, jid in ((a, ja), (b, jb)):
            field = "from_job" if sid == a else "to_job"
            if jid is None or s.scalar(select(Job.id).where(Job.id == jid, Job.survey_id == sid, Job.kind.in_(
                    RESULT_KINDS), Job.state == "succeeded")) is None:
                raise InputError("params", field, f"survey {sid} has no succeeded result job {jid or ''}".rstrip())
            mesh = mesh_newer_than(s, sid, jid)
            if mesh is not None:  # its colonies' facet ids index the mesh it ran on, not the stored one
                raise InputError(f"survey {sid}", "mesh", f"the mesh ({mesh.original_name}) was uploaded after "
                                 f"job {jid}, whose colonies index the facets of the mesh it ran on: rerun the "
                                 "pipeline job on the current mesh")
        return sb.site_id, a, b, ja, jb


@handles("compare")
def run_compare(ctx: JobContext, job: Job, params: CompareParams, scratch: Path) -> dict:
    from core.change.compare import compare_colonies, truth_report

    site_id, a, b, ja, jb = _sides(job, params)
    p = ctx.stage("materialize", 0.0, 0.15)
    loaded = []
    for k, (sid, jid) in enumerate(((a, ja), (b, jb))):
        with db.session() as s:
            m = materialize_survey(s, db.store(), sid, scratch / f"survey-{sid}")
        survey = load_materialized(m)
        cols = _colonies(sid, jid, len(survey.mesh.faces))
        ctx.log(f"survey {sid}: {len(cols)} colonies of job {jid}, {len(survey.mesh.faces)} facets")
        loaded.append((survey, cols))
        p((k + 1) / 2)
    (sa, ca), (sb, cb) = loaded
    p = ctx.stage("compare", 0.15, 0.95)  # registration (about half), matching, same/grow/shrink
    res = compare_colonies(sa, ca, sb, cb, threshold=params.threshold, tol=params.tol, method=params.method,
                           progress=p, registration_method=params.registration)
    ctx.check()
    reg = res["registration"]
    counts: dict[str, int] = {}
    for t in res["transitions"]:
        counts[t["type"]] = counts.get(t["type"], 0) + 1
    truth = truth_report(sa, ca, sb, cb, res)  # None unless the stored surveys carry a synthetic pair's truth
    ctx.log(f"registration ({reg.method}: {reg.note}) residual {reg.residual_rms:.6g} (survey {a}'s mesh units) RMS; "
            + ", ".join(f"{n} {t}" for t, n in sorted(counts.items())))
    report = Report(method="compare", counts=counts, report={
        "from_survey": a, "to_survey": b, "from_job": ja, "to_job": jb, "method": params.method,
        "threshold": params.threshold, "tol": params.tol, "counts": counts,
        "registration": {**reg.to_json(), "units": f"survey {a}'s mesh units",
                         "note": "transform maps the later survey's frame onto the earlier's; residuals are "
                                 "distances of the later survey's substrate to the earlier's surface; "
                                 "markers' residuals (when markers were used) are distances of the later "
                                 "survey's moved markers to the earlier's"},
        "truth": truth})
    ctx.stage("store", 0.95, 1.0)
    with db.session() as s:
        return finish_compare(s, job.id, ctx.token, site_id=site_id, survey_a=a, survey_b=b,
                              transitions=res["transitions"], report=report,
                              message=f"finished: {len(res['transitions'])} transitions")
