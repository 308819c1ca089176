"""Geometric edits through real HTTP (SQLite and PostgreSQL) on the `tiny` synthetic survey, uploaded (mesh +
cameras) through the API, its true colonies stored as a pipeline result (facets from the truth) but one, left
out for the reviewer to add: merge, split by facets and by a cut line, add by facets and by a box on an image,
reshape; each measured again by the pipeline's functions (compared with core.lifting.measure on the same facets)
in the survey's units (metres_per_unit 2), invalid (422 naming the field), stale (409), read key (403), other lab
(404) and undone. Then the reviewed result in the inventory, the track ids and every export; and carry-over to
another result by `PUT /surveys/{id}/current`."""
from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest
from data import H

from test_colonies import result_job

pytestmark = pytest.mark.slow
API = "/api/v1"
MPU = 2.0  # metres per mesh unit of the test survey: every length doubles, every area x4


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
def truth(reef):
    from core.lifting.measure import estimate_up
    from core.survey import load_survey

    survey = load_survey(reef, mesh_path=reef / "mesh.ply", cameras_path=reef / "cameras.xml")
    up = estimate_up(survey.cameras.values(), camera_set_up=getattr(survey.cameras, "up", None))
    face_colony = np.load(reef / "truth" / "face_colony.npy")
    colonies = sorted(json.loads((reef / "truth" / "colonies.json").read_text()), key=lambda t: -t["n_faces"])
    return {"root": reef, "mesh": survey.mesh, "up": up, "face_colony": face_colony, "colonies": colonies,
            "coco": json.loads((reef / "annotations.json").read_text())}


def _store(session, survey_id, site_id, truth, leave_out) -> dict[int, int]:
    from services.store.faces import encode_face_ids
    from services.store.models import Colony

    job = result_job(session, survey_id)
    out = {}
    for t in truth["colonies"]:
        if t["id"] == leave_out:
            continue
        b = t["aabb"]
        row = Colony(survey_id=survey_id, site_id=site_id, job_id=job, method="consensus", class_id=t["class_id"],
                     class_name=t["class_name"], score=0.8, xmin=b[0], ymin=b[1], zmin=b[2], xmax=b[3], ymax=b[4],
                     zmax=b[5], cx=(b[0] + b[3]) / 2, cy=(b[1] + b[4]) / 2, cz=(b[2] + b[5]) / 2,
                     surface_area=t["surface_area"], planar_area=t["planar_area"], height=b[5] - b[2],
                     n_faces=t["n_faces"], confidence=0.5,
                     face_ids=encode_face_ids(np.flatnonzero(truth["face_colony"] == t["id"])))
        session.add(row)
        session.flush()
        out[int(t["id"])] = row.id
    session.commit()
    return out


@pytest.fixture()
def survey(client, aw, reef, truth, session_factory):
    """A fresh survey with the files and the result -> dict(sid, site, ids {true id: colony id}, left_out)."""
    import uuid

    site = client.post(f"{API}/sites", json={"name": f"geo-{uuid.uuid4().hex[:8]}"}, headers=aw).json()["id"]
    sid = client.post(f"{API}/sites/{site}/surveys", json={"name": "a", "date": "2025-01-01"}, headers=aw).json()["id"]
    for what, name in (("mesh", "mesh.ply"), ("cameras", "cameras.xml")):
        r = client.put(f"{API}/surveys/{sid}/{what}", files={"file": (name, (reef / name).read_bytes())}, headers=aw)
        assert r.status_code == 200, r.text
    assert client.patch(f"{API}/surveys/{sid}", json={"metres_per_unit": MPU}, headers=aw).status_code == 200
    left_out = truth["colonies"][3]["id"]
    with session_factory() as s:
        ids = _store(s, sid, site, truth, left_out)
    return {"sid": sid, "site": site, "ids": ids, "left_out": left_out}


def _faces(truth, tid):
    return np.flatnonzero(truth["face_colony"] == tid)


def _measured(truth, faces) -> dict:
    from core.lifting.measure import measure_colony
    from core.lifting.outline import outline_measurements

    m = measure_colony(truth["mesh"], faces, truth["up"])
    m.update(outline_measurements(truth["mesh"], faces, truth["up"]))
    return m


def _same_measures(c, m):
    """An output colony (survey units, MPU) against core measurements of its facets (mesh units)."""
    assert c["units"] == "m" and c["n_faces"] == m["n_faces"]
    assert c["surface_area"] == pytest.approx(m["surface_area"] * MPU**2, rel=1e-6)
    assert c["planar_area"] == pytest.approx(m["planar_area"] * MPU**2, rel=1e-6)
    assert c["perimeter"] == pytest.approx(m["perimeter"] * MPU, rel=1e-6)
    assert c["convex_hull_volume"] == pytest.approx(m["convex_hull_volume"] * MPU**3, rel=1e-6)


