"""Compare jobs at submission (422 naming the survey and why), GET /sites/{id}/changes (404 until a compare
job of the pair succeeded, then its transitions in the earlier survey's units) and the inventory's steps.
Jobs, colonies and transitions are rows inserted through the ORM, as a worker would write them."""
from __future__ import annotations

import numpy as np
import pytest

import data

API = "/api/v1"


def _upload_mesh_cameras(client, aw, sid):
    for what, files in (("mesh", {"file": ("reef.ply", data.PLY_LABELLED)}),
                        ("cameras", {"file": ("cameras.xml", data.metashape_xml())})):
        r = client.put(f"{API}/surveys/{sid}/{what}", files=files, headers=aw)
        assert r.status_code == 200, r.text


def _result(session_factory, site, sid, *, face_ids=(0, 1), n_faces=2, method="consensus", n=2) -> tuple[int, list]:
    """A succeeded pipeline job of survey `sid` with `n` colonies; face_ids None: box-only. (job id, colony ids)"""
    from services.store.faces import encode_face_ids
    from services.store.models import Colony, Job

    with session_factory() as s:
        job = Job(survey_id=sid, kind="pipeline", params={"method": method}, state="succeeded", progress=1.0, log="")
        s.add(job)
        s.flush()
        cols = [Colony(survey_id=sid, site_id=site, job_id=job.id, method=method, class_id=2, class_name="Orbicella",
                       score=0.9, xmin=0, ymin=0, zmin=0, xmax=1, ymax=1, zmax=0.1, cx=0.5, cy=0.5, cz=0.05,
                       surface_area=0.5, planar_area=0.5, height=0.1, n_faces=n_faces,
                       face_ids=encode_face_ids(np.array(face_ids)) if face_ids is not None else None)
                for _ in range(n)]
        s.add_all(cols)
        s.commit()
        return job.id, [c.id for c in cols]


@pytest.fixture()
def pair(client, aw, new_survey, session_factory):
    """A site with two surveys (2024, 2025), mesh and cameras uploaded, no results yet."""
    site, s0 = new_survey(date="2024-05-01")
    s1 = client.post(f"{API}/sites/{site}/surveys", json={"name": "later", "date": "2025-05-01"}, headers=aw).json()["id"]
    for sid in (s0, s1):
        _upload_mesh_cameras(client, aw, sid)
    return site, s0, s1


def _compare(client, aw, to, **params):
    return client.post(f"{API}/surveys/{to}/jobs", json={"kind": "compare", "params": params}, headers=aw)


def _msg(r) -> str:
    return " ".join(d["msg"] for d in r.json()["detail"])


def test_compare_refused_naming_the_survey_and_why(client, aw, bw, pair, new_survey, session_factory, dispatched):
    site, s0, s1 = pair
    r = _compare(client, aw, s1, from_survey=s0)
    assert r.status_code == 422 and f"survey {s0} has no result yet" in _msg(r), r.text
    box_job, _ = _result(session_factory, site, s0, face_ids=None, n_faces=None, method="base")
    r = _compare(client, aw, s1, from_survey=s0)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "from_job"
    assert f"survey {s0}'s current result (job {box_job}) has box-only colonies (method base)" in _msg(r)
    old_job, _ = _result(session_factory, site, s0, face_ids=None, n_faces=40)  # facets counted, not kept
    r = _compare(client, aw, s1, from_survey=s0)
    assert r.status_code == 422 and f"(job {old_job}) has colonies stored before facets were kept: rerun" in _msg(r)
    good, _ = _result(session_factory, site, s0)
    r = _compare(client, aw, s1, from_survey=s0)
    assert r.status_code == 422 and f"survey {s1} has no result yet" in _msg(r)
    later, _ = _result(session_factory, site, s1)
    # the earlier survey must be named from the later one, of the same site and lab
    r = _compare(client, aw, s0, from_survey=s1)
    assert r.status_code == 422 and "not earlier" in _msg(r)
    r = _compare(client, aw, s1, from_survey=s1)
    assert r.status_code == 422 and "itself" in _msg(r)
    other_site, other = new_survey(date="2020-01-01")
    r = _compare(client, aw, s1, from_survey=other)
    assert r.status_code == 422 and f"site {other_site}" in _msg(r)
    _, foreign = new_survey(headers=bw, date="2020-01-01")
    r = _compare(client, aw, s1, from_survey=foreign)
    assert r.status_code == 422 and f"no survey {foreign}" in _msg(r)
    r = _compare(client, aw, s1, from_survey=s0, from_job=later)
    assert r.status_code == 422 and f"job {later} is not a succeeded pipeline" in _msg(r)
    r = _compare(client, aw, s1, from_survey=s0, threshold=1.0)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "threshold"
    assert dispatched == []
    # then it is queued with the results it will compare
    r = _compare(client, aw, s1, from_survey=s0, method="area")
    assert r.status_code == 202, r.text
    assert r.json()["params"] == {"from_survey": s0, "from_job": good, "to_job": later, "method": "area",
                                  "threshold": 1.05, "tol": 0.03, "registration": "auto"}
    assert dispatched == [r.json()["id"]]


