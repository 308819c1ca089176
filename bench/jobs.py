"""Job queue bench: throughput and queue overhead of 100 small jobs on 2 workers, and the wall time of a
`pipeline` job on the `standard` synthetic survey split by stage.

    .venv/bin/python bench/jobs.py [--backend pg|sqlite|both] [--jobs 100] [--standard DIR] [--skip-standard]

Small jobs are the internal `probe` kind (one progress step, no work), inserted as rows and enqueued exactly
as `services/api/jobs_dispatch.py` does. Per job: submit -> start = started_at - created_at (commit of the
row to the worker's claim); finish -> visible = the first time a poller (every 20 ms, reading the DB as the
API does) sees the final state, minus finished_at. The pipeline job goes through the real API (upload +
submit + poll), on the given backend; stage times come from the job log's stage lines.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # tests/stack.py: the API + worker stack the tests run

STANDARD_CANDIDATES = ("/tmp/reef-standard", "/tmp/syn_standard", str(ROOT / "var" / "bench" / "standard"))


def _aware(t):
    return t.replace(tzinfo=timezone.utc) if t is not None and t.tzinfo is None else t


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def small_jobs(stack, n: int) -> dict:
    from sqlalchemy import select

    from services.store.models import Job, Lab, Site, Survey

    with stack.Session() as s:
        lab = s.scalar(select(Lab))
        site = Site(lab_id=lab.id, name=f"bench-{time.time()}")
        s.add(site)
        s.flush()
        sv = Survey(site_id=site.id, name="bench", date=datetime(2024, 1, 1).date())
        s.add(sv)
        s.commit()
        survey_id = sv.id
    env_code = ("import sys, json; from services.worker.app import enqueue\n"
                "ids = json.loads(sys.stdin.read())\n"
                "for i in ids: enqueue(i, 'probe')\n")
    # rows first, then the messages (as the API does: enqueue after commit), from one producer process
    with stack.Session() as s:
        rows = [Job(survey_id=survey_id, kind="probe", params={"steps": 1, "seconds": 0}, state="queued", progress=0.0,
                    log="", attempts=1) for _ in range(n)]
        s.add_all(rows)
        s.commit()
        ids = [r.id for r in rows]
    seen: dict[int, float] = {}
    stop = threading.Event()

    def poll():
        from sqlalchemy import select as sel

        with stack.Session() as s:
            while not stop.is_set():
                for jid, state in s.execute(sel(Job.id, Job.state).where(Job.id.in_(ids), Job.state == "succeeded")):
                    seen.setdefault(jid, time.time())
                s.commit()
                if len(seen) == n:
                    return
                time.sleep(0.02)

    th = threading.Thread(target=poll, daemon=True)
    producer = subprocess.Popen([sys.executable, "-c", env_code], cwd=ROOT, env=stack.env, stdin=subprocess.PIPE)
    t0 = time.time()
    producer.communicate(json.dumps(ids).encode())
    th.start()
    th.join(timeout=600)
    stop.set()
    wall = max(seen.values()) - t0 if seen else float("nan")
    with stack.Session() as s:
        jobs = s.execute(select(Job.id, Job.state, Job.created_at, Job.started_at, Job.finished_at)
                         .where(Job.id.in_(ids))).all()
    to_start = [(_aware(j.started_at) - _aware(j.created_at)).total_seconds() for j in jobs if j.started_at]
    visible = [seen[j.id] - _aware(j.finished_at).timestamp() for j in jobs if j.id in seen and j.finished_at]
    run = [(_aware(j.finished_at) - _aware(j.started_at)).total_seconds() for j in jobs if j.finished_at and j.started_at]
    return {"jobs": n, "succeeded": sum(j.state == "succeeded" for j in jobs), "wall_s": round(wall, 2),
            "jobs_per_s": round(n / wall, 1) if wall == wall else None,
            "submit_to_start_s": {"median": round(statistics.median(to_start), 3), "p90": round(pct(to_start, 0.9), 3),
                                  "note": "includes waiting behind earlier jobs (100 submitted at once)"},
            "first_job_submit_to_start_s": round(min(to_start), 3),  # includes the producer process start-up
            "run_s_median": round(statistics.median(run), 3),
            "finish_to_visible_s": {"median": round(statistics.median(visible), 3), "p90": round(pct(visible, 0.9), 3),
                                    "note": "poller every 20 ms"}}


def latency_probe(stack, n: int = 10) -> dict:
    """Submit-to-start on an idle queue: one job at a time."""
    from sqlalchemy import select

    from services.store.models import Job, Survey

    with stack.Session() as s:
        survey_id = s.scalar(select(Survey.id).order_by(Survey.id.desc()))
    code = ("import sys; from services.worker.app import enqueue\n"
            "for line in sys.stdin:\n    enqueue(int(line), 'probe')\n")
    prod = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=stack.env, stdin=subprocess.PIPE, text=True)
    out = []
    time.sleep(2)
    for _ in range(n):
        with stack.Session() as s:
            j = Job(survey_id=survey_id, kind="probe", params={"steps": 1}, state="queued", progress=0.0, log="", attempts=1)
            s.add(j)
            s.commit()
            jid = j.id
        prod.stdin.write(f"{jid}\n")
        prod.stdin.flush()
        while True:
            with stack.Session() as s:
                row = s.execute(select(Job.state, Job.created_at, Job.started_at).where(Job.id == jid)).first()
            if row.state == "succeeded":
                out.append((_aware(row.started_at) - _aware(row.created_at)).total_seconds())
                break
            time.sleep(0.01)
    prod.stdin.close()
    prod.wait()
    return {"idle_submit_to_start_s": {"median": round(statistics.median(out), 3), "max": round(max(out), 3)}}


def stage_times(log: str) -> dict:
    stamps = []
    for line in log.splitlines():
        m = re.match(r"(\S+Z) (.*)", line)
        if m:
            stamps.append((datetime.fromisoformat(m.group(1).replace("Z", "+00:00")), m.group(2)))
    out: dict = {}
    marks = [(t, msg.split(" ", 1)[1]) for t, msg in stamps if msg.startswith("stage ")]
    end = next((t for t, msg in reversed(stamps) if msg.startswith("finished")), stamps[-1][0] if stamps else None)
    for (t, name), nxt in zip(marks, marks[1:] + [(end, None)]):
        out[name] = round(out.get(name, 0.0) + (nxt[0] - t).total_seconds(), 2)
    return out


def find_standard(explicit: str | None) -> Path | None:
    for c in ([explicit] if explicit else []) + list(STANDARD_CANDIDATES):
        p = Path(c)
        if (p / "annotations.json").exists() and (p / "mesh.ply").exists():
            return p
    return None


def with_photos(folder: Path, tmp: Path) -> Path:
    """`folder`, or for a survey written with `reeflift synth --no-images` a stand-in under `tmp`: its files
    linked, and a plain grey JPEG of each annotated image's size (the API takes detections only on uploaded
    images; lifting and scoring read no pixels, the report's overlays draw on grey as they do without photos)."""
    photos = folder / "images"
    if photos.is_dir() and any(photos.iterdir()):
        return folder
    from PIL import Image

    out = tmp / folder.name
    (out / "images").mkdir(parents=True)
    for p in folder.iterdir():
        if p.name != "images":
            (out / p.name).symlink_to(p.resolve())
    for im in json.loads((folder / "annotations.json").read_text())["images"]:
        Image.new("RGB", (int(im["width"]), int(im["height"])), (40, 40, 40)).save(out / "images" / im["file_name"],
                                                                                   quality=50)
    return out