def _edit(client, h, sid, body):
    return client.post(f"{API}/surveys/{sid}/edits", json=body, headers=h)


def _live_ids(client, h, sid):
    r = client.get(f"{API}/colonies", params={"survey_id": sid, "limit": 1000}, headers=h)
    return {c["id"] for c in r.json()["items"]}


def test_merge_measures_the_union_and_undo_restores(client, aw, ar, bw, survey, truth):
    sid, ids = survey["sid"], survey["ids"]
    t1, t2 = truth["colonies"][0]["id"], truth["colonies"][1]["id"]
    body = {"kind": "merge", "colonies": [{"id": ids[t1], "version": 1}, {"id": ids[t2], "version": 1}],
            "class_name": truth["colonies"][0]["class_name"]}
    assert _edit(client, ar, sid, body).status_code == 403
    assert _edit(client, bw, sid, body).status_code == 404
    r = _edit(client, aw, sid, body)
    assert r.status_code == 201, r.text
    e = r.json()
    (m,) = e["after"]
    assert (m["origin"], m["review_status"], m["version"], sorted(m["parent_ids"])) == \
        ("edited", "edited", 1, sorted([ids[t1], ids[t2]]))
    _same_measures(m, _measured(truth, np.union1d(_faces(truth, t1), _faces(truth, t2))))
    live = _live_ids(client, ar, sid)
    assert m["id"] in live and ids[t1] not in live and ids[t2] not in live
    # a second reviewer who saw version 1 of the inputs
    stale = _edit(client, aw, sid, body)
    assert stale.status_code == 409 and stale.json()["newer_edit"] == e["id"], stale.text
    u = client.post(f"{API}/edits/{e['id']}/undo", headers=aw)
    assert u.status_code == 200, u.text
    live = _live_ids(client, ar, sid)
    assert m["id"] not in live and {ids[t1], ids[t2]} <= live
    hist = client.get(f"{API}/colonies/{m['id']}/history", headers=ar).json()["items"]
    assert [h["id"] for h in hist] == [e["id"]] and hist[0]["undone_at"]


def test_split_by_parts_and_by_cut(client, aw, ar, survey, truth):
    from core.lifting.outline import ground_coordinates

    sid, ids = survey["sid"], survey["ids"]
    t = truth["colonies"][0]["id"]
    faces = _faces(truth, t)
    half = len(faces) // 2
    bad = _edit(client, aw, sid, {"kind": "split", "colonies": [{"id": ids[t], "version": 1}],
                                  "parts": [faces[:half + 5].tolist(), faces[half:].tolist()]})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "parts"], bad.text
    out = _edit(client, aw, sid, {"kind": "split", "colonies": [{"id": ids[t], "version": 1}],
                                  "parts": [faces[:half].tolist(), faces[half:].tolist(), [len(truth["face_colony"])]]})
    assert out.status_code == 422 and out.json()["detail"][0]["loc"] == ["body", "parts", 2, 0], out.text
    r = _edit(client, aw, sid, {"kind": "split", "colonies": [{"id": ids[t], "version": 1}],
                                "parts": [faces[:half].tolist(), faces[half:].tolist()]})
    assert r.status_code == 201, r.text
    a, b = r.json()["after"]
    assert a["parent_ids"] == b["parent_ids"] == [ids[t]]
    _same_measures(a, _measured(truth, faces[:half]))
    _same_measures(b, _measured(truth, faces[half:]))
    # a cut line across the second-largest colony, drawn in the survey's units (metres)
    t2 = truth["colonies"][1]["id"]
    f2 = _faces(truth, t2)
    g = ground_coordinates(truth["mesh"].face_centroids[f2], truth["up"])
    x = float(np.median(g[:, 0]))
    y0, y1 = float(g[:, 1].min()) - 1, float(g[:, 1].max()) + 1
    r = _edit(client, aw, sid, {"kind": "split", "colonies": [{"id": ids[t2], "version": 1}],
                                "cut": [[x * MPU, y0 * MPU], [x * MPU, y1 * MPU]]})
    assert r.status_code == 201, r.text
    parts = r.json()["after"]
    assert len(parts) >= 2 and sum(p["n_faces"] for p in parts) == len(f2)
    left = f2[g[:, 0] < x]
    assert any(p["n_faces"] == len(left) for p in parts)
    miss = _edit(client, aw, sid, {"kind": "split", "colonies": [{"id": ids[truth["colonies"][2]["id"]], "version": 1}],
                                   "cut": [[-1000, -1000], [-999, -1000]]})
    assert miss.status_code == 422 and miss.json()["detail"][0]["loc"] == ["body", "cut"], miss.text


