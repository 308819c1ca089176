"""Metashape / PhotoScan XML: 1.2 and 1.4/2.0 layouts written by hand, round trips, bad input."""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from core.cameras import Camera, CameraSet, Distortion, Intrinsics, look_at
from core.errors import InputError
from core.io.cameras import load_cameras
from core.io.metashape import read_metashape_xml, write_metashape_xml


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _pose(r: np.ndarray, c) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3], p[:3, 3] = r, c
    return p


def _txt(values) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(values).ravel())


def _write(tmp_path, text: str, name: str = "cameras.xml"):
    path = tmp_path / name
    path.write_text(text)
    return path


P0 = _pose(_rot("x", np.pi) @ _rot("z", 0.3), [1.0, 2.0, 10.0])
P1 = _pose(_rot("x", np.pi - 0.2) @ _rot("y", 0.1), [3.0, 2.5, 9.0])

V12 = f"""<?xml version="1.0" encoding="UTF-8"?>
<document version="1.2.0">
  <chunk label="Chunk 1" enabled="true">
    <sensors>
      <sensor id="0" label="Canon S110 (5.2 mm)" type="frame">
        <resolution width="4000" height="3000"/>
        <property name="pixel_width" value="0.0018"/>
        <property name="focal_length" value="5.2"/>
        <calibration type="frame" class="initial">
          <resolution width="4000" height="3000"/>
          <fx>2900</fx><fy>2900</fy><cx>2000</cx><cy>1500</cy>
        </calibration>
        <calibration type="frame" class="adjusted">
          <resolution width="4000" height="3000"/>
          <fx>3000.5</fx><fy>2999.5</fy><cx>2010.25</cx><cy>1490.75</cy><skew>0.5</skew>
          <k1>-0.12</k1><k2>0.03</k2><k3>-0.004</k3><p1>0.0011</p1><p2>-0.0007</p2>
        </calibration>
      </sensor>
    </sensors>
    <cameras>
      <camera id="0" label="IMG_0001" sensor_id="0" enabled="true">
        <transform>{_txt(P0)}</transform>
      </camera>
      <camera id="1" label="IMG_0002" sensor_id="0" enabled="true">
        <transform>{_txt(P1)}</transform>
      </camera>
      <camera id="2" label="IMG_0003" sensor_id="0" enabled="true"/>
    </cameras>
  </chunk>
</document>
"""


def test_v12_calibration_pose_and_unaligned(tmp_path):
    cs = load_cameras(_write(tmp_path, V12))
    assert cs.format == "metashape" and cs.format_version == "1.2.0"
    assert sorted(cs) == ["IMG_0001", "IMG_0002"] and cs.unaligned == ["IMG_0003"] and cs.disabled == []
    intr = cs["IMG_0001"].intrinsics
    # The adjusted block wins over the initial one; 1.2 uses absolute cx, cy and OpenCV's p1, p2 order.
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, intr.skew) == (
        4000, 3000, 3000.5, 2999.5, 2010.25, 1490.75, 0.5)
    assert intr.distortion == Distortion(k1=-0.12, k2=0.03, k3=-0.004, p1=0.0011, p2=-0.0007)
    np.testing.assert_allclose(cs["IMG_0001"].pose, P0, atol=1e-15)
    assert cs.up is None
    assert cs.sensors["0"]["label"] == "Canon S110 (5.2 mm)" and cs.sensors["0"]["calibration"] == "adjusted"


def _metashape_14_project(xc: np.ndarray, w, h, f, cx, cy, b1, b2, k, p) -> np.ndarray:
    """Metashape 1.4+ manual's frame camera model, written out independently of core/cameras/."""
    x, y = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    r2 = x * x + y * y
    rad = 1 + k[0] * r2 + k[1] * r2**2 + k[2] * r2**3 + k[3] * r2**4
    sc = 1 + p[2] * r2 + p[3] * r2**2
    xd = x * rad + (p[0] * (r2 + 2 * x * x) + 2 * p[1] * x * y) * sc
    yd = y * rad + (p[1] * (r2 + 2 * y * y) + 2 * p[0] * x * y) * sc
    return np.column_stack([w * 0.5 + cx + xd * f + xd * b1 + yd * b2, h * 0.5 + cy + yd * f])