def _succeeded_compare(session_factory, site, s0, s1, ja, jb, transitions, residual=0.002):
    from services.store.models import ColonyTransition, EvaluationReport, Job

    with session_factory() as s:
        job = Job(survey_id=s1, kind="compare", state="succeeded", progress=1.0, log="",
                  params={"from_survey": s0, "from_job": ja, "to_job": jb, "method": "surface"})
        s.add(job)
        s.flush()
        for ty, a, b, area_a, area_b in transitions:
            s.add(ColonyTransition(job_id=job.id, site_id=site, survey_a_id=s0, survey_b_id=s1, type=ty,
                                   class_name="Orbicella", colonies_a=a, colonies_b=b, area_a=area_a, area_b=area_b,
                                   detail={"areas_a": [area_a] if a else [], "areas_b": [area_b] if b else []}))
        counts = {}
        for t in transitions:
            counts[t[0]] = counts.get(t[0], 0) + 1
        s.add(EvaluationReport(job_id=job.id, survey_id=s1, method="compare", counts=counts,
                               report={"counts": counts, "registration": {"residual_rms": residual, "scale": 1.0}}))
        s.commit()
        return job.id


def test_changes_404_until_compared_then_in_the_earlier_surveys_units(client, aw, ar, pair, session_factory):
    site, s0, s1 = pair
    r = client.get(f"{API}/sites/{site}/changes", params={"from": s0, "to": s1}, headers=ar)
    assert r.status_code == 404 and f"POST /surveys/{s1}/jobs" in r.json()["detail"] and "compare" in r.json()["detail"]
    ja, (a0, a1) = _result(session_factory, site, s0)
    jb, (b0, b1) = _result(session_factory, site, s1)
    inv = client.get(f"{API}/sites/{site}/inventory", headers=ar).json()
    assert inv["changes"][0]["compared"] is False and inv["changes"][0]["births"] is None
    assert "not compared" in " ".join(inv["changes"][0]["notes"])
    job = _succeeded_compare(session_factory, site, s0, s1, ja, jb,
                             [("grow", [a0], [b0], 0.5, 0.6), ("dead", [a1], [], 0.5, 0.0), ("born", [], [b1], 0.0, 0.5)])
    r = client.get(f"{API}/sites/{site}/changes", params={"from": s0, "to": s1}, headers=ar)
    assert r.status_code == 200, r.text
    ch = r.json()
    assert ch["job_id"] == job and ch["current"] is True and ch["units"] == "model"
    assert "scale is unknown" in ch["warnings"][0]
    assert [(t["type"], t["colonies_a"], t["colonies_b"]) for t in ch["transitions"]] == [
        ("grow", [a0], [b0]), ("dead", [a1], []), ("born", [], [b1])]
    assert ch["transitions"][0]["area_change"] == pytest.approx(0.1)
    # the earlier survey's scale converts areas (s^2) and the residual (s)
    assert client.patch(f"{API}/surveys/{s0}", json={"metres_per_unit": 0.5}, headers=aw).status_code == 200
    ch = client.get(f"{API}/sites/{site}/changes", params={"from": s0, "to": s1}, headers=ar).json()
    assert ch["units"] == "m" and ch["warnings"] == []
    assert ch["transitions"][0]["area_b"] == pytest.approx(0.6 * 0.25)
    assert ch["transitions"][0]["detail"]["areas_b"] == [pytest.approx(0.15)]
    assert ch["registration"]["residual_rms"] == pytest.approx(0.001)
    inv = client.get(f"{API}/sites/{site}/inventory", headers=ar).json()
    step = inv["changes"][0]
    assert (step["compared"], step["births"], step["deaths"], step["compare_job_id"]) == (True, 1, 1, job)
    assert step["transitions"] == {"grow": 1, "dead": 1, "born": 1}
    assert step["units"] is None and step["surface_area_change"] is None  # one survey in m, the other in model
    # a survey of another site is 422
    other_site = client.post(f"{API}/sites", json={"name": f"elsewhere-{site}"}, headers=aw).json()["id"]
    other = client.post(f"{API}/sites/{other_site}/surveys", json={"name": "x", "date": "2025-01-01"},
                        headers=aw).json()["id"]
    r = client.get(f"{API}/sites/{site}/changes", params={"from": s0, "to": other}, headers=ar)
    assert r.status_code == 422 and f"survey {other} is not a survey of site {site}" in r.text


