"""Exports through real HTTP (SQLite and PostgreSQL): the TagLab project of a survey and of a site's two surveys
(read back by core/exchange/taglab.py's reader, written from TagLab's loader), the survey mesh as PLY with per-face
colony and track ids, one colony's facets as PLY and OBJ.

Data: the `tiny` synthetic survey and its `synth evolve` descendant, uploaded (mesh + cameras) through the API;
their true colonies inserted as a pipeline job's colonies (facet ids from the truth), and the true transitions as a
compare job's colony_transitions rows."""
from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from data import H

from test_colonies import result_job

API = "/api/v1"
LINKED_TYPES = {"same", "grow", "shrink", "fission", "fusion"}


@pytest.fixture(scope="module")
def settings(db_url, tmp_path_factory):
    """conftest's settings with an upload limit that takes the tiny survey's 0.8 MB mesh."""
    from services.settings import Settings

    return Settings(database_url=db_url, storage_dir=tmp_path_factory.mktemp("store"),
                    broker_url="redis://127.0.0.1:6379/15", max_upload_bytes=8 * 1024 * 1024,
                    auth_cache_seconds=0, db_pool_size=4)


@pytest.fixture(scope="module")
def reef(tmp_path_factory, synth_cache, tiny_dir):
    """a: the tiny survey, b: a year later (links to the read-only cached surveys)."""
    root = tmp_path_factory.mktemp("reef")
    (root / "a").symlink_to(tiny_dir)
    (root / "b").symlink_to(synth_cache.evolved(tiny_dir, 1.0, 3))
    return root


def _truth(folder):
    return (np.load(folder / "truth" / "face_colony.npy"), json.loads((folder / "truth" / "colonies.json").read_text()))


def _upload(client, h, sid, folder):
    for what, name in (("mesh", "mesh.ply"), ("cameras", "cameras.xml")):
        r = client.put(f"{API}/surveys/{sid}/{what}", files={"file": (name, (folder / name).read_bytes())}, headers=h)
        assert r.status_code == 200, r.text


def _store_colonies(session, survey_id, site_id, folder) -> dict[int, int]:
    """The survey's true colonies as its current result's colonies -> {true id: colonies.id}."""
    from services.store.faces import encode_face_ids
    from services.store.models import Colony

    face_colony, truth = _truth(folder)
    job = result_job(session, survey_id)
    out = {}
    for t in truth:
        b = t["aabb"]
        row = Colony(survey_id=survey_id, site_id=site_id, job_id=job, method="consensus", class_id=t["class_id"],
                     class_name=t["class_name"], score=1.0, xmin=b[0], ymin=b[1], zmin=b[2], xmax=b[3], ymax=b[4],
                     zmax=b[5], cx=(b[0] + b[3]) / 2, cy=(b[1] + b[4]) / 2, cz=(b[2] + b[5]) / 2,
                     surface_area=t["surface_area"], planar_area=t["planar_area"], height=b[5] - b[2],
                     n_faces=t["n_faces"], face_ids=encode_face_ids(np.flatnonzero(face_colony == t["id"])))
        session.add(row)
        session.flush()
        out[int(t["id"])] = row.id
    return out


def metres_per_unit(folder) -> float:
    """The survey's true scale: `synth evolve` misregisters the later survey by a similarity of scale ~1.01."""
    mis = folder / "truth" / "misregistration.json"
    if not mis.exists():
        return 1.0
    return 1.0 / float(np.cbrt(np.linalg.det(np.array(json.loads(mis.read_text())["world_to_survey"])[:3, :3])))


def _new_site(client, h, name, reef, dates=("2025-01-01", "2026-01-01")):
    site = client.post(f"{API}/sites", json={"name": name}, headers=h).json()["id"]
    sids = []
    for label, date in zip("ab", dates):
        r = client.post(f"{API}/sites/{site}/surveys", json={"name": f"plot {label}", "date": date}, headers=h)
        assert r.status_code == 201, r.text
        sids.append(r.json()["id"])
        _upload(client, h, sids[-1], reef / label)
        r = client.patch(f"{API}/surveys/{sids[-1]}", json={"metres_per_unit": metres_per_unit(reef / label)},
                         headers=h)
        assert r.status_code == 200, r.text
    return site, sids


