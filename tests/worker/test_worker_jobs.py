"""Jobs end to end with real processes: uvicorn API + `celery -A services.worker.app worker`, on
PostgreSQL + Redis and on the embedded default (SQLite + SQLAlchemy broker)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable

pytestmark = pytest.mark.timeout(600)

PIPELINE = {"detections": "oracle", "method": "consensus", "tau_merge": 0.6}
PIPELINE_STAGES = ("lift", "consensus", "merge", "refine", "measure", "evaluate", "store", "colonies", "done")


@pytest.fixture(scope="module", params=["pg", "sqlite"])
def stack(request, make_stack):
    with make_stack(request.param).running(concurrency=2) as st:
        yield st


@pytest.fixture(scope="module")
def survey(stack, tiny_survey):
    return stack.seed_survey(tiny_survey)


def _enqueue_again(stack, job_id: int, kind: str = "pipeline") -> None:
    subprocess.run([PY, "-c", f"from services.worker.app import enqueue; enqueue({job_id}, {kind!r})"],
                   cwd=ROOT, env=stack.env, check=True, timeout=60)


def _check_colonies(stack, job_id: int, expected: dict) -> None:
    cols = stack.colonies_of(job_id)
    assert len(cols) == expected["n"], f"{len(cols)} colonies, expected {expected['n']}"
    assert Counter(c.class_name for c in cols) == expected["classes"]


def test_pipeline_succeeds_progress_monotonic_api_responsive(stack, survey, expected_colonies):
    job = stack.client.submit_job(survey["survey"]["id"], "pipeline", PIPELINE)
    assert job["state"] == "queued"
    record: list = []
    latencies: list[float] = []
    t0 = time.monotonic()
    while True:
        t = time.perf_counter()
        j = stack.client.job(job["id"])
        stack.client.health()
        latencies.append(time.perf_counter() - t)
        record.append((j["state"], j["progress"], j["stage"]))
        if j["state"] in ("succeeded", "failed", "cancelled"):
            break
        assert time.monotonic() - t0 < 120, j["log"] + stack.worker_logs()
        time.sleep(0.05)
    assert j["state"] == "succeeded", j["error"] + "\n" + (j["traceback"] or "") + j["log"]
    progress = [p for _, p, _ in record]
    assert all(b >= a for a, b in zip(progress, progress[1:])), progress
    assert progress[-1] == 1.0
    assert len(set(progress)) >= 3, record  # progress was visible while it ran
    assert {"running"} <= {s for s, _, _ in record}
    assert j["started_at"] and j["finished_at"] and j["worker_id"]
    assert "stage materialize" in j["log"] and "finished:" in j["log"]
    _check_colonies(stack, job["id"], expected_colonies)
    report = stack.client.report(job["id"])
    assert report["method"] == "consensus" and report["map"] is not None
    cols = list(stack.client.colonies(survey_id=survey["survey"]["id"], job_id=job["id"]))
    assert len(cols) == expected_colonies["n"]
    # every colony with facets has its planar outline, area and perimeter
    assert all(c["outline"]["type"] in ("Polygon", "MultiPolygon") and c["outline_area"] > 0 and c["perimeter"] > 0
               for c in cols if c["n_faces"])
    # the API answered while the worker was busy
    assert max(latencies) < 2.0, max(latencies)
    stack.done_job = job["id"]


def test_redelivery_is_idempotent(stack, survey, expected_colonies):
    """A second message for a finished job does nothing; two messages at once give one result set."""
    done = getattr(stack, "done_job", None)
    if done is not None:
        _enqueue_again(stack, done)
    job = stack.client.submit_job(survey["survey"]["id"], "pipeline", PIPELINE)
    _enqueue_again(stack, job["id"])  # a duplicate delivery racing the first (worker concurrency 2)
    j = stack.wait(job["id"], timeout=120)
    assert j["state"] == "succeeded", j["log"]
    time.sleep(3)  # let the duplicate (retried while the first ran) find the job finished
    _check_colonies(stack, job["id"], expected_colonies)
    if done is not None:
        _check_colonies(stack, done, expected_colonies)
        assert stack.client.job(done)["finished_at"] is not None


def test_cancel_running_job_then_retry(stack, survey, expected_colonies):
    job = stack.client.submit_job(survey["survey"]["id"], "pipeline", PIPELINE)
    stack.wait_stage(job["id"], lambda j: j["state"] == "running" and (j["stage"] or "") in PIPELINE_STAGES[:5])
    t = time.monotonic()
    stack.client.cancel_job(job["id"])
    j = stack.wait(job["id"], timeout=30)
    assert j["state"] == "cancelled", j["log"]
    assert time.monotonic() - t < 10
    assert stack.colonies_of(job["id"]) == []  # nothing half-written
    again = stack.client.retry_job(job["id"])
    assert again["state"] == "queued" and again["attempts"] == 2
    j = stack.wait(job["id"], timeout=120)
    assert j["state"] == "succeeded", j["log"]
    _check_colonies(stack, job["id"], expected_colonies)


def test_cancel_queued_and_probe_job(stack, survey):
    """Machinery on the internal `probe` kind: a long probe is cancelled within seconds."""
    from services.store.models import Job

    with stack.Session() as s:
        row = Job(survey_id=survey["survey"]["id"], kind="probe", params={"seconds": 60, "steps": 600}, state="queued",
                  progress=0.0, log="", attempts=1)
        s.add(row)
        s.commit()
        jid = row.id
    _enqueue_again(stack, jid, "probe")
    stack.wait_stage(jid, lambda j: j["progress"] > 0.01)
    stack.client.cancel_job(jid)
    j = stack.wait(jid, timeout=10)
    assert j["state"] == "cancelled"
    assert 0.01 < j["progress"] < 0.5


def test_stored_params_are_validated_by_the_worker(stack, survey):
    """The worker parses a row's params with the kind's typed model: a row written around the API fails
    with the field named, instead of running with a wrong value."""
    from services.store.models import Job

    with stack.Session() as s:
        row = Job(survey_id=survey["survey"]["id"], kind="probe", params={"steps": "many", "bogus": 1},
                  state="queued", progress=0.0, log="", attempts=1)
        s.add(row)
        s.commit()
        jid = row.id
    _enqueue_again(stack, jid, "probe")
    j = stack.wait(jid, timeout=30)
    assert j["state"] == "failed" and "steps" in j["error"] and "bogus" in j["error"], j["error"]


def test_corrupt_input_fails_with_message(stack, tiny_survey, tmp_path):
    """A survey whose stored mesh is damaged: the job ends `failed`, error readable, traceback in the log."""
    c = stack.client
    site = c.create_site("corrupt-site")
    sv = c.create_survey(site["id"], "corrupt", "2024-05-02")
    mesh = (tiny_survey["dir"] / "mesh.ply").read_bytes()
    i = mesh.index(b"\n") + 1
    (tmp_path / "mesh.ply").write_bytes(mesh[:i] + b"comment unique copy for this test\n" + mesh[i:])
    c.upload_mesh(sv["id"], tmp_path / "mesh.ply")
    c.upload_cameras(sv["id"], tiny_survey["dir"] / "cameras.xml")
    c.upload_images(sv["id"], tiny_survey["dir"] / "images")
    c.upload_detections(sv["id"], "oracle", tiny_survey["detections"])
    files = c.files(sv["id"], kind="mesh")
    from services.store.files import LocalFileStore

    blob = LocalFileStore(stack.env["REEFLIFT_STORAGE_DIR"]).local_path(files[0]["sha256"])
    blob.chmod(0o644)
    data = blob.read_bytes()
    blob.write_bytes(data[: len(data) // 3])  # truncated on disk
    job = c.submit_job(sv["id"], "pipeline", PIPELINE)
    j = stack.wait(job["id"], timeout=60)
    assert j["state"] == "failed", j["log"]
    assert j["error"] and len(j["error"]) < 2000
    assert "Traceback" in j["log"] and j["traceback"]
    assert stack.colonies_of(job["id"]) == []


def test_worker_killed_mid_job_is_replaced(stack, survey, expected_colonies):
    job = stack.client.submit_job(survey["survey"]["id"], "pipeline", PIPELINE)
    first = stack.wait_stage(job["id"], lambda j: j["state"] == "running" and (j["stage"] or "") in PIPELINE_STAGES[:5])
    for w in list(stack.workers):
        stack.kill(w)  # SIGKILL to the whole worker: main process and pool children
    # what killed jobs leave behind: a finished job's scratch folder with a checkpoint copy, an old temporary
    from services.store.files import LocalFileStore

    store = LocalFileStore(stack.env["REEFLIFT_STORAGE_DIR"])
    left = store.root / "scratch" / "job-999999-chunk-0-abcdef"
    left.mkdir(parents=True, exist_ok=True)
    (left / "detector-1.pt").write_bytes(b"x" * 1000)
    old_tmp = store.tmp / "stale.pt"
    old_tmp.write_bytes(b"x")
    os.utime(old_tmp, (time.time() - 40 * 86400, time.time() - 40 * 86400))
    stack.start_worker(concurrency=1)
    assert not left.exists() and not old_tmp.exists()  # cleaned at worker start (issue 12 row 10)
    j = stack.wait(job["id"], timeout=150)
    assert j["state"] == "succeeded", j["log"] + stack.worker_logs()
    assert "resumed by" in j["log"] or "re-queued" in j["log"], j["log"]
    _check_colonies(stack, job["id"], expected_colonies)  # one set, no duplicates
    # issue 19: two executions counted, the first start kept; the reaper counts its recoveries in a column
    assert j["attempts"] == 2, j["log"]
    assert j["started_at"] == first["started_at"]
    assert j["recoveries"] == 1
    assert not (store.root / "scratch" / f"job-{job['id']}").exists()


@pytest.fixture(scope="module")
def evaluate_cli_report(tiny_survey, tmp_path_factory) -> dict:
    """`reeflift evaluate`'s report.json on the oracle detections (consensus, tau 0.6): one run for both backends,
    whose jobs read the same survey and detections (run as the stack's worker runs: one OpenMP thread)."""
    # The worker reads a stored set in canonical order (image name, score desc, box); consensus still depends
    # on input order (issue 19), so the CLI gets the same set in that order until it sorts by itself.
    ann = json.loads((tiny_survey["dir"] / "annotations.json").read_text())
    names = {im["id"]: im["file_name"] for im in ann["images"]}
    res = json.loads(Path(tiny_survey["detections"]).read_text())
    res.sort(key=lambda r: (names[r["image_id"]], -r["score"], r["bbox"][0], r["bbox"][1], r["bbox"][0] + r["bbox"][2],
                            r["bbox"][1] + r["bbox"][3], r["category_id"]))
    tmp = tmp_path_factory.mktemp("evaluate_cli")
    dets = tmp / "oracle.json"
    dets.write_text(json.dumps(res))
    out = tmp / "cli"
    subprocess.run([PY, "-m", "reeflift", "evaluate", str(tiny_survey["dir"]), "--detections",
                    str(dets), "--methods", "consensus", "--tau-merge", "0.6", "--out", str(out)],
                   cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}, check=True,
                   timeout=300, capture_output=True)
    return json.loads((out / "report.json").read_text())


