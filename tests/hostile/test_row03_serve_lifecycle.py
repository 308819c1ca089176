"""Issue 26 row 3 (and issue 29's clean stop), with real processes: `kill -9` of `reeflift serve` during a job
leaves nothing it started alive more than 10 s later, running job included, and the next `serve` on the same
folder re-queues that job, which then succeeds; SIGTERM stops serve cleanly, in one line, without Celery's
`ForkPoolWorker exited with 'signal 15'` error."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from stack import ROOT, _free_port

pytestmark = [pytest.mark.timeout(400), pytest.mark.skipif(not sys.platform.startswith("linux"),
                                                           reason="parent-death signal is Linux only")]


def descendants(pid: int) -> set[int]:
    """Every live process below `pid` (from /proc: children, grandchildren, ...)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if fields[0] != "Z":
                parent[int(d.name)] = int(fields[1])
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out.update(kids)
        todo += kids
    return out


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_for(pred, timeout: float, what: str):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Serve:
    def __init__(self, var: Path):
        self.var = var
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("REEFLIFT_")}
        self.env.update(PYTHONPATH=str(ROOT), REEFLIFT_JOB_STALE_SECONDS="4", OMP_NUM_THREADS="1")
        self.p = subprocess.Popen([sys.executable, "-m", "reeflift", "serve", "--port", str(self.port), "--var",
                                   str(var), "--concurrency", "1", "--grace", "10"], cwd=ROOT, env=self.env,
                                  stdout=subprocess.DEVNULL, stderr=open(var.parent / f"serve-{self.port}.log", "wb"),
                                  start_new_session=True)

    @property
    def log(self) -> str:
        return (self.var.parent / f"serve-{self.port}.log").read_text(errors="replace")

    def ready(self) -> bool:
        try:
            up = httpx.get(self.url + "/health", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False
        procs = descendants(self.p.pid)
        return up and any(descendants(c) for c in procs if "celery" in _cmdline(c))  # a pool process is up


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _job(url: str, jid: int) -> dict:
    from services.store.db import make_engine, make_session_factory
    from services.store.models import Job

    engine = make_engine(url)
    try:
        with make_session_factory(engine)() as s:
            j = s.get(Job, jid)
            return {"state": j.state, "progress": j.progress, "attempts": j.attempts, "recoveries": j.recoveries}
    finally:
        engine.dispose()


def test_row03_sigkill_of_serve_mid_job_leaves_nothing_and_the_job_is_requeued(tmp_path):
    var = tmp_path / "var"
    serve = Serve(var)
    everyone: set[int] = set()
    try:
        wait_for(serve.ready, 180, "serve's API and worker")
        db_url = f"sqlite:///{var.resolve()}/reeflift.db"
        from services.store.db import make_engine, make_session_factory
        from services.store.keys import create_key
        from services.store.models import Job

        engine = make_engine(db_url)
        with make_session_factory(engine)() as s:
            key, _ = create_key(s, "lab", "write")
            s.commit()
        h = {"Authorization": f"Bearer {key}"}
        site = httpx.post(serve.url + "/api/v1/sites", json={"name": "s"}, headers=h).json()
        survey = httpx.post(serve.url + f"/api/v1/sites/{site['id']}/surveys", json={"name": "a", "date": "2024-05-01"},
                            headers=h).json()
        with make_session_factory(engine)() as s:  # the internal probe kind: a job that runs for 15 s
            row = Job(survey_id=survey["id"], kind="probe", params={"seconds": 15, "steps": 150}, state="queued",
                      progress=0.0, log="", attempts=1)
            s.add(row)
            s.commit()
            jid = row.id
        engine.dispose()
        env = dict(serve.env, REEFLIFT_DATABASE_URL=db_url, REEFLIFT_BROKER_URL=f"sqla+sqlite:///{var.resolve()}/broker.db",
                   REEFLIFT_STORAGE_DIR=str(var.resolve() / "store"))
        subprocess.run([sys.executable, "-c", f"from services.worker.app import enqueue; enqueue({jid}, 'probe')"],
                       cwd=ROOT, env=env, check=True, timeout=120)
        wait_for(lambda: _job(db_url, jid)["progress"] > 0.05, 120, "the job to run")
        everyone = descendants(serve.p.pid)
        assert any("celery" in _cmdline(p) for p in everyone) and any("uvicorn" in _cmdline(p) for p in everyone)
        os.kill(serve.p.pid, signal.SIGKILL)
        serve.p.wait(timeout=10)
        t0 = time.monotonic()
        left = wait_for(lambda: not any(alive(p) for p in everyone) or None, 10,
                        f"serve's processes to die: {[(p, _cmdline(p)) for p in everyone if alive(p)]}")
        assert left and time.monotonic() - t0 <= 10
        assert _job(db_url, jid)["state"] == "running"  # cut off mid-run
        # the next serve re-queues the job, which runs to the end
        serve2 = Serve(var)
        try:
            wait_for(serve2.ready, 180, "the second serve")
            j = wait_for(lambda: (j := _job(db_url, jid))["state"] in ("succeeded", "failed") and j, 180,
                         "the re-queued job to finish")
            assert j["state"] == "succeeded" and j["attempts"] >= 2, j
            # a clean SIGTERM stop: one line, no error, a few seconds
            kids = descendants(serve2.p.pid)
            t0 = time.monotonic()
            serve2.p.send_signal(signal.SIGTERM)
            serve2.p.wait(timeout=60)
            took = time.monotonic() - t0
            log = serve2.log
            assert serve2.p.returncode == 0
            assert "stopped cleanly" in log and "ERROR" not in log and "signal 15" not in log, log[-2000:]
            assert took < 15, took  # ~1-2 s on an idle machine
            assert not any(alive(p) for p in kids)
        finally:
            if serve2.p.poll() is None:
                os.killpg(serve2.p.pid, signal.SIGKILL)
    finally:
        if serve.p.poll() is None:
            os.killpg(serve.p.pid, signal.SIGKILL)
        for p in everyone:
            if alive(p):
                os.kill(p, signal.SIGKILL)
