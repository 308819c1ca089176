"""The review loop's edits through real HTTP (SQLite and PostgreSQL): confirm, reject, reclassify on box-only
colony rows inserted through the ORM (no mesh needed), each valid, invalid, stale, cross-lab, read key and undone;
the history per survey and per colony; the review queue in doubt order with its progress; the reviewed result in
the listings and the inventory. Geometric edits (merge, split, add, reshape) are in test_edits_geometry.py."""
from __future__ import annotations

import json
import random

import pytest

from test_client_cli import served  # noqa: F401 (a fixture)
from test_colonies import colony, result_job

pytestmark = pytest.mark.both_databases  # concurrent edits race on row versions: the database's locking decides

API = "/api/v1"


@pytest.fixture()
def result(client, aw, new_survey, session_factory):
    """A survey whose current result has 6 colonies with confidences 0.9, 0.2, 0.5, 0.7, None, 0.1 ->
    (survey id, site id, [colony ids])."""
    site, sid = new_survey()
    rng = random.Random(1)
    confidences = [0.9, 0.2, 0.5, 0.7, None, 0.1]
    with session_factory() as s:
        job = result_job(s, sid)
        rows = [colony(sid, site, i, rng, job_id=job, confidence=c,
                       doubts=[{"code": "fused", "text": "fused with a neighbour?"}] if c is not None and c < 0.3 else [])
                for i, c in enumerate(confidences)]
        s.add_all(rows)
        s.commit()
        ids = [r.id for r in rows]
    return sid, site, ids


def _get(client, h, cid):
    r = client.get(f"{API}/colonies/{cid}", headers=h)
    assert r.status_code == 200, r.text
    return r.json()


def _edit(client, h, sid, body):
    return client.post(f"{API}/surveys/{sid}/edits", json=body, headers=h)


def _ids(client, h, sid):
    r = client.get(f"{API}/colonies", params={"survey_id": sid}, headers=h)
    assert r.status_code == 200, r.text
    return [c["id"] for c in r.json()["items"]]


def test_colonies_carry_review_fields(client, ar, result):
    sid, _, ids = result
    c = _get(client, ar, ids[1])
    assert (c["origin"], c["version"], c["review_status"], c["confidence"]) == ("lifted", 1, "unreviewed", 0.2)
    assert c["doubts"] == [{"code": "fused", "text": "fused with a neighbour?"}]


def test_confirm_records_who_when_what(client, aw, ar, keys, result):
    sid, _, ids = result
    r = _edit(client, aw, sid, {"kind": "confirm", "colonies": [{"id": ids[0], "version": 1}], "note": "checked"})
    assert r.status_code == 201, r.text
    e = r.json()
    assert e["kind"] == "confirm" and e["lab"] == "lab-a" and e["note"] == "checked" and e["undone_at"] is None
    assert e["created_at"].endswith("Z") and isinstance(e["key_id"], int)
    assert [c["version"] for c in e["before"]] == [1] and e["before"][0]["review_status"] == "unreviewed"
    assert [c["version"] for c in e["after"]] == [2] and e["after"][0]["review_status"] == "confirmed"
    assert e["params"]["colonies"] == [{"id": ids[0], "version": 1}]
    assert _get(client, ar, ids[0])["review_status"] == "confirmed"


def test_reject_takes_the_colony_out_of_every_count(client, aw, ar, result):
    sid, site, ids = result
    inv0 = client.get(f"{API}/sites/{site}/inventory", headers=ar).json()["surveys"][0]["count"]
    r = _edit(client, aw, sid, {"kind": "reject", "colonies": [{"id": ids[2], "version": 1}]})
    assert r.status_code == 201, r.text
    assert r.json()["after"] == [] and r.json()["before"][0]["id"] == ids[2]
    assert ids[2] not in _ids(client, ar, sid)
    assert client.get(f"{API}/sites/{site}/inventory", headers=ar).json()["surveys"][0]["count"] == inv0 - 1
    assert client.get(f"{API}/surveys/{sid}/current", headers=ar).json()["n_colonies"] == 5
    # undo brings it back, one version on
    u = client.post(f"{API}/edits/{r.json()['id']}/undo", headers=aw)
    assert u.status_code == 200, u.text
    assert u.json()["undone_at"] is not None
    assert ids[2] in _ids(client, ar, sid)
    assert _get(client, ar, ids[2])["version"] == 3  # rejected (2), restored (3)
    again = client.post(f"{API}/edits/{r.json()['id']}/undo", headers=aw)
    assert again.status_code == 409