@pytest.fixture(scope="module")
def stored(client, keys, session_factory, reef):
    """Site 1: surveys a (2025) and b (2026) with results and a compare job's transitions; site 2: the same two
    surveys' files and results, never compared. Survey a also has one box-only colony."""
    from services.store.models import Colony, ColonyTransition, Job

    aw = H(keys["a_write"])
    site, (sa, sb) = _new_site(client, aw, "exports-compared", reef)
    site2, (sa2, sb2) = _new_site(client, aw, "exports-uncompared", reef)
    trans = json.loads((reef / "b" / "truth" / "transitions.json").read_text())["transitions"]
    with session_factory() as s:
        ids_a, ids_b = _store_colonies(s, sa, site, reef / "a"), _store_colonies(s, sb, site, reef / "b")
        _store_colonies(s, sa2, site2, reef / "a"), _store_colonies(s, sb2, site2, reef / "b")
        box = Colony(survey_id=sa, site_id=site, job_id=s.get(Colony, ids_a[0]).job_id, method="base", class_id=2,
                     class_name="Orbicella", score=0.1, xmin=0, ymin=0, zmin=0, xmax=0.1, ymax=0.1, zmax=0.1, cx=0.05,
                     cy=0.05, cz=0.05, surface_area=0.0, planar_area=0.0, height=0.1)
        s.add(box)
        tracked = sorted(ids_a.values())[:3]
        for k, cid in enumerate(tracked):
            s.get(Colony, cid).track_id = 500 + k
        # "compare" (the job kind that writes transitions; not a colony-producing kind, so b's result stays put)
        jobs = {side: s.get(Colony, next(iter(ids.values()))).job_id for side, ids in (("a", ids_a), ("b", ids_b))}
        compare = Job(survey_id=sb, kind="compare", state="succeeded", progress=1.0, log="",
                      params={"from_survey": sa, "from_job": jobs["a"], "to_job": jobs["b"]})
        s.add(compare)
        s.flush()
        rows = [{"type": t["type"], "a": [ids_a[i] for i in t["a"]], "b": [ids_b[j] for j in t["b"]]} for t in trans]
        s.add_all([ColonyTransition(job_id=compare.id, site_id=site, survey_a_id=sa, survey_b_id=sb, type=t["type"],
                                    class_name="any", colonies_a=t["a"], colonies_b=t["b"]) for t in rows])
        s.commit()
        box_id = box.id
    return {"site": site, "sa": sa, "sb": sb, "site2": site2, "ids_a": ids_a, "ids_b": ids_b, "box": box_id,
            "tracked": tracked, "transitions": rows, "compare_job": compare.id}


def _read_zip(content: bytes, tmp_path):
    from core.exchange.taglab import read_taglab_project

    path = tmp_path / "p.zip"
    path.write_bytes(content)
    return read_taglab_project(path), zipfile.ZipFile(io.BytesIO(content)).read("README.txt").decode()


def _expected_regions(folder, ids: dict[int, int], mm_per_px: float, world=None):
    """{colonies.id: (class name, area of its outline parts of a pixel or more, in map pixels, their summed
    perimeter in pixels, their count)} and the number of parts under a pixel, from the survey's mesh and true
    facets (the outline of core/lifting/outline.py), seen from above in the first survey's frame (`world`: that
    survey's folder) with its true misregistration undone."""
    from core.change.registration import transform_mesh
    from core.lifting.measure import estimate_up
    from core.lifting.outline import colony_outline
    from core.survey import load_survey

    s, ref = load_survey(folder), load_survey(world or folder)
    mesh = s.mesh
    mis = folder / "truth" / "misregistration.json"
    if world is not None and mis.exists():
        mesh = transform_mesh(mesh, np.linalg.inv(np.array(json.loads(mis.read_text())["world_to_survey"])))
    up = estimate_up(ref.cameras.values(), camera_set_up=getattr(ref.cameras, "up", None))
    face_colony, truth = _truth(folder)
    out, small = {}, 0
    px = mm_per_px / 1000.0 / (1.0 if world is not None else metres_per_unit(folder))  # mesh units per pixel
    for t in truth:
        poly = colony_outline(mesh, np.flatnonzero(face_colony == t["id"]), up)
        parts = [p for p in getattr(poly, "geoms", []) if p.area / px ** 2 >= 1.0]
        small += len(getattr(poly, "geoms", [])) - len(parts)
        if parts:
            out[ids[t["id"]]] = (t["class_name"], sum(p.area for p in parts) / px ** 2,
                                 sum(p.length for p in parts) / px, len(parts))
    return out, small


