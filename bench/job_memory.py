"""Peak memory of the API and of the worker over a real upload and `pipeline` job (issue 27's goal on `large`:
<= 6 GB each, uploads streamed so the API's memory stays flat).

    .venv/bin/python bench/job_memory.py SURVEY DETECTIONS [--backend pg|sqlite] [--method consensus]

The stack of tests/stack.py (API + one worker of concurrency 1, on the machine's PostgreSQL + Redis by
default) with the production job timeouts (a heartbeat older than 60 s re-queues; the tests' 4 s re-queue
a multi-million-facet lift). The survey's parts are uploaded one by one (mesh, cameras, images,
annotations, split, truth, the detections as set `retina`), then a pipeline job runs on them. A
`--no-images` survey (`large`) gets placeholder images: copies of one grey JPEG of the cameras' size (a
pipeline job needs images; consensus on uploaded detections never reads them). Every 0.2 s the RSS of
the API process and of the worker's process tree (celery's parent and its forked child) is read from
/proc; the report gives per upload part and for the job the largest RSS, the peak (VmHWM) of each, and
for reference each one's RSS before the first upload (the imports). Peak: the VmHWM of the largest process of
the role; RSS per phase: the sum over its processes.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # tests/stack.py: the API + worker stack the tests run

from core.io.coco import read_coco  # noqa: E402
from stack import Stack  # noqa: E402


def _tree(pid: int) -> list[int]:
    """pid and its descendants (from /proc/PID/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for t in Path(f"/proc/{p}/task").iterdir():
                todo += [int(k) for k in (t / "children").read_text().split()]
        except OSError:
            pass
    return out


def _status_mib(pid: int, key: str) -> float:
    """A /proc/PID/status field (VmRSS, VmHWM) in MiB; 0 for a process gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def placeholder_images(survey: Path, out: Path) -> Path:
    """The survey's images/ when it has JPEGs; else `out` filled with copies of one grey JPEG per
    annotations.json image, at that image's size."""
    names = {p.name for p in (survey / "images").glob("*.jpg")} if (survey / "images").is_dir() else set()
    if names:
        return survey / "images"
    out.mkdir(parents=True, exist_ok=True)
    blobs: dict[tuple[int, int], bytes] = {}
    for im in read_coco(survey / "annotations.json").images:
        size = (int(im["width"]), int(im["height"]))
        if size not in blobs:
            ok, buf = cv2.imencode(".jpg", np.full((size[1], size[0], 3), 96, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 50])
            blobs[size] = buf.tobytes()
        (out / im["file_name"]).write_bytes(blobs[size])  # copies: the image upload refuses links in its tar
    return out


def measure(survey: Path, dets: Path, backend: str, method: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="reeflift-jobmem-") as tmp:
        images = placeholder_images(survey, Path(tmp) / "images")
        (Path(tmp) / "stack").mkdir()
        st = Stack(backend, Path(tmp) / "stack")
        st.env["REEFLIFT_JOB_STALE_SECONDS"] = "60"  # the production defaults (module docstring)
        st.env.pop("REEFLIFT_VISIBILITY_TIMEOUT", None)
        phase = ["imports"]
        rss: dict[str, float] = {}
        stop = threading.Event()
        try:
            st.start_api()
            st.start_worker(concurrency=1)
            roles = {"api": st.procs[0].pid, "worker": st.workers[0].pid}
            hwm = {r: 0.0 for r in roles}

            def sample() -> None:
                while not stop.is_set():
                    for role, pid in roles.items():
                        pids = _tree(pid)
                        hwm[role] = max([hwm[role]] + [_status_mib(p, "VmHWM") for p in pids])
                        now = sum(_status_mib(p, "VmRSS") for p in pids)
                        key = f"{phase[0]} ({role})"
                        rss[key] = max(rss.get(key, 0.0), now)
                    time.sleep(0.2)

            th = threading.Thread(target=sample, daemon=True)
            th.start()
            time.sleep(1.0)
            c = st.client
            site = c.create_site(f"jobmem-{time.time()}")
            sv = c.create_survey(site["id"], survey.name, "2024-05-01")
            upload_s = {}
            for part, call in (("mesh", lambda: c.upload_mesh(sv["id"], survey / "mesh.ply", None)),
                               ("cameras", lambda: c.upload_cameras(sv["id"], survey / "cameras.xml")),
                               ("images", lambda: c.upload_images(sv["id"], images)),
                               ("annotations", lambda: c.upload_annotations(sv["id"], survey / "annotations.json")),
                               ("split", lambda: c.upload_split(sv["id"], survey / "split.json")),
                               ("truth", lambda: c.upload_truth(sv["id"], survey / "truth")),
                               ("detections", lambda: c.upload_detections(sv["id"], "retina", dets))):
                phase[0] = f"upload {part}"
                t = time.perf_counter()
                call()
                upload_s[part] = round(time.perf_counter() - t, 1)
            phase[0] = "job"
            t = time.perf_counter()
            job = c.submit_job(sv["id"], "pipeline", {"detections": "retina", "method": method})
            j = st.wait(job["id"], timeout=3000, poll=1.0)
            job_s = time.perf_counter() - t
            time.sleep(0.5)
            stop.set()
            th.join()
            image_bytes = sum(p.stat().st_size for p in images.glob("*.jpg"))
            return {"survey": str(survey), "backend": backend, "state": j["state"], "error": j["error"],
                    "n_colonies": len(st.colonies_of(job["id"])), "upload_s": upload_s, "job_s": round(job_s, 1),
                    "image_mb": round(image_bytes / 1e6, 1), "peak_mib": {r: round(v) for r, v in hwm.items()},
                    "max_rss_mib": {k: round(v) for k, v in rss.items()}, "log": j["log"]}
        finally:
            stop.set()
            st.stop()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("survey")
    ap.add_argument("detections")
    ap.add_argument("--backend", default="pg", choices=("pg", "sqlite"))
    ap.add_argument("--method", default="consensus")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    r = measure(Path(args.survey), Path(args.detections), args.backend, args.method)
    print(f"{r['survey']} ({r['backend']}): job {r['state']}, {r['n_colonies']} colonies, {r['job_s']} s wall; "
          f"uploads {sum(r['upload_s'].values()):.1f} s wall ({r['image_mb']} MB of images)")
    for role in ("api", "worker"):
        print(f"{role}: peak {r['peak_mib'][role]} MiB (goal 6144); largest RSS per phase: "
              + ", ".join(f"{k.split(' (')[0]} {v}" for k, v in r["max_rss_mib"].items() if k.endswith(f"({role})")))
    if r["error"]:
        print("error:", r["error"])
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=1))
    return 0 if r["state"] == "succeeded" else 1


if __name__ == "__main__":
    raise SystemExit(main())
