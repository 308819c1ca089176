"""Issue 26 rows 5 and 10: numbers outside their documented range, booleans for numbers, blank or case-duplicate
names and impossible files are refused with a 4xx naming the field, before anything is stored or runs; reads of
the lab keep working afterwards."""
from __future__ import annotations

import json

import pytest

import data

BAD_SCALES = [1e300, 1e-320, True, 1e7, 1e-7]  # (0 and negative numbers were refused already)


def _names(detail) -> str:
    return json.dumps(detail)


@pytest.mark.parametrize("scale", BAD_SCALES)
def test_row05_survey_scale_range(sqlite_api, scale):
    http = sqlite_api.http
    sid = sqlite_api.survey()
    r = http.patch(f"/surveys/{sid}", json={"metres_per_unit": scale})
    assert r.status_code == 422, r.text
    assert "metres_per_unit" in _names(r.json()["detail"])
    site = http.get(f"/surveys/{sid}").json()["site_id"]
    r = http.post(f"/sites/{site}/surveys", json={"name": "t", "date": "2024-05-02", "metres_per_unit": scale})
    assert r.status_code == 422, r.text
    assert http.get(f"/surveys/{sid}").json()["metres_per_unit"] is None  # nothing stored
    for path in ("/colonies", f"/sites/{site}/inventory"):
        assert http.get(path).status_code == 200
    # the documented bounds themselves are fine
    for ok in (1e-6, 1e6, 1):
        r = http.patch(f"/surveys/{sid}", json={"metres_per_unit": ok})
        assert r.status_code == 200 and r.json()["metres_per_unit"] == ok


def test_row05_camera_file_scale_range(sqlite_api):
    sid = sqlite_api.survey()
    def cams(scale):
        return json.dumps({
            "format": "reeflift-cameras", "version": 1, "metres_per_unit": scale,
            "sensors": {"s": {"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240}},
            "cameras": [{"label": "img_000", "sensor": "s",
                         "pose": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 10], [0, 0, 0, 1]]}]}).encode()

    for scale in (1e300, 1e-300):
        r = sqlite_api.http.put(f"/surveys/{sid}/cameras", files={"file": ("c.json", cams(scale))})
        assert r.status_code == 422 and r.json()["detail"]["file"] == "c.json", r.text
        assert sqlite_api.http.get(f"/surveys/{sid}").json()["metres_per_unit"] is None
    r = sqlite_api.http.put(f"/surveys/{sid}/cameras", files={"file": ("c.json", cams(0.25))})
    assert r.status_code == 200, r.text
    assert sqlite_api.http.get(f"/surveys/{sid}").json()["metres_per_unit"] == 0.25


def _ply_negative_faces() -> bytes:
    return data.PLY_UNLABELLED.replace(b"element face 1", b"element face -5")


def _cameras(f="500", width="640") -> bytes:
    return data.metashape_xml().replace(b"<f>500</f>", f"<f>{f}</f>".encode()).replace(
        b'<resolution width="640"', f'<resolution width="{width}"'.encode())


def test_row10_refused_before_anything_runs(sqlite_api):
    http = sqlite_api.http
    # site names: blank, or the same name in other case
    assert http.post("/sites", json={"name": "   "}).status_code == 422
    assert http.post("/sites", json={"name": "Looe Key A"}).status_code == 201
    r = http.post("/sites", json={"name": "LOOE KEY A"})
    assert r.status_code == 409, r.text
    assert http.post("/sites", json={"name": "Looe Key A", "latitude": True}).status_code == 422
    sid = sqlite_api.survey()
    # files
    r = http.put(f"/surveys/{sid}/mesh", files={"file": ("neg.ply", _ply_negative_faces())})
    assert r.status_code == 422 and r.json()["detail"]["file"] == "neg.ply", r.text
    for f, width, element in (("-320", "640", "focal"), ("500", "1099511627776", "width")):
        r = http.put(f"/surveys/{sid}/cameras", files={"file": ("c.xml", _cameras(f, width))})
        assert r.status_code == 422, (f, width, r.text)
        assert r.json()["detail"]["file"] == "c.xml" and element in r.json()["detail"]["element"], r.text
    nan_box = json.dumps([{"id": 0, "class_id": 1, "aabb": [0, 0, 0, float("nan"), 1, 1]}]).encode()
    object_id = json.dumps([{"id": {"x": 1}, "class_id": 1, "aabb": [0, 0, 0, 1, 1, 1]}]).encode()
    for body, element in ((nan_box, "colonies[0].aabb"), (object_id, "colonies[0].id")):
        r = http.put(f"/surveys/{sid}/truth", files={"colonies": ("colonies.json", body)})
        assert r.status_code == 422 and r.json()["detail"]["element"] == element, r.text
    assert http.get(f"/surveys/{sid}/files").json() == {"items": [], "next_cursor": None}  # nothing stored
    # jobs: absurd options and missing inputs are refused at submission, no job is created
    r = http.post(f"/surveys/{sid}/jobs", json={"kind": "train_detector", "params": {"config": {"epochs": 1e12}}})
    assert r.status_code == 422 and "epochs" in r.text, r.text
    r = http.post(f"/surveys/{sid}/jobs", json={"kind": "train_detector", "params": {"config": {"epochs": True}}})
    assert r.status_code == 422 and "epochs" in r.text, r.text
    r = http.post(f"/surveys/{sid}/jobs", json={"kind": "pipeline", "params": {"score_threshold": True}})
    assert r.status_code == 422 and "score_threshold" in r.text, r.text
    r = http.post(f"/surveys/{sid}/jobs", json={"kind": "detect"})
    assert 400 <= r.status_code < 500 and "mesh" in r.text, r.text
    assert http.get("/jobs", params={"survey_id": sid}).json()["items"] == []