def _check_regions(got_map, expected) -> bool:
    """Each colony's parts are its regions, regrouped by the reader; their summed area is the outline's.
    True when some colony has several parts (the callers check that the surveys they test have one)."""
    expected = expected[0]
    assert set(got_map["colonies"]) == set(expected)
    assert sum(len(c["regions"]) for c in got_map["colonies"].values()) == len(got_map["regions"])
    for cid, (cls, area_px, perim_px, n_parts) in expected.items():
        c = got_map["colonies"][cid]
        assert c["class"] == cls and len(c["regions"]) == n_parts and c["regions"][0] == cid, (cid, c)
        assert all(got_map["regions"][r]["class"] == cls for r in c["regions"])
        # TagLab's area is its pixel mask of the contour rounded to pixel centres: each boundary pixel is in or
        # out, so the mask differs from the polygon's area by at most about half a pixel per pixel of boundary
        # (plus a few pixels at each part's corners); the outline moves by the misregistration in map2, not its area.
        assert abs(c["area_px"] - area_px) <= 0.6 * perim_px + 4 * n_parts, (cid, c["area_px"], area_px, perim_px)
    return any(n > 1 for *_, n in expected.values())


def _same_colony_offsets_px(stored, maps) -> list[float]:
    """Distances (map pixels) between the region centroids of each colony pair the truth calls "same"."""
    cols_a, cols_b = maps["map1"]["colonies"], maps["map2"]["colonies"]
    same = [t for t in stored["transitions"] if t["type"] == "same" and t["a"][0] in cols_a and t["b"][0] in cols_b]
    assert same
    return [float(np.linalg.norm(np.subtract(maps["map1"]["regions"][t["a"][0]]["centroid"],
                                             maps["map2"]["regions"][t["b"][0]]["centroid"]))) for t in same]


def _site_project(client, keys, site: int, mm_per_px: float, tmp_path):
    """GET the site's TagLab project (no images): (response, project read back, README.txt)."""
    r = client.get(f"{API}/sites/{site}/exports/taglab", params={"mm_per_px": mm_per_px, "images": False},
                   headers=H(keys["a_read"]))
    assert r.status_code == 200, r.text
    got, readme = _read_zip(r.content, tmp_path)
    return r, got, readme


