"""Issue 26 rows 1-2: parallel uploads of the same detection set / mesh / cameras / image keep one row each (a
unique index in the database, not a check-then-insert), every answer is a success or a 409, the row kept is one
complete upload, and every blob a row names is still in the store."""
from __future__ import annotations

import hashlib
import json
import threading
from concurrent.futures import ThreadPoolExecutor

import httpx
from sqlalchemy import func, select

import data
from services.store.models import Detection, SurveyFile


def parallel(api, n: int, send) -> list[httpx.Response]:
    """`send(client, k)` for k in range(n), from n threads released together, each with its own connection."""
    barrier = threading.Barrier(n)

    def one(k):
        with httpx.Client(base_url=api.url, headers=api.headers, timeout=120) as c:
            barrier.wait()
            return send(c, k)

    with ThreadPoolExecutor(n) as pool:
        return list(pool.map(one, range(n)))


def results(k: int, n: int = 104) -> bytes:
    """n detections, all with score k / 100: which upload a stored row came from."""
    return json.dumps([{"image_id": 1 + i % 2, "category_id": 1, "bbox": [10 + i, 10, 20, 20], "score": k / 100}
                       for i in range(n)]).encode()


def rows_of(api, sid: int, kind: str):
    with api.stack.Session() as s:
        return list(s.scalars(select(SurveyFile).where(SurveyFile.survey_id == sid, SurveyFile.kind == kind)))


def assert_blobs_intact(api, sid: int) -> None:
    for f in api.stack.Session().scalars(select(SurveyFile).where(SurveyFile.survey_id == sid)):
        r = api.http.get(f"/surveys/{sid}/files/{f.id}/content")
        assert r.status_code == 200, (f.kind, f.name, r.status_code)
        assert hashlib.sha256(r.content).hexdigest() == f.sha256


def test_row01_parallel_detection_sets_of_one_name(api):
    sid = api.survey()
    r = api.http.put(f"/surveys/{sid}/annotations", files={"file": ("ann.json", data.coco_annotations())})
    assert r.status_code == 200, r.text
    out = parallel(api, 10, lambda c, k: c.post(f"/surveys/{sid}/detections", params={"name": "same"},
                                                files={"file": (f"d{k}.json", results(k + 1))}))
    codes = sorted(r.status_code for r in out)
    assert set(codes) <= {201, 409}, [(r.status_code, r.text[:200]) for r in out]
    assert codes.count(201) >= 1
    with api.stack.Session() as s:
        scores = s.execute(select(Detection.score, func.count()).where(Detection.survey_id == sid)
                           .group_by(Detection.score)).all()
    assert len(scores) == 1 and scores[0][1] == 104, scores  # one complete upload's 104 detections, no mixture
    summary = api.http.get(f"/surveys/{sid}/summary").json()
    assert summary["detection_sets"] == ["same"]
    assert [f.name for f in rows_of(api, sid, "detections")] == ["same"]
    assert_blobs_intact(api, sid)


def test_row02_parallel_replaces_of_one_per_survey_files(api):
    sid = api.survey()
    mesh = lambda k: data.PLY_UNLABELLED.replace(b"1 1 0\n", f"1 1 {k}\n".encode())  # noqa: E731
    out = parallel(api, 20, lambda c, k: c.put(f"/surveys/{sid}/mesh", files={"file": (f"m{k}.ply", mesh(k))}))
    cams = lambda k: data.metashape_xml(labels=("P1_0005", "P1_0006")) + f"<!-- {k} -->".encode()  # noqa: E731
    out += parallel(api, 10, lambda c, k: c.put(f"/surveys/{sid}/cameras", files={"file": (f"c{k}.xml", cams(k))}))
    out += parallel(api, 20, lambda c, k: c.post(f"/surveys/{sid}/images", files=[
        ("files", ("P1_0005.jpg", data.jpeg(quality=40 + 2 * k))), ("files", ("P1_0006.jpg", data.jpeg(quality=41 + 2 * k)))]))
    assert {r.status_code for r in out} <= {200, 201, 409}, [r.text[:300] for r in out if r.status_code not in (200, 201, 409)]
    meshes, cameras, images = rows_of(api, sid, "mesh"), rows_of(api, sid, "cameras"), rows_of(api, sid, "images")
    assert len(meshes) == 1 and len(cameras) == 1
    assert sorted(f.name for f in images) == ["P1_0005.jpg", "P1_0006.jpg"]
    # the kept row is one complete upload: the stored bytes are exactly what one request sent
    content = api.http.get(f"/surveys/{sid}/files/{meshes[0].id}/content").content
    assert content in [mesh(k) for k in range(20)]
    assert_blobs_intact(api, sid)
    # then a plain re-upload still replaces
    r = api.http.put(f"/surveys/{sid}/mesh", files={"file": ("again.ply", mesh(99))})
    assert r.status_code == 200 and r.json()["replaced"] == 1
    assert len(rows_of(api, sid, "mesh")) == 1
    assert_blobs_intact(api, sid)
