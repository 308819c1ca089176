"""The reeflift HTTP API: `create_app(settings=None)`; run with
`uvicorn --factory services.api.app:create_app`."""
from __future__ import annotations
# Deferred imports: the routers import the app's dependencies (services.api.deps), so they are
# imported once the app exists.

import math
import re
import time
from concurrent.futures import ThreadPoolExecutor

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, IntegrityError

from services.settings import Settings
from services.store.db import make_engine, make_session_factory
from services.store.files import LocalFileStore, TooLarge
from services.store.validation import UploadError
from core.errors import ExpansionLimit, InputError
from services.api.deps import Db
from services.api.guard import Guard
from services.web import STATIC
from services.web import mount_web

API = "/api/v1"

DESCRIPTION = """
Survey store and colony inventory of **reeflift**.

Every endpoint but `/health` and `/ready` needs an API key: `Authorization: Bearer rl_...`
(create one with `reeflift keys create --lab NAME --role write`). A key sees only its lab's sites,
surveys and colonies (anything else answers 404); a `read` key on a write endpoint answers 403.

Upload errors answer 4xx with `{"detail": {"file", "element", "problem"}}`.
"""


class ServerTiming:
    """Pure ASGI middleware: `Server-Timing: app;dur=MS`, from the app's entry to the start of the response."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()

        async def timed_send(message):
            if message["type"] == "http.response.start":
                dur = f"app;dur={1000 * (time.perf_counter() - t0):.3f}".encode()
                message = {**message, "headers": [*message.get("headers", ()), (b"server-timing", dur)]}
            await send(message)

        await self.app(scope, receive, timed_send)


_SURROGATE = re.compile("[\ud800-\udfff]")


def json_safe(value):
    """`value` with every non-finite float replaced by its JSON5 spelling ("NaN", "Infinity", "-Infinity") and every
    lone surrogate by "?": a 422 body echoes the offending input, and strict JSON (UTF-8) cannot carry them."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    if isinstance(value, str):  # a lone surrogate ("\ud800") has no UTF-8 form: echoed as "?"
        return value.encode("utf-8", "replace").decode("utf-8") if _SURROGATE.search(value) else value
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def without_store_paths(text: str, store_root, name: str) -> str:
    """`text` with paths inside the file store (temporary upload files, blobs) replaced by `name`, the user's own
    file name: an error names the file the user sent, never the server's layout."""
    return re.sub(re.escape(str(store_root)) + r"[^\s'\":,;()\[\]]*", name, text)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    # /docs (Swagger UI) and /redoc with their scripts and styles served by the API itself (the fastapi-offline
    # package ships them): the documentation works with no internet access.
    from fastapi_offline import FastAPIOffline

    app: FastAPI = FastAPIOffline(title="reeflift API", version="1.0.0", description=DESCRIPTION,
                                  static_url="/docs-assets",
                                  # no badge fetched from validator.swagger.io
                                  swagger_ui_parameters={"validatorUrl": None})
    app.state.settings = settings
    app.state.engine = make_engine(settings.database_url, pool_size=settings.db_pool_size, echo=settings.db_echo)
    app.state.session_factory = make_session_factory(app.state.engine)
    # read-only routes (`Db.run`): an autocommit engine (its own pool), so no BEGIN/ROLLBACK round trips. (Not
    # `engine.execution_options(isolation_level=...)`: psycopg2 then switches the level per checkout and back per
    # checkin, which costs more than the rollback it saves.)
    app.state.read_engine = make_engine(settings.database_url, pool_size=settings.db_pool_size, echo=settings.db_echo,
                                        autocommit=True)
    app.state.read_session_factory = make_session_factory(app.state.read_engine)
    # at most as many threads doing `Db` work as the pool has connections: no overflow connections opened and
    # closed under bursts, fewer threads fighting for the GIL
    app.state.db = Db(app.state.read_session_factory, app.state.read_engine,
                      ThreadPoolExecutor(settings.db_pool_size, thread_name_prefix="reeflift-db"))
    app.state.store = LocalFileStore(settings.storage_dir)
    app.state.auth_cache = {}
    app.state.auth_revocation_stamp = 0  # see services/store/keys.py: REVOCATION_MARKER

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError):
        return JSONResponse({"detail": json_safe(jsonable_encoder(exc.errors()))}, status_code=422)

    store_root = app.state.store.root

    def public(detail: dict, name: str) -> dict:
        return {k: without_store_paths(v, store_root, name) if isinstance(v, str) else v for k, v in detail.items()}

    @app.exception_handler(UploadError)
    async def _upload_error(_: Request, exc: UploadError):
        return JSONResponse({"detail": public(exc.to_dict(), exc.file)}, status_code=exc.status)

    @app.exception_handler(InputError)
    async def _input_error(_: Request, exc: InputError):
        return JSONResponse({"detail": public(exc.to_dict(), "(uploaded file)")},
                            status_code=413 if isinstance(exc, ExpansionLimit) else 422)

    @app.exception_handler(TooLarge)
    async def _too_large(_: Request, exc: TooLarge):
        return JSONResponse({"detail": {"file": "body", "element": "size",
                                        "problem": f"upload larger than the limit of {exc.limit} bytes"}},
                            status_code=413, headers={"Connection": "close"})

    @app.exception_handler(IntegrityError)
    async def _integrity(_: Request, exc: IntegrityError):
        return JSONResponse({"detail": "conflicts with an existing resource"}, status_code=409)

    @app.exception_handler(DataError)
    async def _data_error(_: Request, exc: DataError):
        return JSONResponse({"detail": "a value is out of the database's range"}, status_code=422)

    from services.api import (changes, colonies, colony_views, current, edits, exports, geotiff_exports, health,
                              jobs, param_forms, reports, results, review, sites, survey_exports, surveys, uploads,
                              views)

    app.include_router(health.router)
    app.include_router(health.router, prefix=API, include_in_schema=False)
    for module in (sites, surveys, current, uploads, jobs, colonies, changes, reports, results, param_forms,
                   exports, survey_exports, geotiff_exports, views, colony_views, edits, review):
        app.include_router(module.router, prefix=API)
    mount_web(app)
    app.add_middleware(Guard, api_prefix=API, max_json_bytes=settings.max_json_bytes, index_html=STATIC / "index.html")
    if settings.server_timing:
        app.add_middleware(ServerTiming)
    return app