S = 2.5
RC = _rot("z", 0.7) @ _rot("x", 0.2)
TC = np.array([100.0, -50.0, 20.0])
RCOMP = _rot("y", -0.4)
TCOMP = np.array([-7.0, 3.0, 1.0])
SCOMP = 0.5
R_OFF = _rot("y", 0.25)
LOC = np.array([0.3, -0.05, 0.02])


def _v2_document(version: str = "2.0.0", chunk_rotation: np.ndarray = RC) -> str:
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<document version="{version}">
  <chunk label="Reef" enabled="true">
    <sensors next_id="3">
      <sensor id="0" label="GoPro left" type="frame">
        <resolution width="4000" height="3000"/>
        <calibration type="frame" class="initial">
          <resolution width="4000" height="3000"/><f>2000</f>
        </calibration>
        <calibration type="frame" class="adjusted">
          <resolution width="4000" height="3000"/>
          <f>3000</f><cx>12.5</cx><cy>-8.25</cy><b1>1.5</b1><b2>0.25</b2>
          <k1>-0.11</k1><k2>0.02</k2><k3>0.003</k3><k4>-0.0004</k4>
          <p1>0.0012</p1><p2>-0.0004</p2><p3>0.01</p3><p4>-0.002</p4>
        </calibration>
      </sensor>
      <sensor id="1" label="GoPro right" type="frame" master_id="0">
        <resolution width="4000" height="3000"/>
        <calibration type="frame" class="adjusted">
          <resolution width="4000" height="3000"/><f>3010</f><cx>-3</cx><cy>4</cy>
        </calibration>
        <rotation>{_txt(R_OFF)}</rotation>
        <location>{_txt(LOC)}</location>
      </sensor>
      <sensor id="2" label="Sony" type="frame">
        <resolution width="6000" height="4000"/>
        <calibration type="frame" class="adjusted">
          <resolution width="6000" height="4000"/><f>5000</f><cx>0</cx><cy>0</cy>
        </calibration>
      </sensor>
    </sensors>
    <components next_id="2" active_id="0">
      <component id="0" label="Component 1"/>
      <component id="1" label="Component 2">
        <transform>
          <rotation locked="true">{_txt(RCOMP)}</rotation>
          <translation locked="true">{_txt(TCOMP)}</translation>
          <scale locked="true">{SCOMP!r}</scale>
        </transform>
      </component>
    </components>
    <cameras next_id="7" next_group_id="1">
      <group id="0" label="dive 1" type="folder">
        <camera id="0" sensor_id="0" component_id="0" label="L0001"><transform>{_txt(P0)}</transform></camera>
        <camera id="1" sensor_id="1" component_id="0" label="R0001" master_id="0"/>
        <camera id="2" sensor_id="0" component_id="0" label="L0002" enabled="false">
          <transform>{_txt(P1)}</transform></camera>
      </group>
      <camera id="3" sensor_id="2" label="S0001"><transform>{_txt(P1)}</transform></camera>
      <camera id="4" sensor_id="2" component_id="1" label="S0002"><transform>{_txt(P0)}</transform></camera>
      <camera id="5" sensor_id="2" label="S0003" enabled="0"><transform>{_txt(P0)}</transform></camera>
      <camera id="6" sensor_id="2" label="S0004"/>
    </cameras>
    <reference>LOCAL_CS["Local Coordinates (m)",LOCAL_DATUM["Local Datum",0],UNIT["metre",1]]</reference>
    <transform>
      <rotation locked="true">{_txt(chunk_rotation)}</rotation>
      <translation locked="true">{_txt(TC)}</translation>
      <scale locked="true">{S!r}</scale>
    </transform>
  </chunk>
