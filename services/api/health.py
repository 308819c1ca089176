"""`/health`: the process is up. `/ready`: database, broker and store reachable (both without a key)."""
from __future__ import annotations

import os
import re
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from sqlalchemy import text
from sqlalchemy.engine import make_url

from services.api.schemas import Health, Ready

router = APIRouter(tags=["health"])

_ABSOLUTE_PATH = re.compile(r"(?<![\w.:/])/(?:[^\s'\"/:,;()\[\]]+/)*[^\s'\"/:,;()\[\]]*")


def without_paths(text: str) -> str:
    """`text` with absolute filesystem paths removed: a probe's message must not show the server's layout."""
    return _ABSOLUTE_PATH.sub("(server path)", text)


@router.get("/health", response_model=Health, summary="The process is up")
def health() -> Health:
    return Health(status="ok")


def _first_line(exc: Exception) -> str:
    """The driver's own message (SQLAlchemy appends the SQL and a help link on further lines)."""
    return str(getattr(exc, "orig", None) or exc).strip().split("\n", 1)[0]


def check_broker(url: str, timeout: float) -> tuple[bool, str]:
    scheme = url.split("://", 1)[0].lower()
    if scheme in ("redis", "rediss"):
        import redis

        try:
            client = redis.Redis.from_url(url, socket_timeout=timeout, socket_connect_timeout=timeout)
            try:
                client.ping()
            finally:
                client.close()
            return True, "redis ping ok"
        except Exception as exc:  # noqa: BLE001 - any failure means not ready
            return False, without_paths(f"redis: {type(exc).__name__}: {exc}")[:300]
    if scheme.startswith("sqla+"):
        inner = url[len("sqla+"):]
        try:
            u = make_url(inner)
        except Exception as exc:  # noqa: BLE001
            return False, without_paths(f"bad broker URL: {exc}")[:300]
        if u.get_backend_name() == "sqlite":
            path = Path(u.database or "")
            if path.is_file():
                return True, "sqlite broker file exists"
            parent = path.parent if str(path.parent) else Path(".")
            if parent.is_dir() and os.access(parent, os.W_OK):
                return True, "sqlite broker file absent; its folder is writable (created on first use)"
            return False, "sqlite broker file absent and its folder is not writable"
        from sqlalchemy import create_engine

        try:
            eng = create_engine(inner, pool_pre_ping=True, connect_args={"connect_timeout": int(timeout)}
                                if u.get_backend_name() == "postgresql" else {})
            with eng.connect() as conn:
                conn.execute(text("SELECT 1"))
            eng.dispose()
            return True, "broker database reachable"
        except Exception as exc:  # noqa: BLE001
            return False, without_paths(f"broker database: {type(exc).__name__}: {_first_line(exc)}")[:300]
    if scheme == "memory":
        return True, "in-memory broker"
    return False, f"unsupported broker scheme {scheme!r}"


@router.get("/ready", response_model=Ready, summary="Database, broker and store reachable",
            responses={503: {"model": Ready, "description": "something is not reachable"}})
def ready(request: Request):
    settings = request.app.state.settings
    checks: dict[str, dict] = {}
    try:
        with request.app.state.engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        checks["database"] = {"ok": True}
    except Exception as exc:  # noqa: BLE001
        checks["database"] = {"ok": False, "detail": without_paths(f"{type(exc).__name__}: {_first_line(exc)}")[:300]}
    ok, detail = check_broker(settings.broker_url, settings.ready_timeout_seconds)
    checks["broker"] = {"ok": ok, "detail": detail}
    checks["store"] = {"ok": bool(request.app.state.store.ping())}
    all_ok = all(c["ok"] for c in checks.values())
    body = Ready(status="ready" if all_ok else "not ready", checks=checks)
    return JSONResponse(body.model_dump(), status_code=200 if all_ok else 503)
