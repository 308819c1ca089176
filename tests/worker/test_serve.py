"""`reeflift serve` under SIGKILL, with real processes (issue 12 rows 8 and 9): the embedded supervisor
restarts a dead worker while the API stays up, and the children die with serve."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.timeout(300), pytest.mark.skipif(not sys.platform.startswith("linux"),
                                                           reason="parent-death signal is Linux only")]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _children(pid: int) -> list[tuple[int, str]]:
    out = subprocess.run(["ps", "-o", "pid=,args=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [(int(line.split(None, 1)[0]), line.split(None, 1)[1]) for line in out.strip().splitlines() if line.strip()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _wait(pred, timeout: float, what: str):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _healthy(url: str) -> bool:
    try:
        return httpx.get(url + "/health", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def _worker(serve_pid: int, not_pid: int | None = None) -> int | None:
    """The serve's Celery main process once its pool process is up."""
    for p, a in _children(serve_pid):
        if "celery" in a and p != not_pid and _children(p):
            return p
    return None


def test_worker_restarted_api_up_children_die_with_serve(tmp_path):
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), REEFLIFT_JOB_STALE_SECONDS="4", OMP_NUM_THREADS="1")
    for k in ("REEFLIFT_DATABASE_URL", "REEFLIFT_BROKER_URL", "REEFLIFT_STORAGE_DIR"):
        env.pop(k, None)
    serve = subprocess.Popen([sys.executable, "-m", "reeflift", "serve", "--port", str(port), "--var",
                              str(tmp_path / "var"), "--concurrency", "1", "--quiet", "--grace", "5"],
                             cwd=ROOT, env=env, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait(lambda: _healthy(url), 120, "the API")
        worker = _wait(lambda: _worker(serve.pid), 120, "the worker")
        api = next(p for p, a in _children(serve.pid) if "uvicorn" in a)
        pool = [p for p, _ in _children(worker)]
        # row 8: SIGKILL the embedded Celery main process
        os.kill(worker, signal.SIGKILL)
        _wait(lambda: not _alive(worker), 10, "the worker to die")
        assert _healthy(url)
        new_worker = _wait(lambda: _worker(serve.pid, not_pid=worker), 120, "a restarted worker")
        assert serve.poll() is None and _alive(api) and _healthy(url)
        _wait(lambda: not any(_alive(p) for p in pool), 10, "the dead worker's pool processes to die")
        # row 9: SIGKILL serve itself: every child goes with it and the port is free again
        everyone = [api, new_worker] + [p for p, _ in _children(new_worker)]
        os.kill(serve.pid, signal.SIGKILL)
        serve.wait(timeout=10)
        _wait(lambda: not any(_alive(p) for p in everyone), 20, "the children to die with serve")
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", port))
    finally:
        if serve.poll() is None:
            os.killpg(serve.pid, signal.SIGKILL)
            serve.wait()
        for p, _ in _children(serve.pid):
            try:
                os.killpg(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
