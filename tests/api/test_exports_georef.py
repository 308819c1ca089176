"""GeoJSON export in the chunk's CRS for surveys their markers georeference (cameras uploaded through HTTP),
site-local otherwise and when the exported surveys do not share one CRS."""
from __future__ import annotations

import random

import numpy as np
import pytest

from tests.api.test_colonies import colony, result_job
from tests.test_georef import UTM, WGS84, ROT, _reef_ecef
from tests.test_markers import TARGETS, _cameras, _document, _ecef_to_geodetic, _with_references

API = "/api/v1"
RING = [[0.0, 0.0], [2.0, 0.0], [2.0, 1.5], [0.0, 1.5], [0.0, 0.0]]  # mesh units, ground plane of world +z


def _survey_with(client, aw, session_factory, tmp_path, name, refs=None, crs=None, site=None):
    if site is None:
        site = client.post(f"{API}/sites", json={"name": f"geo-{name}"}, headers=aw).json()["id"]
    sid = client.post(f"{API}/sites/{site}/surveys", json={"name": name, "date": "2024-04-02"}, headers=aw).json()["id"]
    extra = _with_references(refs, crs) if refs is not None else None
    xml = _document(tmp_path, _cameras(), extra=extra, name=f"{name}.xml").read_bytes()
    r = client.put(f"{API}/surveys/{sid}/cameras", files={"file": ("cameras.xml", xml)}, headers=aw)
    assert r.status_code == 200, r.text
    with session_factory() as s:
        s.add(colony(sid, site, 0, random.Random(1), job_id=result_job(s, sid), cx=1.0, cy=0.75, cz=0.1,
                     outline={"type": "Polygon", "coordinates": [RING]}))
        s.commit()
    return sid, r.json()["files"][0]["meta"]


def _export(client, ar, params):
    r = client.get(f"{API}/exports/colonies.geojson", params=params, headers=ar)
    assert r.status_code == 200, r.text
    return r.json()


def test_geographic_markers_give_lon_lat_outlines(client, aw, ar, session_factory, tmp_path):
    ecef, _, m = _reef_ecef(0.5)
    sid, meta = _survey_with(client, aw, session_factory, tmp_path, "geographic", _ecef_to_geodetic(ecef), WGS84)
    assert meta["georeference"]["output_crs"] == "EPSG:4326" and meta["metres_per_unit"] == pytest.approx(0.5)
    gj = _export(client, ar, {"survey_id": sid})
    assert gj["crs"]["properties"]["name"] == "urn:ogc:def:crs:OGC:1.3:CRS84"
    feat = gj["features"][0]
    assert feat["properties"]["crs"] == "EPSG:4326" and feat["properties"]["units"] == "m"
    # independently: world (x, y, cz) -> ECEF the way the references were made -> geodetic
    up = np.array(meta["georeference"]["matrix"])[2, :3]
    assert np.degrees(np.arccos(up[2] / np.linalg.norm(up))) < 0.2  # the survey's up is about world +z
    origin = ecef[0] - 0.5 * TARGETS[0] @ m.T
    world = np.array([[x, y, 0.1] for x, y in RING])
    want = _ecef_to_geodetic(origin + 0.5 * world @ m.T)[:, :2]
    got = np.array(feat["geometry"]["coordinates"][0])
    # the outline's plane is the ellipsoid's tangent, 0.1 deg from world +z: a vertex 2 units out moves
    # 0.5 m * 2 * 0.0019 * 0.1 / 2 ~ 0.2 mm at most, i.e. under 2e-8 degrees
    np.testing.assert_allclose(got, want, atol=3e-8)


def test_projected_markers_give_easting_northing_and_mixed_exports_stay_local(client, aw, ar, session_factory,
                                                                              tmp_path):
    refs = 0.25 * TARGETS @ ROT.T + [368200.0, 8131500.0, -4.0]
    sid, meta = _survey_with(client, aw, session_factory, tmp_path, "utm", refs, UTM)
    gj = _export(client, ar, {"survey_id": sid})
    assert gj["crs"]["properties"]["name"] == "urn:ogc:def:crs:EPSG::32755"
    got = np.array(gj["features"][0]["geometry"]["coordinates"][0])
    # the ring lies in the plane normal to the CRS's vertical through the centroid: map its 3D points
    from core.lifting.measure import up_frame

    frame = up_frame(ROT.T @ [0, 0, 1.0])
    world = np.array(RING) @ frame[:2] + (np.array([1.0, 0.75, 0.1]) @ frame[2]) * frame[2]
    want = (0.25 * world @ ROT.T + [368200.0, 8131500.0, -4.0])[:, :2]
    # fitted in ground metres (PROJ), these grid-similar references leave ~10 micrometres (tests/test_georef.py)
    np.testing.assert_allclose(got, want, atol=1e-4)
    # a survey without references: alone it is site-local; exported with the UTM one (same site), both stay local
    site = client.get(f"{API}/surveys/{sid}", headers=ar).json()["site_id"]
    plain, meta2 = _survey_with(client, aw, session_factory, tmp_path, "plain", site=site)
    assert "georeference" not in meta2
    for params in ({"survey_id": plain}, {"site_id": site}):
        gj = _export(client, ar, params)
        assert gj["crs"]["properties"]["name"] == "reeflift:site-local"
        assert {f["properties"]["crs"] for f in gj["features"]} == {"reeflift:site-local"}
    both = _export(client, ar, {"site_id": site})["features"]
    assert {f["properties"]["survey_id"] for f in both} == {sid, plain}
    local = [f for f in both if f["properties"]["survey_id"] == sid][0]
    # 2 units x 0.25 grid metres / k (UTM's point scale factor there, 0.999819): ground metres
    assert local["geometry"]["coordinates"][0][1] == pytest.approx([0.5 / 0.999819, 0.0], abs=1e-6)
