"""The lift's claims fanned out over Celery workers (services/worker/lift_fanout.py): the claims-stage time of one
`pipeline` job (consensus, oracle detections: the survey's annotations, score 1) on one worker process, then
on two, every worker process single-threaded (concurrency 1, OMP/BLAS threads 1, pinned to one core each),
and whether the colonies are identical. Each run also says each worker's CPU seconds (user + sys of its processes,
from submission to the job's end, read in /proc) and each chunk's log line (its survey load and claims, wall and
CPU, and the worker process's pid), so on a shared machine the split of the work shows even when the wall
times do not.

    .venv/bin/python bench/lift_fanout.py [SURVEY] [--backend sqlite|pg] [--chunk N] [--workers 2]
                                          [--fanout-on-one] [--repeat K] [--out JSON]

Runs, each on a fresh stack (tests/stack.py: API + workers, SQLite or PostgreSQL + Redis):
  reference  1 worker, REEFLIFT_LIFT_CHUNK=0 (the unsplit lift, as before the fan-out)
  one        1 worker, the fan-out on (its overhead: every chunk loads the survey), with --fanout-on-one
  fanout     --workers workers, the fan-out on
The lift stage is read from the job log: `stage lift` (unsplit: the rays, then core's `claims`) or `stage
claim_chunks` (fan-out: queueing, each chunk's survey load and BVH, its rays and claims, the done task's survey
load and the parts' combination) to `stage associate`. The survey is uploaded without split and truth, so the job lifts and stores only (not scored); a survey
without images (`synth --no-images`) gets black placeholder images of its cameras' sizes.
SURVEY: default var/standard1 (`reeflift synth --preset standard --seed 1 --no-images --out var/standard1`), then var/bench/standard. The chunk size defaults to an eighth of the
detections (eight chunks: a worker that is still loading the survey takes fewer).
The CPU figures: each worker's user + sys CPU over the lift stage, sampled at 0.1 s polls (so +- 0.1 s of a
worker's CPU at each end); their ratio is the speed-up on a machine where every worker has a core to itself.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
import uuid
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # tests/stack.py: the API + worker stack the tests run

from sqlalchemy import select  # noqa: E402
from sqlalchemy.orm import undefer  # noqa: E402

from PIL import Image  # noqa: E402

from services.store.models import Colony, Detection, DetectionLift  # noqa: E402
from stack import Stack, _pg_available  # noqa: E402

CANDIDATES = (str(ROOT / "var" / "standard1"), str(ROOT / "var" / "bench" / "standard"))
THREADS = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                            "VECLIB_MAXIMUM_THREADS", "TBB_NUM_THREADS")}
SKIP = {"id", "job_id", "survey_id", "site_id", "created_at", "track_id"}


def oracle_results(folder: Path, out: Path, repeat: int = 1) -> int:
    """COCO results by image name of the survey's annotations, score 1; the number of boxes. repeat K: each box
    K times, copy k shrunk by k px a side and scored 1 - 0.01 k (a denser set, as a detector's boxes before
    non-maximum suppression: more claims per mesh)."""
    ann = json.loads((folder / "annotations.json").read_text())
    names = {im["id"]: im["file_name"] for im in ann["images"]}
    res = []
    for a in ann["annotations"]:
        x, y, w, h = a["bbox"]
        for k in range(repeat):
            d = k if min(w, h) > 4 * k else 0
            res.append({"image_name": names[a["image_id"]], "category_id": a["category_id"],
                        "bbox": [x + d, y + d, w - 2 * d, h - 2 * d], "score": 1.0 - 0.01 * k})
    out.write_text(json.dumps(res))
    return len(res)


def placeholder_images(folder: Path, out: Path) -> Path:
    """The survey's images, or (a `--no-images` synth survey) black JPEGs of the annotations' sizes: the lift
    never reads pixels, a pipeline job needs the images uploaded."""
    if any((folder / "images").glob("*.*")):
        return folder / "images"
    out.mkdir(parents=True, exist_ok=True)
    for im in json.loads((folder / "annotations.json").read_text())["images"]:
        Image.new("L", (im["width"], im["height"])).save(out / Path(im["file_name"]).name, quality=50)
    return out


def pin(p, cpu: int) -> None:
    """The worker process and its pool processes on one core (Open3D's ray casting ignores OMP_NUM_THREADS)."""
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                if os.getpgid(int(pid)) == p.pid:
                    os.sched_setaffinity(int(pid), {cpu})
            except (ProcessLookupError, PermissionError, OSError):
                pass


def cpu_seconds(p) -> float:
    """user + sys CPU seconds so far of the worker's processes (its process group: the main process and its pool
    child, which runs the tasks)."""
    tick, total = os.sysconf("SC_CLK_TCK"), 0
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                if os.getpgid(int(pid)) == p.pid:
                    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                    total += int(fields[11]) + int(fields[12])  # utime, stime
            except (ProcessLookupError, FileNotFoundError, PermissionError, OSError):
                pass
    return total / tick


# job stages up to the end of the lift stage (consensus's claims): the fan-out's done task passes through
# materialize, load_detections and lift again before `associate`
BEFORE_LIFT = {None, "queued", "restarting", "materialize", "load_detections"}
IN_LIFT = {"lift", "claims", "claim_chunks"}


def wait_sampling_cpu(stack: Stack, job_id: int, procs: list, timeout: float = 3000) -> tuple[dict, list[float]]:
    """The finished job, and each worker's CPU seconds over its lift stage: sampled (/proc) at every poll
    (0.1 s), from the first poll that sees the stage in IN_LIFT to the first that sees it past, once more
    lifting only after BEFORE_LIFT stages (the done task). On a loaded machine these say what the
    wall times cannot: how much work each worker did in the stage."""
    t0, start, end = time.monotonic(), None, None
    while True:
        j = stack.client.job(job_id)
        cpu = [cpu_seconds(p) for p in procs]
        stage, state = j["stage"], j["state"]
        if start is None and stage in IN_LIFT:
            start = cpu
        elif start is not None and end is None and stage not in IN_LIFT | BEFORE_LIFT:
            end = cpu
        if state in ("succeeded", "failed", "cancelled"):
            end = end or cpu
            return j, [round(b - a, 2) for a, b in zip(start or end, end)]
        if time.monotonic() - t0 > timeout:
            raise SystemExit(f"job {job_id} still {state} after {timeout} s")
        time.sleep(0.1)


def lift_seconds(log: str) -> float | None:
    """Seconds from the first `stage lift` / `stage claim_chunks` to `stage associate` in a job log: the ray
    casting and claims (core's `claims` stage starts after the rays are cast, in `lift`)."""
    t = {}
    for line in log.splitlines():
        m = re.match(r"(\S+Z) stage (lift|claim_chunks|associate)$", line)
        key = m and ("end" if m.group(2) == "associate" else "start")
        if m and key not in t:
            t[key] = datetime.fromisoformat(m.group(1).replace("Z", "+00:00"))
    return (t["end"] - t["start"]).total_seconds() if {"start", "end"} <= t.keys() else None


def result(stack: Stack, job_id: int) -> tuple[list[dict], list[tuple]]:
    """The job's colonies (every column but ids and times, facets included) and detection lifts, comparable
    across stacks (detections by image and box)."""
    with stack.Session() as s:
        rows = list(s.scalars(select(Colony).options(undefer(Colony.face_ids)).where(Colony.job_id == job_id)
                              .order_by(Colony.id)))
        rank = {r.id: k for k, r in enumerate(rows)}
        cols = [{c.key: getattr(r, c.key) for c in Colony.__mapper__.column_attrs if c.key not in SKIP} for r in rows]
        lifts = sorted((d.image_name, d.x0, d.y0, d.x1, d.y1, d.class_id, rank[lift.colony_id])
                       for lift, d in s.execute(select(DetectionLift, Detection).join(
                           Detection, Detection.id == DetectionLift.detection_id).where(DetectionLift.job_id == job_id)))
    return cols, lifts


def run(backend: str, folder: Path, images: Path, dets: Path, workers: int, chunk: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="reeflift-bench-lift-", dir=ROOT / "var") as tmp:
        stack = Stack(backend, Path(tmp))
        # the tests' Redis visibility timeout (6 s) redelivers every task running longer: not what is measured here
        stack.env.update(THREADS, REEFLIFT_JOB_STALE_SECONDS="120", REEFLIFT_LIFT_CHUNK=str(chunk),
                         REEFLIFT_VISIBILITY_TIMEOUT="7200")
        try:
            stack.start_api()
            procs = [stack.start_worker(concurrency=1) for _ in range(workers)]
            for k, p in enumerate(procs):
                pin(p, k % os.cpu_count())
            c = stack.client
            site = c.create_site(f"bench-{uuid.uuid4().hex[:6]}")
            sv = c.create_survey(site["id"], "s", "2024-05-01")
            c.upload_mesh(sv["id"], folder / "mesh.ply", None)
            c.upload_cameras(sv["id"], folder / "cameras.xml")
            c.upload_images(sv["id"], images)
            c.upload_annotations(sv["id"], folder / "annotations.json")  # no split: not scored
            c.upload_detections(sv["id"], "oracle", dets)
            t, cpu0 = time.perf_counter(), [cpu_seconds(p) for p in procs]
            job = c.submit_job(sv["id"], "pipeline", {"detections": "oracle", "method": "consensus"})
            j, lift_cpu = wait_sampling_cpu(stack, job["id"], procs)
            wall = time.perf_counter() - t
            cpu = [round(cpu_seconds(p) - c0, 1) for p, c0 in zip(procs, cpu0)]
            if j["state"] != "succeeded":
                raise SystemExit(f"job {j['state']}: {j['error']}\n{j['log'][-3000:]}")
            return {"workers": workers, "lift_chunk": chunk, "lift_s": lift_seconds(j["log"]),
                    "job_s": round(wall, 1), "worker_cpu_s": cpu, "lift_cpu_s": lift_cpu, "chunks": len(re.findall(r"lift chunk \d+/\d+:", j["log"])),
                    "chunk_lines": re.findall(r"lift chunk \d+/\d+: .*", j["log"]), "log": j["log"],
                    "result": result(stack, job["id"])}
        finally:
            stack.stop()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("survey", nargs="?")
    ap.add_argument("--backend", default="sqlite", choices=["sqlite", "pg"])
    ap.add_argument("--chunk", type=int, default=None, help="REEFLIFT_LIFT_CHUNK of the fan-out runs")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fanout-on-one", action="store_true", help="also the fan-out on one worker")
    ap.add_argument("--repeat", type=int, default=1, help="each oracle box this many times (a denser set)")
    ap.add_argument("--out")
    args = ap.parse_args()
    folder = next((Path(p) for p in ([args.survey] if args.survey else CANDIDATES)
                   if (Path(p) / "annotations.json").is_file()), None)
    if folder is None:
        raise SystemExit("no survey: pass SURVEY (a `reeflift synth` folder)")
    if args.backend == "pg" and not _pg_available():
        raise SystemExit("PostgreSQL / Redis not reachable (scripts/services.sh)")
    (ROOT / "var").mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(dir=ROOT / "var") as tmp:
        dets = Path(tmp) / "oracle.json"
        n = oracle_results(folder, dets, args.repeat)
        images = placeholder_images(folder, Path(tmp) / "images")
        chunk = args.chunk or -(-n // 8)
        load = os.getloadavg()
        print(f"{folder}: {n} detections; load average {load[0]:.1f}; {args.backend}", flush=True)
        runs = {"reference": run(args.backend, folder, images, dets, 1, 0)}
        if args.fanout_on_one:
            runs["one"] = run(args.backend, folder, images, dets, 1, chunk)
        runs["fanout"] = run(args.backend, folder, images, dets, args.workers, chunk)
    ref = runs["reference"]
    for name, r in runs.items():
        r["identical"] = r.pop("result") == ref.get("result", None) if name != "reference" else True
        print(f"{name:9s}: {r['workers']} worker(s), {r['chunks']} chunk(s): lift stage {r['lift_s']:.1f} s, "
              f"job {r['job_s']:.1f} s; CPU per worker: lift stage {' + '.join(f'{x:.1f}' for x in r['lift_cpu_s'])} s, "
              f"job {' + '.join(f'{x:.1f}' for x in r['worker_cpu_s'])} s"
              + ("" if name == "reference" else f", colonies identical: {r['identical']}"),
              flush=True)
        for line in r["chunk_lines"]:
            print(f"           {line}")
    ref.pop("result", None)
    fan = runs["fanout"]
    print(f"lift stage, 1 worker unsplit / {fan['workers']} workers fanned out: "
          f"{ref['lift_s'] / fan['lift_s']:.2f}x (goal >= 1.6x); load average now {os.getloadavg()[0]:.1f}")
    ref_cpu, fan_cpu = ref["lift_cpu_s"][0], fan["lift_cpu_s"]
    print(f"lift stage CPU: 1 worker {ref_cpu:.1f} s; {fan['workers']} workers {sum(fan_cpu):.1f} s in all, the busiest "
          f"{max(fan_cpu):.1f} s: {ref_cpu / max(fan_cpu):.2f}x if every worker had a core of its own "
          f"({ref_cpu / (sum(fan_cpu) / len(fan_cpu)):.2f}x with the work evenly spread)")
    if args.out:
        Path(args.out).write_text(json.dumps({"survey": str(folder), "detections": n, "load": load, "runs": runs},
                                             indent=1))
    return 0 if all(r["identical"] for r in runs.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
