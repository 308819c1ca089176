"""Sites and surveys CRUD; the access rules between two labs and the two roles."""
from __future__ import annotations

import pytest
from data import H
from sqlalchemy import select

API = "/api/v1"


def test_auth_required(client):
    assert client.get("/health").status_code == 200
    r = client.get(f"{API}/sites")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert client.get(f"{API}/sites", headers=H("rl_not-a-key")).status_code == 401
    assert client.get(f"{API}/sites", headers={"Authorization": "Basic abc"}).status_code == 401


def test_site_crud(client, aw, ar):
    r = client.post(f"{API}/sites", json={"name": "Looe Key", "region": "Keys", "latitude": 24.5, "longitude": -81.4},
                    headers=aw)
    assert r.status_code == 201, r.text
    site = r.json()
    assert site["id"] > 0 and site["name"] == "Looe Key"
    assert client.post(f"{API}/sites", json={"name": "Looe Key"}, headers=aw).status_code == 409
    assert client.get(f"{API}/sites/{site['id']}", headers=ar).json()["region"] == "Keys"
    assert any(s["id"] == site["id"] for s in client.get(f"{API}/sites", headers=ar).json()["items"])
    r = client.patch(f"{API}/sites/{site['id']}", json={"region": "Lower Keys"}, headers=aw)
    assert r.status_code == 200 and r.json()["region"] == "Lower Keys"
    assert client.delete(f"{API}/sites/{site['id']}", headers=aw).status_code == 204
    assert client.get(f"{API}/sites/{site['id']}", headers=ar).status_code == 404


def test_site_validation_errors_name_the_field(client, aw):
    r = client.post(f"{API}/sites", json={"name": "x", "latitude": 200}, headers=aw)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "latitude"
    r = client.post(f"{API}/sites", json={}, headers=aw)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "name"
    r = client.post(f"{API}/sites", json={"name": "a\x00b"}, headers=aw)
    assert r.status_code == 422


def test_survey_crud(client, aw, ar):
    site = client.post(f"{API}/sites", json={"name": "crud-site"}, headers=aw).json()
    r = client.post(f"{API}/sites/{site['id']}/surveys", json={"name": "spring", "date": "2024-05-01"}, headers=aw)
    assert r.status_code == 201, r.text
    sv = r.json()
    assert sv["id"] > 0 and sv["site_id"] == site["id"] and sv["date"] == "2024-05-01" and not sv["archived"]
    bad = client.post(f"{API}/sites/{site['id']}/surveys", json={"name": "x", "date": "2024-13-01"}, headers=aw)
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"][-1] == "date"
    assert client.get(f"{API}/surveys/{sv['id']}", headers=ar).json()["name"] == "spring"
    assert [s["id"] for s in client.get(f"{API}/sites/{site['id']}/surveys", headers=ar).json()["items"]] == [sv["id"]]
    assert sv["id"] in [s["id"] for s in client.get(f"{API}/surveys", params={"site_id": site["id"]},
                                                    headers=ar).json()["items"]]
    r = client.patch(f"{API}/surveys/{sv['id']}", json={"notes": "12 m", "plot": "plot 3"}, headers=aw)
    assert r.status_code == 200 and r.json()["notes"] == "12 m" and r.json()["plot"] == "plot 3"
    assert client.get(f"{API}/surveys/{sv['id']}", headers=ar).json()["plot"] == "plot 3"
    r = client.patch(f"{API}/surveys/{sv['id']}", json={"plot": ""}, headers=aw)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "plot"
    r = client.delete(f"{API}/surveys/{sv['id']}", headers=aw)
    assert r.status_code == 200 and r.json() == {"id": sv["id"], "deleted": True, "archived": False}
    assert client.get(f"{API}/surveys/{sv['id']}", headers=ar).status_code == 404