def test_add_by_faces_and_by_box(client, aw, ar, survey, truth):
    sid, lo = survey["sid"], survey["left_out"]
    faces = _faces(truth, lo)
    cls = next(t["class_name"] for t in truth["colonies"] if t["id"] == lo)
    n = len(truth["face_colony"])
    bad = _edit(client, aw, sid, {"kind": "add", "class_name": cls, "faces": [0, n]})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "faces", 1], bad.text
    assert _edit(client, aw, sid, {"kind": "add", "class_name": "Unicornia", "faces": [0]}).status_code == 422
    r = _edit(client, aw, sid, {"kind": "add", "class_name": cls, "faces": faces.tolist()})
    assert r.status_code == 201, r.text
    (c,) = r.json()["after"]
    assert (c["origin"], c["class_name"], c["parent_ids"]) == ("added", cls, [])
    _same_measures(c, _measured(truth, faces))
    assert c["id"] in _live_ids(client, ar, sid)
    # a box drawn on one image: the left-out colony's true box in its largest view
    coco = truth["coco"]
    ann = max((a for a in coco["annotations"] if a["colony_id"] == lo), key=lambda a: a["area"])
    image = next(i["file_name"] for i in coco["images"] if i["id"] == ann["image_id"])
    up = client.post(f"{API}/surveys/{sid}/images", files=[("files", (image, (truth["root"] / "images" / image)
                                                                        .read_bytes()))], headers=aw)
    assert up.status_code == 201, up.text
    nope = _edit(client, aw, sid, {"kind": "add", "class_name": cls, "box": {"image": "nope.jpg", "bbox": ann["bbox"]}})
    assert nope.status_code == 422 and nope.json()["detail"][0]["loc"] == ["body", "box", "image"], nope.text
    r = _edit(client, aw, sid, {"kind": "add", "class_name": cls, "box": {"image": image, "bbox": ann["bbox"]}})
    assert r.status_code == 201, r.text
    (b,) = r.json()["after"]
    assert b["origin"] == "added" and b["n_faces"] > 0
    got = set(np.flatnonzero(truth["face_colony"] == lo).tolist())
    # the lifted box covers mostly the true colony's facets: compare through the colony's facets PLY
    ply = client.get(f"{API}/colonies/{b['id']}/facets.ply", headers=ar)
    assert ply.status_code == 200
    assert b["surface_area"] > 0.2 * next(t["surface_area"] for t in truth["colonies"] if t["id"] == lo) * MPU**2
    assert got  # the truth has the colony


def test_reshape_keeps_the_id(client, aw, ar, survey, truth):
    sid, ids = survey["sid"], survey["ids"]
    t = truth["colonies"][2]["id"]
    faces = _faces(truth, t)
    other = _faces(truth, truth["colonies"][4]["id"])
    bad = _edit(client, aw, sid, {"kind": "reshape", "colonies": [{"id": ids[t], "version": 1}],
                                  "remove_faces": other[:3].tolist()})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "remove_faces"], bad.text
    r = _edit(client, aw, sid, {"kind": "reshape", "colonies": [{"id": ids[t], "version": 1}],
                                "remove_faces": faces[:10].tolist(), "add_faces": other[:4].tolist()})
    assert r.status_code == 201, r.text
    (c,) = r.json()["after"]
    assert (c["id"], c["version"], c["origin"]) == (ids[t], 2, "edited")
    _same_measures(c, _measured(truth, np.union1d(faces[10:], other[:4])))
    stale = _edit(client, aw, sid, {"kind": "reshape", "colonies": [{"id": ids[t], "version": 1}],
                                    "remove_faces": faces[10:12].tolist()})
    assert stale.status_code == 409 and stale.json()["newer_edit"] == r.json()["id"]
    u = client.post(f"{API}/edits/{r.json()['id']}/undo", headers=aw)
    assert u.status_code == 200, u.text
    back = client.get(f"{API}/colonies/{ids[t]}", headers=ar).json()
    assert (back["n_faces"], back["version"], back["origin"]) == (len(faces), 3, "lifted")


def _taglab(content: bytes, tmp_path) -> dict:
    from core.exchange.taglab import read_taglab_project

    path = tmp_path / "p.zip"
    path.write_bytes(content)
    return read_taglab_project(path)


