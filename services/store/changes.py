"""Compare jobs as the store keeps them, shared by the API (/changes, inventory) and the worker (track ids).

A compare job runs on the later survey of a pair (`jobs.survey_id`) and names the earlier one in its params
(`from_survey`), with the result jobs it compared (`from_job`, `to_job`). Its transitions are
`colony_transitions` rows. A pair's compare *counts* for the site's chain (track ids, births and deaths in
the inventory) only while both results it compared are still the surveys' current results; otherwise the
pair reads as not compared, and nothing is carried over from colonies that are no longer counted.
"""
from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from services.store.current import current_jobs
from services.store.models import ColonyTransition, Job, Survey


@dataclass
class PairCompare:
    """The latest succeeded compare job of a pair (earlier survey a, later survey b)."""

    job: Job
    from_job: int | None
    to_job: int | None

    def is_current(self, current: dict[int, int | None], a: int, b: int) -> bool:
        """Both compared results are still the surveys' current results."""
        return self.from_job is not None and self.from_job == current.get(a) and self.to_job == current.get(b)


def latest_compare(session: Session, survey_a: int, survey_b: int) -> PairCompare | None:
    """The latest succeeded compare job of survey_b whose params name survey_a as `from_survey`, or None."""
    jobs = session.scalars(select(Job).where(Job.survey_id == survey_b, Job.kind == "compare",
                                             Job.state == "succeeded").order_by(Job.id.desc()))
    for job in jobs:  # few per survey: params are JSON, filtered here rather than in SQL (SQLite and PostgreSQL)
        p = job.params or {}
        if p.get("from_survey") == survey_a:
            return PairCompare(job=job, from_job=p.get("from_job"), to_job=p.get("to_job"))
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
