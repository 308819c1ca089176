"""`reeflift keys create/list/revoke`: found like `serve --var` finds its database, one-line errors (exit 2)
with no stray database file, and a revocation refused from the API's very next request even with the key cache
on."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.both_databases  # the CLI finds either database

API = "/api/v1"


def _keys(capsys, *argv) -> tuple[int, str, str]:
    from reeflift.cli import main

    rc = main(["keys", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_missing_database_is_one_line_and_leaves_nothing(tmp_path, monkeypatch, capsys, db_url):
    if not db_url.startswith("sqlite"):
        pytest.skip("about SQLite files: run once")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("REEFLIFT_DATABASE_URL", raising=False)
    for argv in (["list"], ["revoke", "1"], ["list", "--var", str(tmp_path / "elsewhere")]):
        rc, out, err = _keys(capsys, *argv)
        assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert "no database at" in err and "reeflift.db" in err
    assert list(tmp_path.iterdir()) == []  # no ./var, no empty reeflift.db
    rc, _, err = _keys(capsys, "list", "--database-url", "postgresql+psycopg2://nobody@127.0.0.1:1/none")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "cannot use the database" in err, err


def test_create_list_revoke_with_the_cache_on(tmp_path, monkeypatch, capsys, db_url):
    from fastapi.testclient import TestClient

    from services.api.app import create_app
    from services.settings import Settings

    monkeypatch.delenv("REEFLIFT_DATABASE_URL", raising=False)
    monkeypatch.delenv("REEFLIFT_STORAGE_DIR", raising=False)
    var = tmp_path / "var"
    where = ["--var", str(var)] + ([] if db_url.startswith("sqlite") else ["--database-url", db_url])
    url = f"sqlite:///{var.resolve()}/reeflift.db" if db_url.startswith("sqlite") else db_url
    rc, token, err = _keys(capsys, "create", "--lab", "cli-lab", "--role", "write", "--name", "field laptop", *where)
    assert rc == 0 and token.strip().startswith("rl_"), err
    token = token.strip()
    rc, _, _ = _keys(capsys, "create", "--lab", "cli-lab", "--role", "read", *where)
    rc, listing, _ = _keys(capsys, "list", *where)
    assert rc == 0 and "field laptop" in listing and token not in listing and token[:10] in listing
    key_id = int(next(line for line in listing.splitlines() if "field laptop" in line).split()[0])

    app = create_app(Settings(database_url=url, storage_dir=var / "store", broker_url="memory://",
                              auth_cache_seconds=3600))
    h = {"Authorization": f"Bearer {token}"}
    try:
        with TestClient(app) as c:
            assert c.get(f"{API}/sites", headers=h).status_code == 200  # cached for an hour from here
            assert c.get(f"{API}/sites", headers=h).status_code == 200
            rc, _, err = _keys(capsys, "revoke", str(key_id), *where)
            assert rc == 0, err
            assert c.get(f"{API}/sites", headers=h).status_code == 401  # the next request
    finally:
        app.state.engine.dispose()
        app.state.read_engine.dispose()
    rc, listing, _ = _keys(capsys, "list", *where)
    assert "field laptop" not in listing
    rc, listing, _ = _keys(capsys, "list", "--all", *where)
    assert "revoked" in next(line for line in listing.splitlines() if "field laptop" in line)
    rc, _, err = _keys(capsys, "revoke", "99999", *where)
    assert rc == 2 and "no key 99999" in err and len(err.strip().splitlines()) == 1
