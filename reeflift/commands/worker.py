"""`reeflift worker [--queues cpu,gpu] [--concurrency N] [--pool prefork|solo|threads]`: a Celery worker
for the job queue (services/worker). Broker and database come from REEFLIFT_BROKER_URL / REEFLIFT_DATABASE_URL."""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import argparse
import socket


def worker_argv(args: argparse.Namespace) -> list[str]:
    argv = ["worker", "-Q", args.queues, "-l", args.loglevel, "-n", args.name or f"reeflift-{socket.gethostname()}-%i@%h",
            "--without-gossip", "--without-mingle"]
    if args.concurrency:
        argv += ["-c", str(args.concurrency)]
    if args.pool:
        argv += ["--pool", args.pool]
    return argv


def _run(args: argparse.Namespace) -> int:
    from services.worker.app import app

    app.worker_main(worker_argv(args))
    return 0


def add_worker_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--queues", default="cpu,gpu", help="comma-separated queues: cpu, gpu (default both)")
    p.add_argument("--concurrency", type=int, default=None, help="pool processes (default: CPU count)")
    p.add_argument("--pool", default=None, choices=["prefork", "solo", "threads"],
                   help="prefork (default); solo for a GPU worker that must not fork after CUDA init")
    p.add_argument("--loglevel", default="info")
    p.add_argument("--name", default=None, help="worker node name (default reeflift-HOST-N@HOST)")


def register(subparsers) -> None:
    p = subparsers.add_parser("worker", help="run a job worker (Celery) for the API's queue")
    add_worker_arguments(p)
    p.set_defaults(func=_run)