def test_survey_with_finished_job_is_archived_not_destroyed(client, aw, ar, new_survey, session_factory):
    from services.store.models import Job

    site_id, sid = new_survey()
    with session_factory() as s:
        s.add(Job(survey_id=sid, kind="pipeline", params={}, state="succeeded", progress=1.0, log=""))
        s.commit()
    r = client.delete(f"{API}/surveys/{sid}", headers=aw)
    assert r.status_code == 200 and r.json()["archived"] and not r.json()["deleted"]
    assert client.get(f"{API}/surveys/{sid}", headers=ar).json()["archived"] is True
    assert sid not in [s["id"] for s in client.get(f"{API}/surveys", params={"limit": 1000}, headers=ar).json()["items"]]
    assert sid in [s["id"] for s in client.get(f"{API}/surveys", params={"include_archived": True, "limit": 1000},
                                               headers=ar).json()["items"]]
    assert client.delete(f"{API}/sites/{site_id}", headers=aw).status_code == 409
    # archived surveys take no uploads or jobs; un-archive with PATCH
    assert client.post(f"{API}/surveys/{sid}/jobs", json={"kind": "detect"}, headers=aw).status_code == 409
    assert client.patch(f"{API}/surveys/{sid}", json={"archived": False}, headers=aw).json()["archived"] is False


def test_survey_with_active_job_cannot_be_deleted(client, aw, new_survey, session_factory):
    from services.store.models import Job

    _, sid = new_survey()
    with session_factory() as s:
        s.add(Job(survey_id=sid, kind="pipeline", params={}, state="running", progress=0.1, log=""))
        s.commit()
    assert client.delete(f"{API}/surveys/{sid}", headers=aw).status_code == 409


def test_other_lab_sees_404(client, aw, bw, keys, new_survey):
    site_id, sid = new_survey()
    br = H(keys["b_read"])
    for url in (f"{API}/sites/{site_id}", f"{API}/surveys/{sid}", f"{API}/surveys/{sid}/summary",
                f"{API}/sites/{site_id}/inventory", f"{API}/sites/{site_id}/surveys"):
        assert client.get(url, headers=br).status_code == 404, url
    assert client.patch(f"{API}/sites/{site_id}", json={"region": "x"}, headers=bw).status_code == 404
    assert client.delete(f"{API}/surveys/{sid}", headers=bw).status_code == 404
    assert client.post(f"{API}/sites/{site_id}/surveys", json={"name": "x", "date": "2024-01-01"},
                       headers=bw).status_code == 404
    assert client.put(f"{API}/surveys/{sid}/cameras", files={"file": ("c.xml", b"<document/>")},
                      headers=bw).status_code == 404
    assert site_id not in [s["id"] for s in client.get(f"{API}/sites", headers=br).json()["items"]]
    # the same name is free in another lab
    name = client.get(f"{API}/sites/{site_id}", headers=aw).json()["name"]
    assert client.post(f"{API}/sites", json={"name": name}, headers=bw).status_code == 201


def test_read_key_cannot_write(client, ar, new_survey):
    site_id, sid = new_survey()
    assert client.post(f"{API}/sites", json={"name": "nope"}, headers=ar).status_code == 403
    assert client.patch(f"{API}/sites/{site_id}", json={"region": "x"}, headers=ar).status_code == 403
    assert client.delete(f"{API}/sites/{site_id}", headers=ar).status_code == 403
    assert client.delete(f"{API}/surveys/{sid}", headers=ar).status_code == 403
    assert client.post(f"{API}/sites/{site_id}/surveys", json={"name": "x", "date": "2024-01-01"},
                       headers=ar).status_code == 403
    assert client.put(f"{API}/surveys/{sid}/mesh", files={"file": ("m.ply", b"ply")}, headers=ar).status_code == 403
    assert client.post(f"{API}/surveys/{sid}/jobs", json={"kind": "detect"}, headers=ar).status_code == 403
    assert client.get(f"{API}/surveys/{sid}", headers=ar).status_code == 200


def test_keys_are_stored_hashed(keys, session_factory):
    from services.store.models import ApiKey

    with session_factory() as s:
        hashes = set(s.scalars(select(ApiKey.key_hash)))
    assert not any(tok in hashes for tok in keys.values())
    import hashlib

    assert hashlib.sha256(keys["a_write"].encode()).hexdigest() in hashes


