"""`CameraSet.metres_per_unit` from Metashape transforms and CRSs, camera JSON, COLMAP, `cameras info`."""
from __future__ import annotations

import json

import numpy as np
import pytest

from core.cameras import Camera, CameraSet, FileReference, Intrinsics, look_at
from core.errors import InputError
from core.io.camjson import read_camera_json, write_camera_json
from core.io.cameras import load_cameras
from core.io.colmap import write_colmap_model
from core.io.metashape import read_metashape_xml, write_metashape_xml
from reeflift.cli import main

LOCAL_M = 'LOCAL_CS["Local Coordinates (m)",LOCAL_DATUM["Local Datum",0],UNIT["metre",1,AUTHORITY["EPSG","9001"]]]'
LOCAL_FT = ('LOCAL_CS["Local Coordinates (ft)",LOCAL_DATUM["Local Datum",0],'
            'UNIT["US survey foot",0.304800609601219,AUTHORITY["EPSG","9003"]]]')
WGS84 = 'GEOGCS["WGS 84",DATUM["World Geodetic System 1984",SPHEROID["WGS 84",6378137,298.257223563]],UNIT["degree",0.01745329251994328]]'


def _document(transform: str = "", reference: str = "", components: str = "", version: str = "1.4.0") -> str:
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<document version="{version}">
  <chunk label="Chunk 1" enabled="true">
    <sensors>
      <sensor id="0" label="cam" type="frame">
        <resolution width="4000" height="3000"/>
        <calibration type="frame" class="adjusted">
          <resolution width="4000" height="3000"/><f>3000</f>
        </calibration>
      </sensor>
    </sensors>
    {components}
    <cameras>
      <camera id="0" label="A" sensor_id="0" {'component_id="0"' if components else ''}>
        <transform>1 0 0 0 0 -1 0 0 0 0 -1 0 0 0 0 1</transform>
      </camera>
      <camera id="1" label="B" sensor_id="0" {'component_id="0"' if components else ''}>
        <transform>1 0 0 2 0 -1 0 0 0 0 -1 0 0 0 0 1</transform>
      </camera>
    </cameras>
    {transform}
    {f'<reference>{reference}</reference>' if reference else ''}
  </chunk>
