"""Request dependencies: settings, database session, file store, the caller's API key, owned resources."""
from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Annotated, AsyncIterator, Callable, Iterator, TypeVar

import anyio
from fastapi import Depends, HTTPException, Path, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import Connection, Row, bindparam, func, select
from sqlalchemy.orm import Session

from services.api.uploading import ParsedForm, parse_multipart
from services.settings import Settings
from services.store.files import LocalFileStore
from services.store.keys import hash_token, revocation_stamp
from services.store.models import ApiKey, Colony, Job, Site, Survey, SurveyFile

INT32_MAX = 2**31 - 1
INT64_MAX = 2**63 - 1
SiteId = Annotated[int, Path(ge=1, le=INT32_MAX, description="Site id")]
SurveyId = Annotated[int, Path(ge=1, le=INT32_MAX, description="Survey id")]
JobId = Annotated[int, Path(ge=1, le=INT32_MAX, description="Job id")]
ColonyId = Annotated[int, Path(ge=1, le=INT64_MAX, description="Colony id")]

bearer = HTTPBearer(auto_error=False, description="An API key: `Authorization: Bearer rl_...`")


# The light dependencies are `async def`: a sync dependency costs a worker-thread round trip per request.
async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> LocalFileStore:
    return request.app.state.store


async def get_session(request: Request) -> AsyncIterator[Session]:
    """A session per request, for the sync routes (it connects lazily, on first use, in the route's worker thread).

    Closing a session that is still in a transaction rolls back: a database round trip, so it is done in a worker
    thread, never on the event loop (which would stall every other request meanwhile)."""
    session = request.app.state.session_factory()
    try:
        yield session
    finally:
        if session.in_transaction():
            with anyio.CancelScope(shield=True):  # the connection must go back to the pool even on a disconnect
                await run_in_threadpool(session.close)
        else:
            session.close()  # no I/O


T = TypeVar("T")


def _in_session(factory, fn, args):
    with factory() as session:
        return fn(session, *args)


def _in_connection(engine, fn, args):
    with engine.connect() as conn:
        return fn(conn, *args)


class Db:
    """For read-only `async def` routes, one per app (`app.state.db`): `await db.run(fn, *args)` calls
    `fn(session, *args)` in one worker-thread hop, with a session opened and closed (connection back to the pool)
    in that same thread; `await db.core(fn, *args)` the same with a Core connection instead of an ORM session (no
    session, no identity map, no ORM loading: about 0.3 ms of CPU less per call, for the hot GETs that read rows
    into a response model). Both are in autocommit mode (each statement on its own: no BEGIN/ROLLBACK round
    trips), so `fn` must not write. Build the response model inside `fn`; the route's response validation then
    runs on the loop, no second hop.

    The hop is the event loop's `run_in_executor` on a pool of `db_pool_size` threads (at most that many calls at
    once, so no overflow connections, fewer threads fighting for the GIL): about 40 us of CPU less per call than
    `anyio.to_thread.run_sync` with a limiter. A started call always runs to its end in its thread, so its
    session or connection is closed even when the request is cancelled meanwhile."""

    __slots__ = ("factory", "engine", "executor")

    def __init__(self, factory, engine, executor: ThreadPoolExecutor):
        self.factory = factory
        self.engine = engine
        self.executor = executor

    async def run(self, fn: Callable[..., T], *args) -> T:
        return await asyncio.get_running_loop().run_in_executor(self.executor, _in_session, self.factory, fn, args)

    async def core(self, fn: Callable[..., T], *args) -> T:
        return await asyncio.get_running_loop().run_in_executor(self.executor, _in_connection, self.engine, fn, args)


def request_db(request: Request) -> Db:
    return request.app.state.db


async def get_db(request: Request) -> Db:
    return request.app.state.db