def test_pipeline_report_equals_reeflift_evaluate(stack, survey, tiny_survey, evaluate_cli_report):
    """Issue 17: the job's thesis-protocol row is `reeflift evaluate`'s (same survey, detections, method);
    issue 12 row 12: the job stores report.md and its PNGs, served by the API."""
    stack.client.upload_truth(survey["survey"]["id"], tiny_survey["dir"] / "truth")  # true-3D rows too
    job = stack.client.submit_job(survey["survey"]["id"], "pipeline", PIPELINE)
    j = stack.wait(job["id"], timeout=180)
    assert j["state"] == "succeeded", j["log"]
    cli_row = next(r for r in evaluate_cli_report["rows"] if r["method"] == "consensus")
    rep = stack.client.report(job["id"])
    rows = rep["report"]["rows"]
    row = next(r for r in rows if r["method"] == "consensus" and r.get("protocol") is None)
    for k in ("map_2d", "map_3d", "map_3d_occl", "ap3d_iou25", "ap3d_iou50"):
        assert cli_row[k] is not None and abs(row[k] - cli_row[k]) <= 0.01, (k, row[k], cli_row[k])
    assert row["n_pred"] == cli_row["n_pred"] and row["n_true"] == cli_row["n_true"]
    assert any(r["method"] == "truth (reference)" for r in rows)
    for r in rows:
        assert {"lift_scope", "n_lifted_images", "n_eval_images", "split"} <= set(r), r
    assert row["lift_scope"] == "test" and rep["report"]["scope"]["lift_scope"] == "test"
    whole = [r for r in rows if r.get("protocol")]
    assert len(whole) == 1 and whole[0]["lift_scope"] == "all" and "whole survey" in whole[0]["protocol"]
    assert rep["map"] == row["map_3d"]
    import httpx

    h = {"Authorization": f"Bearer {stack.key}"}
    md = httpx.get(f"{stack.url}/api/v1/reports/{job['id']}/markdown", headers=h, timeout=30)
    assert md.status_code == 200 and md.text.startswith("# reeflift evaluation\n\nScope: lift_scope test"), md.text[:300]
    assert rep["has_markdown"] and rep["plots"], rep
    png = httpx.get(f"{stack.url}/api/v1/reports/{job['id']}/plots/{rep['plots'][0]}", headers=h, timeout=30)
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    shown = subprocess.run([PY, "-m", "reeflift", "client", "--url", stack.url, "--key", stack.key, "report",
                            str(job["id"])], cwd=ROOT, env=stack.env, check=True, timeout=60, capture_output=True,
                           text=True).stdout
    assert shown.splitlines()[0].startswith("Scope: lift_scope test"), shown[:300]


