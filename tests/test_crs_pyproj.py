"""Coordinate systems through pyproj (issue 25): the horizontal unit of a compound CRS, marker references in
compound, projected, geographic (another datum) and local CRSs as Metashape writes them (WKT1), converted by
PROJ to ground metres before the similarity is fitted."""
from __future__ import annotations

import numpy as np
import pytest
from pyproj import CRS, Transformer
from scipy.spatial.transform import Rotation

from core.georef import crs_kind, crs_linear_unit, ecef_to_geodetic, enu_frame, geodetic_to_ecef
from core.io.metashape import read_metashape_xml
from tests.test_markers import TARGETS, _cameras, _document, _with_references

# Metashape's WKT1 of EPSG:32617 + EPSG:6360 (UTM 17N metres, NAVD88 height in US survey feet): the
# vertical part's UNIT comes last, where the old parser took the whole CRS's unit from.
UTM17_NAVD88_FT = CRS.from_user_input("EPSG:32617+6360").to_wkt("WKT1_GDAL")
UTM17 = CRS.from_epsg(32617).to_wkt("WKT1_GDAL")
ED50 = CRS.from_epsg(4230).to_wkt("WKT1_GDAL")  # geographic on the International 1924 ellipsoid
LOCAL_FT = ('LOCAL_CS["Local Coordinates (ft)",LOCAL_DATUM["Local Datum",0],UNIT["US survey foot",0.304800609601219,'
            'AUTHORITY["EPSG","9003"]]]')
ROT = Rotation.from_rotvec([0.02, -0.04, 1.1]).as_matrix()
SCALE = 0.25  # ground metres per world unit
MIAMI = (-80.1, 25.2, -6.0)  # a reef off Miami, 6 m below the ellipsoid (UTM 17N)
CORSICA = (9.4, 42.1, -4.0)  # a reef off Corsica (inside ED50's area, where PROJ has its datum shift)


def _ground_ecef(site) -> np.ndarray:
    """ECEF metres of the targets: world -> ENU at `site` (lon, lat, h) by SCALE * ROT (the truth)."""
    lon, lat, h = site
    centre = geodetic_to_ecef(np.array([lon]), np.array([lat]), np.array([h]))[0]
    return centre + (SCALE * (TARGETS - TARGETS.mean(axis=0)) @ ROT.T) @ enu_frame(lon, lat)


def _refs_in(crs_wkt: str, site) -> np.ndarray:
    crs = CRS.from_wkt(crs_wkt)
    t = Transformer.from_crs("EPSG:4978", crs.to_3d() if len(crs.axis_info) == 2 else crs, always_xy=True)
    e = _ground_ecef(site)
    return np.column_stack(t.transform(e[:, 0], e[:, 1], e[:, 2]))


def test_a_compound_crs_unit_is_its_horizontal_part():
    """Today's main answered ('US survey foot', 0.3048...) here: the vertical part's unit."""
    assert crs_kind(UTM17_NAVD88_FT) == "projected"
    assert crs_linear_unit(UTM17_NAVD88_FT) == ("metre", 1.0)
    assert crs_linear_unit(LOCAL_FT)[0] == "US survey foot"
    assert crs_linear_unit(LOCAL_FT)[1] == pytest.approx(0.304800609601219)
    assert crs_linear_unit(ED50) is None  # degrees are no length


@pytest.mark.parametrize("wkt", [UTM17_NAVD88_FT, UTM17, ED50], ids=["compound-ftUS", "projected", "geographic-ED50"])
def test_earth_crs_references_give_the_ground_scale(tmp_path, wkt):
    site = CORSICA if wkt is ED50 else MIAMI
    refs = _refs_in(wkt, site)
    if wkt is UTM17_NAVD88_FT:
        utm = _refs_in(UTM17, site)
        np.testing.assert_allclose(refs[:, :2], utm[:, :2], atol=1e-6)
        # heights in US survey feet (PROJ's ballpark vertical: no geoid grid here, the unit is converted)
        np.testing.assert_allclose(refs[:, 2] * 0.304800609601219, utm[:, 2], atol=1e-6)
    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=_with_references(refs, wkt)))
    geo = cs.georeference
    assert geo is not None and geo.origin is not None, cs.georeference_summary
    # main: 0.25 * 0.3048 for the compound CRS, 0.25 * k (grid metres) for the projected one, and the
    # ED50 coordinates taken as WGS84 ones (a 100 m shift, and the wrong ellipsoid)
    assert cs.metres_per_unit == pytest.approx(SCALE, rel=1e-6)
    assert geo.rms < 1e-5 and "by PROJ" in cs.georeference_summary
    np.testing.assert_allclose(cs.up, ROT.T @ [0, 0, 1.0], atol=1e-6)
    back = geo.to_crs(TARGETS)  # world -> the output CRS
    if wkt is ED50:
        truth = ecef_to_geodetic(_ground_ecef(site))  # WGS84 lon, lat, h: the datum shift undone
        assert geo.output_crs == "EPSG:4326"
        assert np.abs(refs[:, :2] - truth[:, :2]).max() > 5e-4  # ED50 is ~100 m off WGS84 there
        np.testing.assert_allclose(back[:, :2], truth[:, :2], atol=1e-9)
    else:
        assert geo.output_crs.startswith("EPSG:")
        np.testing.assert_allclose(back, refs, atol=1e-5)


def test_local_crs_references_stay_in_their_grid_and_unit(tmp_path):
    refs = SCALE * TARGETS @ ROT.T / 0.304800609601219 + [1000.0, 2000.0, 30.0]  # feet
    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=_with_references(refs, LOCAL_FT)))
    assert cs.georeference.kind == "local" and cs.georeference.origin is None
    assert cs.metres_per_unit == pytest.approx(SCALE, rel=1e-9)
    np.testing.assert_allclose(cs.georeference.to_crs(TARGETS), refs, atol=1e-6)


def test_ecef_and_geodetic_go_through_pyproj_and_round_trip():
    lon, lat, h = np.array([145.8, -80.1, 0.0]), np.array([-16.9, 25.2, 89.9]), np.array([-30.0, 12.0, 5.0])
    e = geodetic_to_ecef(lon, lat, h)
    want = np.column_stack(Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True).transform(lon, lat, h))
    np.testing.assert_allclose(e, want, atol=1e-9)
    np.testing.assert_allclose(ecef_to_geodetic(e), np.column_stack([lon, lat, h]), atol=1e-8)
