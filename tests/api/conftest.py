"""API integration fixtures: through HTTP requests to the app (TestClient), on a fresh database built by the
Alembic migrations per module: SQLite (the embedded default, as `reeflift serve` runs), and the real PostgreSQL
server as well for the modules marked `both_databases` (those about the database: SQL that differs, constraints,
migrations, concurrency, what a column keeps). `pytest --all-databases` runs every module on both."""
from __future__ import annotations

from data import TEST_MAX_UPLOAD, H  # noqa: F401  (shared with the test modules)

import os
import sys
import uuid
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

PG_ADMIN_DSN = "host=127.0.0.1 port=5432 user=postgres dbname=postgres"
PG_URL = "postgresql+psycopg2://postgres@127.0.0.1:5432/{name}"


def _pg_admin():
    import psycopg2

    conn = psycopg2.connect(PG_ADMIN_DSN, connect_timeout=3)
    conn.autocommit = True
    return conn


def make_database(kind: str, tmp: Path) -> tuple[str, callable]:
    """A fresh, migrated database. Returns (url, drop)."""
    from services.store.db import run_migrations

    if kind == "sqlite":
        url = f"sqlite:///{tmp / 'api.db'}"
        run_migrations(url)
        return url, lambda: None
    try:
        admin = _pg_admin()
    except Exception as exc:  # noqa: BLE001
        # In CI (`.ci/run` starts PostgreSQL) a missing server is a failure, never a silent skip.
        (pytest.fail if os.environ.get("CI") else pytest.skip)(f"PostgreSQL not reachable at 127.0.0.1:5432: {exc}")
    name = f"reeflift_test_{uuid.uuid4().hex[:12]}"
    with admin.cursor() as cur:
        cur.execute(f'CREATE DATABASE "{name}"')
    admin.close()
    url = PG_URL.format(name=name)

    def drop():
        conn = _pg_admin()
        with conn.cursor() as cur:
            cur.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.close()

    try:
        run_migrations(url)
    except BaseException:
        drop()
        raise
    return url, drop


def pytest_generate_tests(metafunc):
    if "db_url" in metafunc.fixturenames:
        both = metafunc.definition.get_closest_marker("both_databases") or metafunc.config.getoption("all_databases")
        metafunc.parametrize("db_url", ["sqlite", "postgresql"] if both else ["sqlite"], indirect=True, scope="module")


@pytest.fixture(scope="module")
def db_url(request, tmp_path_factory):
    """The database URL of the module's backend (parametrized by pytest_generate_tests)."""
    url, drop = make_database(request.param, tmp_path_factory.mktemp(f"db-{request.param}"))
    yield url
    drop()


@pytest.fixture(scope="module")
def settings(db_url, tmp_path_factory):
    from services.settings import Settings

    return Settings(database_url=db_url, storage_dir=tmp_path_factory.mktemp("store"),
                    broker_url="redis://127.0.0.1:6379/15", max_upload_bytes=TEST_MAX_UPLOAD,
                    auth_cache_seconds=0, db_pool_size=4)


@pytest.fixture(scope="module")
def app(settings):
    from services.api.app import create_app

    app = create_app(settings)
    yield app
    app.state.engine.dispose()
    app.state.read_engine.dispose()


@pytest.fixture(scope="module")
def client(app):
    from fastapi.testclient import TestClient

    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def session_factory(app):
    return app.state.session_factory


@pytest.fixture(scope="module")
def keys(session_factory):
    """Tokens of two labs, each with a write and a read key."""
    from services.store.keys import create_key

    out = {}
    with session_factory() as s:
        for lab in ("a", "b"):
            for role in ("write", "read"):
                out[f"{lab}_{role}"], _ = create_key(s, f"lab-{lab}", role)
        s.commit()
    return out


@pytest.fixture(autouse=True)
def dispatched(monkeypatch):
    """The API tests test the API, not the queue: `dispatch_job` records the job ids it is called with."""
    from services.api import jobs_dispatch

    calls: list[int] = []
    monkeypatch.setattr(jobs_dispatch, "dispatch_job", lambda job_id: calls.append(job_id))
    return calls


@pytest.fixture(scope="module")
def aw(keys):
    return H(keys["a_write"])


@pytest.fixture(scope="module")
def ar(keys):
    return H(keys["a_read"])


@pytest.fixture(scope="module")
def bw(keys):
    return H(keys["b_write"])


@pytest.fixture()
def new_survey(client, aw):
    """Factory: a new site + survey of lab a; returns (site_id, survey_id)."""

    def make(headers=None, date="2024-05-01"):
        h = headers or aw
        site = client.post("/api/v1/sites", json={"name": f"site-{uuid.uuid4().hex[:8]}"}, headers=h)
        assert site.status_code == 201, site.text
        sv = client.post(f"/api/v1/sites/{site.json()['id']}/surveys", json={"name": "s", "date": date}, headers=h)
        assert sv.status_code == 201, sv.text
        return site.json()["id"], sv.json()["id"]

    return make


@pytest.fixture
def database_factory():
    """make_database(kind, tmp) for tests that build their own database (a fixture, not an import: the suite has
    two conftest modules and `from conftest import ...` would find whichever loaded first)."""
    return make_database
