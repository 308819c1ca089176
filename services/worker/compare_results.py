"""Writing a compare job's results: its colony transitions, its report and the site's track ids, in ONE
transaction that also marks the job succeeded (fenced by the execution token like finish_job, so a
redelivered or cancelled execution writes nothing and a job that ran twice keeps one set of rows)."""
from __future__ import annotations

from sqlalchemy import delete, update
from sqlalchemy.orm import Session

from services.store.changes import recompute_tracks
from services.store.models import ColonyTransition, Job
from services.worker.progress import stamp
from services.worker.results import Report, _plain, mark_succeeded, write_report

_TOP = ("type", "a", "b", "class_name", "area_a", "area_b")


def transition_rows(transitions: list[dict], *, job_id: int, site_id: int, survey_a: int, survey_b: int) -> list[dict]:
    """core.change.compare transitions (colony ids = colonies.id) -> colony_transitions column values: total
    areas on each side, the per-colony areas and the rest (fragments, moved fractions) in `detail`."""
    rows = []
    for t in transitions:
        detail = {k: _plain(v) for k, v in t.items() if k not in _TOP and not k.startswith("_")}
        detail["areas_a"], detail["areas_b"] = list(t["area_a"]), list(t["area_b"])
        rows.append({"job_id": job_id, "site_id": site_id, "survey_a_id": survey_a, "survey_b_id": survey_b,
                     "type": t["type"], "class_name": str(t["class_name"])[:200],
                     "colonies_a": [int(x) for x in t["a"]], "colonies_b": [int(x) for x in t["b"]],
                     "area_a": float(sum(t["area_a"])), "area_b": float(sum(t["area_b"])), "detail": detail})
    return rows


def finish_compare(session: Session, job_id: int, token: str, *, site_id: int, survey_a: int, survey_b: int,
                   transitions: list[dict], report: Report, message: str) -> dict:
    """Replace the job's transitions and report, mark it succeeded and recompute the site's track ids,
    atomically. Raises OwnershipLost when the job is no longer this execution's (nothing written)."""
    try:
        mark_succeeded(session, job_id, token, message)
        session.execute(delete(ColonyTransition).where(ColonyTransition.job_id == job_id))
        rows = transition_rows(transitions, job_id=job_id, site_id=site_id, survey_a=survey_a, survey_b=survey_b)
        session.add_all([ColonyTransition(**r) for r in rows])
        write_report(session, job_id, survey_b, report)
        session.flush()
        tracks = recompute_tracks(session, site_id)
        session.execute(update(Job).where(Job.id == job_id).values(log=Job.log + (
            f"{stamp()} track ids: {tracks['tracks']} tracks over {tracks['surveys']} surveys "
            f"({tracks['compared_pairs']} compared pairs)\n")))
        session.commit()
    except BaseException:
        session.rollback()
        raise
    return {"transitions": len(rows), **tracks}
