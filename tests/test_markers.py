"""Markers and scale bars: triangulation through fisheye and rolling-shutter rays, the scale they give."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.cameras import Camera, CameraSet, Distortion, Intrinsics, RollingShutter, look_at
from core.errors import InputError
from core.io.metashape import read_metashape_xml, write_metashape_xml
from core.markers import closest_point_to_rays, triangulate
from reeflift.cli import main

FRAME = Intrinsics(4000, 3000, 2900.0, 2905.0, 2011.5, 1493.0, 0.4,
                   Distortion(k1=-0.12, k2=0.03, k3=-0.004, p1=0.0006, p2=-0.0004))
FISHEYE = Intrinsics(2704, 2028, 900.0, 900.0, 1355.0, 1012.0, 0.0, Distortion(k1=0.03, k2=-0.004), "equisolid")
TARGETS = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.1], [2.0, 1.5, -0.1], [0.0, 1.5, 0.05], [1.0, 0.7, 0.3]])


def _cameras() -> list[Camera]:
    cams = []
    rng = np.random.default_rng(3)
    for i, x in enumerate(np.linspace(-0.5, 2.5, 6)):
        eye = np.array([x, 0.75 + 0.3 * np.sin(i), 5.0 + 0.2 * i])
        pose = look_at(eye, np.array([1.0, 0.75, 0.0]), up=np.array([1.0, 0.0, 0.0]))
        motion = RollingShutter(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), rng.normal(0, 0.03, 3))
        intr = FISHEYE if i == 5 else FRAME
        cams.append(Camera(f"IMG_{i}", intr, pose, "fish" if i == 5 else "frame", motion if i % 2 else None))
    return cams


def _document(tmp_path, cams, targets=TARGETS, chunk_transform=None, bars=(), noise=0.0, extra=None,
              name="cameras.xml"):
    """Write the cameras, then add markers seen by every camera (pixels from `project`) and scale bars.

    bars: (endpoint attribute, value, distance) triples; extra(marker_el, frame_el) may edit the tree.
    """
    path = tmp_path / name
    write_metashape_xml(path, CameraSet(cams), chunk_transform=chunk_transform, version="1.7.0")
    tree = ET.parse(path)
    chunk = tree.getroot().find("chunk")
    markers_el = ET.SubElement(chunk, "markers")
    frames = ET.SubElement(ET.SubElement(chunk, "frames"), "frame", id="0")
    fm = ET.SubElement(frames, "markers")
    rng = np.random.default_rng(5)
    for j, p in enumerate(targets):
        ET.SubElement(markers_el, "marker", id=str(j), label=f"target {j + 1}")
        m_el = ET.SubElement(fm, "marker", marker_id=str(j))
        for i, cam in enumerate(cams):
            uv = cam.project(p[None])[0] + rng.normal(0, noise, 2) * (noise > 0)
            ET.SubElement(m_el, "location", camera_id=str(i), pinned="true", x=repr(float(uv[0])),
                          y=repr(float(uv[1])))
    if bars:
        sb = ET.SubElement(chunk, "scalebars")
        for k, (attr, value, dist) in enumerate(bars):
            b = ET.SubElement(sb, "scalebar", id=str(k), label=f"bar {k}", **{attr: value})
            if dist is not None:
                ET.SubElement(b, "reference", distance=repr(dist), accuracy="0.001", enabled="true")
    if extra:
        extra(chunk)
    tree.write(path)
    return path


def test_closest_point_to_rays_is_exact_for_meeting_rays():
    p = np.array([1.0, -2.0, 3.0])
    o = np.array([[0.0, 0.0, 0.0], [5.0, 1.0, 0.0], [1.0, 1.0, 9.0]])
    d = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
    np.testing.assert_allclose(closest_point_to_rays(o, d), p, atol=1e-12)
    assert closest_point_to_rays(o[:1], d[:1]) is None
    assert closest_point_to_rays(o[:2], np.array([[0, 0, 1.0], [0, 0, 1.0]])) is None


def test_markers_triangulate_exactly_through_fisheye_and_rolling_shutter(tmp_path):
    cams = _cameras()
    assert cams[1].rolling_shutter is not None and cams[5].intrinsics.projection == "equisolid"
    cs = read_metashape_xml(_document(tmp_path, cams))
    assert sorted(m.label for m in cs.markers.values()) == [f"target {j}" for j in range(1, 6)]
    for j, m in cs.markers.items():
        assert m.used == 6 and len(m.projections) == 6
        np.testing.assert_allclose(m.position, TARGETS[j], atol=1e-9)
        assert m.rms_px < 1e-6
    # Ignoring the rolling shutter would leave pixels of error (what the issue measured on real data).
    glob = [Camera(c.label, c.intrinsics, c.pose) for c in cs.values()]
    m = cs.markers[4]
    pos, rms = triangulate(glob, np.array([[p.u, p.v] for p in m.projections]))
    assert rms > 0.3  # vs < 1e-6 px with it


def test_noisy_projections_give_a_least_squares_point(tmp_path):
    cs = read_metashape_xml(_document(tmp_path, _cameras(), noise=0.3))
    for j, m in cs.markers.items():
        assert 0.05 < m.rms_px < 0.6
        assert np.linalg.norm(m.position - TARGETS[j]) < 5e-3


def test_unpinned_guesses_are_not_used_when_two_are_pinned(tmp_path):
    def add_bad_guess(chunk):
        loc = chunk.find("frames/frame/markers/marker/location")
        loc.set("x", "10.0")
        loc.set("pinned", "false")

    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=add_bad_guess))
    m = cs.markers[0]
    assert m.used == 5 and not m.projections[0].pinned
    np.testing.assert_allclose(m.position, TARGETS[0], atol=1e-9)


def test_unscaled_chunk_takes_its_scale_from_scale_bars(tmp_path):
    # Model units: targets 1-2 are 2.0025 units apart; a 0.5 m bar says 1 unit = 0.5 / 2.0025 m.
    d12 = float(np.linalg.norm(TARGETS[0] - TARGETS[1]))
    d34 = float(np.linalg.norm(TARGETS[2] - TARGETS[3]))
    mpu = 0.5 / d12
    bars = [("marker_ids", "0 1", 0.5), ("point0_id", "2", mpu * d34)]
    text_path = _document(tmp_path, _cameras(), bars=bars)
    root = ET.parse(text_path).getroot()
    root.find("chunk/scalebars/scalebar[@id='1']").set("point1_id", "3")
    ET.ElementTree(root).write(text_path)
    cs = read_metashape_xml(text_path)
    assert cs.metres_per_unit == pytest.approx(mpu, rel=1e-9)
    assert "2 scale bar(s)" in cs.metres_per_unit_source and cs.warnings == []
    for bar in cs.scale_bars:
        assert bar.length * cs.metres_per_unit == pytest.approx(bar.distance, rel=1e-9)


def test_scale_bar_with_endpoint_children(tmp_path):
    # the layout another public reader expects: <endpoint marker_id=".."/> children instead of attributes
    d12 = float(np.linalg.norm(TARGETS[0] - TARGETS[1]))
    text_path = _document(tmp_path, _cameras(), bars=[("marker_ids", "0 1", 0.5)])
    root = ET.parse(text_path).getroot()
    bar = root.find("chunk/scalebars/scalebar")
    del bar.attrib["marker_ids"]
    for mid in ("0", "1"):
        ET.SubElement(bar, "endpoint", marker_id=mid)
    ET.ElementTree(root).write(text_path)
    cs = read_metashape_xml(text_path)
    assert cs.scale_bars[0].endpoints == (("marker", 0), ("marker", 1)) and not cs.scale_bars[0].problem
    assert cs.metres_per_unit == pytest.approx(0.5 / d12, rel=1e-9)


def test_disagreeing_scale_bars_warn_and_take_the_median(tmp_path):
    d12 = float(np.linalg.norm(TARGETS[0] - TARGETS[1]))
    d23 = float(np.linalg.norm(TARGETS[1] - TARGETS[2]))
    bars = [("marker_ids", "0 1", 1.0 * d12), ("marker_ids", "1 2", 1.02 * d23)]
    cs = read_metashape_xml(_document(tmp_path, _cameras(), bars=bars))
    assert cs.metres_per_unit == pytest.approx(1.01, rel=1e-9)
    assert len(cs.warnings) == 1 and "disagree by 2.00 %" in cs.warnings[0]


def test_scale_bar_between_cameras(tmp_path):
    cams = _cameras()
    d = float(np.linalg.norm(cams[0].center - cams[3].center))
    cs = read_metashape_xml(_document(tmp_path, cams, bars=[("camera_ids", "0 3", 3.0 * d)]))
    assert cs.metres_per_unit == pytest.approx(3.0, rel=1e-12)


def test_scaled_chunk_keeps_its_scale_and_checks_the_bars(tmp_path):
    T = np.eye(4)
    T[:3, :3] = 4.0 * Rotation.from_rotvec([0.2, -0.1, 0.4]).as_matrix()
    T[:3, 3] = [100.0, 50.0, -3.0]
    d12 = float(np.linalg.norm(TARGETS[0] - TARGETS[1]))
    bars = [("marker_ids", "0 1", d12), ("marker_ids", "2 3", 5.0)]
    cs = read_metashape_xml(_document(tmp_path, _cameras(), chunk_transform=T, bars=bars))
    assert cs.metres_per_unit == 1.0 and "chunk transform" in cs.metres_per_unit_source
    np.testing.assert_allclose(cs.markers[0].position, TARGETS[0], atol=1e-9)
    assert len(cs.warnings) == 1 and "'bar 1'" in cs.warnings[0]


def test_scale_bar_without_reference_or_unknown_layout_is_reported_not_used(tmp_path):
    bars = [("marker_ids", "0 1", None), ("ends", "0 1", 1.0)]
    cs = read_metashape_xml(_document(tmp_path, _cameras(), bars=bars))
    assert cs.metres_per_unit is None
    assert cs.scale_bars[0].problem == "no reference distance" and cs.scale_bars[0].length > 0
    assert "endpoints not understood" in cs.scale_bars[1].problem


def test_marker_projection_naming_a_missing_camera_is_refused(tmp_path):
    def bad(chunk):
        chunk.find("frames/frame/markers/marker/location").set("camera_id", "99")

    with pytest.raises(InputError) as exc:
        read_metashape_xml(_document(tmp_path, _cameras(), extra=bad))
    assert exc.value.element == "frame[0]/marker[marker_id=0]/location/@camera_id"


def test_info_lists_markers_and_scale_bars(tmp_path, capsys):
    d12 = float(np.linalg.norm(TARGETS[0] - TARGETS[1]))
    path = _document(tmp_path, _cameras(), bars=[("marker_ids", "0 1", 0.5 * d12)])
    assert main(["cameras", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "markers:  5, 5 triangulated" in out
    assert f"scale bar bar 0: reference {0.5 * d12:.6g} m, measures {0.5 * d12:.6g} m" in out
    assert "scale:    0.5 m per model unit, 1 scale bar(s)" in out


def test_writer_round_trips_markers_and_scale_bars(tmp_path):
    cams = _cameras()
    d = float(np.linalg.norm(cams[0].center - cams[3].center))
    d12 = float(np.linalg.norm(TARGETS[0] - TARGETS[1]))
    bars = [("camera_ids", "0 3", 0.5 * d), ("marker_ids", "0 1", 0.5 * d12), ("marker_ids", "2 3", None)]
    first = read_metashape_xml(_document(tmp_path, cams, bars=bars))
    first.markers[2].reference, first.markers[2].reference_enabled = np.array([10.0, 20.0, -3.5]), True
    first.markers[0].projections[1].pinned = False
    write_metashape_xml(tmp_path / "again.xml", first)
    back = read_metashape_xml(tmp_path / "again.xml")
    assert back.metres_per_unit == pytest.approx(first.metres_per_unit, rel=1e-12)
    assert [(b.label, b.endpoints, b.distance, b.problem) for b in back.scale_bars] == \
        [(b.label, b.endpoints, b.distance, b.problem) for b in first.scale_bars]
    assert back.scale_bars[0].endpoints == (("camera", "IMG_0"), ("camera", "IMG_3"))
    for mid, m in first.markers.items():
        got = back.markers[mid]
        assert got.label == m.label and [(p.camera, p.u, p.v, p.pinned) for p in got.projections] == \
            [(p.camera, p.u, p.v, p.pinned) for p in m.projections]
        np.testing.assert_allclose(got.position, m.position, atol=1e-9)
    np.testing.assert_array_equal(back.markers[2].reference, [10.0, 20.0, -3.5])
    assert back.markers[2].reference_enabled and back.markers[0].used == 5


def _with_references(refs, crs):
    def edit(chunk):
        for m_el, ref in zip(chunk.findall("markers/marker"), refs):
            ET.SubElement(m_el, "reference", x=repr(float(ref[0])), y=repr(float(ref[1])), z=repr(float(ref[2])),
                          enabled="true")
        ET.SubElement(chunk, "reference").text = crs
    return edit


def test_marker_references_in_a_local_crs_give_the_scale(tmp_path):
    r = Rotation.from_rotvec([0.1, -0.3, 0.7]).as_matrix()
    refs = 0.25 * TARGETS @ r.T + [100.0, 200.0, 5.0]
    crs = 'LOCAL_CS["Local Coordinates (m)",LOCAL_DATUM["Local Datum",0],UNIT["metre",1]]'
    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=_with_references(refs, crs)))
    assert cs.metres_per_unit == pytest.approx(0.25, rel=1e-9)
    assert "5 marker references" in cs.metres_per_unit_source
    # In feet, the same numbers mean 0.3048 times as many metres.
    crs_ft = crs.replace('UNIT["metre",1]', 'UNIT["foot",0.3048]')
    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=_with_references(refs, crs_ft)))
    assert cs.metres_per_unit == pytest.approx(0.25 * 0.3048, rel=1e-9)


def _ecef_to_geodetic(p):
    """Bowring-style fixed point (independent of the reader's forward formula)."""
    a, e2 = 6378137.0, 6.69437999014e-3
    lon = np.arctan2(p[:, 1], p[:, 0])
    rho = np.hypot(p[:, 0], p[:, 1])
    lat = np.arctan2(p[:, 2], rho * (1 - e2))
    for _ in range(10):
        n = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
        h = rho / np.cos(lat) - n
        lat = np.arctan2(p[:, 2], rho * (1 - e2 * n / (n + h)))
    return np.column_stack([np.degrees(lon), np.degrees(lat), h])


def test_geographic_marker_references_give_the_scale_through_ecef(tmp_path):
    lat, lon = np.radians(-16.9), np.radians(145.8)  # a reef off Cairns
    up = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    east = np.array([-np.sin(lon), np.cos(lon), 0.0])
    north = np.cross(up, east)
    origin = 6378137.0 * up * 0.9984  # near the surface
    ecef = origin + 0.5 * TARGETS @ np.column_stack([east, north, up]).T
    refs = _ecef_to_geodetic(ecef)
    crs = 'GEOGCS["WGS 84",DATUM["World Geodetic System 1984",SPHEROID["WGS 84",6378137,298.257223563]]]'
    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=_with_references(refs, crs)))
    assert cs.metres_per_unit == pytest.approx(0.5, rel=1e-6)


def test_fewer_than_three_references_leave_the_scale_unknown(tmp_path):
    crs = 'LOCAL_CS["Local Coordinates (m)",LOCAL_DATUM["Local Datum",0],UNIT["metre",1]]'
    cs = read_metashape_xml(_document(tmp_path, _cameras(), extra=_with_references(TARGETS[:2], crs)))
    assert cs.metres_per_unit is None
