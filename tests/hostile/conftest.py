"""Hostile-use tests (issue 26): one test per row, through real HTTP to a real uvicorn process (`Stack`, shared
with tests/worker), on SQLite and on PostgreSQL where the row is about the database."""
from __future__ import annotations

import sys
import uuid
from pathlib import Path

import httpx
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "api"))
from stack import make_stack  # noqa: E402,F401  (the fixture, shared with tests/worker)

API = "/api/v1"


class Api:
    """httpx against the stack's API with its write key."""

    def __init__(self, stack):
        self.stack = stack
        self.url = stack.url + API
        self.headers = {"Authorization": f"Bearer {stack.key}"}
        self.http = httpx.Client(base_url=self.url, headers=self.headers, timeout=60)

    def survey(self) -> int:
        site = self.http.post("/sites", json={"name": f"site-{uuid.uuid4().hex[:8]}"})
        assert site.status_code == 201, site.text
        sv = self.http.post(f"/sites/{site.json()['id']}/surveys", json={"name": "s", "date": "2024-05-01"})
        assert sv.status_code == 201, sv.text
        return sv.json()["id"]


@pytest.fixture(scope="module", params=["sqlite", "pg"])
def api(request, make_stack):
    stack = make_stack(request.param)
    try:
        stack.start_api()
        a = Api(stack)
        yield a
        a.http.close()
    finally:
        stack.stop()


@pytest.fixture(scope="module")
def sqlite_api(make_stack):
    """For rows that are not about the database."""
    stack = make_stack("sqlite")
    try:
        stack.start_api()
        a = Api(stack)
        yield a
        a.http.close()
    finally:
        stack.stop()
