"""Hostile-use tests (issue 26): one test per row, through real HTTP to a real uvicorn process (`Stack`, shared
with tests/worker), on SQLite and on PostgreSQL where the row is about the database."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "api"))
from stack import Api, make_stack  # noqa: E402,F401  (make_stack: the fixture, shared with tests/worker)

def _running_api(make_stack, backend: str):
    stack = make_stack(backend)
    try:
        stack.start_api()
        a = Api(stack)
        yield a
        a.http.close()
    finally:
        stack.stop()


@pytest.fixture(scope="module", params=["sqlite", "pg"])
def api(request, make_stack):
    yield from _running_api(make_stack, request.param)


@pytest.fixture(scope="module")
def sqlite_api(make_stack):
    """For rows that are not about the database."""
    yield from _running_api(make_stack, "sqlite")
