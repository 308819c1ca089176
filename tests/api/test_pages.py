"""Issue 23: every list the API answers is one page envelope `{items, next_cursor}`, paged by an opaque keyset
cursor. Per endpoint family, a list longer than a page is walked to its end, every item once, in a stable order;
`services.client` returns all of it; a bad cursor or limit is a 422 naming the field, on every list."""
from __future__ import annotations

import base64
import json
import random
import uuid

import pytest
from data import H

from test_colonies import colony, result_job
from services.client import Client
from services.store.models import EvaluationReport
from services.store.models import SurveyFile

pytestmark = pytest.mark.both_databases  # keyset pagination is SQL that differs

API = "/api/v1"


def walk(client, h, path, **params) -> tuple[list[dict], int]:
    """Every item of a list through pages of `params["limit"]`, and how many pages it took."""
    items, cursor, pages = [], None, 0
    while True:
        r = client.get(f"{API}{path}", params={**params, **({"cursor": cursor} if cursor else {})}, headers=h)
        assert r.status_code == 200, r.text
        page = r.json()
        assert {"items", "next_cursor"} <= set(page), page
        assert len(page["items"]) <= params["limit"]
        items += page["items"]
        pages += 1
        assert pages <= 50, f"{path}: the pages do not end"
        cursor = page["next_cursor"]
        if cursor is None:
            return items, pages


def ids(items) -> list[int]:
    return [x["id"] for x in items]


@pytest.fixture()
def api(client, keys):
    """services.client over the test app."""
    with Client("http://testserver", keys["a_write"], transport=client._transport) as c:
        yield c


@pytest.fixture()
def five_jobs(new_survey, session_factory):
    """A survey with 5 finished jobs, each with an evaluation report -> (survey id, [job ids])."""
    _, sid = new_survey()
    with session_factory() as s:
        jobs = [result_job(s, sid, kind="evaluate") for _ in range(5)]
        s.add_all([EvaluationReport(job_id=j, survey_id=sid, method="consensus") for j in jobs])
        s.commit()
    return sid, jobs


def test_sites_are_walked_by_id(client, aw, ar, api):
    region = f"paging-{uuid.uuid4().hex[:8]}"
    made = [client.post(f"{API}/sites", json={"name": f"{region}-{k}", "region": region}, headers=aw).json()["id"]
            for k in range(5)]
    got, pages = walk(client, ar, "/sites", region=region, limit=2)
    assert (ids(got), pages) == (made, 3)
    assert ids(api.list_sites(region=region)) == made
    assert ids(api.pages("/sites", limit=2, region=region)) == made


def test_surveys_are_walked_by_id_and_a_sites_by_date(client, aw, ar, api):
    site = client.post(f"{API}/sites", json={"name": f"paging-{uuid.uuid4().hex[:8]}"}, headers=aw).json()["id"]
    dates = ["2024-03-01", "2022-01-01", "2024-03-01", "2023-07-15", "2021-12-31"]  # two on one day: by id
    made = [client.post(f"{API}/sites/{site}/surveys", json={"name": f"s{k}", "date": d}, headers=aw).json()["id"]
            for k, d in enumerate(dates)]
    got, pages = walk(client, ar, "/surveys", site_id=site, limit=2)
    assert (ids(got), pages) == (made, 3)
    assert ids(api.list_surveys(site_id=site)) == made
    by_date = [i for _, i in sorted(zip(dates, made))]
    got, pages = walk(client, ar, f"/sites/{site}/surveys", limit=2)
    assert (ids(got), pages) == (by_date, 3)
    assert ids(api.pages(f"/sites/{site}/surveys", limit=2)) == by_date


def test_a_surveys_files_are_walked_in_upload_order(client, ar, api, new_survey, session_factory):
    _, sid = new_survey()
    with session_factory() as s:
        rows = [SurveyFile(survey_id=sid, kind="images", name=f"img{k}.jpg", original_name=f"img{k}.jpg",
                           sha256=f"{k:064x}", size=10) for k in range(5)]
        s.add_all(rows)
        s.commit()
        made = [r.id for r in rows]
    got, pages = walk(client, ar, f"/surveys/{sid}/files", limit=2)
    assert (ids(got), pages) == (made, 3)
    assert ids(api.files(sid)) == made
    assert ids(api.pages(f"/surveys/{sid}/files", limit=2, kind="images")) == made


def test_jobs_are_walked_newest_first(client, ar, api, five_jobs):
    sid, jobs = five_jobs
    got, pages = walk(client, ar, "/jobs", survey_id=sid, limit=2)
    assert (ids(got), pages) == (jobs[::-1], 3)
    assert ids(api.list_jobs(survey_id=sid)) == jobs[::-1]
    assert ids(api.pages("/jobs", limit=2, survey_id=sid, kind="evaluate")) == jobs[::-1]


def test_reports_are_walked_oldest_first(client, ar, api, five_jobs):
    sid, jobs = five_jobs
    got, pages = walk(client, ar, "/reports", survey_id=sid, limit=2)
    assert ([r["job_id"] for r in got], pages) == (jobs, 3)
    assert len(set(ids(got))) == 5
    assert [r["job_id"] for r in api.reports(survey_id=sid)] == jobs


