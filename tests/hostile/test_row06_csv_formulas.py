"""Issue 26 row 6: CSV export cells a spreadsheet would run (= + - @ tab CR at the start) are neutralised with a
leading `'`; numbers, negative ones included, stay numbers."""
from __future__ import annotations

import csv
import io

from services.store.models import Colony, Job, Survey

FORMULAS = ['=HYPERLINK("http://evil.example","x")', "+1+1", "-2+3", "@SUM(A1)", "\tTAB", "\rCR"]


def test_row06_csv_cells_are_not_formulas(sqlite_api):
    http = sqlite_api.http
    rows = []
    for name in FORMULAS:
        site = http.post("/sites", json={"name": name})
        assert site.status_code == 201, site.text
        sv = http.post(f"/sites/{site.json()['id']}/surveys", json={"name": name, "date": "2024-05-01", "plot": name})
        assert sv.status_code == 201, sv.text
        rows.append((site.json()["id"], sv.json()["id"]))
    with sqlite_api.stack.Session() as s:
        for site_id, survey_id in rows:
            job = Job(survey_id=survey_id, kind="pipeline", params={}, state="succeeded", progress=1.0, log="")
            s.add(job)
            s.flush()
            s.add(Colony(survey_id=survey_id, site_id=site_id, job_id=job.id, method="consensus", class_id=1,
                         class_name="=cmd|' /C calc'!A0", score=0.9, xmin=-1.5, ymin=0, zmin=0, xmax=1, ymax=1, zmax=1,
                         cx=-0.25, cy=0.5, cz=0.5, surface_area=1, planar_area=1, height=1))
            assert s.get(Survey, survey_id) is not None
        s.commit()
    r = http.get("/exports/colonies.csv")
    assert r.status_code == 200
    table = list(csv.DictReader(io.StringIO(r.text)))
    assert len(table) >= len(FORMULAS)
    for row in table:
        for k, cell in row.items():
            assert not cell.startswith(("=", "+", "@", "\t", "\r")), (k, cell)
            if cell.startswith("-"):
                float(cell)  # only a number may start with a minus sign
    sites = {row["site"] for row in table}
    assert "'" + FORMULAS[0] in sites and "'-2+3" in sites
    assert {row["class_name"] for row in table} == {"'=cmd|' /C calc'!A0"}
    assert {row["xmin"] for row in table} == {"-1.5"}
