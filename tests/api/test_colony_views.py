"""The colony's views (images that see it, its outline projected into each crop), its facet ids, facet picking and
the survey's up, through real HTTP on SQLite and PostgreSQL, checked against the tiny survey's truth: each outline
must cover the annotated box of the same true colony in that image."""
from __future__ import annotations

import io
import json
import re

import numpy as np
import pytest

from data import H
from test_colonies import result_job

API = "/api/v1"


@pytest.fixture(scope="module")
def settings(db_url, tmp_path_factory):
    from services.settings import Settings

    return Settings(database_url=db_url, storage_dir=tmp_path_factory.mktemp("store"),
                    broker_url="redis://127.0.0.1:6379/15", max_upload_bytes=8 * 1024 * 1024,
                    auth_cache_seconds=0, db_pool_size=4)


@pytest.fixture(scope="module")
def reef(tiny_dir):
    return tiny_dir


@pytest.fixture(scope="module")
def stored(client, keys, session_factory, reef):
    """A survey with mesh, cameras and images, and the true colonies as its result (no detections: the views
    must come from the facets, as for an edited or added colony)."""
    from services.store.faces import encode_face_ids
    from services.store.models import Colony

    h = H(keys["a_write"])
    site = client.post(f"{API}/sites", json={"name": "views"}, headers=h).json()["id"]
    sid = client.post(f"{API}/sites/{site}/surveys", json={"name": "v", "date": "2025-01-01"}, headers=h).json()["id"]
    for what, name in (("mesh", "mesh.ply"), ("cameras", "cameras.xml")):
        r = client.put(f"{API}/surveys/{sid}/{what}", files={"file": (name, (reef / name).read_bytes())}, headers=h)
        assert r.status_code == 200, r.text
    imgs = sorted((reef / "images").iterdir())
    r = client.post(f"{API}/surveys/{sid}/images", files=[("files", (p.name, p.read_bytes())) for p in imgs], headers=h)
    assert r.status_code in (200, 201), r.text
    face_colony = np.load(reef / "truth" / "face_colony.npy")
    truth = json.loads((reef / "truth" / "colonies.json").read_text())
    ids = {}
    with session_factory() as s:
        job = result_job(s, sid)
        for t in truth:
            b = t["aabb"]
            row = Colony(survey_id=sid, site_id=site, job_id=job, method="consensus", class_id=t["class_id"],
                         class_name=t["class_name"], score=1.0, xmin=b[0], ymin=b[1], zmin=b[2], xmax=b[3],
                         ymax=b[4], zmax=b[5], cx=(b[0] + b[3]) / 2, cy=(b[1] + b[4]) / 2, cz=(b[2] + b[5]) / 2,
                         surface_area=t["surface_area"], planar_area=t["planar_area"], height=b[5] - b[2],
                         n_faces=t["n_faces"], face_ids=encode_face_ids(np.flatnonzero(face_colony == t["id"])))
            s.add(row)
            s.flush()
            ids[int(t["id"])] = row.id
        s.commit()
    return {"survey": sid, "ids": ids, "face_colony": face_colony}


def _iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_the_views_outline_covers_the_annotated_colony(client, keys, stored, reef):
    ann = json.loads((reef / "annotations.json").read_text())
    names = {im["id"]: im["file_name"] for im in ann["images"]}
    boxes = {(names[a["image_id"]], a["colony_id"]): a["bbox"] for a in ann["annotations"]}
    checked, ious = 0, []
    for true_id, cid in stored["ids"].items():
        r = client.get(f"{API}/colonies/{cid}/views", params={"limit": 4}, headers=H(keys["a_read"]))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["n_faces"] == int((stored["face_colony"] == true_id).sum())
        for v in body["views"]:
            assert v["detection_id"] is None and v["outline"], v
            x0, y0, x1, y1 = v["crop"]
            pts = np.concatenate([np.array(ring) for ring in v["outline"]])
            assert (pts >= -0.01).all() and (pts[:, 0] <= x1 - x0 + 0.01).all() and (pts[:, 1] <= y1 - y0 + 0.01).all()
            box = boxes.get((v["image"], true_id))
            if box is None:  # annotated only above a visibility threshold
                continue
            lo, hi = pts.min(axis=0) + [x0, y0], pts.max(axis=0) + [x0, y0]
            ious.append(_iou([*lo, *hi], [box[0], box[1], box[0] + box[2], box[1] + box[3]]))
            checked += 1
    assert checked >= len(stored["ids"])
    assert np.median(ious) > 0.8 and min(ious) > 0.4, sorted(ious)[:5]


