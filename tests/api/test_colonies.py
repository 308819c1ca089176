"""Colony inventory: filters, sorting, keyset pagination (stable while rows are added), detail, per-site
inventory, survey comparison, exports and reports. Colony rows are inserted directly via the ORM."""
from __future__ import annotations

import json
import random

import pytest
from data import H

API = "/api/v1"
CLASSES = ["Orbicella", "Siderastrea", "Porites astreoides"]


def colony(survey_id, site_id, i, rng, **kw):
    from services.store.models import Colony

    x, y = rng.uniform(0, 100), rng.uniform(0, 100)
    w, h = rng.uniform(0.1, 2), rng.uniform(0.1, 2)
    vals = dict(survey_id=survey_id, site_id=site_id, method="consensus", class_id=2 + i % 3,
                class_name=CLASSES[i % 3], score=round(rng.random(), 2), xmin=x, ymin=y, zmin=0.0, xmax=x + w,
                ymax=y + h, zmax=0.5, cx=x + w / 2, cy=y + h / 2, cz=0.25, surface_area=w * h * 1.5,
                planar_area=w * h, height=rng.uniform(0.05, 1), n_views=3, n_faces=100,
                footprint=[[x, y], [x + w, y], [x + w, y + h], [x, y + h]])
    vals.update(kw)
    return Colony(**vals)


@pytest.fixture(scope="module")
def inventory(client, keys, session_factory):
    """Lab a: one site with two surveys (2023, 2024), 120 + 80 colonies; lab b: a site with 10 colonies."""
    aw, bw = H(keys["a_write"]), H(keys["b_write"])
    site = client.post(f"{API}/sites", json={"name": "inventory-site"}, headers=aw).json()["id"]
    s1 = client.post(f"{API}/sites/{site}/surveys", json={"name": "2023", "date": "2023-06-01"}, headers=aw).json()["id"]
    s2 = client.post(f"{API}/sites/{site}/surveys", json={"name": "2024", "date": "2024-06-01"}, headers=aw).json()["id"]
    bsite = client.post(f"{API}/sites", json={"name": "b-site"}, headers=bw).json()["id"]
    bs = client.post(f"{API}/sites/{bsite}/surveys", json={"name": "b", "date": "2024-01-01"}, headers=bw).json()["id"]
    rng = random.Random(1)
    with session_factory() as s:
        s.add_all([colony(s1, site, i, rng) for i in range(120)])
        s.add_all([colony(s2, site, i, rng) for i in range(80)])
        s.add_all([colony(bs, bsite, i, rng) for i in range(10)])
        s.commit()
    return {"site": site, "s1": s1, "s2": s2, "bsite": bsite, "bs": bs}


def _all(client, h, params):
    items, cursor, pages = [], None, 0
    while True:
        p = dict(params, **({"cursor": cursor} if cursor else {}))
        r = client.get(f"{API}/colonies", params=p, headers=h)
        assert r.status_code == 200, r.text
        items += r.json()["items"]
        cursor = r.json()["next_cursor"]
        pages += 1
        if cursor is None:
            return items, pages


