"""`reeflift client` as a user runs it (a subprocess) against the API served over a real socket (uvicorn):
problems on the user's side are one line and exit 2; `--job-id` reaches colonies, inventory and the current
result."""
from __future__ import annotations

import json
import os
import random
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def served(app):
    import uvicorn

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(10)


def cli(*args, key=None, url=None, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("REEFLIFT_URL", None)
    env.pop("REEFLIFT_API_KEY", None)
    pre = [*(["--url", url] if url else []), *(["--key", key] if key else [])]
    return subprocess.run([sys.executable, "-m", "reeflift", "client", *pre, *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=60, **kw)


def _one_line(r, *words):
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert all(w in lines[0] for w in words), lines[0]


def _one_backend(db_url):
    if not db_url.startswith("sqlite"):
        pytest.skip("about the client's side, not the database: run once")


def test_user_side_problems_are_one_line_exit_2(served, keys, tmp_path, db_url):
    _one_backend(db_url)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        dead = f"http://127.0.0.1:{s.getsockname()[1]}"
    _one_line(cli("sites", "list", url=dead), "cannot reach the API", dead)
    key = keys["a_write"]
    _one_line(cli("jobs", "submit", "1", "--kind", "pipeline", "--params", "{not json", url=served, key=key),
              "--params", "JSON")
    _one_line(cli("jobs", "submit", "1", "--kind", "pipeline", "--params", "[1]", url=served, key=key), "--params")
    missing = tmp_path / "nope" / "mesh.ply"
    _one_line(cli("upload", "1", "--mesh", str(missing), url=served, key=key), str(missing), "No such file")


def test_closed_pipe_stops_quietly(served, client, aw, keys, db_url):
    _one_backend(db_url)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for i in range(30):  # enough output that it cannot all sit in the pipe's buffer
        client.post("/api/v1/sites", json={"name": f"pipe-site-{i}-{'x' * 150}", "region": "r" * 190}, headers=aw)
    proc = subprocess.Popen([sys.executable, "-m", "reeflift", "client", "--url", served, "--key", keys["a_read"],
                             "sites", "list"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, env=env)
    proc.stdout.close()  # the reader is gone before the client writes
    err = proc.stderr.read().decode()
    rc = proc.wait(60)
    # `| head` closing early is the reader's choice: no line about it, exit 128 + SIGPIPE as `cat` does
    assert rc == 141 and err == "", err


def test_job_id_for_colonies_inventory_and_current(served, client, aw, keys, new_survey, session_factory):
    from test_colonies import colony, result_job

    site, sid = new_survey()
    with session_factory() as s:
        first, second = result_job(s, sid), result_job(s, sid)
        s.add_all([colony(sid, site, i, random.Random(i), job_id=first) for i in range(3)])
        s.add_all([colony(sid, site, i, random.Random(i), job_id=second) for i in range(5)])
        s.commit()
    key = keys["a_write"]

    def run_json(*args):
        r = cli(*args, url=served, key=key)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)

    count = lambda inv: next(x["count"] for x in inv["surveys"] if x["survey_id"] == sid)  # noqa: E731
    assert count(run_json("inventory", str(site), "--json")) == 5
    assert count(run_json("inventory", str(site), "--job-id", str(first), "--json")) == 3
    # by default a table: the survey's count, then a row per class with its areas' unit in the header
    table = cli("inventory", str(site), url=served, key=key)
    assert table.returncode == 0, table.stderr
    assert f"survey {sid} " in table.stdout and ": 5 colonies, planar area" in table.stdout
    assert "planar area (model^2)" in table.stdout or "planar area (m^2)" in table.stdout
    listed = cli("colonies", "list", "--survey-id", str(sid), url=served, key=key)
    assert listed.returncode == 0 and re.search(r"planar area \((m|model)\^2\)", listed.stdout.splitlines()[0])
    assert len(run_json("colonies", "list", "--survey-id", str(sid), "--job-id", str(first), "--json")) == 3
    assert run_json("surveys", "current", str(sid), "--job-id", str(first))["job_id"] == first
    assert count(run_json("inventory", str(site), "--json")) == 3
    assert len(run_json("colonies", "list", "--survey-id", str(sid), "--json")) == 3
    assert run_json("surveys", "current", str(sid), "--latest")["job_id"] == second


def test_lists_print_every_item(served, keys, new_survey, session_factory, db_url):
    """Issue 23: `jobs list`, `surveys list` and `colonies list` print the whole list as one JSON list (the API
    answers pages: the client follows them), and `--limit N` asks for no more than N."""
    _one_backend(db_url)
    from test_colonies import colony, result_job

    site, sid = new_survey()
    with session_factory() as s:
        jobs = [result_job(s, sid) for _ in range(3)]
        s.add_all([colony(sid, site, i, random.Random(i), job_id=jobs[-1]) for i in range(4)])
        s.commit()

    def run_json(*args):
        r = cli(*args, url=served, key=keys["a_read"])
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)

    assert [j["id"] for j in run_json("jobs", "list", "--survey-id", str(sid))] == jobs[::-1]
    assert [v["id"] for v in run_json("surveys", "list", "--site-id", str(site))] == [sid]
    every = [c["id"] for c in run_json("colonies", "list", "--survey-id", str(sid), "--json")]
    assert len(every) == 4 and every == sorted(every)
    assert [c["id"] for c in run_json("colonies", "list", "--survey-id", str(sid), "--limit", "3", "--json")] \
        == every[:3]