@pytest.fixture()
def result(new_survey, session_factory):
    """A survey whose current result has 5 colonies with confidences -> (survey id, [colony ids])."""
    site, sid = new_survey()
    rng = random.Random(23)
    with session_factory() as s:
        job = result_job(s, sid)
        rows = [colony(sid, site, i, rng, job_id=job, confidence=c) for i, c in enumerate([0.4, 0.1, 0.4, None, 0.8])]
        s.add_all(rows)
        s.commit()
        return sid, [r.id for r in rows]


def test_colonies_are_walked_in_each_order(client, ar, api, result):
    sid, made = result
    got, pages = walk(client, ar, "/colonies", survey_id=sid, limit=2)
    assert (ids(got), pages) == (made, 3)
    whole = client.get(f"{API}/colonies", params={"survey_id": sid, "sort": "planar_area", "order": "desc"},
                       headers=ar).json()["items"]
    got, _ = walk(client, ar, "/colonies", survey_id=sid, sort="planar_area", order="desc", limit=2)
    assert ids(got) == ids(whole) and sorted(ids(got)) == made
    assert ids(api.colonies(survey_id=sid, limit=2)) == made


def test_edits_are_walked_newest_first(client, aw, ar, api, result):
    sid, cols = result
    made = []
    for cid in cols:
        r = client.post(f"{API}/surveys/{sid}/edits", json={"kind": "confirm", "colonies": [{"id": cid, "version": 1}]},
                        headers=aw)
        assert r.status_code == 201, r.text
        made.append(r.json()["id"])
    got, pages = walk(client, ar, f"/surveys/{sid}/edits", limit=2)
    assert (ids(got), pages) == (made[::-1], 3)
    assert ids(api.edits(survey_id=sid)) == made[::-1]
    assert ids(api.pages(f"/surveys/{sid}/edits", limit=2)) == made[::-1]
    assert ids(api.pages(f"/colonies/{cols[0]}/history", limit=1)) == [made[0]]


def test_the_review_queue_is_walked_with_its_progress_on_every_page(client, ar, api, result):
    sid, cols = result
    items, cursor, progress = [], None, []
    while True:
        page = client.get(f"{API}/surveys/{sid}/review", params={"limit": 2, **({"cursor": cursor} if cursor else {})},
                          headers=ar).json()
        items += page["items"]
        progress.append(page["progress"])
        cursor = page["next_cursor"]
        if cursor is None:
            break
    # confidences 0.4, 0.1, 0.4, None, 0.8: lowest first, ties by id, unknown last
    expected = [cols[1], cols[0], cols[2], cols[4], cols[3]]
    assert ids(items) == expected
    assert progress == [{"reviewed": 0, "total": 5}] * 3
    assert ids(api.pages(f"/surveys/{sid}/review", limit=2)) == expected


def _cursor(*values) -> str:
    return base64.urlsafe_b64encode(json.dumps(list(values)).encode()).decode().rstrip("=")


def _lists(new_survey, session_factory) -> list[str]:
    """A path of every list endpoint, on a survey with a result (two sites, two colonies: lists of two pages)."""
    new_survey()
    site, sid = new_survey()
    with session_factory() as s:
        job = result_job(s, sid)
        rows = [colony(sid, site, i, random.Random(i), job_id=job) for i in range(2)]
        s.add_all(rows)
        s.commit()
        cid = rows[0].id
    return ["/sites", "/surveys", f"/sites/{site}/surveys", f"/surveys/{sid}/files", "/jobs", "/reports", "/colonies",
            f"/surveys/{sid}/edits", f"/colonies/{cid}/history", f"/surveys/{sid}/review"]


def test_bad_cursors_and_limits_are_422_naming_the_field_on_every_list(client, ar, new_survey, session_factory):
    paths = _lists(new_survey, session_factory)
    for path in paths:
        first = client.get(f"{API}{path}", params={"limit": 1}, headers=ar)
        assert first.status_code == 200 and set(first.json()) >= {"items", "next_cursor"}, (path, first.text)
        for cursor in ("garbage", "", _cursor("sites"), _cursor(path, 1), _cursor("sites", "1"), _cursor("jobs", True),
                       _cursor("colonies?sort=id&order=asc", 1e400), "x" * 501, "%%%", _cursor({"a": 1})):
            r = client.get(f"{API}{path}", params={"cursor": cursor}, headers=ar)
            assert r.status_code == 422, (path, cursor, r.text)
            assert r.json()["detail"][0]["loc"] == ["query", "cursor"], (path, r.text)
        for limit in (0, 1001, "many"):
            r = client.get(f"{API}{path}", params={"limit": limit}, headers=ar)
            assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "limit"], (path, r.text)
    # a cursor of one list is refused by another, and by the same list in another order
    nxt = client.get(f"{API}/sites", params={"limit": 1}, headers=ar).json()["next_cursor"]
    assert nxt is not None
    for path, params in (("/surveys", {}), ("/colonies", {}), ("/sites", {"region": "x"})):
        r = client.get(f"{API}{path}", params={**params, "cursor": nxt}, headers=ar)
        assert (r.status_code == 200) == (path == "/sites"), (path, r.text)  # a filter does not change the order
    colonies = client.get(f"{API}/colonies", params={"limit": 1, "sort": "score"}, headers=ar).json()["next_cursor"]
    r = client.get(f"{API}/colonies", params={"cursor": colonies, "sort": "score", "order": "desc"}, headers=ar)
    assert r.status_code == 422 and "another list or order" in r.json()["detail"][0]["msg"], r.text