def test_revoked_key_is_refused(client, session_factory):
    from services.store.keys import create_key

    with session_factory() as s:
        token, row = create_key(s, "lab-a", "read")
        s.commit()
        assert client.get(f"{API}/sites", headers=H(token)).status_code == 200
        row.revoked = True
        s.commit()
    assert client.get(f"{API}/sites", headers=H(token)).status_code == 401


def _raw_json(client, method, url, body: str, headers):
    """A JSON body as written (Python's JSON reader, like the server's, accepts NaN and Infinity)."""
    return client.request(method, url, content=body.encode(), headers={**headers, "Content-Type": "application/json"})


def test_non_finite_numbers_are_422_naming_the_field(client, aw, new_survey):
    site_id, sid = new_survey()
    cases = [
        ("POST", f"{API}/sites", '{"name": "nan-site", "latitude": NaN}', "latitude"),
        ("POST", f"{API}/sites", '{"name": "inf-site", "longitude": -Infinity}', "longitude"),
        ("POST", f"{API}/sites", '{"name": NaN}', "name"),
        ("PATCH", f"{API}/sites/{site_id}", '{"latitude": Infinity}', "latitude"),
        ("POST", f"{API}/sites/{site_id}/surveys", '{"name": "s", "date": NaN}', "date"),
        ("PATCH", f"{API}/surveys/{sid}", '{"date": Infinity}', "date"),
        ("POST", f"{API}/surveys/{sid}/jobs", '{"kind": "pipeline", "params": {"tau_merge": NaN}}', "tau_merge"),
    ]
    for method, url, body, field in cases:
        r = _raw_json(client, method, url, body, aw)
        assert r.status_code == 422, (method, url, body, r.status_code, r.text)
        detail = r.json()["detail"]
        assert any(field in d["loc"] for d in detail), (body, detail)
    assert client.get(f"{API}/sites/{site_id}", headers=aw).json()["latitude"] is None  # nothing stored


def test_ids_are_never_reused(client, aw, ar, new_survey):
    """SQLite reuses the largest id after a delete unless the table is AUTOINCREMENT; job params and clients
    refer to rows by id, so a deleted row's id must never name a new row (of this lab or another)."""
    import data

    first = client.post(f"{API}/sites", json={"name": "reuse-1"}, headers=aw).json()["id"]
    assert client.delete(f"{API}/sites/{first}", headers=aw).status_code == 204
    second = client.post(f"{API}/sites", json={"name": "reuse-2"}, headers=aw).json()["id"]
    assert second > first
    _, sid = new_survey()
    put = lambda: client.put(f"{API}/surveys/{sid}/mesh", files={"file": ("m.ply", data.PLY_LABELLED)},  # noqa: E731
                             headers=aw).json()["id"]
    ids = [put() for _ in range(3)]  # each upload replaces (deletes) the previous row
    assert ids == sorted(set(ids)), ids
    sv = client.post(f"{API}/sites/{second}/surveys", json={"name": "x", "date": "2024-01-01"}, headers=aw).json()["id"]
    assert client.delete(f"{API}/surveys/{sv}", headers=aw).json()["deleted"]
    sv2 = client.post(f"{API}/sites/{second}/surveys", json={"name": "y", "date": "2024-01-01"}, headers=aw).json()["id"]
    assert sv2 > sv


def test_client_lists_every_site_past_one_page(client, keys, aw, db_url):
    """Issue 23: the client followed only the first page (100 sites) and said nothing."""
    if not db_url.startswith("sqlite"):
        pytest.skip("about the client's paging, not the database: run once")
    from services.client import Client

    have = {s["name"] for s in client.get(f"{API}/sites", params={"limit": 1000}, headers=aw).json()["items"]}
    for k in range(105 - len(have)):
        assert client.post(f"{API}/sites", json={"name": f"paging site {k}"}, headers=aw).status_code == 201
    api = Client("http://testserver", keys["a_write"], transport=client._transport)
    assert len(api.list_sites()) == len({s["id"] for s in api.list_sites()}) >= 105
