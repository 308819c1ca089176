"""Colony inventory: filters, sorting, keyset pagination (stable while rows are added), detail, per-site
inventory, survey comparison, exports and reports. Colony rows are inserted directly via the ORM."""
from __future__ import annotations

import json
import random

import pytest
from data import H

pytestmark = pytest.mark.both_databases  # filters, sorting and keyset pagination are SQL that differs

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


def result_job(session, survey_id, kind="pipeline", state="succeeded") -> int:
    """A finished job of the survey (the colonies a test inserts are this job's: its result)."""
    from services.store.models import Job

    job = Job(survey_id=survey_id, kind=kind, params={}, state=state, progress=1.0, log="")
    session.add(job)
    session.flush()
    return job.id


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
        j1, j2, jb = result_job(s, s1), result_job(s, s2), result_job(s, bs)
        s.add_all([colony(s1, site, i, rng, job_id=j1) for i in range(120)])
        s.add_all([colony(s2, site, i, rng, job_id=j2) for i in range(80)])
        s.add_all([colony(bs, bsite, i, rng, job_id=jb) for i in range(10)])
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
        job = result_job(s, sid)
        s.add_all([colony(sid, site, i, rng, job_id=job) for i in range(50)])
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
                s.add_all([colony(sid, site, 1000 + added + k, rng, job_id=job) for k in range(3)])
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
        b_job = s.scalar(select(Colony.job_id).where(Colony.survey_id == inventory["bs"]).limit(1))
    assert client.get(f"{API}/colonies/{bid}", headers=ar).status_code == 404
    # naming another lab's job shows none of its colonies (listings, exports)
    assert _all(client, ar, {"job_id": b_job})[0] == []
    csv = client.get(f"{API}/exports/colonies.csv", params={"job_id": b_job}, headers=ar).text.strip().splitlines()
    assert len(csv) == 1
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
    assert lines[0].startswith("site,survey,survey_date,plot,id,survey_id,site_id") and len(lines) == 41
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
    assert [x["job_id"] for x in client.get(f"{API}/reports", params={"survey_id": sid}, headers=ar).json()["items"]] \
        == [jid]


def _one(client, h, sid):
    items, _ = _all(client, h, {"survey_id": sid})
    assert len(items) == 1
    return items[0]