def workers_cpu(stack) -> float | None:
    """CPU seconds (user + system) used so far by the workers' processes (each worker's session: the Celery
    main process and its pool child that runs the job); None where /proc is not there to read."""
    groups = {p.pid for p in stack.workers}
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    try:
        stats = [Path(d, "stat") for d in Path("/proc").iterdir() if d.name.isdigit()]
    except OSError:
        return None
    for st in stats:
        try:
            fields = st.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the process ended meanwhile
        if int(fields[2]) in groups:  # pgrp (each worker starts its own session)
            total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / tick


def pipeline_standard(stack, folder: Path, method: str, tmp: Path) -> dict:
    dets = folder.parent / f"{folder.name}-thesis-faster-rcnn.json"
    if not dets.exists():
        subprocess.run([sys.executable, "-m", "reeflift", "synth", "detections", str(folder), "--profile",
                        "thesis-faster-rcnn", "--seed", "0", "--out", str(dets)], check=True, cwd=ROOT)
    c = stack.client
    site = c.create_site(f"standard-{time.time()}")
    sv = c.create_survey(site["id"], "standard", "2024-05-01")
    source = with_photos(folder, tmp)
    t = time.perf_counter()
    c.upload_survey(sv["id"], source, detections={"faster": dets})
    upload = time.perf_counter() - t
    cpu0 = workers_cpu(stack)
    t = time.perf_counter()
    job = c.submit_job(sv["id"], "pipeline", {"detections": "faster", "method": method, "tau_merge": 0.6})
    j = stack.wait(job["id"], timeout=3000, poll=0.5)
    wall = time.perf_counter() - t
    cpu = workers_cpu(stack)
    started = (_aware(datetime.fromisoformat(j["started_at"])) - _aware(datetime.fromisoformat(j["created_at"]))).total_seconds()
    n = len(stack.colonies_of(job["id"]))
    ref = core_reference(folder, dets, method)
    print(f"pipeline job on {folder.name}: {wall:.1f} s submit to succeeded; reference, the same core work in one "
          f"fresh process in the same run: {ref['wall_s']:.1f} s ({', '.join(f'{k} {v}' for k, v in ref['stages_s'].items())})",
          flush=True)
    return {"survey": str(folder), "method": method, "state": j["state"], "photos": source == folder,
            "reference_core_in_one_process": ref,
            "upload_s": round(upload, 1),
            "submit_to_succeeded_s": round(wall, 1), "submit_to_start_s": round(started, 2),
            "workers_cpu_s": round(cpu - cpu0, 2) if cpu is not None and cpu0 is not None else None,
            "colonies": n, "stages_s": stage_times(j["log"]), "error": j["error"]}