def test_the_crop_is_the_box_the_views_name(client, keys, stored):
    cid = next(iter(stored["ids"].values()))
    v = client.get(f"{API}/colonies/{cid}/views", headers=H(keys["a_read"])).json()["views"][0]
    r = client.get(f"{API}/colonies/{cid}/views/crop", params={"image": v["image"], "size": 2048},
                   headers=H(keys["a_read"]))
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert r.headers["x-crop-box"] == ",".join(str(c) for c in v["crop"])
    from PIL import Image

    im = Image.open(io.BytesIO(r.content))
    assert im.size == (v["crop"][2] - v["crop"][0], v["crop"][3] - v["crop"][1])
    bad = client.get(f"{API}/colonies/{cid}/views/crop", params={"image": "nope.jpg"}, headers=H(keys["a_read"]))
    assert bad.status_code == 404 and "nope.jpg" in bad.json()["detail"]
    assert client.get(f"{API}/colonies/{cid}/views", headers=H(keys["b_read"])).status_code == 404


def test_faces_pick_and_up(client, keys, stored, reef):
    from core.io.cameras import load_cameras
    from core.io.mesh import load_mesh
    from core.lifting.measure import estimate_up

    true_id, cid = next(iter(stored["ids"].items()))
    faces = client.get(f"{API}/colonies/{cid}/faces", headers=H(keys["a_read"])).json()["face_ids"]
    assert faces == np.flatnonzero(stored["face_colony"] == true_id).tolist()
    mesh = load_mesh(reef / "mesh.ply")
    f = faces[len(faces) // 2]
    c = mesh.vertices[mesh.faces[f]].mean(axis=0)
    r = client.get(f"{API}/surveys/{stored['survey']}/view/pick", params={"x": c[0], "y": c[1], "z": c[2]},
                   headers=H(keys["a_read"]))
    assert r.status_code == 200 and r.json()["face_id"] == f and r.json()["face_ids"] == [f]
    r = client.get(f"{API}/surveys/{stored['survey']}/view/pick",
                   params={"x": c[0], "y": c[1], "z": c[2], "radius": 0.05}, headers=H(keys["a_read"])).json()
    cent = mesh.vertices[mesh.faces].mean(axis=1)
    assert r["face_ids"] == np.flatnonzero(np.linalg.norm(cent - c, axis=1) <= 0.05).tolist()
    assert client.get(f"{API}/surveys/{stored['survey']}/view/pick", params={"x": "nan", "y": 0, "z": 0},
                      headers=H(keys["a_read"])).status_code == 422
    cams = client.get(f"{API}/surveys/{stored['survey']}/view/cameras", headers=H(keys["a_read"])).json()
    cs = load_cameras(reef / "cameras.xml")
    assert np.allclose(cams["up"], estimate_up(cs.values(), camera_set_up=cs.up))
    assert re.fullmatch(r"RLVM0002", client.get(f"{API}/surveys/{stored['survey']}/view/mesh",
                                                headers=H(keys["a_read"])).content[:8].decode())


def test_view_cameras_follow_a_new_camera_file(client, keys, stored, reef):
    """The cameras' body is kept per stored file: asked again it is the same, and a new camera file is read anew."""
    url, h = f"{API}/surveys/{stored['survey']}/view/cameras", H(keys["a_read"])
    first = client.get(url, headers=h)
    assert first.status_code == 200 and client.get(url, headers=h).content == first.content
    xml = (reef / "cameras.xml").read_text()
    fewer = re.sub(r'\s*<camera id="0" .*?</camera>', "", xml, count=1, flags=re.S)
    assert fewer != xml
    try:
        r = client.put(f"{API}/surveys/{stored['survey']}/cameras", files={"file": ("cameras.xml", fewer.encode())},
                       headers=H(keys["a_write"]))
        assert r.status_code == 200, r.text
        labels = [c["label"] for c in client.get(url, headers=h).json()["cameras"]]
        assert labels == [c["label"] for c in first.json()["cameras"]][1:]
    finally:
        r = client.put(f"{API}/surveys/{stored['survey']}/cameras", files={"file": ("cameras.xml", xml.encode())},
                       headers=H(keys["a_write"]))
        assert r.status_code == 200, r.text
    assert client.get(url, headers=h).content == first.content