def test_site_taglab_project_round_trips_with_correspondences(client, keys, stored, reef, tmp_path):
    r, got, readme = _site_project(client, keys, stored["site"], 10, tmp_path)
    assert r.headers["content-type"] == "application/zip" and r.headers["x-reeflift-uncompared-pairs"] == "0"
    maps = got["maps"]
    assert list(maps) == ["map1", "map2"]
    assert [maps[m]["date"] for m in maps] == ["2025-01-01", "2026-01-01"]
    assert maps["map1"]["mm_per_px"] == pytest.approx(10.0) and maps["map1"]["name"] == "plot a"
    parted = [_check_regions(maps["map1"], _expected_regions(reef / "a", stored["ids_a"], 10.0)),
              _check_regions(maps["map2"], _expected_regions(reef / "b", stored["ids_b"], 10.0, world=reef / "a"))]
    assert any(parted)  # `tiny` has colonies in several parts: they are what is tested
    assert stored["box"] not in maps["map1"]["colonies"]
    assert "box-only colonies (no facets, so no outline) not drawn: 1" in readme
    labels = got["project"]["labels"]
    assert {r["class"] for m in maps.values() for r in m["regions"].values()} <= set(labels)
    # every stored transition whose colonies all have regions is in TagLab's table: a row per colony pair once
    # regrouped, and blob to blob a row per pair of their parts (k x m)
    rows = got["correspondences"]["map1-map2"]
    cols_a, cols_b = maps["map1"]["colonies"], maps["map2"]["colonies"]
    parts_a, parts_b = ({**{c: v["regions"] for c, v in cols.items()}, -1: [-1]} for cols in (cols_a, cols_b))
    want_colonies, want_blobs = set(), []
    for t in stored["transitions"]:
        if not (set(t["a"]) <= set(cols_a) and set(t["b"]) <= set(cols_b)):
            continue
        flag = "fuse" if len(t["a"]) > 1 else "split" if len(t["b"]) > 1 else "none"
        pairs = [(i, j) for i in (t["a"] or [-1]) for j in (t["b"] or [-1])]
        want_colonies |= {(i, j, flag) for i, j in pairs}
        want_blobs += [(p, q, flag) for i, j in pairs for p in parts_a[i] for q in parts_b[j]]
    assert sorted((row[1], row[2], row[7]) for row in rows) == sorted(want_blobs)
    colony_rows = got["colony_correspondences"]["map1-map2"]
    assert {(row[0], row[1], row[6]) for row in colony_rows} == want_colonies
    fragmented = [row for row in colony_rows if -1 not in row[:2] and row[6] == "none"
                  and (len(cols_a[row[0]]["regions"]) > 1 or len(cols_b[row[1]]["regions"]) > 1)]
    assert fragmented  # a fragmented colony matched 1:1: its part rows say "n/s", the colony row grow/shrink/same
    extra_parts = [r for r in rows if -1 not in r[1:3] and (r[1] not in cols_a or r[2] not in cols_b)]
    assert extra_parts and all(r[6] == "n/s" for r in extra_parts)  # ids of parts after the largest are no colony's
    assert {row[5] for row in colony_rows if row[6] == "none" and -1 not in row[:2]} <= {"grow", "shrink", "same"}
    assert {"born", "dead"} <= {row[6] for row in rows} and {"split", "fuse"} & {row[7] for row in rows}
    assert f"correspondences of compare job {stored['compare_job']}" in readme
    assert "registered onto map1 by ICP on the meshes (from " in readme  # started from the linked colonies
    # a colony the truth calls "same" lands on the same pixels in both maps after that registration (1 px = 1 cm)
    err = _same_colony_offsets_px(stored, maps)
    assert np.median(err) < 2.0, err


def test_site_taglab_draws_with_the_compare_jobs_own_registration(client, keys, stored, reef, tmp_path,
                                                                  session_factory):
    from services.store.models import EvaluationReport

    # the registration the compare job found its correspondences with; here the true one (exact: `tiny` has no
    # plot scale error, so survey b's misregistration is its whole map from a's frame)
    world_to_b = np.array(json.loads((reef / "b" / "truth" / "misregistration.json").read_text())["world_to_survey"])
    true_b_to_a = np.linalg.inv(world_to_b)
    with session_factory() as s:
        s.add(EvaluationReport(job_id=stored["compare_job"], survey_id=stored["sb"], method="compare",
                               report={"registration": {"transform": true_b_to_a.tolist(), "residual_rms": 0.0005}}))
        s.commit()
    try:
        _, got, readme = _site_project(client, keys, stored["site"], 10, tmp_path)
    finally:
        with session_factory() as s:
            s.query(EvaluationReport).filter_by(job_id=stored["compare_job"]).delete()
            s.commit()
    assert f"map2 drawn on map1 with compare job {stored['compare_job']}'s registration" in readme
    assert "by ICP" not in readme
    err = _same_colony_offsets_px(stored, got["maps"])
    assert np.median(err) < 1.0, err


def test_site_taglab_takes_the_latest_compare_of_the_pair(client, keys, stored, tmp_path, session_factory):
    # a later succeeded compare of other results (no transition rows) wins over the earlier one: no table
    from services.store.models import Job

    with session_factory() as s:
        later = Job(survey_id=stored["sb"], kind="compare", state="succeeded", progress=1.0, log="",
                    params={"from_survey": stored["sa"], "from_job": -1, "to_job": -2})
        s.add(later)
        s.commit()
        later_id = later.id
    try:
        r, got, readme = _site_project(client, keys, stored["site"], 20, tmp_path)
    finally:
        with session_factory() as s:
            s.query(Job).filter_by(id=later_id).delete()
            s.commit()
    assert not any(got["correspondences"].values()) and r.headers["x-reeflift-correspondences"] == "0"
    assert f"compare job {later_id} compared results -1 and -2, not the current" in readme


