"""Property-based run over the OpenAPI schema (schemathesis): no request may answer 5xx.

Bounded: a few examples per operation (about 100 in all per database backend). A second pass sends the same
generated JSON bodies with one value (anywhere in the body) made non-finite (`NaN`, `Infinity`, `-Infinity`:
Python's JSON reader accepts them, so the server sees real non-finite floats); every such request must be 422."""
from __future__ import annotations

import json
import math
import os
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.both_databases  # PostgreSQL refuses values SQLite keeps (NUL in text, integers past 64 bits)

API = "/api/v1"
EXAMPLES_PER_OPERATION = int(os.environ.get("REEFLIFT_FUZZ_EXAMPLES", "3"))
NON_FINITE = (math.nan, math.inf, -math.inf)


@pytest.fixture(scope="module")
def seeded(client, aw):
    """Some resources, so that generated ids (small integers) sometimes hit real rows."""
    import data

    site = client.post(f"{API}/sites", json={"name": "fuzz-site"}, headers=aw).json()["id"]
    sid = client.post(f"{API}/sites/{site}/surveys", json={"name": "fuzz", "date": "2024-01-01"}, headers=aw).json()["id"]
    client.put(f"{API}/surveys/{sid}/mesh", files={"file": ("m.ply", data.PLY_LABELLED)}, headers=aw)
    client.put(f"{API}/surveys/{sid}/cameras", files={"file": ("c.xml", data.metashape_xml())}, headers=aw)
    return site, sid


def _paths(value, prefix=()):
    """Every place in a JSON value where a number could stand: (path, ...), the root included."""
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, (*prefix, i))


def _replaced(value, path, new):
    if not path:
        return new
    head, rest = path[0], path[1:]
    if isinstance(value, dict):
        return {**value, head: _replaced(value[head], rest, new)}
    return [*value[:head], _replaced(value[head], rest, new), *value[head + 1:]]


# issue 26: values at the edges of what JSON can carry: huge and subnormal numbers, a boolean where a number may
# stand, a lone surrogate, a string of 300 kB (under the 1 MiB JSON limit)
EXTREMES = (1e300, -1e300, 1e-320, True, "x\ud800y", "\udfff", "x" * 300_000, 2**70)


@st.composite
def with_non_finite(draw, case_strategy, values=NON_FINITE):
    """A generated case whose JSON body carries one of `values` somewhere (sent as raw bytes: JSON5 `NaN` etc.)."""
    case = draw(case_strategy)
    body = case.body
    if not isinstance(body, (dict, list)):
        return None
    paths = list(_paths(body))
    # prefer leaves and direct fields over replacing the whole body
    path = draw(st.sampled_from(paths[1:] or paths))
    case.body = json.dumps(_replaced(body, path, draw(st.sampled_from(values)))).encode()
    case.media_type = "application/json"
    return case, path


def _fuzz(schema, aw, make_strategy, check, examples=EXAMPLES_PER_OPERATION) -> tuple[int, list[str], float]:
    failures: list[str] = []
    n_cases = 0
    # CPU seconds of this process (the app runs in it): the fuzz's own cost, not the machine's load
    started = time.process_time()
    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) >= 30

    for op in operations:
        strategy = make_strategy(op)
        if strategy is None:
            continue

        @settings(max_examples=examples, deadline=None, database=None,
                  derandomize=os.environ.get("REEFLIFT_FUZZ_RANDOM") is None, suppress_health_check=list(HealthCheck))
        @given(drawn=strategy)
        def run(drawn):
            nonlocal n_cases
            if drawn is None:
                return
            n_cases += 1
            problem = check(drawn, aw)
            if problem:
                failures.append(problem)

        run()
    return n_cases, failures, time.process_time() - started


def test_no_server_errors(app, aw, seeded):
    import schemathesis

    schema = schemathesis.openapi.from_asgi("/openapi.json", app)

    def check(case, headers):
        resp = case.call(headers=headers)
        if resp.status_code >= 500:
            return f"{case.method} {case.formatted_path} -> {resp.status_code}: {resp.text[:300]}"
        return None

    n_cases, failures, elapsed = _fuzz(schema, aw, lambda op: op.as_strategy(), check)
    print(f"schemathesis: {n_cases} cases in {elapsed:.1f} s of CPU")
    assert not failures, "\n".join(failures)
    assert elapsed < 60


def test_non_finite_numbers_in_json_bodies_are_422(app, aw, seeded):
    import schemathesis

    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    json_ops = 0

    def strategy(op):
        nonlocal json_ops
        body = op.definition.raw.get("requestBody", {}).get("content", {})
        if "application/json" not in body:
            return None
        json_ops += 1
        return with_non_finite(op.as_strategy())

    def check(drawn, headers):
        case, path = drawn
        resp = case.call(headers=headers)
        where = f"{case.method} {case.formatted_path} body{list(path)}"
        if resp.status_code >= 500:
            return f"{where} -> {resp.status_code}: {resp.text[:300]}"
        if resp.status_code in (401, 403, 404, 405, 409, 413, 415):
            return None  # refused before the body mattered
        if resp.status_code != 422:
            return f"{where} -> {resp.status_code} (expected 422): {resp.text[:300]}"
        detail = resp.json()["detail"]  # the body renders as strict JSON
        if not isinstance(detail, list) or not all(d.get("loc", [None])[0] == "body" for d in detail):
            return f"{where}: 422 without a body field named: {resp.text[:300]}"
        return None

    n_cases, failures, elapsed = _fuzz(schema, aw, strategy, check, examples=4 * EXAMPLES_PER_OPERATION)
    print(f"schemathesis (non-finite): {n_cases} cases over {json_ops} JSON-body operations in {elapsed:.1f} s of CPU")
    assert json_ops >= 4 and n_cases >= json_ops
    assert not failures, "\n".join(failures)


def test_extreme_values_in_json_bodies_never_5xx(app, aw, seeded):
    """Issue 26: 1e300, 1e-320, booleans, lone surrogates, huge strings and integers anywhere in a JSON body: a
    4xx or a success, never a 5xx, and a 422 body is always strict JSON."""
    import schemathesis

    schema = schemathesis.openapi.from_asgi("/openapi.json", app)

    def strategy(op):
        body = op.definition.raw.get("requestBody", {}).get("content", {})
        return with_non_finite(op.as_strategy(), EXTREMES) if "application/json" in body else None

    def check(drawn, headers):
        case, path = drawn
        resp = case.call(headers=headers)
        where = f"{case.method} {case.formatted_path} body{list(path)}"
        if resp.status_code >= 500:
            return f"{where} -> {resp.status_code}: {resp.text[:300]}"
        if resp.status_code == 422:
            json.loads(resp.text)  # strict JSON (no NaN, no unencodable text)
        return None

    n_cases, failures, elapsed = _fuzz(schema, aw, strategy, check, examples=3 * EXAMPLES_PER_OPERATION)
    print(f"extremes: {n_cases} cases in {elapsed:.1f} s of CPU")
    assert n_cases >= 20
    assert not failures, "\n".join(failures)