def test_evaluate_job_stores_a_scoped_report_only(stack, survey):
    import httpx

    job = stack.client.submit_job(survey["survey"]["id"], "evaluate",
                                  {"detections": "oracle", "method": "refine2", "tau_merge": 0.4, "lift_scope": "all",
                                   "plots": False})
    j = stack.wait(job["id"], timeout=180)
    assert j["state"] == "succeeded", j["log"]
    assert stack.colonies_of(job["id"]) == []
    rep = stack.client.report(job["id"])
    assert rep["report"]["scope"]["lift_scope"] == "all" and rep["has_markdown"] and rep["plots"] == []
    row = next(r for r in rep["report"]["rows"] if r["method"] == "refine2")
    assert row["tau_merge"] == 0.4 and row["lift_scope"] == "all" and row["map_3d"] is not None
    md = httpx.get(f"{stack.url}/api/v1/reports/{job['id']}/markdown",
                   headers={"Authorization": f"Bearer {stack.key}"}, timeout=30)
    assert md.status_code == 200 and "Scope: lift_scope all" in md.text.splitlines()[2]


@pytest.fixture(scope="session")
def untrained_detector(tmp_path_factory):
    """A randomly initialised light detector checkpoint: exercises the detection machinery, not accuracy."""
    import torch

    from core.detection.checkpoint import save_checkpoint, vocabulary_dict
    from core.detection.models import ModelSpec, build_model
    from core.vocabulary import Vocabulary

    torch.manual_seed(0)
    # small inputs: the fan-out is under test, and a 640x360 render at 128x224 is a quarter of 256x448's CPU
    spec = ModelSpec(arch="fasterrcnn_mobilenet_v3", num_classes=7, min_size=128, max_size=224)
    model = build_model(spec)
    path = tmp_path_factory.mktemp("ckpt") / "detector.pt"
    save_checkpoint(path, {"spec": spec.to_dict(), "vocabulary": vocabulary_dict(Vocabulary.default()),
                           "model": {k: v.detach().cpu() for k, v in model.state_dict().items()}})
    return path


@pytest.mark.slow
def test_detect_fans_out_over_chunks(stack, survey, untrained_detector):
    """14 images in chunks of 7 (REEFLIFT_DETECT_CHUNK): a chord of chunk tasks, then the finishing task."""
    if stack.backend == "pg":
        pytest.skip("fan-out exercised on the embedded broker (database result backend); Redis chords are native")
    sid = survey["survey"]["id"]
    stack.client.upload_checkpoint(sid, "detector", untrained_detector)
    job = stack.client.submit_job(sid, "detect", {"name": "untrained", "score_threshold": 0.0})
    j = stack.wait(job["id"], timeout=150)
    assert j["state"] == "succeeded", f"{j['error']}\n{j['log'][-4000:]}"
    assert "fan-out: 2 chunk tasks queued" in j["log"]
    assert j["log"].count("chunk ") >= 2
    assert "untrained" in stack.client.survey_summary(sid)["detection_sets"]