def test_site_never_compared_has_no_correspondences_and_says_so(client, keys, stored, reef, tmp_path):
    r, got, readme = _site_project(client, keys, stored["site2"], 20, tmp_path)
    assert r.headers["x-reeflift-uncompared-pairs"] == "1" and r.headers["x-reeflift-correspondences"] == "0"
    assert len(got["maps"]) == 2 and all(m["regions"] for m in got["maps"].values())
    assert not any(got["correspondences"].values())
    assert "not compared" in readme and "(from the surveys' scale ratio)" in readme
    # at 20 mm/px some outline parts are under a pixel: left out, and README.txt counts them
    small = _expected_regions(reef / "a", stored["ids_a"], 20.0)[1] + \
        _expected_regions(reef / "b", stored["ids_b"], 20.0, world=reef / "a")[1]
    assert small > 0 and f"outline parts under 1 px (a pixel: 20 x 20 mm) left out: {small}\n" in readme, readme
    # an archived survey leaves the site's project, as it leaves the site's chain
    aw = H(keys["a_write"])
    sb2 = max(client.get(f"{API}/sites/{stored['site2']}/surveys", headers=aw).json()["items"], key=lambda x: x["date"])
    assert client.patch(f"{API}/surveys/{sb2['id']}", json={"archived": True}, headers=aw).status_code == 200
    try:
        r, got, readme = _site_project(client, keys, stored["site2"], 20, tmp_path)
        assert r.headers["x-reeflift-maps"] == "1" and len(got["maps"]) == 1 and f"survey {sb2['id']}" not in readme
    finally:
        assert client.patch(f"{API}/surveys/{sb2['id']}", json={"archived": False}, headers=aw).status_code == 200


def test_survey_taglab_is_one_map_of_its_current_result(client, keys, stored, reef, tmp_path):
    r = client.get(f"{API}/surveys/{stored['sb']}/exports/taglab", params={"mm_per_px": 10},
                   headers=H(keys["a_read"]))
    assert r.status_code == 200, r.text
    got, _ = _read_zip(r.content, tmp_path)
    (only,) = got["maps"].values()
    _check_regions(only, _expected_regions(reef / "b", stored["ids_b"], 10.0))
    assert only["image"].std() > 5  # label colours shaded (no images uploaded), not blank


def test_taglab_refusals(client, keys, stored, new_survey, session_factory):
    ar = H(keys["a_read"])
    site, sid = new_survey()
    r = client.get(f"{API}/surveys/{sid}/exports/taglab", headers=ar)
    assert r.status_code == 404 and "no result" in r.json()["detail"]
    assert client.get(f"{API}/sites/{site}/exports/taglab", headers=ar).status_code == 404
    with session_factory() as s:
        result_job(s, sid)
        s.commit()
    r = client.get(f"{API}/surveys/{sid}/exports/taglab", headers=ar)
    assert r.status_code == 409 and "metres_per_unit" in r.json()["detail"], r.text
    r = client.get(f"{API}/surveys/{stored['sa']}/exports/taglab", params={"mm_per_px": 0.01}, headers=ar)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "mm_per_px"], r.text
    for tiny in (1e-200, 1e-320):  # pixel counts past int64, and a pixel size that underflows: 422, not 500
        r = client.get(f"{API}/surveys/{stored['sa']}/exports/taglab", params={"mm_per_px": tiny}, headers=ar)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "mm_per_px"], r.text
    assert client.get(f"{API}/surveys/{stored['sa']}/exports/taglab", headers=H(keys["b_read"])).status_code == 404


