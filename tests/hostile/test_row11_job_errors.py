"""Issue 26 row 11, with a real worker: a job that fails on a damaged stored file names the file, never a path
inside the server's storage folder (error, traceback, log)."""
from __future__ import annotations

import time

import pytest

import data
from services.store.files import LocalFileStore


@pytest.fixture(scope="module")
def worker_api(make_stack):
    from conftest import Api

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
    mesh = http.get(f"/surveys/{sid}/files", params={"kind": "mesh"}).json()[0]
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
