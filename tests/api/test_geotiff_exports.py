"""GET /surveys/{id}/exports/{ortho,dem,colonies}.tif through real HTTP (SQLite and PostgreSQL): the `tiny`
survey's true colonies as its current result, the GeoTIFFs opened with rasterio (local frame, metres, the
transform at the asked resolution, every colony pixel on its outline), and the refusals."""
from __future__ import annotations

import numpy as np
import pytest
import rasterio
from data import H
from rasterio.io import MemoryFile
from shapely.geometry import Point

from test_colonies import result_job
from test_survey_exports import _store_colonies, _truth, _upload, reef, settings  # noqa: F401 (fixtures)
from core.lifting.measure import estimate_up
from core.lifting.outline import facet_outline
from core.survey import load_survey

API = "/api/v1"


@pytest.fixture(scope="module")
def survey(client, keys, session_factory, reef):  # noqa: F811
    aw = H(keys["a_write"])
    site = client.post(f"{API}/sites", json={"name": "geotiff"}, headers=aw).json()["id"]
    sid = client.post(f"{API}/sites/{site}/surveys", json={"name": "plot", "date": "2025-01-01"}, headers=aw).json()["id"]
    _upload(client, aw, sid, reef / "a")
    assert client.patch(f"{API}/surveys/{sid}", json={"metres_per_unit": 0.5}, headers=aw).status_code == 200
    with session_factory() as s:
        ids = _store_colonies(s, sid, site, reef / "a")
        s.commit()
    return sid, ids


def _open(content: bytes):
    mem = MemoryFile(content)
    return mem, mem.open()


def test_colony_raster_pixels_fall_on_their_outlines(client, keys, survey, reef):
    sid, ids = survey
    r = client.get(f"{API}/surveys/{sid}/exports/colonies.tif", params={"res_mm": 20}, headers=H(keys["a_read"]))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/tiff" and r.headers["x-reeflift-frame"] == "local"
    mem, ds = _open(r.content)
    with mem, ds:
        assert ds.crs is None and "local frame" in ds.tags()["REEFLIFT_FRAME"]
        assert ds.transform.a == pytest.approx(0.02) and ds.transform.e == pytest.approx(-0.02)
        assert ds.nodata == -1
        raster = ds.read(1)
        s = load_survey(reef / "a")
        up = estimate_up(s.cameras.values(), camera_set_up=getattr(s.cameras, "up", None))
        face_colony, truth = _truth(reef / "a")
        seen = 0
        for t in truth:
            rows, cols = np.nonzero(raster == ids[t["id"]])
            if len(rows) == 0:
                continue  # hidden under others from above
            seen += 1
            outline = facet_outline(s.mesh, np.flatnonzero(face_colony == t["id"]), up)  # mesh units
            xs, ys = rasterio.transform.xy(ds.transform, rows, cols)
            # map metres -> the ground plane's mesh units (0.5 m per unit), the frame of the outline
            grown = outline.buffer(1e-9)
            inside = [grown.contains(Point(x / 0.5, y / 0.5)) for x, y in zip(xs, ys)]
            assert all(inside), (t["id"], sum(inside), len(inside))
        assert seen >= 0.8 * len(truth)


def test_ortho_and_dem(client, keys, survey):
    sid, _ = survey
    ar = H(keys["a_read"])
    r = client.get(f"{API}/surveys/{sid}/exports/dem.tif", params={"res_mm": 25}, headers=ar)
    assert r.status_code == 200, r.text
    mem, ds = _open(r.content)
    with mem, ds:
        dem = ds.read(1)
        assert ds.dtypes[0] == "float32" and np.isfinite(dem).mean() > 0.5 and ds.transform.a == pytest.approx(0.025)
        assert ds.tags()["REEFLIFT_HEIGHT_UNIT"] == "m"
    r = client.get(f"{API}/surveys/{sid}/exports/ortho.tif", params={"res_mm": 25, "images": False}, headers=ar)
    assert r.status_code == 200, r.text
    mem, ds = _open(r.content)
    with mem, ds:
        assert ds.count == 3 and ds.read().std() > 5 and (ds.width, ds.height) == dem.shape[::-1]


def test_refusals(client, keys, survey, new_survey, session_factory):
    ar = H(keys["a_read"])
    site, sid = new_survey()
    with session_factory() as s:
        result_job(s, sid)
        s.commit()
    for kind in ("ortho", "dem", "colonies"):
        r = client.get(f"{API}/surveys/{sid}/exports/{kind}.tif", headers=ar)
        assert r.status_code == 409 and "metres_per_unit" in r.json()["detail"], r.text
    r = client.get(f"{API}/surveys/{survey[0]}/exports/dem.tif", params={"res_mm": 0.01}, headers=ar)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "res_mm"], r.text
    assert client.get(f"{API}/surveys/{survey[0]}/exports/dem.tif", headers=H(keys["b_read"])).status_code == 404