def test_mesh_ply_has_colony_and_track_ids(client, keys, stored, reef, tmp_path):
    from core.io.ply import read_ply

    r = client.get(f"{API}/surveys/{stored['sa']}/exports/mesh.ply", headers=H(keys["a_read"]))
    assert r.status_code == 200, r.text
    assert r.headers["x-reeflift-box-only"] == "1"
    (tmp_path / "m.ply").write_bytes(r.content)
    assert b"format binary_little_endian" in r.content[:100] and b"1 unit = 1 m" in r.content[:1000]
    ply = read_ply(tmp_path / "m.ply")
    face_colony, _ = _truth(reef / "a")
    ids = stored["ids_a"]
    expect = np.array([ids[int(t)] if t >= 0 else -1 for t in face_colony])
    assert np.array_equal(ply.face["colony_id"], expect)
    track_of = {cid: 500 + k for k, cid in enumerate(stored["tracked"])}
    assert np.array_equal(ply.face["track_id"], np.array([track_of.get(int(c), -1) for c in expect]))
    assert len(ply.face["label"]) == len(face_colony)


@pytest.mark.parametrize("fmt", ["ply", "obj"])
def test_one_colonys_facets(client, keys, stored, reef, tmp_path, fmt):
    from core.io.mesh import load_mesh

    face_colony, truth = _truth(reef / "a")
    t = max(truth, key=lambda c: c["n_faces"])
    cid = stored["ids_a"][t["id"]]
    r = client.get(f"{API}/colonies/{cid}/facets.{fmt}", headers=H(keys["a_read"]))
    assert r.status_code == 200, r.text
    assert r.headers["x-reeflift-metres-per-unit"] == "1"  # survey a: the world frame, metres
    assert b"1 unit = 1 m" in r.content[:1000]
    (tmp_path / f"c.{fmt}").write_bytes(r.content)
    got = load_mesh(tmp_path / f"c.{fmt}")
    whole = load_mesh(reef / "a" / "mesh.ply")
    mine = np.flatnonzero(face_colony == t["id"])
    assert got.n_faces == len(mine) and got.n_vertices == len(np.unique(whole.faces[mine]))
    # the same triangles, vertex for vertex, in the survey's frame
    np.testing.assert_allclose(got.triangles, whole.triangles[mine], rtol=0, atol=1e-12)


def test_facets_refusals(client, keys, stored):
    r = client.get(f"{API}/colonies/{stored['box']}/facets.ply", headers=H(keys["a_read"]))
    assert r.status_code == 409 and "box-only" in r.json()["detail"], r.text
    cid = stored["ids_a"][0]
    assert client.get(f"{API}/colonies/{cid}/facets.obj", headers=H(keys["b_read"])).status_code == 404
    assert client.get(f"{API}/surveys/{stored['sa']}/exports/mesh.ply", headers=H(keys["b_read"])).status_code == 404


def test_view_mesh_reads_the_stored_mesh_as_the_exports_do(client, keys, stored):
    import struct

    r = client.get(f"{API}/surveys/{stored['sa']}/view/mesh", headers=H(keys["a_read"]))
    assert r.status_code == 200, r.text
    magic, n_v, n_f = r.content[:8], *struct.unpack("<II", r.content[8:16])
    assert magic == b"RLVM0002" and n_v > 0 and 0 < n_f <= 25704


def test_a_mesh_uploaded_after_the_job_is_409_not_wrong_facets(client, keys, new_survey, session_factory):
    import data
    from services.store.faces import encode_face_ids
    from services.store.models import Colony

    aw, ar = H(keys["a_write"]), H(keys["a_read"])
    site, sid = new_survey()
    with session_factory() as s:
        job = result_job(s, sid)
        row = Colony(survey_id=sid, site_id=site, job_id=job, method="consensus", class_id=1,
                     class_name="Acropora palmata", score=0.9, xmin=0, ymin=0, zmin=0, xmax=1, ymax=1, zmax=0, cx=0.5,
                     cy=0.5, cz=0, face_ids=encode_face_ids([5, 6]))
        s.add(row)
        s.commit()
        cid = row.id
    r = client.put(f"{API}/surveys/{sid}/mesh", files={"file": ("m.ply", data.PLY_LABELLED)}, headers=aw)
    assert r.status_code == 200, r.text
    for url in (f"{API}/colonies/{cid}/facets.obj", f"{API}/surveys/{sid}/exports/mesh.ply"):
        r = client.get(url, headers=ar)
        assert r.status_code == 409 and "rerun the pipeline job" in r.json()["detail"], (url, r.text)