def test_reclassify_checks_the_vocabulary(client, aw, ar, result):
    sid, _, ids = result
    bad = _edit(client, aw, sid, {"kind": "reclassify", "colonies": [{"id": ids[3], "version": 1}],
                                  "class_name": "Unicornia"})
    assert bad.status_code == 422, bad.text
    assert bad.json()["detail"][0]["loc"] == ["body", "class_name"] and "vocabulary" in bad.json()["detail"][0]["msg"]
    assert _get(client, ar, ids[3])["version"] == 1  # nothing written
    ok = _edit(client, aw, sid, {"kind": "reclassify", "colonies": [{"id": ids[3], "version": 1}],
                                 "class_name": "Siderastrea"})
    assert ok.status_code == 201, ok.text
    c = _get(client, ar, ids[3])
    assert (c["class_name"], c["class_id"], c["origin"], c["review_status"], c["version"]) == \
        ("Siderastrea", 3, "edited", "edited", 2)
    u = client.post(f"{API}/edits/{ok.json()['id']}/undo", headers=aw)
    assert u.status_code == 200, u.text
    c = _get(client, ar, ids[3])
    assert (c["class_name"], c["origin"], c["review_status"], c["version"]) == \
        (ok.json()["before"][0]["class_name"], "lifted", "unreviewed", 3)


@pytest.mark.parametrize("body,loc", [
    ({"kind": "confirm", "colonies": []}, ["body", "confirm", "colonies"]),
    ({"kind": "paint", "colonies": [{"id": 1, "version": 1}]}, ["body"]),
    ({"kind": "reject", "colonies": [{"id": 1}]}, ["body", "reject", "colonies", 0, "version"]),
    ({"kind": "reclassify", "colonies": [{"id": 1, "version": 1}]}, ["body", "reclassify", "class_name"]),
    ({"kind": "merge", "colonies": [{"id": 1, "version": 1}]}, ["body", "merge", "colonies"]),
    ({"kind": "split", "colonies": [{"id": 1, "version": 1}], "parts": [[-1, 2], [3]]},
     ["body", "split", "parts", 0, 0]),
    ({"kind": "add", "class_name": "Orbicella", "box": {"image": "a.jpg", "bbox": [0, 0, -1, 5]}},
     ["body", "add", "box"]),
])
def test_invalid_bodies_are_422_naming_the_field(client, aw, result, body, loc):
    sid, _, _ = result
    r = _edit(client, aw, sid, body)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][:len(loc)] == loc, r.json()


def test_colony_of_another_survey_is_422(client, aw, result, new_survey, session_factory):
    sid, _, _ = result
    _, other_sid, other_ids = result_of_other(new_survey, session_factory)
    r = _edit(client, aw, sid, {"kind": "confirm", "colonies": [{"id": other_ids[0], "version": 1}]})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "colonies", 0, "id"]
    assert f"survey {sid}" in r.json()["detail"][0]["msg"]


def result_of_other(new_survey, session_factory):
    site, sid = new_survey()
    with session_factory() as s:
        job = result_job(s, sid)
        row = colony(sid, site, 0, random.Random(2), job_id=job)
        s.add(row)
        s.commit()
        return site, sid, [row.id]


def test_stale_version_is_409_naming_the_newer_edit(client, aw, ar, result):
    sid, _, ids = result
    first = _edit(client, aw, sid, {"kind": "confirm", "colonies": [{"id": ids[4], "version": 1}]})
    assert first.status_code == 201
    # a second reviewer, who saw version 1 too
    stale = _edit(client, aw, sid, {"kind": "reclassify", "colonies": [{"id": ids[4], "version": 1}],
                                    "class_name": "Orbicella"})
    assert stale.status_code == 409, stale.text
    assert stale.json()["newer_edit"] == first.json()["id"] and "version 2" in stale.json()["detail"]
    assert _get(client, ar, ids[4])["class_name"] == first.json()["after"][0]["class_name"]  # nothing lost
    # several colonies, one stale: nothing of the edit is written
    both = _edit(client, aw, sid, {"kind": "confirm", "colonies": [{"id": ids[5], "version": 1},
                                                                    {"id": ids[4], "version": 1}]})
    assert both.status_code == 409
    assert _get(client, ar, ids[5])["version"] == 1


def test_retired_colony_is_409_naming_the_edit(client, aw, result):
    sid, _, ids = result
    rej = _edit(client, aw, sid, {"kind": "reject", "colonies": [{"id": ids[1], "version": 1}]})
    assert rej.status_code == 201
    again = _edit(client, aw, sid, {"kind": "confirm", "colonies": [{"id": ids[1], "version": 2}]})
    assert again.status_code == 409 and again.json()["newer_edit"] == rej.json()["id"]
    assert "retired" in again.json()["detail"]