def test_units_follow_the_survey_scale_with_no_rerun(client, aw, ar, session_factory):
    """Stored in mesh units; every output converts with the survey's current scale and says its units."""
    from services.store.models import Colony, Detection, DetectionLift, Job

    site = client.post(f"{API}/sites", json={"name": "units-site"}, headers=aw).json()["id"]
    sid = client.post(f"{API}/sites/{site}/surveys", json={"name": "u", "date": "2024-06-01"}, headers=aw).json()
    assert sid["metres_per_unit"] is None and sid["units"] == "model"
    sid = sid["id"]
    stored = dict(xmin=2.0, ymin=4.0, zmin=-1.0, xmax=6.0, ymax=8.0, zmax=3.0, cx=4.0, cy=6.0, cz=1.0,
                  surface_area=32.0, planar_area=16.0, height=4.0, max_diameter=5.0, perpendicular_width=3.0,
                  hemi_ellipsoid_volume=64.0, convex_hull_volume=48.0, rugosity=2.0, n_views=3, n_faces=10,
                  footprint=[[2.0, 4.0], [6.0, 4.0], [6.0, 8.0], [2.0, 8.0]])
    with session_factory() as s:
        job = Job(survey_id=sid, kind="pipeline", params={}, state="succeeded")
        s.add(job)
        s.flush()
        col = Colony(survey_id=sid, site_id=site, job_id=job.id, method="consensus", class_id=2,
                     class_name="Orbicella", score=0.9, **stored)
        det = Detection(survey_id=sid, set_name="d", image_name="a.jpg", class_id=2, class_name="Orbicella",
                        x0=1, y0=1, x1=5, y1=5, score=0.9)
        s.add_all([col, det])
        s.flush()
        s.add(DetectionLift(detection_id=det.id, job_id=job.id, colony_id=col.id))
        s.commit()
        cid = col.id
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["units"] == "model" and sum("scale unknown" in w for w in summ["warnings"]) == 1

    def outputs():
        page = _one(client, ar, sid)
        detail = client.get(f"{API}/colonies/{cid}", headers=ar).json()
        csv_text = client.get(f"{API}/exports/colonies.csv", params={"survey_id": sid}, headers=ar).text
        import csv as _csv
        import io as _io

        csv_row = list(_csv.DictReader(_io.StringIO(csv_text)))[0]
        feat = json.loads(client.get(f"{API}/exports/colonies.geojson", params={"survey_id": sid}, headers=ar).text)
        inv = client.get(f"{API}/sites/{site}/inventory", headers=ar).json()["surveys"][0]
        return page, detail, csv_row, feat["features"][0], inv

    page, detail, row, feat, inv = outputs()
    for k, v in stored.items():
        assert page[k] == v, k
    assert page["units"] == detail["units"] == row["units"] == feat["properties"]["units"] == inv["units"] == "model"
    assert float(row["planar_area"]) == 16.0

    r = client.patch(f"{API}/surveys/{sid}", json={"metres_per_unit": 0.25}, headers=aw)
    assert r.status_code == 200 and r.json()["units"] == "m" and r.json()["metres_per_unit_source"] == "user"
    page, detail, row, feat, inv = outputs()
    assert page["units"] == detail["units"] == row["units"] == feat["properties"]["units"] == inv["units"] == "m"
    for k in ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax", "cx", "cy", "cz", "height", "max_diameter",
              "perpendicular_width"):
        assert page[k] == pytest.approx(stored[k] * 0.25) and float(row[k]) == pytest.approx(stored[k] * 0.25), k
    for k in ("surface_area", "planar_area"):
        assert page[k] == pytest.approx(stored[k] * 0.0625) and detail[k] == pytest.approx(stored[k] * 0.0625), k
    for k in ("hemi_ellipsoid_volume", "convex_hull_volume"):
        assert page[k] == pytest.approx(stored[k] * 0.25 ** 3), k
    assert page["rugosity"] == 2.0 and page["n_faces"] == 10 and page["score"] == 0.9
    assert page["footprint"][1] == [1.5, 1.0]
    assert feat["geometry"]["coordinates"][0][2] == [1.5, 2.0]
    assert inv["planar_area"] == pytest.approx(1.0) and inv["classes"][0]["surface_area"] == pytest.approx(2.0)
    summ = client.get(f"{API}/surveys/{sid}/summary", headers=ar).json()
    assert summ["units"] == "m" and not any("scale unknown" in w for w in summ["warnings"])
    with session_factory() as s:  # stored figures untouched
        assert s.get(Colony, cid).planar_area == 16.0
    # null clears the scale: model units again
    assert client.patch(f"{API}/surveys/{sid}", json={"metres_per_unit": None}, headers=aw).json()["units"] == "model"
    assert _one(client, ar, sid)["planar_area"] == 16.0