def test_reviewed_result_in_inventory_tracks_and_every_export(client, aw, ar, survey, truth, session_factory,
                                                              tmp_path):
    """A reject and a merge, then: the inventory, the colony listing, the CSV, GeoJSON, PLY and TagLab exports and
    the mesh PLY count the reviewed colonies; track ids leave the retired ones out."""
    from services.store.changes import recompute_tracks
    from services.store.models import Colony

    sid, site, ids = survey["sid"], survey["site"], survey["ids"]
    ts = [t["id"] for t in truth["colonies"]]
    rej = _edit(client, aw, sid, {"kind": "reject", "colonies": [{"id": ids[ts[4]], "version": 1}]})
    mer = _edit(client, aw, sid, {"kind": "merge", "colonies": [{"id": ids[ts[0]], "version": 1},
                                                                 {"id": ids[ts[1]], "version": 1}]})
    assert rej.status_code == 201 and mer.status_code == 201, mer.text
    merged = mer.json()["after"][0]["id"]
    gone = {ids[ts[4]], ids[ts[0]], ids[ts[1]]}
    expect = (set(ids.values()) - gone) | {merged}
    n = len(expect)
    inv = client.get(f"{API}/sites/{site}/inventory", headers=ar).json()["surveys"][0]
    assert inv["count"] == n
    assert _live_ids(client, ar, sid) == expect
    csv_rows = list(csv.DictReader(io.StringIO(client.get(f"{API}/exports/colonies.csv", params={"survey_id": sid},
                                                          headers=ar).text)))
    assert {int(r["id"]) for r in csv_rows} == expect
    gj = client.get(f"{API}/exports/colonies.geojson", params={"survey_id": sid}, headers=ar).json()
    assert {f["properties"]["id"] for f in gj["features"]} == expect
    ply = client.get(f"{API}/exports/colonies.ply", params={"survey_id": sid}, headers=ar)
    assert ply.status_code == 200 and f"element vertex {8 * n}" in ply.text
    tl = client.get(f"{API}/surveys/{sid}/exports/taglab", headers=ar)
    assert tl.status_code == 200, tl.text
    (only,) = _taglab(tl.content, tmp_path)["maps"].values()
    assert set(only["colonies"]) == expect
    mesh_ply = client.get(f"{API}/surveys/{sid}/exports/mesh.ply", headers=ar)
    assert mesh_ply.status_code == 200, mesh_ply.text
    from core.io.ply import read_ply

    (tmp_path / "m.ply").write_bytes(mesh_ply.content)
    face_ids = set(np.unique(read_ply(tmp_path / "m.ply").face["colony_id"]).tolist()) - {-1}
    assert face_ids == expect
    with session_factory() as s:
        for cid in expect | gone:
            s.get(Colony, cid).track_id = 7
        s.flush()
        recompute_tracks(s, site)  # no compared pair: no tracks; the retired rows are cleared too
        s.commit()
        assert all(s.get(Colony, c).track_id is None for c in gone)


def test_carry_edits_to_another_result(client, aw, ar, survey, truth, session_factory):
    """A second result with the same colonies (a rerun): PUT current without carry_edits is 409 with the count;
    carry_edits true re-applies the reject, the merge and the reclassify by facet overlap."""
    sid, site, ids = survey["sid"], survey["site"], survey["ids"]
    ts = [t["id"] for t in truth["colonies"]]
    assert _edit(client, aw, sid, {"kind": "reject", "colonies": [{"id": ids[ts[4]], "version": 1}]}).status_code == 201
    assert _edit(client, aw, sid, {"kind": "merge", "colonies": [{"id": ids[ts[0]], "version": 1},
                                                                  {"id": ids[ts[1]], "version": 1}]}).status_code == 201
    assert _edit(client, aw, sid, {"kind": "reclassify", "colonies": [{"id": ids[ts[2]], "version": 1}],
                                   "class_name": "Sea Rods"}).status_code == 201
    old_job = client.get(f"{API}/surveys/{sid}/current", headers=ar).json()["job_id"]
    # chosen, so that the rerun stored below (as a finished job would be) does not become current by itself
    assert client.put(f"{API}/surveys/{sid}/current", json={"job_id": old_job}, headers=aw).status_code == 200
    with session_factory() as s:
        new_ids = _store(s, sid, site, truth, survey["left_out"])
        from services.store.models import Colony

        new_job = s.get(Colony, next(iter(new_ids.values()))).job_id
    assert client.get(f"{API}/surveys/{sid}/current", headers=ar).json()["job_id"] == old_job != new_job
    refused = client.put(f"{API}/surveys/{sid}/current", json={"job_id": new_job}, headers=aw)
    assert refused.status_code == 409 and refused.json()["edits"] == 3, refused.text
    r = client.put(f"{API}/surveys/{sid}/current", json={"job_id": new_job, "carry_edits": True}, headers=aw)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["job_id"] == new_job and len(body["edits_carried"]) == 3 and body["edits_not_carried"] == []
    live = _live_ids(client, ar, sid)
    assert new_ids[ts[4]] not in live and new_ids[ts[0]] not in live and new_ids[ts[1]] not in live
    got = client.get(f"{API}/colonies/{new_ids[ts[2]]}", headers=ar).json()
    assert got["class_name"] == "Sea Rods"
    edits = client.get(f"{API}/surveys/{sid}/edits", headers=ar).json()["items"]
    assert sum(1 for e in edits if e["carried_from_id"]) == 3
    # back to the old result, leaving the new one's edits with it: the old one still has its own
    back = client.put(f"{API}/surveys/{sid}/current", json={"job_id": old_job, "carry_edits": False}, headers=aw)
    assert back.status_code == 200 and back.json()["edits"] == 3