SessionDep = Annotated[Session, Depends(get_session)]
DbDep = Annotated[Db, Depends(get_db)]
StoreDep = Annotated[LocalFileStore, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


@dataclass(frozen=True)
class Principal:
    key_id: int
    lab_id: int
    role: str

    @property
    def can_write(self) -> bool:
        return self.role == "write"


def _unauthorized(msg: str) -> HTTPException:
    return HTTPException(401, detail=msg, headers={"WWW-Authenticate": "Bearer"})


def _lookup_key(session: Session, digest: str):
    return session.execute(
        select(ApiKey.id, ApiKey.lab_id, ApiKey.role).where(ApiKey.key_hash == digest, ApiKey.revoked.is_(False))
    ).first()


async def current_key(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> Principal:
    """The caller's key. 401 without a valid, unrevoked key. Resolved keys are cached briefly in-process; a cache
    hit costs no database session, no thread hop (one stat() of the revocation marker: a revocation through
    `reeflift keys revoke` holds from the next request). A key the API's guard already resolved (before the
    body was read: services/api/guard.py) is not looked up again."""
    early = request.scope.get("reeflift.principal")
    if early is not None:
        return early
    if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
        raise _unauthorized("missing API key (Authorization: Bearer ...)")
    digest = hash_token(credentials.credentials)
    state = request.app.state
    cache: dict = state.auth_cache
    ttl = state.settings.auth_cache_seconds
    now = time.monotonic()
    if ttl > 0:
        # read before any lookup below, so an entry cached now is never older than the stamp it is kept under
        stamp = revocation_stamp(state.store.root)
        if stamp != state.auth_revocation_stamp:  # `reeflift keys revoke` ran: forget every cached key
            cache.clear()
            state.auth_revocation_stamp = stamp
    hit = cache.get(digest)
    if hit is not None and hit[1] > now:
        return hit[0]
    row = await request_db(request).run(_lookup_key, digest)
    if row is None:
        cache.pop(digest, None)
        raise _unauthorized("invalid API key")
    principal = Principal(row.id, row.lab_id, row.role)
    if ttl > 0 and stamp == state.auth_revocation_stamp:  # no revocation seen while the lookup ran
        if len(cache) > 10_000:
            cache.clear()
        cache[digest] = (principal, now + ttl)
    return principal


async def require_write(principal: Annotated[Principal, Depends(current_key)]) -> Principal:
    if not principal.can_write:
        raise HTTPException(403, detail="this API key is read-only; the endpoint needs a `write` key")
    return principal


ReadKey = Annotated[Principal, Depends(current_key)]
WriteKey = Annotated[Principal, Depends(require_write)]


# ------------------------------------------------------------------------------- owned resources
def not_found(what: str, ident) -> HTTPException:
    return HTTPException(404, detail=f"{what} {ident} not found")


def load_site(session: Session, principal: Principal, site_id: int) -> Site:
    site = session.get(Site, site_id)
    if site is None or site.lab_id != principal.lab_id:
        raise not_found("site", site_id)
    return site


def load_survey(session: Session, principal: Principal, survey_id: int) -> Survey:
    row = session.execute(
        select(Survey).join(Site, Site.id == Survey.site_id).where(Survey.id == survey_id, Site.lab_id == principal.lab_id)
    ).scalar_one_or_none()
    if row is None:
        raise not_found("survey", survey_id)
    return row


def load_job(session: Session, principal: Principal, job_id: int) -> Job:
    row = session.execute(
        select(Job).join(Survey, Survey.id == Job.survey_id).join(Site, Site.id == Survey.site_id)
        .where(Job.id == job_id, Site.lab_id == principal.lab_id)
    ).scalar_one_or_none()
    if row is None:
        raise not_found("job", job_id)
    return row


def load_colony(session: Session, principal: Principal, colony_id: int) -> Colony:
    row = session.execute(
        select(Colony).join(Site, Site.id == Colony.site_id).where(Colony.id == colony_id, Site.lab_id == principal.lab_id)
    ).scalar_one_or_none()
    if row is None:
        raise not_found("colony", colony_id)
    return row


# The same lookups for `Db.core`: one statement each, built once; rows carry the table's columns (the response
# models read them by attribute, as they read ORM objects).
_SITE_ROW = select(Site.__table__).where(Site.id == bindparam("id"), Site.lab_id == bindparam("lab"))
_SURVEY_ROW = (select(Survey.__table__).join(Site, Site.id == Survey.site_id)
               .where(Survey.id == bindparam("id"), Site.lab_id == bindparam("lab")))
_JOB_ROW = (select(Job.__table__).join(Survey, Survey.id == Job.survey_id).join(Site, Site.id == Survey.site_id)
            .where(Job.id == bindparam("id"), Site.lab_id == bindparam("lab")))


def _owned_row(conn: Connection, stmt, what: str, ident: int, principal: Principal) -> Row:
    row = conn.execute(stmt, {"id": ident, "lab": principal.lab_id}).first()
    if row is None:
        raise not_found(what, ident)
    return row


def site_row(conn: Connection, principal: Principal, site_id: int) -> Row:
    return _owned_row(conn, _SITE_ROW, "site", site_id, principal)


def survey_row(conn: Connection, principal: Principal, survey_id: int) -> Row:
    return _owned_row(conn, _SURVEY_ROW, "survey", survey_id, principal)


def job_row(conn: Connection, principal: Principal, job_id: int) -> Row:
    return _owned_row(conn, _JOB_ROW, "job", job_id, principal)


def writable_survey(survey_id: SurveyId, session: SessionDep, principal: WriteKey) -> Survey:
    """The caller's survey, for an upload: checked (auth, role, ownership) before the body is read.

    `survey.files_seen`: the survey's highest file id when the request began; an upload that would replace a
    file stored after that (a concurrent upload of the same file finished first) answers 409."""
    survey = load_survey(session, principal, survey_id)
    if survey.archived:
        raise HTTPException(409, detail=f"survey {survey_id} is archived")
    survey.files_seen = session.scalar(select(func.max(SurveyFile.id)).where(SurveyFile.survey_id == survey.id)) or 0
    session.commit()  # end the read transaction: the body may take minutes to arrive
    return survey


WritableSurvey = Annotated[Survey, Depends(writable_survey)]


async def upload_form(request: Request, survey: WritableSurvey) -> Iterator[ParsedForm]:
    """The multipart body, streamed into temporary files; temporary files left uncommitted are removed after."""
    settings: Settings = request.app.state.settings
    form = await parse_multipart(request, request.app.state.store, settings.max_upload_bytes)
    try:
        yield form
    finally:
        form.discard()


UploadForm = Annotated[ParsedForm, Depends(upload_form)]