</document>
"""


def _transform(scale: float, translation=(0.0, 0.0, 0.0)) -> str:
    t = " ".join(repr(float(v)) for v in translation)
    return (f"<transform><rotation locked=\"true\">1 0 0 0 1 0 0 0 1</rotation>"
            f"<translation locked=\"true\">{t}</translation><scale locked=\"true\">{scale!r}</scale></transform>")


def _read(tmp_path, text: str):
    path = tmp_path / "cameras.xml"
    path.write_text(text)
    return read_metashape_xml(path)


def test_no_transform_is_unknown(tmp_path):
    cs = _read(tmp_path, _document())
    assert cs.metres_per_unit is None and "unknown" in cs.metres_per_unit_source
    # Poses stay in internal units: the two centres 2 units apart.
    assert np.linalg.norm(cs["A"].center - cs["B"].center) == pytest.approx(2.0)


def test_chunk_scale_gives_metric_poses(tmp_path):
    """The reader applies s to the poses, so the world frame (and a mesh exported in it) is in metres."""
    cs = _read(tmp_path, _document(_transform(12.354), LOCAL_M))
    assert cs.metres_per_unit == 1.0
    assert "12.354" in cs.metres_per_unit_source and "metre" in cs.metres_per_unit_source
    assert np.linalg.norm(cs["A"].center - cs["B"].center) == pytest.approx(2.0 * 12.354)


def test_component_transform_2x(tmp_path):
    comps = f"""<components next_id="1" active_id="0"><component id="0" label="Component 1">
      {_transform(0.25)}</component></components>"""
    cs = _read(tmp_path, _document(components=comps, reference=LOCAL_M, version="2.0.0"))
    assert cs.metres_per_unit == 1.0 and "0.25" in cs.metres_per_unit_source


def test_local_crs_in_feet(tmp_path):
    cs = _read(tmp_path, _document(_transform(3.0), LOCAL_FT))
    assert cs.metres_per_unit == pytest.approx(0.304800609601219)
    assert "US survey foot" in cs.metres_per_unit_source


def test_geographic_crs_is_geocentric_metres(tmp_path):
    cs = _read(tmp_path, _document(_transform(2.5, (4e6, 3e6, 3.5e6)), WGS84))
    assert cs.metres_per_unit == 1.0 and "geocentric" in cs.metres_per_unit_source


@pytest.mark.parametrize("wkt", [
    'GEOGRAPHICCRS["WGS 84",DATUM["World Geodetic System 1984",ELLIPSOID["WGS 84",6378137,298.257223563]],'
    'CS[ellipsoidal,2],ANGLEUNIT["degree",0.0174532925199433]]',
    'PROJECTEDCRS["WGS 84 / UTM zone 55S",BASEGEOGCRS["WGS 84",DATUM["World Geodetic System 1984",'
    'ELLIPSOID["WGS 84",6378137,298.257223563]]],CONVERSION["UTM zone 55S"],LENGTHUNIT["metre",1]]'])
def test_wkt2_long_keywords_are_earth_frames(tmp_path, wkt):
    # the reader and the georeference share core.georef.crs_kind: WKT2's long keywords are earth CRSs too
    cs = _read(tmp_path, _document(_transform(2.5, (4e6, 3e6, 3.5e6)), wkt))
    assert cs.metres_per_unit == 1.0 and "geocentric" in cs.metres_per_unit_source


def test_transform_without_crs_assumes_metres_and_says_so(tmp_path):
    cs = _read(tmp_path, _document(_transform(2.0)))
    assert cs.metres_per_unit == 1.0 and "assumed" in cs.metres_per_unit_source


def test_bad_crs_unit_is_refused(tmp_path):
    with pytest.raises(InputError) as exc:
        _read(tmp_path, _document(_transform(2.0), LOCAL_M.replace('"metre",1', '"metre",0')))
    assert exc.value.element == "chunk/reference"


def test_wkt2_length_unit_and_one_parser_for_reader_and_georeference(tmp_path):
    """The reader's metres per unit and a georeference's CRS unit come from one parser (core.georef):
    a WKT2 LENGTHUNIT counts, angular units never do, a factor that is no positive number is refused."""
    from core.georef import crs_linear_unit, crs_unit_factor

    eng_ft = 'ENGCRS["Site grid",EDATUM["Local"],CS[Cartesian,2],LENGTHUNIT["foot",0.3048]]'
    cs = _read(tmp_path, _document(_transform(3.0), eng_ft))
    assert cs.metres_per_unit == pytest.approx(0.3048) and "'foot'" in cs.metres_per_unit_source
    assert crs_unit_factor(eng_ft) == pytest.approx(0.3048) and crs_linear_unit(LOCAL_FT)[0] == "US survey foot"
    assert crs_linear_unit(WGS84) is None and crs_unit_factor(WGS84) == 1.0  # degrees are not a length
    bad = LOCAL_M.replace('"metre",1', '"metre",1e')
    assert crs_unit_factor(bad) == 1.0
    with pytest.raises(InputError) as exc:
        _read(tmp_path, _document(_transform(2.0), bad))
    assert exc.value.element == "chunk/reference" and "expected > 0" in exc.value.problem


def _cameras(mpu=None) -> CameraSet:
    intr = Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0)
    cams = [Camera(n, intr, look_at([i, 0.0, 5.0], [i, 0.0, 0.0], up=[0, 1.0, 0])) for i, n in enumerate("AB")]
    return CameraSet(cams, reference=FileReference(metres_per_unit=mpu, metres_per_unit_source="test" if mpu else ""))


@pytest.mark.parametrize("mpu", [None, 1.0, 0.25])
def test_metashape_writer_round_trips_the_scale(tmp_path, mpu):
    write_metashape_xml(tmp_path / "c.xml", _cameras(mpu))
    back = read_metashape_xml(tmp_path / "c.xml")
    assert back.metres_per_unit == mpu
    np.testing.assert_allclose(back["B"].center, [1.0, 0.0, 5.0], atol=1e-12)


@pytest.mark.parametrize("mpu", [None, 0.25])
def test_camera_json_round_trips_the_scale(tmp_path, mpu):
    write_camera_json(tmp_path / "c.json", _cameras(mpu))
    data = json.loads((tmp_path / "c.json").read_text())
    assert "metres_per_unit" in data and data["metres_per_unit"] == mpu
    back = read_camera_json(tmp_path / "c.json")
    assert back.metres_per_unit == mpu
    assert back.metres_per_unit_source == ("test" if mpu else "unknown: the camera JSON gives no metres_per_unit")


@pytest.mark.parametrize("value", [0, -1.5, "1", True, float("nan")])
def test_camera_json_bad_scale_is_refused(tmp_path, value):
    write_camera_json(tmp_path / "c.json", _cameras(0.5))
    data = json.loads((tmp_path / "c.json").read_text())
    data["metres_per_unit"] = value
    (tmp_path / "c.json").write_text(json.dumps(data))
    with pytest.raises(InputError) as exc:
        read_camera_json(tmp_path / "c.json")
    assert exc.value.element == "metres_per_unit"


def test_colmap_has_no_scale(tmp_path):
    write_colmap_model(tmp_path / "m", _cameras(0.5))
    cs = load_cameras(tmp_path / "m")
    assert cs.metres_per_unit is None and "COLMAP" in cs.metres_per_unit_source


def test_info_shows_scale_and_source(tmp_path, capsys):
    path = tmp_path / "cameras.xml"
    path.write_text(_document(_transform(12.354), LOCAL_M))
    assert main(["cameras", "info", str(path)]) == 0
    out = capsys.readouterr().out
    # one plain sentence: the scale, then where it came from
    assert "scale:    1 m per model unit, the chunk transform (scale 12.354) places the model in a coordinate system" in out
    path.write_text(_document())
    assert main(["cameras", "info", str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["metres_per_unit"] is None and s["metres_per_unit_source"].startswith("unknown")
    assert main(["cameras", "info", str(path)]) == 0
    assert "scale:    unknown, so lengths stay in model units: the chunk has no transform" in capsys.readouterr().out


def test_camera_set_refuses_bad_scale():
    with pytest.raises(ValueError):
        FileReference(metres_per_unit=0.0)
    with pytest.raises(AttributeError):
        CameraSet([]).metres_per_unit = 0.5  # the record is the one place a scale is given