_CORE_WORK = """
import json, sys, tempfile, time
t0 = time.perf_counter()
from core.evaluation.evaluate import evaluate_survey, scope_of
from core.evaluation.report import evaluate_colonies
from core.io.coco import read_coco_results
from core.pipeline import run_pipeline
from core.survey import load_survey
t = {"imports": time.perf_counter() - t0}
t0 = time.perf_counter(); s = load_survey(sys.argv[1]); t["load"] = time.perf_counter() - t0
dets = read_coco_results(sys.argv[2], s.annotations)
t0 = time.perf_counter(); cols = run_pipeline(s, dets, sys.argv[3], 0.6, measure=True); t["pipeline"] = time.perf_counter() - t0
t0 = time.perf_counter()
whole = evaluate_colonies(s, cols, "faster", sys.argv[3], None, detections=dets, extra=dict(scope_of(s, dets, "all")))
t["score whole survey"] = time.perf_counter() - t0
t0 = time.perf_counter()
evaluate_survey(s, {"faster": dets}, tempfile.mkdtemp(), methods=(sys.argv[3],), taus=(0.6,), extra_rows=[whole])
t["evaluate"] = time.perf_counter() - t0
print(json.dumps({k: round(v, 2) for k, v in t.items()}))
"""


def core_reference(folder: Path, dets: Path, method: str) -> dict:
    """The job's core work in one fresh process, as `reeflift run` + `evaluate` would do it (load the survey,
    the pipeline with measurements, the whole-survey row, the test split's thesis protocol): what the service
    adds shows as the job's time less this, measured in the same run."""
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _CORE_WORK, str(folder), str(dets), method], cwd=ROOT,
                         capture_output=True, text=True, check=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    return {"wall_s": round(time.perf_counter() - t, 1), "stages_s": json.loads(out.stdout.strip().splitlines()[-1])}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--backend", default="both", choices=["pg", "sqlite", "both"])
    ap.add_argument("--jobs", type=int, default=100)
    ap.add_argument("--standard", default=None, help="standard survey folder (default: reuse /tmp/reef-standard ...)")
    ap.add_argument("--skip-standard", action="store_true")
    ap.add_argument("--method", default="consensus")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    args = ap.parse_args()
    from stack import Stack, _pg_available

    backends = ["pg", "sqlite"] if args.backend == "both" else [args.backend]
    results: dict = {}
    for b in backends:
        if b == "pg" and not _pg_available():
            print("pg: PostgreSQL / Redis not reachable, skipped", file=sys.stderr)
            continue
        with tempfile.TemporaryDirectory(prefix=f"reeflift-bench-{b}-") as tmp:
            stack = Stack(b, Path(tmp))
            stack.env["REEFLIFT_JOB_STALE_SECONDS"] = "120"
            try:
                stack.start_api()
                for _ in range(2):
                    stack.start_worker(concurrency=1)
                r = {"small": small_jobs(stack, args.jobs)}
                r.update(latency_probe(stack))
                if not args.skip_standard and b == backends[0]:
                    folder = find_standard(args.standard)
                    if folder is None:
                        r["standard"] = "no complete standard survey found (pass --standard DIR)"
                    else:
                        r["standard"] = pipeline_standard(stack, folder, args.method, Path(tmp))
                results[b] = r
            finally:
                stack.stop()
        print(json.dumps({b: results.get(b)}, indent=1), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