def test_list_filters(client, ar, inventory):
    items, _ = _all(client, ar, {"site_id": inventory["site"], "limit": 1000})
    assert len(items) == 200
    assert all(c["site_id"] == inventory["site"] for c in items)
    assert {c["survey_id"] for c in items} == {inventory["s1"], inventory["s2"]}
    items, _ = _all(client, ar, {"survey_id": inventory["s1"], "class_name": "Orbicella", "limit": 1000})
    assert len(items) == 40 and {c["class_name"] for c in items} == {"Orbicella"}
    items, _ = _all(client, ar, {"site_id": inventory["site"], "class_name": ["Orbicella", "Siderastrea"]})
    assert {c["class_name"] for c in items} == {"Orbicella", "Siderastrea"}
    items, _ = _all(client, ar, {"site_id": inventory["site"], "min_score": 0.5, "max_score": 0.8,
                                 "min_planar_area": 0.5, "max_height": 0.7, "min_surface_area": 0.1})
    assert items and all(0.5 <= c["score"] <= 0.8 and c["planar_area"] >= 0.5 and c["height"] <= 0.7 for c in items)
    items, _ = _all(client, ar, {"site_id": inventory["site"], "date_from": "2024-01-01"})
    assert {c["survey_id"] for c in items} == {inventory["s2"]}
    items, _ = _all(client, ar, {"site_id": inventory["site"], "date_to": "2023-12-31"})
    assert {c["survey_id"] for c in items} == {inventory["s1"]}
    items, _ = _all(client, ar, {"site_id": inventory["site"], "bbox": "0,0,30,30"})
    assert items and all(c["xmax"] >= 0 and c["xmin"] <= 30 and c["ymin"] <= 30 for c in items)
    everyone, _ = _all(client, ar, {"site_id": inventory["site"]})
    inside = [c for c in everyone if c["xmax"] >= 0 and c["xmin"] <= 30 and c["ymax"] >= 0 and c["ymin"] <= 30]
    assert {c["id"] for c in items} == {c["id"] for c in inside}


@pytest.mark.parametrize("params,field", [
    ({"bbox": "1,2,3"}, "bbox"), ({"bbox": "a,b,c,d"}, "bbox"), ({"bbox": "5,0,1,1"}, "bbox"),
    ({"limit": 1001}, "limit"), ({"limit": 0}, "limit"), ({"sort": "colour"}, "sort"), ({"cursor": "garbage"}, "cursor"),
    ({"min_score": "nan"}, "min_score"), ({"date_from": "yesterday"}, "date_from"),
])
def test_bad_filters_are_422_naming_the_field(client, ar, params, field):
    r = client.get(f"{API}/colonies", params=params, headers=ar)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][-1] == field


@pytest.mark.parametrize("sort", ["id", "score", "planar_area", "surface_area", "height"])
@pytest.mark.parametrize("order", ["asc", "desc"])
def test_sorting_and_keyset_pages(client, ar, inventory, sort, order):
    base = {"site_id": inventory["site"], "sort": sort, "order": order}
    paged, pages = _all(client, ar, dict(base, limit=17))
    assert pages == 12
    whole, _ = _all(client, ar, dict(base, limit=1000))
    assert [c["id"] for c in paged] == [c["id"] for c in whole]
    keys = [(c[sort], c["id"]) for c in whole]
    assert keys == sorted(keys, reverse=order == "desc")
    # a cursor is tied to its sort
    r = client.get(f"{API}/colonies", params=dict(base, limit=5), headers=ar).json()
    other = "height" if sort != "height" else "score"
    bad = client.get(f"{API}/colonies", params=dict(base, sort=other, cursor=r["next_cursor"]), headers=ar)
    assert bad.status_code == 422


def test_pagination_is_stable_while_rows_are_added(client, aw, ar, new_survey, session_factory):
    site, sid = new_survey()
    rng = random.Random(7)
    with session_factory() as s:
        s.add_all([colony(sid, site, i, rng) for i in range(50)])
        s.commit()
    for sort in ("id", "score"):
        seen, cursor, added = [], None, 0
        while True:
            p = {"survey_id": sid, "sort": sort, "order": "desc", "limit": 7, **({"cursor": cursor} if cursor else {})}
            r = client.get(f"{API}/colonies", params=p, headers=ar).json()
            seen += [c["id"] for c in r["items"]]
            cursor = r["next_cursor"]
            if cursor is None:
                break
            with session_factory() as s:  # rows land between page requests
                s.add_all([colony(sid, site, 1000 + added + k, rng) for k in range(3)])
                s.commit()
            added += 3
        assert len(seen) == len(set(seen)), "a row was returned twice"
        with session_factory() as s:
            from services.store.models import Colony
            from sqlalchemy import select

            first_50 = set(s.scalars(select(Colony.id).where(Colony.survey_id == sid).order_by(Colony.id).limit(50)))
        assert first_50 <= set(seen), "a row that existed before paging started was skipped"