def test_read_key_403_other_lab_404(client, aw, ar, bw, result):
    sid, _, ids = result
    body = {"kind": "confirm", "colonies": [{"id": ids[0], "version": 1}]}
    assert _edit(client, ar, sid, body).status_code == 403
    assert _edit(client, bw, sid, body).status_code == 404
    e = _edit(client, aw, sid, body)
    assert e.status_code == 201
    assert client.post(f"{API}/edits/{e.json()['id']}/undo", headers=ar).status_code == 403
    assert client.post(f"{API}/edits/{e.json()['id']}/undo", headers=bw).status_code == 404
    assert client.get(f"{API}/surveys/{sid}/edits", headers=bw).status_code == 404
    assert client.get(f"{API}/colonies/{ids[0]}/history", headers=bw).status_code == 404
    assert client.get(f"{API}/surveys/{sid}/review", headers=bw).status_code == 404


def test_undo_refuses_while_later_edits_depend(client, aw, ar, result):
    sid, _, ids = result
    c = _edit(client, aw, sid, {"kind": "confirm", "colonies": [{"id": ids[0], "version": 1}]}).json()
    r = _edit(client, aw, sid, {"kind": "reclassify", "colonies": [{"id": ids[0], "version": 2}],
                                "class_name": "Sea Rods"}).json()
    blocked = client.post(f"{API}/edits/{c['id']}/undo", headers=aw)
    assert blocked.status_code == 409, blocked.text
    assert blocked.json()["dependants"] == [r["id"]]
    ur = client.post(f"{API}/edits/{r['id']}/undo", headers=aw)
    assert ur.status_code == 200, ur.text
    assert client.post(f"{API}/edits/{c['id']}/undo", headers=aw).status_code == 200
    got = _get(client, ar, ids[0])
    assert (got["review_status"], got["class_name"], got["version"]) == ("unreviewed", c["before"][0]["class_name"], 5)


def test_history_per_survey_and_per_colony(client, aw, ar, result):
    sid, _, ids = result
    made = []
    for cid in ids[:3]:
        made.append(_edit(client, aw, sid, {"kind": "confirm", "colonies": [{"id": cid, "version": 1}]}).json()["id"])
    made.append(_edit(client, aw, sid, {"kind": "reject", "colonies": [{"id": ids[0], "version": 2}]}).json()["id"])
    page = client.get(f"{API}/surveys/{sid}/edits", params={"limit": 3}, headers=ar).json()
    assert [e["id"] for e in page["items"]] == made[::-1][:3] and page["next_cursor"]
    rest = client.get(f"{API}/surveys/{sid}/edits", params={"limit": 3, "cursor": page["next_cursor"]},
                      headers=ar).json()
    assert [e["id"] for e in rest["items"]] == [made[0]] and rest["next_cursor"] is None
    hist = client.get(f"{API}/colonies/{ids[0]}/history", headers=ar).json()
    assert [e["id"] for e in hist["items"]] == [made[3], made[0]]
    assert client.get(f"{API}/surveys/{sid}/edits", params={"cursor": "x"}, headers=ar).status_code == 422


def test_review_queue_most_doubtful_first_with_progress(client, aw, ar, result):
    sid, _, ids = result
    q = client.get(f"{API}/surveys/{sid}/review", headers=ar).json()
    # confidences 0.9, 0.2, 0.5, 0.7, None, 0.1: lowest first, unknown last
    assert [c["id"] for c in q["items"]] == [ids[5], ids[1], ids[2], ids[3], ids[0], ids[4]]
    assert q["progress"] == {"reviewed": 0, "total": 6}
    assert q["items"][1]["doubts"][0]["code"] == "fused"
    _edit(client, aw, sid, {"kind": "confirm", "colonies": [{"id": ids[5], "version": 1}]})
    _edit(client, aw, sid, {"kind": "reject", "colonies": [{"id": ids[1], "version": 1}]})
    q = client.get(f"{API}/surveys/{sid}/review", headers=ar).json()
    assert [c["id"] for c in q["items"]] == [ids[2], ids[3], ids[0], ids[4]]
    assert q["progress"] == {"reviewed": 2, "total": 6}
    every = client.get(f"{API}/surveys/{sid}/review", params={"status": "all"}, headers=ar).json()
    assert [c["id"] for c in every["items"]][:2] == [ids[5], ids[2]]
    # keyset pages in each order
    for order in ("confidence", "largest", "id"):
        whole = client.get(f"{API}/surveys/{sid}/review", params={"order": order, "status": "all"}, headers=ar).json()
        got, cursor = [], None
        while True:
            p = {"order": order, "status": "all", "limit": 2, **({"cursor": cursor} if cursor else {})}
            page = client.get(f"{API}/surveys/{sid}/review", params=p, headers=ar).json()
            got += [c["id"] for c in page["items"]]
            cursor = page["next_cursor"]
            if cursor is None:
                break
        assert got == [c["id"] for c in whole["items"]], order
    largest = client.get(f"{API}/surveys/{sid}/review", params={"order": "largest", "status": "all"}, headers=ar)
    areas = [c["planar_area"] for c in largest.json()["items"]]
    assert areas == sorted(areas, reverse=True)
    cls = client.get(f"{API}/surveys/{sid}/review", params={"class_name": "Orbicella", "status": "all"},
                     headers=ar).json()
    assert cls["items"] and all(c["class_name"] == "Orbicella" for c in cls["items"])


