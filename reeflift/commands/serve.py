"""`reeflift serve [--port 8000] [--var ./var]`: the embedded default, no servers to install.

Starts the API (uvicorn) and a job worker (Celery) as child processes with SQLite as database
(VAR/reeflift.db), kombu's SQLAlchemy transport on a SQLite file as broker (VAR/broker.db) and the
local file store (VAR/store); runs the migrations first. REEFLIFT_* variables already set win.
SIGINT / SIGTERM stop both children (SIGTERM, then SIGKILL after --grace seconds).

Supervision: a worker that dies (kill -9, OOM) is restarted (at most --max-restarts times in a row within
a minute) while the API stays up; the job it ran is re-queued by the new worker's reaper once its
heartbeat is stale (REEFLIFT_JOB_STALE_SECONDS, 60 by default). The API dying stops everything. The
children die with serve even when it is SIGKILLed: each gets the Linux parent-death signal (prctl
PR_SET_PDEATHSIG), and the worker's pool processes set it too (services.worker.tasks).
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


def embedded_env(var: Path, base: dict | None = None) -> dict:
    env = dict(os.environ if base is None else base)
    var = var.resolve()
    env.setdefault("REEFLIFT_DATABASE_URL", f"sqlite:///{var}/reeflift.db")
    env.setdefault("REEFLIFT_BROKER_URL", f"sqla+sqlite:///{var}/broker.db")
    env.setdefault("REEFLIFT_STORAGE_DIR", str(var / "store"))
    return env


def _child_setup() -> None:
    from services.worker.lifetime import die_with_parent

    os.setsid()  # its own process group: _stop signals the child and everything it started
    die_with_parent(signal.SIGTERM)


def _stop(children: list[subprocess.Popen], grace: float) -> None:
    for p in children:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace
    for p in children:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


def _serve(args: argparse.Namespace) -> int:
    var = Path(args.var)
    var.mkdir(parents=True, exist_ok=True)
    env = embedded_env(var)
    env.setdefault("PYTHONUNBUFFERED", "1")
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    from services.store.db import run_migrations

    run_migrations(env["REEFLIFT_DATABASE_URL"])
    log = (lambda *a: None) if args.quiet else (lambda *a: print("reeflift serve:", *a, file=sys.stderr, flush=True))
    log(f"database {env['REEFLIFT_DATABASE_URL']}, broker {env['REEFLIFT_BROKER_URL']}, store {env['REEFLIFT_STORAGE_DIR']}")
    out = open(var / "serve.log", "ab") if args.quiet else None
    api = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "services.api.app:create_app",
                            "--host", args.host, "--port", str(args.port), "--log-level", "warning"],
                           env=env, cwd=root, preexec_fn=_child_setup, stdout=out, stderr=out)
    wargs = [sys.executable, "-m", "celery", "-A", "services.worker.app", "worker", "-Q", "cpu,gpu",
             "-c", str(args.concurrency), "-n", f"embedded-{os.getpid()}@%h", "--without-gossip", "--without-mingle",
             "--without-heartbeat", "-l", "warning"]
    def start_worker() -> subprocess.Popen:
        return subprocess.Popen(wargs, env=env, cwd=root, preexec_fn=_child_setup, stdout=out, stderr=out)

    worker = start_worker()
    children = [api, worker]
    restarts: list[float] = []
    stopping = {"sig": None}

    def handler(signum, _frame):
        stopping["sig"] = signum

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    log(f"API on http://{args.host}:{args.port} (docs at /docs), worker with {args.concurrency} process(es); "
        "Ctrl-C stops")
    rc = 0
    try:
        while stopping["sig"] is None:
            if api.poll() is not None:
                log(f"the API exited (rc {api.returncode}); stopping")
                rc = 1
                break
            if worker.poll() is not None:
                now = time.monotonic()
                restarts = [t for t in restarts if now - t < 60] + [now]
                if len(restarts) > args.max_restarts:
                    log(f"the worker died {len(restarts)} times within a minute (rc {worker.returncode}); stopping")
                    rc = 1
                    break
                log(f"the worker exited (rc {worker.returncode}); restarting it (the API stays up)")
                try:
                    os.killpg(worker.pid, signal.SIGKILL)  # pool processes it left behind
                except ProcessLookupError:
                    pass
                worker = start_worker()
                children[1] = worker
            time.sleep(0.2)
    finally:
        log("stopping")
        _stop(children, args.grace)
        for s, h in old.items():
            signal.signal(s, h)
    return rc


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the API and a worker on SQLite + a file broker under ./var")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--var", default="./var", help="folder for the database, broker and file store (./var)")
    p.add_argument("--concurrency", type=int, default=2, help="worker processes (2)")
    p.add_argument("--grace", type=float, default=20.0, help="seconds children get to stop before SIGKILL")
    p.add_argument("--quiet", action="store_true", help="children's output to VAR/serve.log")
    p.add_argument("--max-restarts", type=int, default=5, help="worker restarts allowed within a minute (5)")
    p.set_defaults(func=_serve)
