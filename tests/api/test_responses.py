"""What every response shows: timestamps in UTC with `Z`; no server path in /ready or in error messages."""
from __future__ import annotations

import datetime as dt
import re

import data
import pytest

pytestmark = pytest.mark.both_databases  # SQLite keeps no time zone

API = "/api/v1"
ISO_Z = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z$")


def _timestamps(value, key=""):
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _timestamps(v, k)
    elif isinstance(value, list):
        for v in value:
            yield from _timestamps(v, key)
    elif key.endswith("_at") and value is not None:
        yield key, value


def test_every_timestamp_is_utc_with_z(client, aw, ar, new_survey, session_factory):
    from services.store.models import Job

    site_id, sid = new_survey()
    up = client.put(f"{API}/surveys/{sid}/mesh", files={"file": ("reef.ply", data.PLY_LABELLED)}, headers=aw)
    file_id = up.json()["id"]
    with session_factory() as s:
        # a zone other than UTC on the way in: the answer is still UTC
        plus10 = dt.timezone(dt.timedelta(hours=10))
        job = Job(survey_id=sid, kind="pipeline", params={}, state="succeeded",
                  started_at=dt.datetime(2024, 5, 1, 22, 0, tzinfo=plus10),
                  finished_at=dt.datetime(2024, 5, 1, 23, 0, tzinfo=plus10))
        s.add(job)
        s.commit()
        job_id = job.id
    answers = [up.json(),
               client.get(f"{API}/sites/{site_id}", headers=ar).json(),
               client.get(f"{API}/sites", headers=ar).json(),
               client.get(f"{API}/surveys/{sid}", headers=ar).json(),
               client.get(f"{API}/sites/{site_id}/surveys", headers=ar).json(),
               client.get(f"{API}/surveys/{sid}/files", headers=ar).json(),
               client.get(f"{API}/jobs/{job_id}", headers=ar).json(),
               client.get(f"{API}/jobs", params={"survey_id": sid}, headers=ar).json()]
    seen = [ts for a in answers for ts in _timestamps(a)]
    assert {k for k, _ in seen} >= {"created_at", "started_at", "finished_at"}, seen
    bad = [(k, v) for k, v in seen if not ISO_Z.match(v)]
    assert not bad, bad
    got = client.get(f"{API}/jobs/{job_id}", headers=ar).json()
    assert got["started_at"].startswith("2024-05-01T12:00:00") and got["finished_at"].startswith("2024-05-01T13:00:00")
    assert file_id


def test_ready_never_prints_server_paths(app, client, tmp_path):
    old = app.state.settings
    try:
        for broker in (f"sqla+sqlite:///{tmp_path}/missing/dir/b.db", f"sqla+sqlite:///{tmp_path}/b.db",
                       f"sqla+postgresql+psycopg2://nobody@{tmp_path}/x"):
            app.state.settings = old.model_copy(update={"broker_url": broker, "ready_timeout_seconds": 0.5})
            r = client.get("/ready")
            assert r.json()["checks"]["broker"]["detail"], r.text
            assert str(tmp_path) not in r.text and "/missing/dir" not in r.text, r.text
    finally:
        app.state.settings = old
