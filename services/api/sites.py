"""Sites: create, list, get, update, delete; per-site inventory and survey comparison live in colonies.py."""
from __future__ import annotations

import functools

from fastapi import APIRouter, HTTPException, Query, Response
from sqlalchemy import bindparam, delete, func, select

from services.api.deps import DbDep, ReadKey, SessionDep, SiteId, StoreDep, WriteKey, load_site, site_row
from services.api.pages import Cursor, Key, Limit, Order, Page, date_value, id_key
from services.api.schemas import SiteCreate, SiteOut, SiteUpdate, SurveyCreate, SurveyOut
from services.api.surveys import collect_blobs, gc_blobs
from services.store.models import Job, Site, Survey

router = APIRouter(tags=["sites"])
SITES = Order("sites", [id_key(Site.id)])
SITE_SURVEYS = Order("site-surveys", [Key(Survey.date, lambda r: r.date.isoformat(), parse=date_value),
                                      id_key(Survey.id)])


def _name_taken(session, lab_id: int, name: str, exclude: int | None = None) -> bool:
    # names that differ only in case or surrounding spaces ("LOOE KEY A", "Looe Key A ") name the same site
    q = select(Site.id).where(Site.lab_id == lab_id, func.lower(func.trim(Site.name)) == name.strip().lower())
    if exclude is not None:
        q = q.where(Site.id != exclude)
    return session.scalar(q) is not None


@router.post("/sites", response_model=SiteOut, status_code=201, summary="Create a site")
def create_site(body: SiteCreate, session: SessionDep, key: WriteKey) -> Site:
    if _name_taken(session, key.lab_id, body.name):
        raise HTTPException(409, detail=f"a site named {body.name!r} exists (names are compared ignoring case)")
    site = Site(lab_id=key.lab_id, **body.model_dump())
    session.add(site)
    session.commit()
    return site


@functools.cache
def _sites_stmt(region: bool, cursor: bool):
    """The site list's statement for one combination of its filters, built once (bind parameters: lab, region)."""
    q = select(Site.__table__).where(Site.lab_id == bindparam("lab"))
    if region:
        q = q.where(Site.region == bindparam("region"))
    return SITES.statement(q, cursor)


@router.get("/sites", response_model=Page[SiteOut], summary="List the lab's sites (by id)")
async def list_sites(db: DbDep, key: ReadKey, region: str | None = Query(None, max_length=200),
                     limit: Limit = 100, cursor: Cursor = None) -> Page[SiteOut]:
    stmt = _sites_stmt(region is not None, cursor is not None)
    params = {"lab": key.lab_id, "region": region.replace("\x00", "") if region is not None else None}

    def run(conn) -> Page[SiteOut]:
        rows, nxt = SITES.page_built(conn, stmt, params, cursor, limit)
        return Page[SiteOut](items=[SiteOut.model_validate(r) for r in rows], next_cursor=nxt)

    return await db.core(run)


@router.get("/sites/{site_id}", response_model=SiteOut, summary="Get a site")
async def get_site(site_id: SiteId, db: DbDep, key: ReadKey) -> SiteOut:
    return await db.core(lambda conn: SiteOut.model_validate(site_row(conn, key, site_id)))


@router.patch("/sites/{site_id}", response_model=SiteOut, summary="Update a site")
def update_site(site_id: SiteId, body: SiteUpdate, session: SessionDep, key: WriteKey) -> Site:
    site = load_site(session, key, site_id)
    changes = body.model_dump(exclude_unset=True)
    if changes.get("name") is None:
        changes.pop("name", None)
    elif _name_taken(session, key.lab_id, changes["name"], exclude=site.id):
        raise HTTPException(409, detail=f"a site named {changes['name']!r} exists (names are compared ignoring case)")
    for k, v in changes.items():
        setattr(site, k, v)
    session.commit()
    return site


@router.delete("/sites/{site_id}", status_code=204, summary="Delete a site with no finished or active jobs",
               responses={409: {"description": "a survey of the site has jobs: delete (archive) its surveys first"}})
def delete_site(site_id: SiteId, session: SessionDep, store: StoreDep, key: WriteKey) -> Response:
    site = load_site(session, key, site_id)
    survey_ids = select(Survey.id).where(Survey.site_id == site.id)
    if session.scalar(select(Job.id).where(Job.survey_id.in_(survey_ids)).limit(1)) is not None:
        raise HTTPException(409, detail="the site's surveys have jobs; delete or archive the surveys first")
    shas = collect_blobs(session, survey_ids)
    session.execute(delete(Site).where(Site.id == site.id))
    session.commit()
    gc_blobs(session, store, shas)
    return Response(status_code=204)


@router.post("/sites/{site_id}/surveys", response_model=SurveyOut, status_code=201, summary="Create a survey of a site")
def create_survey(site_id: SiteId, body: SurveyCreate, session: SessionDep, key: WriteKey) -> Survey:
    site = load_site(session, key, site_id)
    survey = Survey(site_id=site.id, **body.model_dump(),
                    metres_per_unit_source="user" if body.metres_per_unit is not None else None)
    session.add(survey)
    session.commit()
    return survey


@router.get("/sites/{site_id}/surveys", response_model=Page[SurveyOut], summary="List a site's surveys (by date)")
async def list_site_surveys(site_id: SiteId, db: DbDep, key: ReadKey, include_archived: bool = False,
                            limit: Limit = 100, cursor: Cursor = None) -> Page[SurveyOut]:
    def run(session) -> Page[SurveyOut]:
        site = load_site(session, key, site_id)
        q = select(Survey).where(Survey.site_id == site.id)
        if not include_archived:
            q = q.where(Survey.archived.is_(False))
        rows, nxt = SITE_SURVEYS.page(session, q, cursor, limit)
        return Page[SurveyOut](items=[SurveyOut.model_validate(r) for r in rows], next_cursor=nxt)

    return await db.run(run)