@pytest.mark.parametrize("bad", [0, -1.5, "x", "Infinity"])
def test_bad_scale_is_422(client, aw, new_survey, bad):
    site, sid = new_survey()
    r = client.post(f"{API}/sites/{site}/surveys", json={"name": "s", "date": "2024-01-01", "metres_per_unit": bad},
                    headers=aw)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "metres_per_unit"
    body = '{"metres_per_unit": %s}' % (bad if isinstance(bad, (int, float)) else json.dumps(bad))
    r = client.patch(f"{API}/surveys/{sid}", content=body, headers={**aw, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text


def test_scale_on_create_and_comparison_units(client, aw, ar):
    site = client.post(f"{API}/sites", json={"name": "units-compare"}, headers=aw).json()["id"]
    a = client.post(f"{API}/sites/{site}/surveys", json={"name": "a", "date": "2023-01-01", "metres_per_unit": 0.5},
                    headers=aw).json()
    b = client.post(f"{API}/sites/{site}/surveys", json={"name": "b", "date": "2024-01-01"}, headers=aw).json()
    assert a["metres_per_unit"] == 0.5 and a["units"] == "m" and a["metres_per_unit_source"] == "user"
    cmp = client.get(f"{API}/sites/{site}/compare", params={"survey_a": a["id"], "survey_b": b["id"]},
                     headers=ar).json()
    assert cmp["units"] == "model" and any("scale unknown" in w for w in cmp["warnings"])
    client.patch(f"{API}/surveys/{b['id']}", json={"metres_per_unit": 0.5}, headers=aw)
    cmp = client.get(f"{API}/sites/{site}/compare", params={"survey_a": a["id"], "survey_b": b["id"]},
                     headers=ar).json()
    assert cmp["units"] == "m" and cmp["warnings"] == []


def test_client_colony_table_says_units_and_never_calls_model_units_metres(client, aw, keys, session_factory,
                                                                           capsys):
    import argparse

    from reeflift.commands.client import _colonies_list
    from services.client import Client

    site = client.post(f"{API}/sites", json={"name": "client-units"}, headers=aw).json()["id"]
    sid = client.post(f"{API}/sites/{site}/surveys", json={"name": "c", "date": "2024-01-01"}, headers=aw).json()["id"]
    with session_factory() as s:
        s.add(colony(sid, site, 0, random.Random(3), planar_area=4.0, surface_area=8.0, height=2.0,
                     job_id=result_job(s, sid)))
        s.commit()
    args = argparse.Namespace(survey_id=sid, class_name=None, job_id=None, limit=0, json=False)
    with Client(str(client.base_url), keys["a_read"], transport=client._transport) as c:
        _colonies_list(c, args)
        out = capsys.readouterr()
        header = out.out.splitlines()[0]
        assert "(m^2)" not in header and "(m)" not in header and all(f"{name} ({unit})" in header for name, unit in
                                          (("planar area", "model^2"), ("surface area", "model^2"), ("height", "model")))
        assert "4.0000" in out.out and f"survey {sid}: scale unknown" in out.err
        client.patch(f"{API}/surveys/{sid}", json={"metres_per_unit": 0.5}, headers=aw)
        _colonies_list(c, args)
        out = capsys.readouterr()
        header = out.out.splitlines()[0]
        assert "1.0000" in out.out and "scale unknown" not in out.err and "model" not in header
        assert all(f"{name} ({unit})" in header for name, unit in
                   (("planar area", "m^2"), ("surface area", "m^2"), ("height", "m")))

def test_each_survey_has_one_current_result(client, aw, ar, keys, new_survey, session_factory):
    """Two identical pipeline jobs no longer double the inventory; PUT /current picks the one that counts."""
    site, sid = new_survey(date="2023-01-01")
    _, other_survey = new_survey()
    with session_factory() as s:
        first, second = result_job(s, sid), result_job(s, sid)
        failed = result_job(s, sid, state="failed")
        evaluate = result_job(s, sid, kind="evaluate")
        foreign = result_job(s, other_survey)
        for job, n in ((first, 30), (second, 30), (failed, 5)):  # a failed job's partial rows count for nothing
            s.add_all([colony(sid, site, i, random.Random(job), job_id=job) for i in range(n)])
        s.add_all([colony(sid, site, i, random.Random(9), job_id=second, class_name="Extra") for i in range(4)])
        s.commit()
    inv = lambda **p: next(x for x in client.get(f"{API}/sites/{site}/inventory", params=p,  # noqa: E731
                                                 headers=ar).json()["surveys"] if x["survey_id"] == sid)
    listed = lambda **p: _all(client, ar, {"survey_id": sid, "limit": 1000, **p})[0]  # noqa: E731
    csv_rows = lambda **p: len(client.get(f"{API}/exports/colonies.csv", params={"survey_id": sid, **p},  # noqa: E731
                                          headers=ar).text.strip().splitlines()) - 1

    # default: the latest succeeded pipeline job
    cur = client.get(f"{API}/surveys/{sid}/current", headers=ar).json()
    assert cur == {"survey_id": sid, "job_id": second, "chosen": False, "n_colonies": 34, "edits": 0,
                   "edits_carried": None, "edits_not_carried": None}
    assert inv()["count"] == 34 and {c["job_id"] for c in listed()} == {second} and csv_rows() == 34

    # choose the first job: every view follows
    r = client.put(f"{API}/surveys/{sid}/current", json={"job_id": first}, headers=aw)
    assert r.status_code == 200, r.text
    assert r.json() == {"survey_id": sid, "job_id": first, "chosen": True, "n_colonies": 30, "edits": 0,
                       "edits_carried": None, "edits_not_carried": None}
    assert inv()["count"] == 30 and {c["job_id"] for c in listed()} == {first} and csv_rows() == 30
    geo = client.get(f"{API}/exports/colonies.geojson", params={"survey_id": sid}, headers=ar).json()
    assert {f["properties"]["job_id"] for f in geo["features"]} == {first}
    ply = client.get(f"{API}/exports/colonies.ply", params={"survey_id": sid}, headers=ar).text
    assert f"element vertex {8 * 30}" in ply
    # `?job_id=` asks for another job's colonies
    assert inv(job_id=second)["count"] == 34 and len(listed(job_id=second)) == 34 and csv_rows(job_id=second) == 34
    # comparison of the survey with itself: its current result against another job of it
    cmp = client.get(f"{API}/sites/{site}/compare", params={"survey_a": sid, "survey_b": sid, "job_b": second},
                     headers=ar).json()
    assert cmp["total"]["count_a"] == 30 and cmp["total"]["count_b"] == 34
    bad = client.get(f"{API}/sites/{site}/compare", params={"survey_a": sid, "survey_b": sid, "job_b": foreign},
                     headers=ar)
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"][-1] == "job_b"

    # only a succeeded colony-producing job of this survey can be the current result
    for job, status in ((failed, 409), (evaluate, 422), (foreign, 422), (999999, 422)):
        r = client.put(f"{API}/surveys/{sid}/current", json={"job_id": job}, headers=aw)
        assert r.status_code == status, (job, r.text)
    assert client.get(f"{API}/surveys/{sid}/current", headers=ar).json()["job_id"] == first  # unchanged
    assert client.put(f"{API}/surveys/{sid}/current", json={"job_id": first}, headers=ar).status_code == 403
    assert client.put(f"{API}/surveys/{sid}/current", json={"job_id": first},
                      headers=H(keys["b_write"])).status_code == 404
    # back to the default
    r = client.put(f"{API}/surveys/{sid}/current", json={"job_id": None}, headers=aw)
    assert r.status_code == 200 and r.json()["job_id"] == second and not r.json()["chosen"]

    # a survey with no succeeded pipeline job has no result
    empty_site, empty = new_survey()
    with session_factory() as s:
        j = result_job(s, empty, state="failed")
        s.add_all([colony(empty, empty_site, i, random.Random(1), job_id=j) for i in range(3)])
        s.commit()
    assert client.get(f"{API}/surveys/{empty}/current", headers=ar).json()["job_id"] is None
    assert _all(client, ar, {"survey_id": empty})[0] == []


def test_exports_carry_outlines_site_and_survey_date(client, aw, ar, session_factory):
    """GeoJSON features are the colonies' planar outlines (holes kept), scaled like every figure; CSV and GeoJSON rows
    say their site, survey and survey date."""
    import csv as _csv
    import io as _io

    site = client.post(f"{API}/sites", json={"name": "outline-site"}, headers=aw).json()["id"]
    sid = client.post(f"{API}/sites/{site}/surveys", json={"name": "spring", "date": "2024-04-02", "plot": "T2",
                                                          "metres_per_unit": 0.5}, headers=aw).json()["id"]
    ring = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]]
    hole = [[1.0, 1.0], [1.0, 3.0], [3.0, 3.0], [3.0, 1.0], [1.0, 1.0]]
    with session_factory() as s:
        c = colony(sid, site, 0, random.Random(5), job_id=result_job(s, sid),
                   outline={"type": "Polygon", "coordinates": [ring, hole]}, outline_area=12.0, perimeter=24.0)
        s.add(c)
        s.commit()
    feat = client.get(f"{API}/exports/colonies.geojson", params={"survey_id": sid}, headers=ar).json()["features"][0]
    assert feat["geometry"]["type"] == "Polygon" and len(feat["geometry"]["coordinates"]) == 2  # the hole is kept
    assert feat["geometry"]["coordinates"][1][2] == [1.5, 1.5]  # x 0.5 m per unit
    p = feat["properties"]
    assert (p["site"], p["survey"], p["survey_date"], p["plot"]) == ("outline-site", "spring", "2024-04-02", "T2")
    assert p["outline_area"] == pytest.approx(3.0) and p["perimeter"] == pytest.approx(12.0) and p["units"] == "m"
    row = list(_csv.DictReader(_io.StringIO(client.get(f"{API}/exports/colonies.csv", params={"survey_id": sid},
                                                       headers=ar).text)))[0]
    assert row["site"] == "outline-site" and row["survey_date"] == "2024-04-02" and float(row["perimeter"]) == 12.0
    assert row["plot"] == "T2"
    page = client.get(f"{API}/colonies", params={"survey_id": sid}, headers=ar).json()["items"][0]
    assert page["outline"]["coordinates"][0][1] == [2.0, 0.0] and page["outline_area"] == pytest.approx(3.0)
