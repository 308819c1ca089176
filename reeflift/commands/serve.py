"""`reeflift serve [--port 8000] [--var ./var]`: the embedded default, no servers to install.

Starts the API (uvicorn) and a job worker (Celery) as child processes with SQLite as database
(VAR/reeflift.db), kombu's SQLAlchemy transport on a SQLite file as broker (VAR/broker.db) and the
local file store (VAR/store); runs the migrations first. REEFLIFT_* variables already set win.

SIGINT / SIGTERM: a clean stop. Each child's main process gets SIGTERM (uvicorn closes its connections, Celery
stops its pool processes itself: signalling them too is what made Celery log `ForkPoolWorker exited with
'signal 15'`); whatever is left after --grace seconds is SIGKILLed with its process group. With no job running
the stop takes a second or two and ends with one line, `reeflift serve: stopped cleanly in S s`. A job running
at the time is cut off after the grace (its worker would otherwise wait for it to finish) and re-queued by
the next serve's worker, as below.

Supervision: a worker that dies (kill -9, OOM) is restarted (at most --max-restarts times in a row within
a minute) while the API stays up; the job it ran is re-queued by the new worker's reaper once its
heartbeat is stale (REEFLIFT_JOB_STALE_SECONDS, 60 by default). The API dying stops everything.

kill -9 of serve itself: nothing it started survives it by more than a few seconds. The children get the
Linux parent-death signal (prctl PR_SET_PDEATHSIG): the worker SIGKILL (a SIGTERM would start Celery's warm
shutdown, which waits for the running job, for hours), the API SIGTERM with a 3 s graceful-shutdown bound; the
worker's pool processes get SIGKILL when the worker dies (services.worker.tasks). The job that ran stays
`running` with a stale heartbeat until the next serve's worker re-queues it (docs/jobs.md).
"""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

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


def _child_setup(parent_death_signal: int):
    def setup() -> None:
        from services.worker.lifetime import die_with_parent

        os.setsid()  # its own process group: _stop can SIGKILL the child and everything it started
        die_with_parent(parent_death_signal)

    return setup


def _killpg(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass


def _stop(children: list[subprocess.Popen], grace: float) -> bool:
    """SIGTERM to each child's main process, SIGKILL to the process groups of those still running after `grace`
    seconds. True when every child exited by itself."""
    for p in children:
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace
    clean = True
    for p in children:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            clean = False
            _killpg(p, signal.SIGKILL)
            p.wait()
        _killpg(p, signal.SIGKILL)  # anything the child left behind in its group
    return clean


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
    from services.settings import Settings

    workers = args.api_workers or Settings().api_workers
    api = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "services.api.app:create_app",
                            "--host", args.host, "--port", str(args.port), "--log-level", "warning",
                            "--timeout-graceful-shutdown", "3", "--workers", str(workers)],
                           env=env, cwd=root, preexec_fn=_child_setup(signal.SIGTERM), stdout=out, stderr=out)
    wargs = [sys.executable, "-m", "celery", "-A", "services.worker.app", "worker", "-Q", "cpu,gpu",
             "-c", str(args.concurrency), "-n", f"embedded-{os.getpid()}@%h", "--without-gossip", "--without-mingle",
             "--without-heartbeat", "-l", "warning"]
    def start_worker() -> subprocess.Popen:
        return subprocess.Popen(wargs, env=env, cwd=root, preexec_fn=_child_setup(signal.SIGKILL), stdout=out,
                                stderr=out)

    worker = start_worker()
    children = [api, worker]
    restarts: list[float] = []
    stopping = {"sig": None}

    def handler(signum, _frame):
        stopping["sig"] = signum

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    log(f"API on http://{args.host}:{args.port} (docs at /docs) with {workers} process(es), worker with "
        f"{args.concurrency} process(es); Ctrl-C stops")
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
        t0 = time.monotonic()
        clean = _stop(children, args.grace)
        took = time.monotonic() - t0
        if clean:
            log(f"stopped cleanly in {took:.1f} s")
        else:
            log(f"stopped in {took:.1f} s; a child still running after --grace {args.grace:g} s was killed (a job "
                "it ran is re-queued by the next serve)")
        for s, h in old.items():
            signal.signal(s, h)
    return rc


def _positive(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be 1 or more, not {n}")
    return n


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the API and a worker on SQLite + a file broker under ./var")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--var", default="./var", help="folder for the database, broker and file store (./var)")
    p.add_argument("--concurrency", type=int, default=2, help="worker processes (2)")
    p.add_argument("--api-workers", type=_positive, default=None,
                   help="API (uvicorn) processes (REEFLIFT_API_WORKERS, 1); more serve more requests at once where "
                        "there are cores to spare")
    p.add_argument("--grace", type=float, default=20.0, help="seconds children get to stop before SIGKILL")
    p.add_argument("--quiet", action="store_true", help="children's output to VAR/serve.log")
    p.add_argument("--max-restarts", type=int, default=5, help="worker restarts allowed within a minute (5)")
    p.set_defaults(func=_serve)