def _tracks(client, ar, job) -> dict[int, int | None]:
    """colony id -> track id of one job's colonies, through the API."""
    r = client.get(f"{API}/colonies", params={"job_id": job, "include_archived": True, "limit": 1000}, headers=ar)
    assert r.status_code == 200, r.text
    return {c["id"]: c["track_id"] for c in r.json()["items"]}


def _finish_pipeline(session_factory, site, sid) -> int:
    """A pipeline job of survey `sid` finished by the worker's own result transaction (finish_job): a new result,
    which becomes the survey's current one. Returns its id."""
    from core.lifting.colony import Colony
    from services.store.models import Job
    from services.worker.results import finish_job

    with session_factory() as s:
        job = Job(survey_id=sid, kind="pipeline", params={"method": "consensus"}, state="running",
                  worker_id="token-1", log="")
        s.add(job)
        s.commit()
        col = Colony(id=0, class_id=2, class_name="Orbicella", score=0.8, box=np.array([0, 0, 0, 1, 1, 0.1]),
                     face_ids=np.array([0, 1]), detection_indices=np.array([0]), image_ids=np.array([0]),
                     measurements={"surface_area": 0.5, "planar_area": 0.4, "height": 0.1})
        finish_job(s, job.id, "token-1", survey_id=sid, site_id=site, colonies=[col], method="consensus")
        return job.id


def _tracked_pair(session_factory, pair) -> tuple[int, int, dict[int, int]]:
    """Both surveys' results and a succeeded compare of them (a0 grew into b0, a1 died, b1 was born), with the
    track ids its result transaction sets. Returns (job a, job b, {colony id: track id})."""
    from services.store.changes import recompute_tracks

    site, s0, s1 = pair
    ja, (a0, a1) = _result(session_factory, site, s0)
    jb, (b0, b1) = _result(session_factory, site, s1)
    _succeeded_compare(session_factory, site, s0, s1, ja, jb,
                       [("grow", [a0], [b0], 0.5, 0.6), ("dead", [a1], [], 0.5, 0.0), ("born", [], [b1], 0.0, 0.5)])
    with session_factory() as s:  # what the compare job's result transaction does (finish_compare)
        recompute_tracks(s, site)
        s.commit()
    return ja, jb, {a0: 0, a1: 1, b0: 0, b1: 2}  # numbered in order of first appearance


def test_track_ids_follow_the_current_results(client, aw, ar, pair, session_factory):
    """Track ids hold only while the pair's compare job compared both surveys' current results: a new result,
    choosing another current result, archiving or re-dating a survey clears them (in the same transaction),
    and choosing back, un-archiving or dating back brings them back."""
    site, s0, s1 = pair
    ja, jb, linked = _tracked_pair(session_factory, pair)

    def assert_tracks(expected_linked: bool):
        got = {**_tracks(client, ar, ja), **_tracks(client, ar, jb)}
        assert got == (linked if expected_linked else dict.fromkeys(linked)), got

    assert_tracks(True)
    newer = _finish_pipeline(session_factory, site, s1)  # s1's current result is no longer the compared one
    assert_tracks(False)
    assert list(_tracks(client, ar, newer).values()) == [None]
    r = client.put(f"{API}/surveys/{s1}/current", json={"job_id": jb}, headers=aw)
    assert r.status_code == 200, r.text
    assert_tracks(True)
    assert client.put(f"{API}/surveys/{s1}/current", json={"job_id": newer}, headers=aw).status_code == 200
    assert_tracks(False)
    assert client.put(f"{API}/surveys/{s1}/current", json={"job_id": jb}, headers=aw).status_code == 200
    assert_tracks(True)
    r = client.delete(f"{API}/surveys/{s0}", headers=aw)  # it has succeeded jobs: archived
    assert r.status_code == 200 and r.json()["archived"] is True
    assert_tracks(False)
    assert client.patch(f"{API}/surveys/{s0}", json={"archived": False}, headers=aw).status_code == 200
    assert_tracks(True)
    assert client.patch(f"{API}/surveys/{s0}", json={"date": "2026-01-01"}, headers=aw).status_code == 200
    assert_tracks(False)  # s0 now follows s1: the compared pair is no longer consecutive in that order
    assert client.patch(f"{API}/surveys/{s0}", json={"date": "2024-05-01"}, headers=aw).status_code == 200
    assert_tracks(True)


