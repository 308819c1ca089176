"""Issue 26 row 11, with a real worker: a job that fails on a damaged stored file names the file, never a path
inside the server's storage folder (error, traceback, log)."""
from __future__ import annotations

import time

import pytest

import data
from stack import Api
from services.store.files import LocalFileStore


@pytest.fixture(scope="module")
def worker_api(make_stack):
    stack = make_stack("sqlite")
    try:
        stack.start_api()
        stack.start_worker(concurrency=1)
        a = Api(stack)
        yield a
        a.http.close()
    finally:
        stack.stop()


def test_row11_job_errors_name_no_server_path(worker_api):
    http = worker_api.http
    sid = worker_api.survey()
    assert http.put(f"/surveys/{sid}/mesh", files={"file": ("reef.ply", data.PLY_LABELLED)}).status_code == 200
    assert http.put(f"/surveys/{sid}/cameras", files={"file": ("c.xml", data.metashape_xml())}).status_code == 200
    r = http.post(f"/surveys/{sid}/images", files=[("files", ("img_000.jpg", data.JPEG)),
                                                   ("files", ("img_001.jpg", data.jpeg(quality=80)))])
    assert r.status_code == 201, r.text
    assert http.put(f"/surveys/{sid}/annotations", files={"file": ("a.json", data.coco_annotations())}).status_code == 200
    r = http.post(f"/surveys/{sid}/detections", params={"name": "d"}, files={"file": ("d.json", data.coco_results())})
    assert r.status_code == 201, r.text
    mesh = http.get(f"/surveys/{sid}/files", params={"kind": "mesh"}).json()["items"][0]
    store = LocalFileStore(worker_api.stack.env["REEFLIFT_STORAGE_DIR"])
    blob = store.local_path(mesh["sha256"])
    blob.chmod(0o644)
    blob.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 4\n")  # damaged on disk after the upload
    job = http.post(f"/surveys/{sid}/jobs", json={"kind": "pipeline", "params": {"detections": "d", "method": "base"}})
    assert job.status_code == 202, job.text
    t0 = time.monotonic()
    while (j := http.get(f"/jobs/{job.json()['id']}").json())["state"] not in ("succeeded", "failed", "cancelled"):
        assert time.monotonic() - t0 < 120, j
        time.sleep(0.3)
    assert j["state"] == "failed", j
    root = str(store.root)
    for field in ("error", "traceback", "log"):
        assert root not in (j[field] or ""), (field, j[field])
    assert "mesh" in j["error"], j["error"]


def test_row13_succeeded_only_after_the_scratch_folder_is_gone(worker_api):
    """The cause of the flaky `test_worker_killed_mid_job_is_replaced`: a job was marked succeeded before its
    scratch folder was removed. A folder slow to remove (20,000 files) shows the order deterministically."""
    import subprocess
    import sys

    from stack import ROOT
    from services.store.models import Job
    from services.worker.materialize import job_scratch

    stack = worker_api.stack
    sid = worker_api.survey()
    with stack.Session() as s:
        row = Job(survey_id=sid, kind="probe", params={"seconds": 8, "steps": 8}, state="queued", progress=0.0,
                  log="", attempts=1)
        s.add(row)
        s.commit()
        jid = row.id
    scratch = job_scratch(LocalFileStore(stack.env["REEFLIFT_STORAGE_DIR"]).root, jid)
    subprocess.run([sys.executable, "-c", f"from services.worker.app import enqueue; enqueue({jid}, 'probe')"],
                   cwd=ROOT, env=stack.env, check=True, timeout=120)
    t0 = time.monotonic()
    while True:  # once it runs (the worker's clean-up leaves a running job's folder alone), fill its folder
        with stack.Session() as s:
            if s.get(Job, jid).state == "running":
                break
        assert time.monotonic() - t0 < 120
        time.sleep(0.05)
    for i in range(200):
        d = scratch / f"d{i}"
        d.mkdir(parents=True)
        for k in range(100):
            (d / f"f{k}").write_bytes(b"x")
    while True:
        with stack.Session() as s:
            state = s.get(Job, jid).state
        if state in ("succeeded", "failed", "cancelled"):
            exists = scratch.exists()
            break
        assert time.monotonic() - t0 < 120
        time.sleep(0.02)
    assert state == "succeeded"
    assert not exists, "the job was succeeded while its scratch folder was still there"
