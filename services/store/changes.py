"""Compare jobs as the store keeps them, shared by the API (/changes, inventory) and the worker (track ids).

A compare job runs on the later survey of a pair (`jobs.survey_id`) and names the earlier one in its params
(`from_survey`), with the result jobs it compared (`from_job`, `to_job`). Its transitions are
`colony_transitions` rows. A pair's compare *counts* for the site's chain (track ids, births and deaths in
the inventory) only while both results it compared are still the surveys' current results, with no reviewer's
edit of either made or undone since the job was submitted; otherwise the pair reads as not compared, and nothing is carried over from colonies that are no longer counted.
"""
from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session, load_only

from core.change.tracks import assign_tracks
from services.store.current import current_jobs, reviewed_result
from services.store.models import Colony, ColonyEdit, ColonyTransition, Job, Site, Survey


@dataclass
class PairCompare:
    """The latest succeeded compare job of a pair (earlier survey a, later survey b)."""

    job: Job
    from_job: int | None
    to_job: int | None
    edited_since: bool = False  # a reviewer edited (or undid an edit of) either result after the job was made

    def is_current(self, current: dict[int, int | None], a: int, b: int) -> bool:
        """Both compared results are still the surveys' current results, as reviewed when it was made."""
        return (self.from_job is not None and self.from_job == current.get(a) and self.to_job == current.get(b)
                and not self.edited_since)


def latest_compare(session: Session, survey_a: int, survey_b: int) -> PairCompare | None:
    """The latest succeeded compare job of survey_b whose params name survey_a as `from_survey`, or None."""
    # id and params only: a job's log and traceback can be long, and this runs per pair in request paths
    jobs = session.scalars(select(Job).options(load_only(Job.id, Job.params, Job.created_at))
                           .where(Job.survey_id == survey_b, Job.kind == "compare", Job.state == "succeeded")
                           .order_by(Job.id.desc()))
    for job in jobs:  # few per survey: params are JSON, filtered here rather than in SQL (SQLite and PostgreSQL)
        p = job.params or {}
        if p.get("from_survey") == survey_a:
            results = [j for j in (p.get("from_job"), p.get("to_job")) if j is not None]
            edited = session.scalar(select(ColonyEdit.id).where(
                ColonyEdit.job_id.in_(results),
                or_(ColonyEdit.created_at > job.created_at, ColonyEdit.undone_at > job.created_at)).limit(1))
            return PairCompare(job=job, from_job=p.get("from_job"), to_job=p.get("to_job"),
                               edited_since=edited is not None)
    return None


def site_chain(session: Session, site_id: int) -> list[tuple[int, int]]:
    """(survey id, current result job id) of the site's non-archived surveys that have a result, oldest first
    (by date, then id): the consecutive pairs of this list are the pairs a site's history compares."""
    surveys = session.execute(select(Survey.id).where(Survey.site_id == site_id, Survey.archived.is_(False))
                              .order_by(Survey.date, Survey.id)).scalars().all()
    current = current_jobs(session, list(surveys))
    return [(sid, current[sid]) for sid in surveys if current.get(sid) is not None]


def transitions_of(session: Session, job_id: int) -> list[ColonyTransition]:
    return list(session.scalars(select(ColonyTransition).where(ColonyTransition.job_id == job_id)
                                .order_by(ColonyTransition.id)))


def links_of(transitions: list[ColonyTransition]) -> list[tuple[int, int]]:
    """(colony a, colony b) links that give the same connected components as the matcher's links: every
    colony of a transition's side a (fragments included) with every colony of its side b."""
    out = []
    for t in transitions:
        side_a = list(t.colonies_a) + list((t.detail or {}).get("fragments_a", []))
        side_b = list(t.colonies_b) + list((t.detail or {}).get("fragments_b", []))
        out += [(int(a), int(b)) for a in side_a for b in side_b]
    return out


def recompute_tracks(session: Session, site_id: int) -> dict:
    """Set colonies.track_id over the site's current results, chained by each consecutive pair's latest
    succeeded compare job while both results it compared are still current. Colonies of a survey compared
    with neither neighbour, and colonies no longer counted, get NULL.

    Called inside EVERY transaction that can change a survey's current result or the site's chain (a result
    or compare job finishing, PUT /surveys/{id}/current, a survey archived, un-archived or re-dated), after
    its changes are flushed, so track ids never outlive the pairing they came from.
    Returns {"surveys": n in the chain, "compared_pairs": n, "tracks": n}."""
    # One recompute per site at a time: a concurrent writer of the same site waits here, then sees this one's
    # rows (PostgreSQL; SQLite serialises writers anyway). FOR NO KEY UPDATE, not FOR UPDATE: the colonies and
    # transitions the caller inserted hold KEY SHARE locks on the site row (their foreign key), and FOR UPDATE
    # would make two such transactions of one site wait for each other (deadlock).
    session.execute(select(Site.id).where(Site.id == site_id).with_for_update(key_share=True))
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
        ids.append(list(session.scalars(select(Colony.id).where(*reviewed_result([job])))) if sid in compared else [])
    tracks = assign_tracks(ids, links)
    jobs = [job for _, job in chain]
    # colonies of other results, and those a reviewer's edit retired, are in no track
    stale = [or_(Colony.job_id.is_(None), Colony.job_id.not_in(jobs), Colony.retired_by_edit_id.is_not(None))] \
        if jobs else []
    session.execute(update(Colony).where(Colony.site_id == site_id, Colony.track_id.is_not(None), *stale)
                    .values(track_id=None))
    values = [{"id": cid, "track_id": tid} for m in tracks for cid, tid in m.items()]
    for sid, job in chain:
        if sid not in compared:
            session.execute(update(Colony).where(Colony.job_id == job, Colony.track_id.is_not(None))
                            .values(track_id=None))
    for i in range(0, len(values), 5000):
        session.execute(update(Colony), values[i:i + 5000])
    return {"surveys": len(chain), "compared_pairs": n_pairs, "tracks": len({t for m in tracks for t in m.values()})}