def test_exports_carry_track_ids(client, ar, pair, session_factory):
    site, s0, s1 = pair
    _, _, linked = _tracked_pair(session_factory, pair)
    geo = client.get(f"{API}/exports/colonies.geojson", params={"site_id": site}, headers=ar).json()
    assert {f["id"]: f["properties"]["track_id"] for f in geo["features"]} == linked
    ply = client.get(f"{API}/exports/colonies.ply", params={"site_id": site}, headers=ar).text
    header, body = ply.split("end_header\n")
    assert "property int colony\nproperty int track_id\n" in header
    vertices = [line.split() for line in body.splitlines()[:8 * len(linked)]]
    assert {int(v[3]): int(v[4]) for v in vertices} == linked
    _finish_pipeline(session_factory, site, s1)  # s1's new result: the pair is no longer compared
    ply = client.get(f"{API}/exports/colonies.ply", params={"site_id": site}, headers=ar).text
    vertices = [line.split() for line in ply.split("end_header\n")[1].splitlines()[:8 * 3]]
    assert {int(v[4]) for v in vertices} == {-1}


def test_summary_says_whether_a_compare_can_run(client, ar, pair, session_factory):
    """`ready.compare` and `missing.compare` give the reasons check_compare would answer 422 with."""
    site, s0, s1 = pair

    def summary(sid):
        r = client.get(f"{API}/surveys/{sid}/summary", headers=ar)
        assert r.status_code == 200, r.text
        body = r.json()
        return body["ready"]["compare"], body["missing"]["compare"], body["compare_from"]

    ready, missing, first = summary(s0)
    assert (ready, first) == (False, None) and missing == [f"an earlier survey of site {site} (none before "
                                                           "2024-05-01) to compare with"]
    ready, missing, earlier = summary(s1)
    assert (ready, earlier) == (False, s0)
    assert missing == [f"survey {s0} has no result yet: run a pipeline job on it first",
                       f"survey {s1} has no result yet: run a pipeline job on it first"]
    box_job, _ = _result(session_factory, site, s0, face_ids=None, n_faces=None, method="base")
    _result(session_factory, site, s1)
    ready, missing, _ = summary(s1)
    assert ready is False and len(missing) == 1
    assert f"survey {s0}'s current result (job {box_job}) has box-only colonies (method base)" in missing[0]
    _result(session_factory, site, s0)
    assert summary(s1) == (True, [], s0)


def test_pair_order_archived_and_replaced_meshes_are_refused_not_compared(client, aw, ar, pair, session_factory):
    site, s0, s1 = pair
    ja, (a0, a1) = _result(session_factory, site, s0)
    jb, (b0, b1) = _result(session_factory, site, s1)
    # /changes of one survey with itself, or later -> earlier: 422 naming `from`, not 404 "submit one"
    for params in ({"from": s0, "to": s0}, {"from": s1, "to": s0}):
        r = client.get(f"{API}/sites/{site}/changes", params=params, headers=ar)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "from"], r.text
        assert "is not earlier than" in _msg(r)
    # an archived earlier survey: the site's chain skips it, so its compare would never count
    assert client.patch(f"{API}/surveys/{s0}", json={"archived": True}, headers=aw).status_code == 200
    r = _compare(client, aw, s1, from_survey=s0)
    assert r.status_code == 422 and f"survey {s0} is archived" in _msg(r), r.text
    assert client.patch(f"{API}/surveys/{s0}", json={"archived": False}, headers=aw).status_code == 200
    assert _compare(client, aw, s1, from_survey=s0).status_code == 202
    job = _succeeded_compare(session_factory, site, s0, s1, ja, jb, [("same", [a0], [b0], 0.5, 0.5)])
    assert client.get(f"{API}/sites/{site}/changes", params={"from": s0, "to": s1}, headers=ar).json()["warnings"] \
        == [f"survey {s0}'s scale is unknown: areas and residuals are in its mesh units"]
    # a mesh uploaded after the result job: its colonies' facet ids index a mesh the survey no longer has
    r = client.put(f"{API}/surveys/{s0}/mesh", files={"file": ("reef2.ply", data.PLY_LABELLED)}, headers=aw)
    assert r.status_code == 200, r.text
    r = _compare(client, aw, s1, from_survey=s0)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "from_job", r.text
    assert f"survey {s0}'s mesh (reef2.ply) was uploaded after job {ja}" in _msg(r)
    ch = client.get(f"{API}/sites/{site}/changes", params={"from": s0, "to": s1}, headers=ar).json()
    assert ch["job_id"] == job and any(f"uploaded after job {ja}" in w for w in ch["warnings"]), ch["warnings"]
    summary = client.get(f"{API}/surveys/{s1}/summary", headers=ar).json()
    assert summary["ready"]["compare"] is False and any("uploaded after" in m for m in summary["missing"]["compare"])
