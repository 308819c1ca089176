"""Benchmarks of the HTTP API on loopback (prints figures; not a test).

    .venv/bin/python bench/api.py [--upload-mb 1024 --small-mb 100 --clients 50 --requests 4000 --colonies 1000000]

1. Upload throughput of a large file (PUT /surveys/{id}/checkpoints, streamed multipart) to uvicorn in a
   subprocess, and the API process's peak RSS (VmHWM) after a small and after the large upload.
2. p50/p99 latency of authenticated GETs under N concurrent clients, next to the same load on a bare FastAPI app
   (bench/api_floor.py) on the same uvicorn in the same run: the framework's floor.
3. The filtered colony query (page of 100) over 1,000,000 colonies in PostgreSQL.

Needs PostgreSQL at 127.0.0.1:5432 (user postgres); creates and drops database `reeflift_bench`.
"""
from __future__ import annotations

import argparse
import asyncio
import io
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import psycopg2  # noqa: E402

API = "/api/v1"
PG = "host=127.0.0.1 port=5432 user=postgres dbname=postgres"
DB = "reeflift_bench"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))]


def vm(pid: int, key: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    return 0


def make_db() -> str:
    conn = psycopg2.connect(PG)
    conn.autocommit = True
    with conn.cursor() as cur:
        cur.execute(f'DROP DATABASE IF EXISTS "{DB}" WITH (FORCE)')
        cur.execute(f'CREATE DATABASE "{DB}"')
    conn.close()
    url = f"postgresql+psycopg2://postgres@127.0.0.1:5432/{DB}"
    from services.store.db import run_migrations

    run_migrations(url)
    return url


def drop_db() -> None:
    conn = psycopg2.connect(PG)
    conn.autocommit = True
    with conn.cursor() as cur:
        cur.execute(f'DROP DATABASE IF EXISTS "{DB}" WITH (FORCE)')
    conn.close()


def seed(url: str, n_colonies: int) -> dict:
    """Two labs; lab A: 5 sites x 4 surveys, `n_colonies` colonies (COPY); lab B a little."""
    from services.store.db import make_engine, make_session_factory
    from services.store.keys import create_key
    from services.store.models import Job, Site, Survey
    import datetime as dt

    jobs: dict[int, int] = {}

    eng = make_engine(url)
    sf = make_session_factory(eng)
    with sf() as s:
        token, _ = create_key(s, "bench-a", "write")
        other, _ = create_key(s, "bench-b", "write")
        lab_a = _.lab_id if False else None  # noqa
        s.commit()
        from services.store.models import ApiKey
        from sqlalchemy import select

        lab_a = s.scalar(select(ApiKey.lab_id).where(ApiKey.prefix == token[:10]))
        lab_b = s.scalar(select(ApiKey.lab_id).where(ApiKey.prefix == other[:10]))
        surveys = []
        for lab in (lab_a, lab_b):
            for i in range(5 if lab == lab_a else 1):
                site = Site(lab_id=lab, name=f"site-{i}")
                s.add(site)
                s.flush()
                for y in range(4 if lab == lab_a else 1):
                    sv = Survey(site_id=site.id, name=f"{2020 + y}", date=dt.date(2020 + y, 6, 1))
                    s.add(sv)
                    s.flush()
                    # the survey's current result: the colonies below are this job's
                    job = Job(survey_id=sv.id, kind="pipeline", params={}, state="succeeded", progress=1.0, log="")
                    s.add(job)
                    s.flush()
                    surveys.append((lab, site.id, sv.id))
                    jobs[sv.id] = job.id
        s.commit()
    eng.dispose()
    a_surveys = [x for x in surveys if x[0] == lab_a]
    b_surveys = [x for x in surveys if x[0] == lab_b]
    classes = ["Acropora palmata", "Orbicella", "Siderastrea", "Porites astreoides", "Gorgonia ventalina",
               "Sea Rods", "Antillogorgia"]
    rng = random.Random(0)
    cols = ("survey_id,site_id,job_id,method,class_id,class_name,score,box_xmin,box_ymin,box_zmin,box_xmax,box_ymax,box_zmax,"
            "cx,cy,cz,surface_area,planar_area,height,n_views,n_faces,created_at")
    conn = psycopg2.connect(f"host=127.0.0.1 port=5432 user=postgres dbname={DB}")
    t0 = time.perf_counter()
    with conn, conn.cursor() as cur:
        batch = 100_000
        total = n_colonies + 10_000
        done = 0
        while done < total:
            buf = io.StringIO()
            for i in range(done, min(total, done + batch)):
                _, site, sv = rng.choice(a_surveys) if i < n_colonies else rng.choice(b_surveys)
                c = rng.randrange(7)
                x, y = rng.uniform(0, 500), rng.uniform(0, 500)
                w, h = rng.uniform(0.05, 2.0), rng.uniform(0.05, 2.0)
                hh = rng.uniform(0.02, 1.5)
                pa = w * h
                buf.write(f"{sv}\t{site}\t{jobs[sv]}\tconsensus\t{c + 1}\t{classes[c]}\t{rng.random():.4f}\t{x}\t{y}\t0\t{x + w}\t"
                          f"{y + h}\t{hh}\t{x + w / 2}\t{y + h / 2}\t{hh / 2}\t{pa * rng.uniform(1.1, 2.5)}\t{pa}\t{hh}\t"
                          f"{rng.randrange(1, 30)}\t{rng.randrange(10, 5000)}\t2024-01-01T00:00:00Z\n")
            buf.seek(0)
            cur.copy_expert(f"COPY colonies ({cols}) FROM STDIN", buf)
            done = min(total, done + batch)
    conn.autocommit = True
    with conn.cursor() as cur:
        cur.execute("VACUUM ANALYZE")
    conn.close()
    print(f"  seeded {n_colonies:,} colonies (+10,000 of another lab) in {time.perf_counter() - t0:.1f} s")
    return {"token": token, "surveys": a_surveys, "sites": sorted({x[1] for x in a_surveys}), "classes": classes}


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds process `pid` and its descendants (uvicorn's worker processes) have used (Linux
    /proc; 0 elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        kids = [int(k) for t in Path(f"/proc/{pid}/task").iterdir() for k in (t / "children").read_text().split()]
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK") + sum(cpu_seconds(k) for k in kids)


def start_server(env: dict, port: int, workers: int, extra: list[str] = (),
                 app: tuple[str, ...] = ("--factory", "services.api.app:create_app")) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "uvicorn", *app, "--host", "127.0.0.1",
           "--port", str(port), "--log-level", "warning", "--no-access-log", *extra]
    if workers > 1:
        cmd += ["--workers", str(workers)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    for _ in range(200):
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise SystemExit("uvicorn did not start")


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


def upload(base: str, headers: dict, survey_id: int, path: Path) -> float:
    boundary = "reefliftbenchboundary"
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{path.name}\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode()
    tail = f"\r\n--{boundary}--\r\n".encode()
    size = path.stat().st_size

    def body():
        yield head
        with open(path, "rb") as fh:
            while chunk := fh.read(1 << 20):
                yield chunk
        yield tail

    t0 = time.perf_counter()
    r = httpx.put(f"{base}{API}/surveys/{survey_id}/checkpoints", params={"kind": "detector"}, content=body(),
                  headers={**headers, "Content-Type": f"multipart/form-data; boundary={boundary}",
                           "Content-Length": str(len(head) + size + len(tail))}, timeout=600)
    dt_ = time.perf_counter() - t0
    assert r.status_code == 200, r.text[:300]
    return dt_


def make_file(path: Path, mb: int) -> None:
    block = os.urandom(1 << 20)
    with open(path, "wb") as fh:
        for i in range(mb):
            fh.write(block[:-8] + i.to_bytes(8, "little"))


async def load(base: str, headers: dict, urls: list[str], clients: int, total: int) -> list[float]:
    lat: list[float] = []
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=base, headers=headers, limits=limits, timeout=30) as client:
        for u in urls[:5]:  # warm up
            (await client.get(u)).raise_for_status()
        counter = iter(range(total))

        async def worker(k: int):
            for i in counter:
                u = urls[(i + k) % len(urls)]
                t0 = time.perf_counter()
                r = await client.get(u)
                lat.append(time.perf_counter() - t0)
                assert r.status_code == 200, (u, r.status_code, r.text[:200])

        await asyncio.gather(*(worker(k) for k in range(clients)))
    return lat


async def load_raw(port: int, headers: dict, urls: list[str], clients: int, total: int) -> tuple[list[float], list[float]]:
    """The same closed loop as `load` over raw asyncio sockets (HTTP/1.1 keep-alive, one per client): far less
    client CPU than httpx, so on a small box more of the cores go to the server. Returns (latencies, the server's
    own `Server-Timing: app;dur=` figures where it sends them)."""
    extra = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
    reqs = [f"GET {u} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n{extra}\r\n".encode() for u in urls]
    lat: list[float] = []
    app: list[float] = []

    async def one(reader, writer, req: bytes) -> None:
        writer.write(req)
        head = await reader.readuntil(b"\r\n\r\n")
        status = head[9:12]
        n = 0
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            name = name.lower()
            if name == b"content-length":
                n = int(value)
            elif name == b"server-timing" and b"dur=" in value:
                app.append(float(value.split(b"dur=")[1].split(b";")[0].split(b",")[0]) / 1000)
        body = await reader.readexactly(n)
        assert status == b"200", (req[:80], head[:200], body[:200])

    conns = [await asyncio.open_connection("127.0.0.1", port) for _ in range(clients)]
    for i, u in enumerate(reqs[:5]):  # warm up
        await one(*conns[i % clients], u)
    app.clear()
    counter = iter(range(total))

    async def worker(k: int):
        reader, writer = conns[k]
        for i in counter:
            req = reqs[(i + k) % len(reqs)]
            t0 = time.perf_counter()
            await one(reader, writer, req)
            lat.append(time.perf_counter() - t0)

    await asyncio.gather(*(worker(k) for k in range(clients)))
    for _, w in conns:
        w.close()
    return lat, app


def load_wrk(port: int, headers: dict, urls: list[str], clients: int, seconds: float, threads: int) -> str:
    """wrk (C, epoll) for `seconds`, rotating over `urls` with the headers set; returns its report."""
    lua = "local paths = {" + ", ".join(f'"{u}"' for u in urls) + "}\nlocal i = 0\n" + "".join(
        f'wrk.headers["{k}"] = "{v}"\n' for k, v in headers.items()) + (
        "request = function()\n  i = i + 1\n  return wrk.format(\"GET\", paths[(i % #paths) + 1])\nend\n"
        "done = function(summary, latency, requests)\n"
        "  io.write(string.format(\"non-2xx or errors: %d\\n\", summary.errors.status + summary.errors.read"
        " + summary.errors.connect + summary.errors.write + summary.errors.timeout))\nend\n")
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as fh:
        fh.write(lua)
    try:
        out = subprocess.run(["wrk", f"-t{threads}", f"-c{clients}", f"-d{seconds}s", "--latency", "-s", fh.name,
                              f"http://127.0.0.1:{port}"], capture_output=True, text=True, check=True).stdout
    finally:
        os.unlink(fh.name)
    return out


def floor_get(env: dict, args) -> None:
    """The same load on bench/api_floor.py (bare FastAPI, same uvicorn and workers): the framework's floor,
    measured in the same run."""
    port = free_port()
    proc = start_server(env, port, args.workers, args.server_args.split(),
                        app=("--app-dir", str(ROOT / "bench"), "api_floor:app"))
    try:
        t0, cpu0 = time.perf_counter(), cpu_seconds(proc.pid)
        lat, _ = asyncio.run(load_raw(port, {}, ["/ping"], args.clients, args.requests))
        wall, cpu = time.perf_counter() - t0, cpu_seconds(proc.pid) - cpu0
    finally:
        stop(proc)
    print(f"  reference, bare FastAPI (bench/api_floor.py, same uvicorn and load): p50 {1000 * pct(lat, 50):.1f} ms, "
          f"p99 {1000 * pct(lat, 99):.1f} ms, {len(lat) / wall:.0f} req/s; server CPU per request "
          f"{1000 * cpu / max(len(lat), 1):.2f} ms")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--upload-mb", type=int, default=1024)
    ap.add_argument("--small-mb", type=int, default=100)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--requests", type=int, default=4000)
    ap.add_argument("--colonies", type=int, default=1_000_000)
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    ap.add_argument("--keep-db", action="store_true")
    ap.add_argument("--parts", default="upload,get,colonies", help="comma-separated subset of upload,get,colonies")
    ap.add_argument("--client", choices=["raw", "httpx", "wrk"], default="raw",
                    help="GET load generator: raw asyncio sockets (default), httpx.AsyncClient, or wrk")
    ap.add_argument("--wrk-seconds", type=float, default=10)
    ap.add_argument("--server-args", default="", help="extra uvicorn arguments, e.g. '--http httptools --loop uvloop'")
    ap.add_argument("--profile", metavar="FILE", help="py-spy record the server during the GET load into FILE "
                    "(.svg flame graph, or .txt for collapsed stacks; only samples holding the GIL: where the CPU goes)")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="reeflift-bench-"))
    print(f"reeflift API bench: {os.cpu_count()} CPUs, work dir {tmp}")
    url = make_db()
    info = seed(url, args.colonies)
    headers = {"Authorization": f"Bearer {info['token']}"}
    env = dict(os.environ, REEFLIFT_DATABASE_URL=url, REEFLIFT_STORAGE_DIR=str(tmp / "store"),
               REEFLIFT_BROKER_URL="redis://127.0.0.1:6379/15", REEFLIFT_SERVER_TIMING="1",
               PYTHONPATH=str(ROOT))
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = start_server(env, port, args.workers, args.server_args.split())
    try:
        sid = info["surveys"][0][2]
        parts = set(args.parts.split(","))
        # ---------------------------------------------------------------------------- uploads
        if "upload" in parts:
            print("\n[1] upload throughput (PUT /surveys/{id}/checkpoints, multipart, streamed to the store)")
            rss0 = vm(proc.pid, "VmHWM") if args.workers == 1 else 0
            for mb in (args.small_mb, args.upload_mb):
                f = tmp / f"upload-{mb}.bin"
                make_file(f, mb)
                secs = upload(base, headers, sid, f)
                f.unlink()
                hwm = vm(proc.pid, "VmHWM") if args.workers == 1 else 0
                print(f"  {mb:>6} MB: {secs:6.2f} s = {mb * 1.048576 / secs:7.1f} MB/s; "
                      f"API peak RSS so far {hwm / 2**20:6.1f} MiB (before uploads {rss0 / 2**20:.1f} MiB)")
        # ---------------------------------------------------------------------------- GET latency
        if "get" in parts:
            print(f"\n[2] authenticated GETs, {args.clients} concurrent clients, {args.requests} requests")
            site = info["sites"][0]
            urls = [f"{API}/sites/{site}", f"{API}/surveys/{sid}", f"{API}/sites", f"{API}/jobs?limit=10"]
            spy = None
            if args.profile:
                fmt = "raw" if args.profile.endswith(".txt") else "flamegraph"
                py_spy = Path(sys.executable).with_name("py-spy")
                if not py_spy.exists():
                    raise SystemExit(f"--profile needs py-spy beside {sys.executable}: {py_spy} is missing "
                                     "(.venv/bin/pip install py-spy)")
                spy = subprocess.Popen([str(py_spy), "record", "-p", str(proc.pid),
                                        "-o", args.profile, "-f", fmt, "-r", "200", "--gil", "--subprocesses"])
                time.sleep(1.0)
            t0 = time.perf_counter()
            cpu0 = cpu_seconds(proc.pid)
            app_t: list[float] = []
            if args.client == "wrk":
                report = load_wrk(port, headers, urls, args.clients, args.wrk_seconds, 2)
            elif args.client == "raw":
                lat, app_t = asyncio.run(load_raw(port, headers, urls, args.clients, args.requests))
            else:
                lat = asyncio.run(load(base, headers, urls, args.clients, args.requests))
            wall = time.perf_counter() - t0
            cpu = cpu_seconds(proc.pid) - cpu0
            if spy is not None:
                spy.send_signal(signal.SIGINT)
                spy.wait(30)
            print(f"  client {args.client}, server {args.workers} worker(s) {args.server_args}; "
                  f"load average {os.getloadavg()}")
            if args.client == "wrk":
                print("  " + report.strip().replace("\n", "\n  "))
            else:
                print(f"  p50 {1000 * pct(lat, 50):.1f} ms, p99 {1000 * pct(lat, 99):.1f} ms, "
                      f"mean {1000 * statistics.mean(lat):.1f} ms, {len(lat) / wall:.0f} req/s")
                # what a request costs the server (every worker process), whatever else the machine runs
                print(f"  server CPU (user + system) per request: {1000 * cpu / max(len(lat), 1):.2f} ms")
            if app_t:
                print(f"  server-side (Server-Timing, app entry to response start): p50 {1000 * pct(app_t, 50):.2f} ms, "
                      f"p99 {1000 * pct(app_t, 99):.2f} ms, mean {1000 * statistics.mean(app_t):.2f} ms")
            if args.client == "raw":
                floor_get(env, args)
        # ---------------------------------------------------------------------------- colony query
        if "colonies" in parts:
            print(f"\n[3] filtered colony query over {args.colonies:,} colonies (PostgreSQL), page of 100")
            rng = random.Random(1)
            kinds = {}
            with httpx.Client(base_url=base, headers=headers, timeout=30) as c:
                def q():
                    k = rng.randrange(7)
                    p = {"limit": 100}
                    if k == 0:
                        p.update(site_id=rng.choice(info["sites"]), class_name=rng.choice(info["classes"]))
                    elif k == 1:
                        p.update(survey_id=rng.choice(info["surveys"])[2], sort="planar_area", order="desc")
                    elif k == 2:
                        p.update(class_name=rng.choice(info["classes"]), min_score=0.5, sort="score", order="desc")
                    elif k == 3:
                        x, y = rng.uniform(0, 450), rng.uniform(0, 450)
                        p.update(bbox=f"{x},{y},{x + 50},{y + 50}", site_id=rng.choice(info["sites"]))
                    elif k == 4:
                        p.update(min_planar_area=0.5, max_planar_area=2.0, min_height=0.2, date_from="2021-01-01",
                                 sort="surface_area")
                    elif k == 5:
                        p.update(site_id=rng.choice(info["sites"]), sort="height", order="desc")
                    else:  # size range sorted by that size
                        p.update(min_planar_area=0.5, max_planar_area=2.0, min_height=0.2, date_from="2021-01-01",
                                 sort="planar_area")
                    return k, p

                for _ in range(10):
                    c.get(f"{API}/colonies", params=q()[1]).raise_for_status()
                lat = []
                for _ in range(args.queries):
                    k, p = q()
                    t0 = time.perf_counter()
                    r = c.get(f"{API}/colonies", params=p)
                    d = time.perf_counter() - t0
                    assert r.status_code == 200, r.text[:300]
                    lat.append(d)
                    kinds.setdefault(k, []).append(d)
                    if r.json()["next_cursor"] and rng.random() < 0.3:  # follow a page
                        t0 = time.perf_counter()
                        r2 = c.get(f"{API}/colonies", params={**p, "cursor": r.json()["next_cursor"]})
                        lat.append(time.perf_counter() - t0)
                        assert r2.status_code == 200
            names = ["site+class", "survey sort=planar desc", "class+min_score sort=score desc", "bbox+site",
                     "area/height/date ranges sort=surface (adversarial)", "site sort=height desc",
                     "area/height/date ranges sort=planar"]
            print(f"  load average during the run: {os.getloadavg()}")
            print(f"  all: p50 {1000 * pct(lat, 50):.1f} ms, p99 {1000 * pct(lat, 99):.1f} ms over {len(lat)} requests")
            for k in sorted(kinds):
                print(f"    {names[k]:<40} p50 {1000 * pct(kinds[k], 50):6.1f} ms  p99 {1000 * pct(kinds[k], 99):6.1f} ms")
    finally:
        stop(proc)
        if not args.keep_db:
            drop_db()
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