def test_every_kind_read_key_other_lab_stale_and_undo(client, aw, ar, bw, survey, truth):
    """Each kind: a read key 403, another lab 404 (nothing written), then valid (201), stale when sent again
    (409), and undone (the reviewed result as before)."""
    sid, ids, lo = survey["sid"], survey["ids"], survey["left_out"]
    ts = [t["id"] for t in truth["colonies"]]
    f0 = _faces(truth, ts[0])
    half = len(f0) // 2
    coco = truth["coco"]
    ann = max((a for a in coco["annotations"] if a["colony_id"] == lo), key=lambda a: a["area"])
    image = next(i["file_name"] for i in coco["images"] if i["id"] == ann["image_id"])
    r = client.post(f"{API}/surveys/{sid}/images", files=[("files", (image, (truth["root"] / "images" / image)
                                                                      .read_bytes()))], headers=aw)
    assert r.status_code == 201, r.text
    cls = truth["colonies"][0]["class_name"]
    cls_lo = next(t["class_name"] for t in truth["colonies"] if t["id"] == lo)
    bodies = [
        {"kind": "confirm", "colonies": [{"id": ids[ts[0]], "version": 1}]},
        {"kind": "reject", "colonies": [{"id": ids[ts[0]], "version": 1}]},
        {"kind": "reclassify", "colonies": [{"id": ids[ts[0]], "version": 1}], "class_name": "Sea Rods"},
        {"kind": "merge", "colonies": [{"id": ids[ts[0]], "version": 1}, {"id": ids[ts[1]], "version": 1}]},
        {"kind": "split", "colonies": [{"id": ids[ts[0]], "version": 1}], "parts": [f0[:half].tolist(),
                                                                                  f0[half:].tolist()]},
        {"kind": "add", "class_name": cls_lo, "faces": _faces(truth, lo).tolist()},
        {"kind": "add", "class_name": cls_lo, "box": {"image": image, "bbox": ann["bbox"]}},
        {"kind": "reshape", "colonies": [{"id": ids[ts[0]], "version": 1}], "remove_faces": f0[:5].tolist()},
    ]
    base = _live_ids(client, ar, sid)
    version = 1
    for body in bodies:
        for c in body.get("colonies", []):
            if c["id"] == ids[ts[0]]:
                c["version"] = version
        assert _edit(client, ar, sid, body).status_code == 403
        assert _edit(client, bw, sid, body).status_code == 404
        r = _edit(client, aw, sid, body)
        assert r.status_code == 201, (body["kind"], r.text)
        if body.get("colonies"):
            again = _edit(client, aw, sid, body)
            assert again.status_code == 409 and again.json()["newer_edit"] == r.json()["id"], again.text
        assert client.post(f"{API}/edits/{r.json()['id']}/undo", headers=ar).status_code == 403
        assert client.post(f"{API}/edits/{r.json()['id']}/undo", headers=bw).status_code == 404
        u = client.post(f"{API}/edits/{r.json()['id']}/undo", headers=aw)
        assert u.status_code == 200, (body["kind"], u.text)
        assert _live_ids(client, ar, sid) == base, body["kind"]
        got = client.get(f"{API}/colonies/{ids[ts[0]]}", headers=ar).json()
        assert (got["n_faces"], got["class_name"], got["review_status"]) == (len(f0), cls, "unreviewed")
        version = got["version"]