def test_other_lab_colonies_are_invisible(client, ar, keys, inventory, session_factory):
    from services.store.models import Colony
    from sqlalchemy import select

    items, _ = _all(client, ar, {"limit": 1000})
    assert inventory["bsite"] not in {c["site_id"] for c in items}
    assert client.get(f"{API}/colonies", params={"site_id": inventory["bsite"]}, headers=ar).json()["items"] == []
    with session_factory() as s:
        bid = s.scalar(select(Colony.id).where(Colony.survey_id == inventory["bs"]).limit(1))
    assert client.get(f"{API}/colonies/{bid}", headers=ar).status_code == 404
    assert client.get(f"{API}/colonies/{bid}", headers=H(keys["b_read"])).status_code == 200
    assert client.get(f"{API}/sites/{inventory['site']}/inventory", headers=H(keys["b_read"])).status_code == 404


def test_colony_detail_with_supporting_detections(client, aw, ar, new_survey, session_factory):
    from services.store.models import Detection, DetectionLift, Job

    site, sid = new_survey()
    rng = random.Random(3)
    with session_factory() as s:
        job = Job(survey_id=sid, kind="pipeline", params={}, state="succeeded", progress=1.0, log="")
        s.add(job)
        s.flush()
        c = colony(sid, site, 0, rng, job_id=job.id)
        s.add(c)
        s.flush()
        d = Detection(survey_id=sid, set_name="yolo", image_name="img_000.jpg", class_id=2, class_name="Orbicella",
                      x0=10.4, y0=20.6, x1=50.2, y1=70.9, score=0.8)
        s.add(d)
        s.flush()
        s.add(DetectionLift(detection_id=d.id, job_id=job.id, colony_id=c.id))
        s.commit()
        cid, job_id = c.id, job.id
    r = client.get(f"{API}/colonies/{cid}", headers=ar)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["id"] == cid and body["class_name"] == "Orbicella" and len(body["detections"]) == 1
    det = body["detections"][0]
    assert det["image_name"] == "img_000.jpg" and det["crop"] == [10, 20, 51, 71] and det["lift_job_id"] == job_id
    assert "lift_box" not in det  # no per-detection 3D box is computed, so none is promised
    assert client.get(f"{API}/colonies/999999999", headers=ar).status_code == 404


def test_site_inventory_and_comparison(client, ar, inventory):
    r = client.get(f"{API}/sites/{inventory['site']}/inventory", headers=ar)
    assert r.status_code == 200, r.text
    inv = r.json()
    assert [s["survey_id"] for s in inv["surveys"]] == [inventory["s1"], inventory["s2"]]
    s1 = inv["surveys"][0]
    assert s1["count"] == 120 and {c["class_name"]: c["count"] for c in s1["classes"]} == {c: 40 for c in CLASSES}
    assert s1["planar_area"] == pytest.approx(sum(c["planar_area"] for c in s1["classes"]))
    items, _ = _all(client, ar, {"survey_id": inventory["s1"], "class_name": "Orbicella", "limit": 1000})
    orb = next(c for c in s1["classes"] if c["class_name"] == "Orbicella")
    assert orb["planar_area"] == pytest.approx(sum(c["planar_area"] for c in items))
    assert orb["surface_area"] == pytest.approx(sum(c["surface_area"] for c in items))
    r = client.get(f"{API}/sites/{inventory['site']}/compare",
                   params={"survey_a": inventory["s1"], "survey_b": inventory["s2"]}, headers=ar)
    assert r.status_code == 200, r.text
    cmp = r.json()
    assert cmp["total"]["count_a"] == 120 and cmp["total"]["count_b"] == 80 and cmp["total"]["count_change"] == -40
    assert cmp["years"] == pytest.approx(366 / 365.25)
    orb2 = next(c for c in cmp["classes"] if c["class_name"] == "Orbicella")
    assert orb2["planar_area_change"] == pytest.approx(orb2["planar_area_b"] - orb2["planar_area_a"])
    r = client.get(f"{API}/sites/{inventory['site']}/compare",
                   params={"survey_a": inventory["s1"], "survey_b": 999999}, headers=ar)
    assert r.status_code == 404


