"""Writing a compare job's results: its colony transitions, its report and the site's track ids, in ONE
transaction that also marks the job succeeded (fenced by the execution token like finish_job, so a
redelivered or cancelled execution writes nothing and a job that ran twice keeps one set of rows)."""
from __future__ import annotations

from sqlalchemy import delete, or_, select, update
from sqlalchemy.orm import Session

from core.change.tracks import assign_tracks
from services.store.changes import latest_compare, links_of, site_chain, transitions_of
from services.store.models import Colony, ColonyTransition, Job, Site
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


def recompute_tracks(session: Session, site_id: int) -> dict:
    """Set colonies.track_id over the site's current results, chained by each consecutive pair's latest
    succeeded compare job while both results it compared are still current (services/store/changes.py).
    Colonies of a survey compared with neither neighbour, and colonies no longer counted, get NULL.
    Returns {"surveys": n in the chain, "compared_pairs": n, "tracks": n}."""
    # one recompute per site at a time: a concurrent compare job of the same site waits here, then sees
    # this one's transitions (PostgreSQL; SQLite serialises writers anyway)
    session.execute(select(Site.id).where(Site.id == site_id).with_for_update())
    chain = site_chain(session, site_id)
    current = dict(chain)
    links, compared, n_pairs = [], set(), 0
    for (a, _), (b, _) in zip(chain, chain[1:]):
        pc = latest_compare(session, a, b)
        if pc is not None and pc.is_current(current, a, b):
            links.append(links_of(transitions_of(session, pc.job.id)))
            compared |= {a, b}
            n_pairs += 1
        else:
            links.append([])
    ids = []
    for sid, job in chain:
        ids.append(list(session.scalars(select(Colony.id).where(Colony.job_id == job))) if sid in compared else [])
    tracks = assign_tracks(ids, links)
    jobs = [job for _, job in chain]
    stale = [or_(Colony.job_id.is_(None), Colony.job_id.not_in(jobs))] if jobs else []
    session.execute(update(Colony).where(Colony.site_id == site_id, Colony.track_id.is_not(None), *stale)
                    .values(track_id=None))
    values = [{"id": cid, "track_id": tid} for m in tracks for cid, tid in m.items()]
    for sid, job in chain:
        if sid not in compared:
            session.execute(update(Colony).where(Colony.job_id == job).values(track_id=None))
    for i in range(0, len(values), 5000):
        session.execute(update(Colony), values[i:i + 5000])
    return {"surveys": len(chain), "compared_pairs": n_pairs, "tracks": len({t for m in tracks for t in m.values()})}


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
