"""Real processes for the integration tests (tests/worker, tests/hostile): `Stack`, an API (uvicorn) and Celery
workers on one backend, either the machine's PostgreSQL + Redis (fresh database, unique Redis key prefix) or the
embedded default (SQLite + kombu's SQLAlchemy broker on a file). A conftest imports `make_stack` to offer it."""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
from typing import Iterator

import pytest

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
STALE = 4  # REEFLIFT_JOB_STALE_SECONDS in the tests: a dead worker's job is taken over after ~4 s


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pg_available() -> bool:
    try:
        import psycopg2

        psycopg2.connect(host="127.0.0.1", port=5432, user="postgres", dbname="postgres", connect_timeout=2).close()
        import redis

        redis.Redis(host="127.0.0.1", port=6379, socket_connect_timeout=2).ping()
        return True
    except Exception:  # noqa: BLE001
        return False


def _pg_exec(sql: str) -> None:
    import psycopg2

    conn = psycopg2.connect(host="127.0.0.1", port=5432, user="postgres", dbname="postgres")
    conn.autocommit = True
    try:
        with conn.cursor() as cur:
            cur.execute(sql)
    finally:
        conn.close()


class Stack:
    """API + workers on one backend. `client` is a services.client.Client with a write key."""

    def __init__(self, backend: str, root: Path):
        self.backend = backend
        self.root = root
        self.procs: list[subprocess.Popen] = []
        self.workers: list[subprocess.Popen] = []
        env = dict(os.environ)
        env.update(PYTHONPATH=str(ROOT), REEFLIFT_STORAGE_DIR=str(root / "store"), REEFLIFT_JOB_STALE_SECONDS=str(STALE),
                   REEFLIFT_AUTH_CACHE_SECONDS="0", PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1",
                   REEFLIFT_DETECT_CHUNK="7")
        if backend == "pg":
            self.dbname = f"reeflift_t_{uuid.uuid4().hex[:10]}"
            _pg_exec(f'CREATE DATABASE "{self.dbname}"')
            env["REEFLIFT_DATABASE_URL"] = f"postgresql+psycopg2://postgres@127.0.0.1:5432/{self.dbname}"
            env["REEFLIFT_BROKER_URL"] = "redis://127.0.0.1:6379/0"
            env["REEFLIFT_REDIS_PREFIX"] = f"rlt-{uuid.uuid4().hex[:8]}:"
            env["REEFLIFT_VISIBILITY_TIMEOUT"] = "6"
        else:
            self.dbname = None
            env["REEFLIFT_DATABASE_URL"] = f"sqlite:///{root}/reeflift.db"
            env["REEFLIFT_BROKER_URL"] = f"sqla+sqlite:///{root}/broker.db"
        self.env = env
        from services.store.db import make_engine, make_session_factory, run_migrations

        run_migrations(env["REEFLIFT_DATABASE_URL"])
        self.engine = make_engine(env["REEFLIFT_DATABASE_URL"], pool_size=2)
        self.Session = make_session_factory(self.engine)
        from services.store.keys import create_key

        with self.Session() as s:
            self.key, _ = create_key(s, "testlab", "write")
            s.commit()
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"

    # -- processes ------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def running(self, concurrency: int = 1) -> Iterator["Stack"]:
        """The API and one worker process of `concurrency` started; everything stopped on exit."""
        try:
            self.start_api()
            self.start_worker(concurrency=concurrency)
            yield self
        finally:
            self.stop()

    def start_api(self) -> None:
        log = open(self.root / "api.log", "ab")
        p = subprocess.Popen([PY, "-m", "uvicorn", "--factory", "services.api.app:create_app", "--host", "127.0.0.1",
                              "--port", str(self.port), "--log-level", "warning"], cwd=ROOT, env=self.env,
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        import httpx

        for _ in range(300):
            try:
                if httpx.get(self.url + "/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if p.poll() is not None:
                raise RuntimeError((self.root / "api.log").read_text()[-3000:])
            time.sleep(0.1)
        from services.client import Client

        self.client = Client(self.url, self.key, timeout=60)

    def start_worker(self, name: str | None = None, concurrency: int = 1, wait: bool = True) -> subprocess.Popen:
        name = name or f"w{len(self.workers) + 1}-{uuid.uuid4().hex[:4]}"
        logf = self.root / f"worker-{name}.log"
        p = subprocess.Popen([PY, "-m", "celery", "-A", "services.worker.app", "worker", "-Q", "cpu,gpu",
                              "-c", str(concurrency), "-n", f"{name}@%h", "--without-gossip", "--without-mingle",
                              "--without-heartbeat", "-l", "info"], cwd=ROOT, env=self.env,
                             stdout=open(logf, "ab"), stderr=subprocess.STDOUT, start_new_session=True)
        p.logfile = logf  # type: ignore[attr-defined]
        self.procs.append(p)
        self.workers.append(p)
        if wait:
            for _ in range(600):
                if b" ready." in logf.read_bytes():
                    break
                if p.poll() is not None:
                    raise RuntimeError(logf.read_text()[-3000:])
                time.sleep(0.1)
            else:
                raise RuntimeError("worker did not start: " + logf.read_text()[-3000:])
        return p

    def kill(self, p: subprocess.Popen, sig=signal.SIGKILL) -> None:
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            pass
        p.wait(timeout=30)

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.kill(p)
        self.engine.dispose()
        if self.backend == "pg":
            import redis

            r = redis.Redis(host="127.0.0.1", port=6379)
            for k in r.scan_iter(match=self.env["REEFLIFT_REDIS_PREFIX"] + "*"):
                r.delete(k)
            _pg_exec(f'DROP DATABASE IF EXISTS "{self.dbname}" WITH (FORCE)')

    # -- data -----------------------------------------------------------------------------------------
    def seed_survey(self, tiny: dict, name: str = "s1") -> dict:
        c = self.client
        site = c.create_site(f"site-{name}-{uuid.uuid4().hex[:4]}")
        survey = c.create_survey(site["id"], name, "2024-05-01")
        c.upload_survey(survey["id"], tiny["dir"], detections={"oracle": tiny["detections"]})
        return {"site": site, "survey": survey}

    def wait(self, job_id: int, timeout: float = 90, record: list | None = None, poll: float = 0.25) -> dict:
        """The job once finished. Each poll costs ~6 ms of CPU (API and client) while jobs run for seconds to
        minutes: 0.25 s between polls keeps the waiting cheap and adds at most that to a test's time."""
        t0 = time.monotonic()
        while True:
            job = self.client.job(job_id)
            if record is not None:
                record.append((time.monotonic(), job["state"], job["progress"], job["stage"]))
            if job["state"] in ("succeeded", "failed", "cancelled"):
                return job
            if time.monotonic() - t0 > timeout:
                raise AssertionError(f"job {job_id} still {job['state']} ({job['stage']}) after {timeout} s:\n"
                                     f"{job['log'][-2000:]}\n" + self.worker_logs())
            time.sleep(poll)

    def wait_stage(self, job_id: int, pred, timeout: float = 60) -> dict:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            job = self.client.job(job_id)
            if pred(job):
                return job
            if job["state"] in ("succeeded", "failed", "cancelled"):
                raise AssertionError(f"job {job_id} finished ({job['state']}) before the expected point: {job['log']}")
            time.sleep(0.05)
        raise AssertionError(f"job {job_id} never reached the expected point")

    def worker_logs(self) -> str:
        return "\n".join(f"--- {p.logfile.name}\n" + p.logfile.read_text()[-3000:] for p in self.workers)

    def colonies_of(self, job_id: int) -> list:
        from sqlalchemy import select

        from services.store.models import Colony

        with self.Session() as s:
            return list(s.scalars(select(Colony).where(Colony.job_id == job_id)))


@pytest.fixture(scope="session")
def make_stack(tmp_path_factory):
    """make_stack(backend) -> Stack ("pg": PostgreSQL + Redis, "sqlite": the embedded default)."""

    def make(backend: str) -> Stack:
        if backend == "pg" and not _pg_available():
            # In CI (`.ci/run` starts both) a missing server is a failure, never a silent skip.
            (pytest.fail if os.environ.get("CI") else pytest.skip)(
                "PostgreSQL / Redis not reachable on 127.0.0.1 (run scripts/services.sh)")
        return Stack(backend, tmp_path_factory.mktemp(f"stack-{backend}"))

    return make


API_PREFIX = "/api/v1"


class Api:
    """httpx against the stack's API with its write key."""

    def __init__(self, stack):
        self.stack = stack
        self.url = stack.url + API_PREFIX
        self.headers = {"Authorization": f"Bearer {stack.key}"}
        self.http = httpx.Client(base_url=self.url, headers=self.headers, timeout=60)

    def survey(self) -> int:
        site = self.http.post("/sites", json={"name": f"site-{uuid.uuid4().hex[:8]}"})
        assert site.status_code == 201, site.text
        sv = self.http.post(f"/sites/{site.json()['id']}/surveys", json={"name": "s", "date": "2024-05-01"})
        assert sv.status_code == 201, sv.text
        return sv.json()["id"]