def test_comparison_needs_surveys_of_the_site(client, aw, ar, inventory, new_survey):
    _, other = new_survey()
    r = client.get(f"{API}/sites/{inventory['site']}/compare", params={"survey_a": inventory["s1"], "survey_b": other},
                   headers=ar)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "survey_b"


def test_exports(client, ar, inventory):
    q = {"survey_id": inventory["s1"], "class_name": "Orbicella"}
    r = client.get(f"{API}/exports/colonies.csv", params=q, headers=ar)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    lines = r.text.strip().splitlines()
    assert lines[0].startswith("id,survey_id,site_id") and len(lines) == 41
    r = client.get(f"{API}/exports/colonies.geojson", params=q, headers=ar)
    assert r.status_code == 200
    gj = json.loads(r.text)
    assert gj["type"] == "FeatureCollection" and len(gj["features"]) == 40
    ring = gj["features"][0]["geometry"]["coordinates"][0]
    assert gj["features"][0]["geometry"]["type"] == "Polygon" and ring[0] == ring[-1] and len(ring) == 5
    r = client.get(f"{API}/exports/colonies.ply", params=q, headers=ar)
    assert r.status_code == 200
    text = r.text
    header, body = text.split("end_header\n")
    assert "element vertex 320" in header and "element edge 480" in header
    rows = body.strip().splitlines()
    assert len(rows) == 320 + 480
    assert all(0 <= int(v) < 320 for line in rows[320:] for v in line.split())
    empty = client.get(f"{API}/exports/colonies.ply", params={"class_name": "none"}, headers=ar)
    assert "element vertex 0" in empty.text


def test_reports(client, ar, keys, new_survey, session_factory, settings):
    from services.store.models import EvaluationReport, Job

    _, sid = new_survey()
    rep_dir = settings.storage_dir / "reports" / "x"
    rep_dir.mkdir(parents=True)
    (rep_dir / "report.md").write_text("# Evaluation\nmAP 0.5\n")
    png = b"\x89PNG\r\n\x1a\n" + b"\x00" * 20
    (rep_dir / "pr.png").write_bytes(png)
    with session_factory() as s:
        job = Job(survey_id=sid, kind="evaluate", params={}, state="succeeded", progress=1.0, log="")
        s.add(job)
        s.flush()
        s.add(EvaluationReport(job_id=job.id, survey_id=sid, method="consensus", tau_values=[0.25, 0.5],
                               report={"per_class": {"Orbicella": {"ap": 0.5}}}, map=0.5,
                               counts={"gt": 10, "pred": 9}, md_path="reports/x/report.md",
                               png_paths=[str(rep_dir / "pr.png")]))
        no_report = Job(survey_id=sid, kind="pipeline", params={}, state="succeeded", progress=1.0, log="")
        s.add(no_report)
        s.commit()
        jid, other = job.id, no_report.id
    r = client.get(f"{API}/reports/{jid}", headers=ar)
    assert r.status_code == 200, r.text
    assert r.json()["map"] == 0.5 and r.json()["has_markdown"] and r.json()["plots"] == ["pr.png"]
    md = client.get(f"{API}/reports/{jid}/markdown", headers=ar)
    assert md.status_code == 200 and md.text.startswith("# Evaluation") and "markdown" in md.headers["content-type"]
    p = client.get(f"{API}/reports/{jid}/plots/pr.png", headers=ar)
    assert p.status_code == 200 and p.content == png and p.headers["content-type"] == "image/png"
    assert client.get(f"{API}/reports/{jid}/plots/nope.png", headers=ar).status_code == 404
    assert client.get(f"{API}/reports/{other}", headers=ar).status_code == 404
    assert client.get(f"{API}/reports/{jid}", headers=H(keys["b_read"])).status_code == 404
    assert [x["job_id"] for x in client.get(f"{API}/reports", params={"survey_id": sid}, headers=ar).json()] == [jid]