def test_undo_of_a_colony_later_rejected_names_the_reject(client, aw, result):
    sid, _, ids = result
    c = _edit(client, aw, sid, {"kind": "confirm", "colonies": [{"id": ids[0], "version": 1}]}).json()
    rej = _edit(client, aw, sid, {"kind": "reject", "colonies": [{"id": ids[0], "version": 2}]}).json()
    blocked = client.post(f"{API}/edits/{c['id']}/undo", headers=aw)
    assert blocked.status_code == 409 and blocked.json()["dependants"] == [rej["id"]], blocked.text


def test_cli_edits(client, keys, result, served, db_url):
    """`reeflift client edits ...` as a user runs it, over a real socket."""
    from test_client_cli import _one_backend, cli

    _one_backend(db_url)
    sid, _, ids = result
    w, r = keys["a_write"], keys["a_read"]
    out = cli("edits", "confirm", str(sid), str(ids[0]), str(ids[1]), "--note", "fine", key=w, url=served)
    assert out.returncode == 0, out.stderr
    confirm = json.loads(out.stdout)
    assert confirm["kind"] == "confirm" and [c["id"] for c in confirm["after"]] == ids[:2]
    out = cli("edits", "reclassify", str(sid), "Sea Rods", str(ids[0]), key=w, url=served)
    assert out.returncode == 0 and json.loads(out.stdout)["after"][0]["class_name"] == "Sea Rods", out.stderr
    out = cli("edits", "reject", str(sid), str(ids[2]), key=w, url=served)
    assert out.returncode == 0, out.stderr
    reject = json.loads(out.stdout)["id"]
    out = cli("edits", "merge", str(sid), str(ids[3]), str(ids[4]), key=w, url=served)
    assert out.returncode == 1 and "has no mesh" in out.stderr  # said, not a crash
    out = cli("edits", "reject", str(sid), str(ids[3]), key=r, url=served)
    assert out.returncode == 1 and "403" in out.stderr
    out = cli("edits", "undo", str(confirm["id"]), key=w, url=served)
    assert out.returncode == 1 and "dependants" in out.stderr  # the reclassify came after
    out = cli("edits", "undo", str(reject), key=w, url=served)
    assert out.returncode == 0 and json.loads(out.stdout)["undone_at"], out.stderr
    out = cli("edits", "history", "--colony-id", str(ids[0]), key=r, url=served)
    assert out.returncode == 0 and [ln.split()[0:2] for ln in out.stdout.splitlines()][0][0] == "edit", out.stdout
    assert len(out.stdout.splitlines()) == 2 and "reclassify" in out.stdout.splitlines()[0]
    out = cli("edits", "queue", str(sid), key=r, url=served)
    assert out.returncode == 0 and out.stdout.splitlines()[0] == "2 of 6 reviewed", out.stdout
    assert f"colony {ids[5]} " in out.stdout.splitlines()[1]  # confidence 0.1: first
    out = cli("edits", "history", key=r, url=served)
    assert out.returncode == 2


def test_two_reviewers_at_once_never_lose_an_update(client, aw, ar, result):
    """Six reviewers send an edit of one colony at version 1 at the same moment: exactly one wins (201), the
    others get 409 naming its edit, and the colony is the winner's."""
    from concurrent.futures import ThreadPoolExecutor

    sid, _, ids = result
    names = ["Orbicella", "Siderastrea", "Porites astreoides", "Gorgonia ventalina", "Sea Rods", "Antillogorgia"]
    barrier = __import__("threading").Barrier(len(names))

    def send(name):
        barrier.wait()
        return name, _edit(client, aw, sid, {"kind": "reclassify", "colonies": [{"id": ids[0], "version": 1}],
                                             "class_name": name})

    with ThreadPoolExecutor(len(names)) as pool:
        answers = list(pool.map(send, names))
    won = [(n, r) for n, r in answers if r.status_code == 201]
    lost = [r for _, r in answers if r.status_code != 201]
    assert len(won) == 1 and all(r.status_code == 409 for r in lost), [r.text for _, r in answers]
    winner, w = won[0]
    assert all(r.json()["newer_edit"] == w.json()["id"] for r in lost)
    got = _get(client, ar, ids[0])
    assert (got["class_name"], got["version"]) == (winner, 2)
    assert len(client.get(f"{API}/colonies/{ids[0]}/history", headers=ar).json()["items"]) == 1
