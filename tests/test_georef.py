"""Georeferencing from markers (core/georef.py): the similarity to projected, local, geographic and geocentric
CRSs, residuals per marker, a wrongly entered reference dropped, the refusals."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.georef import Georeference, crs_kind, crs_name, ecef_to_geodetic, enu_frame, georeference
from core.io.metashape import read_metashape_xml
from tests.test_markers import TARGETS, _cameras, _document, _ecef_to_geodetic, _with_references

# EPSG:32755 as Metashape writes it (WKT1, with the projection's parameters)
UTM = ('PROJCS["WGS 84 / UTM zone 55S",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,'
       'AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],'
       'UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],AUTHORITY["EPSG","4326"]],'
       'PROJECTION["Transverse_Mercator"],PARAMETER["latitude_of_origin",0],PARAMETER["central_meridian",147],'
       'PARAMETER["scale_factor",0.9996],PARAMETER["false_easting",500000],PARAMETER["false_northing",10000000],'
       'UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],AXIS["Northing",NORTH],'
       'AUTHORITY["EPSG","32755"]]')
WGS84 = 'GEOGCS["WGS 84",DATUM["World Geodetic System 1984",SPHEROID["WGS 84",6378137,298.257223563]],' \
        'AUTHORITY["EPSG","4326"]]'
ROT = Rotation.from_rotvec([0.05, -0.08, 0.9]).as_matrix()  # mostly a turn about the vertical


def _reef_ecef(scale=0.5):
    """ECEF of the targets on a reef off Cairns (world +z = the ellipsoid normal), and the frame used."""
    lat, lon = np.radians(-16.9), np.radians(145.8)
    up = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    east = np.array([-np.sin(lon), np.cos(lon), 0.0])
    north = np.cross(up, east)
    origin = 6378137.0 * up * 0.9984
    m = np.column_stack([east, north, up])
    return origin + scale * TARGETS @ m.T, origin, m


def test_crs_kind_and_name_read_wkt1_wkt2_and_compound():
    assert crs_kind(UTM) == "projected" and crs_name(UTM) == "EPSG:32755"
    assert crs_kind(WGS84) == "geographic" and crs_name(WGS84) == "EPSG:4326"
    assert crs_kind('COMPD_CS["WGS 84 + EGM96 height",' + WGS84 + ',VERT_CS["EGM96 height"]]') == "geographic"
    assert crs_kind('PROJCRS["WGS 84 / UTM zone 55S",BASEGEOGCRS["WGS 84"],ID["EPSG",32755]]') == "projected"
    assert crs_name('PROJCRS["x",BASEGEOGCRS["WGS 84"],ID["EPSG",32755]]') == "EPSG:32755"
    assert crs_kind('LOCAL_CS["Local Coordinates (m)",LOCAL_DATUM["Local Datum",0],UNIT["metre",1]]') == "local"
    assert crs_name('LOCAL_CS["Local Coordinates (m)",UNIT["metre",1]]') == "Local Coordinates (m)"
    assert crs_kind("") == "" and crs_kind('VERT_CS["x"]') == ""


def test_projected_references_give_the_similarity_and_the_vertical(tmp_path):
    """Projected references are converted (PROJ) to ground metres, not fitted in grid coordinates: a UTM grid
    metre is k ground metres (k, the point scale factor: 0.99981 here, 132 km from the central meridian)."""
    from pyproj import Proj

    refs = 0.25 * TARGETS @ ROT.T + [368200.0, 8131500.0, -4.0]
    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=_with_references(refs, UTM)))
    geo = cs.georeference
    assert geo.kind == "projected" and geo.output_crs == "EPSG:32755" and geo.origin is not None
    lon, lat = Proj("EPSG:32755")(368200.0, 8131500.0, inverse=True)
    k = Proj("EPSG:32755").get_factors(lon, lat).meridional_scale
    assert k == pytest.approx(0.99981, abs=1e-5)
    assert geo.scale == pytest.approx(0.25 / k, rel=1e-5) and cs.metres_per_unit == pytest.approx(0.25 / k, rel=1e-5)
    np.testing.assert_allclose(geo.origin[:2], [lon, lat], atol=1e-4)
    # these references are a similarity of grid coordinates, so in ground metres (grid / k horizontally,
    # heights as they are) they are not quite one: 1 - k of 0.5 m leaves ~10 micrometres
    np.testing.assert_allclose(geo.to_crs(TARGETS), refs, atol=5e-5)
    assert set(geo.residuals) == {f"target {j}" for j in range(1, 6)}
    assert all(r < 5e-5 and used for r, used in geo.residuals.values())
    # the CRS's vertical in the world frame (to 1e-4 rad: the grid's anisotropy above tilts the fit by 1.4e-5)
    np.testing.assert_allclose(cs.up, ROT.T @ [0, 0, 1], atol=1e-4)
    back = Georeference.from_dict(geo.to_dict())
    np.testing.assert_array_equal(back.matrix, geo.matrix)
    assert back.residuals == geo.residuals and back.output_crs == "EPSG:32755"


def test_a_wrong_reference_is_dropped_and_reported(tmp_path):
    refs = 0.25 * TARGETS @ ROT.T + [368200.0, 8131500.0, -4.0]
    refs[2] += [1.5, -0.5, 0.0]  # a typo in one marker's easting and northing: 1.58 m off
    cs = read_metashape_xml(_document(tmp_path, _cameras(), noise=0.2, extra=_with_references(refs, UTM)))
    geo = cs.georeference
    assert geo.residuals["target 3"][1] is False and geo.residuals["target 3"][0] == pytest.approx(1.58, rel=0.02)
    assert all(used and r < 0.01 for k, (r, used) in geo.residuals.items() if k != "target 3")
    assert "outliers dropped: target 3" in cs.georeference_summary and geo.rms < 0.01
    assert geo.scale == pytest.approx(0.25, rel=1e-3)  # 0.25 / k, k = 0.99981


@pytest.mark.parametrize("kind", ["geographic", "geocentric"])
def test_geographic_and_geocentric_references_go_through_an_enu_plane(tmp_path, kind):
    ecef, _, m = _reef_ecef()
    refs, crs = (_ecef_to_geodetic(ecef), WGS84) if kind == "geographic" else \
        (ecef, 'GEOCCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],UNIT["metre",1]]')
    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=_with_references(refs, crs)))
    geo = cs.georeference
    assert geo.kind == kind and geo.output_crs == "EPSG:4326" and geo.scale == pytest.approx(0.5, rel=1e-9)
    lonlat = geo.to_crs(TARGETS)
    want = _ecef_to_geodetic(ecef)
    np.testing.assert_allclose(lonlat[:, :2], want[:, :2], atol=1e-10)  # degrees: ~10 micrometres
    np.testing.assert_allclose(lonlat[:, 2], want[:, 2], atol=1e-5)
    # up: the ellipsoid normal at the references' mean (not quite world +z, the normal at -16.9 deg; the
    # targets sit 10 km below the surface, where geodetic and geocentric latitudes part by 0.1 deg)
    lon0, lat0, _ = geo.origin
    np.testing.assert_allclose(cs.up, m.T @ enu_frame(lon0, lat0)[2], atol=1e-9)
    assert cs.metres_per_unit == pytest.approx(0.5, rel=1e-9)


def test_ecef_to_geodetic_inverts_the_forward_formula():
    from core.georef import geodetic_to_ecef

    lon, lat, h = np.array([145.8, -3.0, 0.0]), np.array([-16.9, 51.5, 89.0]), np.array([-30.0, 120.0, 5.0])
    got = ecef_to_geodetic(geodetic_to_ecef(lon, lat, h))
    np.testing.assert_allclose(got, np.column_stack([lon, lat, h]), atol=1e-8)


def test_refusals_say_why(tmp_path):
    refs = 0.25 * TARGETS @ ROT.T + [368200.0, 8131500.0, -4.0]
    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=_with_references(refs[:2], UTM)))
    assert cs.georeference is None
    assert georeference(cs.markers, UTM) == (None, "2 triangulated marker(s) with enabled references (3 needed)")
    assert georeference(cs.markers, "")[1] == "no chunk CRS"
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]])
    cs = read_metashape_xml(_document(tmp_path, _cameras(), targets=line, extra=_with_references(line, UTM)))
    assert cs.georeference is None and georeference(cs.markers, UTM)[1] == "marker references are collinear"


def test_cameras_info_reports_the_georeference_and_each_residual(tmp_path, capsys):
    from reeflift.cli import main

    refs = 0.25 * TARGETS @ ROT.T + [368200.0, 8131500.0, -4.0]
    refs[2] += [1.5, -0.5, 0.0]
    path = _document(tmp_path, _cameras(), extra=_with_references(refs, UTM))
    assert main(["cameras", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "georeference: to EPSG:32755, scale 0.25" in out and "outliers dropped: target 3" in out
    assert "  target 3: residual 1.58 m (outlier, not used)" in out
    assert "  target 1: residual" in out


def test_a_chunk_transformed_to_geocentric_coordinates_is_georeferenced_without_markers(tmp_path):
    from core.cameras import Camera
    from core.georef import enu_frame
    from core.georef import geodetic_to_ecef

    lon, lat, h = 145.8, -16.9, -5.0
    centre = geodetic_to_ecef(np.array([lon]), np.array([lat]), np.array([h]))[0]
    rot = enu_frame(lon, lat).T  # chunk x, y, z = east, north, up
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = 0.5 * rot, centre
    cams = []
    for c in _cameras():
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rot @ c.pose[:3, :3], 0.5 * rot @ c.pose[:3, 3] + centre
        cams.append(Camera(c.label, c.intrinsics, pose, c.sensor))
    path = _document(tmp_path, cams, targets=0.5 * TARGETS @ rot.T + centre, chunk_transform=T,
                     extra=lambda chunk: ET.SubElement(chunk, "reference").__setattr__("text", WGS84))
    cs = read_metashape_xml(path)
    geo = cs.georeference
    assert geo is not None and geo.output_crs == "EPSG:4326" and geo.residuals == {}
    assert "no markers needed" in cs.georeference_summary and cs.metres_per_unit == 1.0
    got = geo.to_crs(0.5 * TARGETS @ rot.T + centre)
    want = _ecef_to_geodetic(0.5 * TARGETS @ rot.T + centre)
    np.testing.assert_allclose(got, want, atol=1e-9)
    np.testing.assert_allclose(got[0], [lon, lat, h], atol=1e-9)