</document>
"""


def _world(rot, scale, trans, local):
    return _pose(rot @ local[:3, :3], scale * rot @ local[:3, 3] + trans)


@pytest.mark.parametrize("version", ["1.4.0", "1.6.0", "2.0.0"])
def test_v14_v2_full_document(tmp_path, version):
    cs = read_metashape_xml(_write(tmp_path, _v2_document(version)))
    assert cs.format_version == version
    assert sorted(cs) == ["L0001", "R0001", "S0001", "S0002"]
    assert cs.unaligned == ["S0004"]
    assert sorted(cs.disabled) == ["L0002", "S0003"]  # enabled="false" and enabled="0"
    assert set(cs.sensors) == {"0", "1", "2"} and cs.sensors["2"]["cameras"] == 4
    np.testing.assert_allclose(cs.up, [0, 0, 1])

    intr = cs["L0001"].intrinsics
    assert (intr.fx, intr.fy, intr.skew, intr.cx, intr.cy) == (3001.5, 3000.0, 0.25, 2012.5, 1491.75)
    d = intr.distortion
    assert (d.k1, d.k2, d.k3, d.k4, d.p3, d.p4) == (-0.11, 0.02, 0.003, -0.0004, 0.01, -0.002)
    assert (d.p1, d.p2) == (-0.0004, 0.0012)  # Metashape's P2 is the internal p1, its P1 the internal p2

    # The chunk transform [s R | t]: rotation composed, centre scaled once; rotations stay pure.
    for label, local in [("L0001", P0), ("S0001", P1)]:
        np.testing.assert_allclose(cs[label].pose, _world(RC, S, TC, local), rtol=0, atol=1e-12)
    # A component with its own transform replaces the chunk transform for its cameras.
    np.testing.assert_allclose(cs["S0002"].pose, _world(RCOMP, SCOMP, TCOMP, P0), atol=1e-12)
    # Rig slave: camera_to_chunk(slave) = camera_to_chunk(master) @ [R_offset | location].
    slave_local = P0 @ _pose(R_OFF, LOC)
    np.testing.assert_allclose(cs["R0001"].pose, _world(RC, S, TC, slave_local), atol=1e-12)
    assert cs["R0001"].sensor == "1" and cs["R0001"].intrinsics.fy == 3010.0
    master, slave = cs["L0001"], cs["R0001"]
    np.testing.assert_allclose(slave.center, master.center + S * master.rotation @ LOC, atol=1e-12)
    for cam in cs.values():
        np.testing.assert_allclose(cam.rotation.T @ cam.rotation, np.eye(3), atol=1e-14)
        assert np.linalg.det(cam.rotation) > 0


def test_v14_projection_matches_metashape_manual(tmp_path):
    cs = read_metashape_xml(_write(tmp_path, _v2_document("1.4.0")))
    cam = cs["L0001"]
    rng = np.random.default_rng(1)
    xc = np.column_stack([rng.uniform(-0.6, 0.6, (50, 2)), np.ones(50)]) * rng.uniform(1, 20, (50, 1))
    pts = xc @ cam.rotation.T + cam.center
    want = _metashape_14_project(xc, 4000, 3000, 3000.0, 12.5, -8.25, 1.5, 0.25,
                                 (-0.11, 0.02, 0.003, -0.0004), (0.0012, -0.0004, 0.01, -0.002))
    np.testing.assert_allclose(cam.project(pts), want, atol=1e-9)


def test_scale_baked_into_rotation_is_applied_once(tmp_path):
    cs = read_metashape_xml(_write(tmp_path, _v2_document("2.0.0", chunk_rotation=S * RC)))
    np.testing.assert_allclose(cs["L0001"].pose, _world(RC, S, TC, P0), atol=1e-12)


def test_slightly_non_orthonormal_rotation_is_reorthonormalised(tmp_path):
    noisy = P0.copy()
    noisy[:3, :3] += 1e-7 * np.array([[1, -2, 0.5], [0.3, 1, -1], [2, 0, 1]])
    text = V12.replace(_txt(P0), _txt(noisy))
    cam = read_metashape_xml(_write(tmp_path, text))["IMG_0001"]
    np.testing.assert_allclose(cam.rotation @ cam.rotation.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(cam.rotation, P0[:3, :3], atol=1e-6)


def test_geographic_reference_up_is_ellipsoid_normal(tmp_path):
    # Chunk transform into ECEF near 45 N, 10 E: up is the ellipsoid normal there, not +z.
    lat, lon = np.radians(45.0), np.radians(10.0)
    normal = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    ecef = 6378137.0 * np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), 0.0])
    ecef[2] = 6356752.314245179 * np.sin(lat)
    text = V12.replace("  </chunk>", f"""    <reference>GEOGCS["WGS 84",DATUM["World Geodetic System 1984"]]</reference>
    <transform><rotation>{_txt(np.eye(3))}</rotation><translation>{_txt(ecef)}</translation>
    <scale>1</scale></transform>
  </chunk>""")
    cs = read_metashape_xml(_write(tmp_path, text))
    assert np.degrees(np.arccos(np.clip(cs.up @ normal, -1, 1))) < 0.2
    assert abs(np.linalg.norm(cs.up) - 1) < 1e-12


@pytest.mark.parametrize("stype", ["spherical", "cylindrical"])
def test_unsupported_sensor_type_is_refused_naming_type_and_count(tmp_path, stype):
    text = _v2_document().replace('label="Sony" type="frame"', f'label="Sony" type="{stype}"')
    with pytest.raises(InputError) as exc:
        read_metashape_xml(_write(tmp_path, text))
    assert stype in str(exc.value) and "4 camera" in str(exc.value)
    assert str(tmp_path / "cameras.xml") in str(exc.value) and exc.value.element == "sensor[id=2]"


# -- round trips -----------------------------------------------------------------------------------------
def _cameras() -> list[Camera]:
    a = Intrinsics(4000, 3000, 3001.25, 2998.5, 2011.5, 1493.25, 0.75,
                   Distortion(k1=-0.13, k2=0.021, k3=-0.0031, k4=0.0004, p1=0.0012, p2=-0.0008, p3=0.02, p4=-0.003))
    b = Intrinsics(1920, 1080, 1500.0, 1500.0, 960.0, 540.0)
    out = []
    for i in range(5):
        eye = [np.cos(i) * 5, np.sin(i) * 5, 10 + i]
        out.append(Camera(f"IMG_{i:04d}", a if i % 2 else b, look_at(eye, [0, 0, 0], up=[0, 1, 0]),
                          "left" if i % 2 else "right"))
    return out


@pytest.mark.parametrize("version", ["1.4.0", "2.0.0"])
@pytest.mark.parametrize("with_transform", [False, True])
def test_write_read_round_trip(tmp_path, version, with_transform):
    cams = _cameras()
    chunk = None
    if with_transform:
        chunk = _pose(3.7 * (_rot("z", 1.1) @ _rot("y", 0.3)), [4.5e5, 8.1e6, -12.0])
    path = tmp_path / "out.xml"
    write_metashape_xml(path, cams, chunk_transform=chunk, version=version)
    back = load_cameras(path)
    assert back.format_version == version and len(back) == len(cams)
    for cam in cams:
        got = back[cam.label]
        assert got.intrinsics == cam.intrinsics or np.allclose(
            [getattr(got.intrinsics, k) for k in ("fx", "fy", "cx", "cy", "skew")],
            [getattr(cam.intrinsics, k) for k in ("fx", "fy", "cx", "cy", "skew")], rtol=1e-12, atol=0)
        assert got.intrinsics.distortion == cam.intrinsics.distortion
        scale = max(1.0, np.abs(cam.pose).max())
        np.testing.assert_allclose(got.pose, cam.pose, rtol=0, atol=1e-9 * scale)


def test_writer_uses_f_equals_fy_and_b1(tmp_path):
    path = tmp_path / "out.xml"
    write_metashape_xml(path, _cameras())
    root = ET.parse(path).getroot()
    calib = root.find("chunk/sensors/sensor/calibration[f='2998.5']")
    assert calib is not None, "f = fy"
    assert float(calib.find("b1").text) == pytest.approx(3001.25 - 2998.5, abs=1e-12)
    assert float(calib.find("b2").text) == 0.75
    assert float(calib.find("cx").text) == 2011.5 - 2000 and float(calib.find("cy").text) == 1493.25 - 1500
    assert float(calib.find("p1").text) == -0.0008 and float(calib.find("p2").text) == 0.0012  # swapped


def test_round_trip_keeps_unaligned_disabled_and_sensor_labels(tmp_path):
    cs = CameraSet(_cameras(), unaligned=["U1"], disabled=["D1", "D2"],
                   sensors={"left": {"label": "Left GoPro"}})
    path = tmp_path / "out.xml"
    write_metashape_xml(path, cs)
    back = read_metashape_xml(path)
    assert back.unaligned == ["U1"] and back.disabled == ["D1", "D2"] and len(back) == 5
    labels = {s["label"] for s in back.sensors.values()}
    assert "Left GoPro" in labels


def test_writer_refuses_rational_terms(tmp_path):
    cam = Camera("A", Intrinsics(100, 100, 80.0, 80.0, 50.0, 50.0, 0.0, Distortion(d1=0.01)), np.eye(4))
    with pytest.raises(InputError, match="d1..d3"):
        write_metashape_xml(tmp_path / "x.xml", [cam])


def test_writer_refuses_a_chunk_transform_that_is_not_a_similarity(tmp_path):
    bad = np.diag([1.0, 2.0, 3.0, 1.0])
    with pytest.raises(InputError, match="chunk_transform"):
        write_metashape_xml(tmp_path / "x.xml", _cameras(), chunk_transform=bad)


# -- bad input -------------------------------------------------------------------------------------------
BAD = {
    "truncated": (lambda t: t[: len(t) // 2], "xml", "not well-formed"),
    "missing sensor": (lambda t: t.replace('label="IMG_0002" sensor_id="0"', 'label="IMG_0002" sensor_id="9"'),
                       "camera[label=IMG_0002]/@sensor_id", "missing sensor 9"),
    "nan in transform": (lambda t: t.replace(_txt(P1), _txt(P1).replace("9.0", "nan", 1)),
                         "camera[label=IMG_0002]/transform", "NaN"),
    "15 transform numbers": (lambda t: t.replace(_txt(P1), _txt(P1.ravel()[:15])),
                             "camera[label=IMG_0002]/transform", "expected 16 numbers, found 15"),
    "bad parameter": (lambda t: t.replace("<k1>-0.12</k1>", "<k1>-0.12 0.5</k1>"),
                      "sensor[id=0]/calibration/k1", "expected 1 numbers, found 2"),
    "word as parameter": (lambda t: t.replace("<fx>3000.5</fx>", "<fx>wide</fx>"),
                          "sensor[id=0]/calibration/fx", "not a number"),
    "missing focal": (lambda t: t.replace("<fx>3000.5</fx>", ""), "sensor[id=0]/calibration/fx", "missing"),
    "duplicate label": (lambda t: t.replace('label="IMG_0002"', 'label="IMG_0001"'),
                        "camera[label=IMG_0001]", "duplicate"),
    "bad last row": (lambda t: t.replace(_txt(P1), _txt(np.vstack([P1[:3], [0, 0, 1, 1]]))),
                     "camera[label=IMG_0002]/transform", "last row"),
    "scaled camera rotation": (lambda t: t.replace(_txt(P1), _txt(_pose(2 * P1[:3, :3], P1[:3, 3]))),
                               "camera[label=IMG_0002]/transform", "pure rotation"),
    "wrong root": (lambda t: t.replace("document", "project"), "project", "not a Metashape"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_names_file_and_element(tmp_path, case):
    edit, element, problem = BAD[case]
    path = _write(tmp_path, edit(V12), "bad.xml")
    with pytest.raises(InputError) as exc:
        read_metashape_xml(path)
    err = exc.value
    assert err.source == str(path) and str(path) in str(err)
    assert err.element == element, str(err)
    assert problem in err.problem, str(err)
    assert err.to_dict() == {"file": str(path), "element": element, "problem": err.problem}


def test_bad_chunk_transform_and_missing_master(tmp_path):
    text = _v2_document().replace(f"<scale locked=\"true\">{S!r}</scale>", "<scale>0 1</scale>")
    with pytest.raises(InputError) as exc:
        read_metashape_xml(_write(tmp_path, text))
    assert exc.value.element == "chunk/transform/scale"
    text = _v2_document().replace('master_id="0"/>', 'master_id="42"/>')
    with pytest.raises(InputError) as exc:
        read_metashape_xml(_write(tmp_path, text))
    assert exc.value.element == "camera[label=R0001]/@master_id" and "42" in exc.value.problem


def test_file_not_found_and_unknown_format(tmp_path):
    with pytest.raises(InputError) as exc:
        read_metashape_xml(tmp_path / "missing.xml")
    assert "not found" in str(exc.value) and "missing.xml" in str(exc.value)
    with pytest.raises(InputError) as exc:
        load_cameras(tmp_path / "missing.xml")
    assert "not found" in str(exc.value)
    junk = _write(tmp_path, "just some words\n", "notes.txt")
    with pytest.raises(InputError) as exc:
        load_cameras(junk)
    assert "unknown camera format" in str(exc.value) and str(junk) in str(exc.value)
    other_xml = _write(tmp_path, "<svg><g/></svg>", "drawing.xml")
    with pytest.raises(InputError, match="Metashape"):
        load_cameras(other_xml)


def test_nothing_but_input_errors_on_mangled_files(tmp_path):
    """Cutting the document anywhere gives an InputError, never a KeyError/IndexError/ParseError."""
    text = _v2_document()
    cuts = sorted({m.start() for m in re.finditer(r"<", text)})[::3]
    for i, cut in enumerate(cuts):
        path = _write(tmp_path, text[:cut], f"cut{i}.xml")
        try:
            read_metashape_xml(path)
        except InputError as exc:
            assert str(path) in str(exc)
