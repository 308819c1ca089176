"""/health, /ready (database, broker, store), the dispatch hook's default, and the `keys` / `db` commands."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.both_databases  # /ready reaches the database

API = "/api/v1"


def test_health_needs_no_key(client):
    r = client.get("/health")
    assert r.status_code == 200 and r.json() == {"status": "ok"}


def test_ready_with_redis_broker(client):
    r = client.get("/ready")
    assert r.status_code == 200, r.text
    assert r.json()["checks"]["database"]["ok"] and r.json()["checks"]["broker"]["ok"] and r.json()["checks"]["store"]["ok"]


def test_ready_reports_unreachable_broker(app, client, tmp_path):
    old = app.state.settings
    try:
        app.state.settings = old.model_copy(update={"broker_url": "redis://127.0.0.1:1/0", "ready_timeout_seconds": 0.5})
        r = client.get("/ready")
        assert r.status_code == 503 and not r.json()["checks"]["broker"]["ok"]
        app.state.settings = old.model_copy(update={"broker_url": f"sqla+sqlite:///{tmp_path}/missing/dir/b.db"})
        assert client.get("/ready").status_code == 503
        (tmp_path / "b.db").write_bytes(b"")
        app.state.settings = old.model_copy(update={"broker_url": f"sqla+sqlite:///{tmp_path}/b.db"})
        assert client.get("/ready").status_code == 200
    finally:
        app.state.settings = old


def test_settings_from_environment(monkeypatch):
    from services.settings import Settings

    s = Settings()
    assert s.database_url == "sqlite:///./var/reeflift.db" and s.max_upload_bytes == 4 * 1024**3
    assert s.broker_url == "sqla+sqlite:///./var/broker.db" and str(s.storage_dir) == "var/store"
    monkeypatch.setenv("REEFLIFT_MAX_UPLOAD_BYTES", "1234")
    monkeypatch.setenv("REEFLIFT_DATABASE_URL", "postgresql+psycopg2://u@h/db")
    s = Settings()
    assert s.max_upload_bytes == 1234 and s.database_url.endswith("/db")


def test_cli_db_upgrade_and_keys_create(tmp_path, capsys, db_url):
    if not db_url.startswith("sqlite"):
        pytest.skip("the CLI is exercised once, on SQLite")
    from fastapi.testclient import TestClient

    from reeflift.cli import main
    from services.api.app import create_app
    from services.settings import Settings

    url = f"sqlite:///{tmp_path / 'cli.db'}"
    assert main(["db", "upgrade", "--database-url", url]) == 0
    capsys.readouterr()
    assert main(["keys", "create", "--lab", "reef-lab", "--role", "write", "--database-url", url]) == 0
    token = capsys.readouterr().out.strip()
    assert token.startswith("rl_") and len(token) > 40
    app = create_app(Settings(database_url=url, storage_dir=tmp_path / "store"))
    with TestClient(app) as c:
        r = c.post(f"{API}/sites", json={"name": "x"}, headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 201
    app.state.engine.dispose()
