"""Rolling-shutter cameras: per-row poses, solved projection, readers/writers, raycasting through them."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.cameras import Camera, CameraSet, Distortion, Intrinsics, RollingShutter, look_at
from core.errors import InputError
from core.io.camjson import read_camera_json, write_camera_json
from core.io.colmap import write_colmap_model
from core.io.metashape import read_metashape_xml, write_metashape_xml
from core.raycast import RayCaster
from tests.test_raycast import wavy

FRAME = Intrinsics(4000, 3000, 2900.0, 2905.0, 2011.5, 1493.0, 0.4,
                   Distortion(k1=-0.12, k2=0.03, k3=-0.004, p1=0.0006, p2=-0.0004))
FISHEYE = Intrinsics(2704, 2028, 900.0, 900.0, 1355.0, 1012.0, 0.0, Distortion(k1=0.03, k2=-0.004), "equisolid")
# A drone's readout: about 1.5 degrees of turn and 4 cm of travel from the middle to the last row.
MOTION = RollingShutter(Rotation.from_rotvec([0.012, -0.02, 0.008]).as_matrix(), np.array([0.03, -0.025, 0.004]))


def _pose():
    return look_at(np.array([2.0, 1.0, 6.0]), np.array([2.3, 1.1, 0.0]), up=np.array([0.0, 1.0, 0.0]))


def _pixels(intr: Intrinsics, step: int = 97) -> np.ndarray:
    cam = Camera("c", intr, np.eye(4))
    w, h = intr.width, intr.height
    edges = np.array([[0, 0], [w, 0], [0, h], [w, h], [w / 2, 0], [w / 2, h], [0, h / 2], [w, h / 2]], float)
    return np.concatenate([cam.pixel_grid(step), edges])


@pytest.mark.parametrize("intr", [FRAME, FISHEYE], ids=["frame", "equisolid"])
def test_pixel_ray_pixel_round_trip(intr):
    cam = Camera("c", intr, _pose(), rolling_shutter=MOTION)
    px = _pixels(intr)
    o, d = cam.pixel_rays(px)
    assert np.all(np.isfinite(d)) and np.all(np.isfinite(o))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    for depth in (1.5, 6.0, 40.0):
        back = cam.project(o + depth * d)
        assert np.abs(back - px).max() < 1e-6
    # Origins move along the row: the first and last rows are 2 |t_rs| apart.
    top, bottom = cam.centres_at_rows(np.array([0.0, intr.height]))
    assert np.linalg.norm(bottom - top) == pytest.approx(2 * np.linalg.norm(MOTION.translation))


def test_projection_is_consistent_with_the_pose_of_its_row():
    cam = Camera("c", FRAME, _pose(), rolling_shutter=MOTION)
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-1, 5, 300), rng.uniform(-1, 3, 300), rng.uniform(-0.5, 0.5, 300)])
    px = cam.project(pts)
    ok = np.isfinite(px[:, 0])
    assert ok.sum() > 200
    for p, uv in zip(pts[ok][:40], px[ok][:40]):
        sigma = (uv[1] - 1500.0) / 1500.0
        partial = np.eye(4)  # [R_rs^(-sigma) | sigma t_rs], the power taken by scipy, independently
        partial[:3, :3] = Rotation.from_rotvec(-sigma * Rotation.from_matrix(MOTION.rotation).as_rotvec()).as_matrix()
        partial[:3, 3] = sigma * MOTION.translation
        row_pose = cam.pose @ partial
        np.testing.assert_allclose(Camera("g", FRAME, row_pose).project(p[None])[0], uv, atol=1e-6)


def test_hand_built_vertical_travel_has_a_closed_form_row():
    """Pinhole at the origin looking along +z, moving down the image (+y) by t per half frame, no turn:
    v = cy + f (Y - sigma t) / Z with sigma = (v - h/2) / (h/2) gives v = (cy + f Y/Z + a h/2) / (1 + a),
    a = f t / (Z h/2); u = cx + f (X - sigma tx) / Z."""
    f, w, h, cx, cy = 1000.0, 2000, 1500, 1003.0, 748.0
    tx, ty = 0.02, 0.05
    cam = Camera("c", Intrinsics(w, h, f, f, cx, cy), np.eye(4),
                 rolling_shutter=RollingShutter(np.eye(3), np.array([tx, ty, 0.0])))
    pts = np.array([[0.3, -0.4, 4.0], [-1.0, 1.1, 5.5], [0.0, 0.0, 2.0]])
    X, Y, Z = pts.T
    a = f * ty / (Z * h / 2)
    v = (cy + f * Y / Z + a * h / 2) / (1 + a)
    sigma = (v - h / 2) / (h / 2)
    u = cx + f * (X - sigma * tx) / Z
    np.testing.assert_allclose(cam.project(pts), np.column_stack([u, v]), atol=1e-9)


def test_hand_built_pan_shifts_columns_row_by_row():
    """A pure yaw of angle phi per half frame: the bottom rows see the scene turned by phi."""
    phi = np.radians(0.5)
    cam = Camera("c", Intrinsics(2000, 2000, 1000.0, 1000.0, 1000.0, 1000.0), np.eye(4),
                 rolling_shutter=RollingShutter(Rotation.from_rotvec([0, phi, 0]).as_matrix(), np.zeros(3)))
    # The ray through the last row's centre pixel turns by R_rs^(-1): an angle phi about -y.
    _, d = cam.pixel_rays(np.array([[1000.0, 2000.0], [1000.0, 1000.0]]))
    straight = np.array([0.0, 1.0, 1.0]) / np.sqrt(2)
    np.testing.assert_allclose(d[0], Rotation.from_rotvec([0, -phi, 0]).apply(straight), atol=1e-12)
    np.testing.assert_allclose(d[1], [0, 0, 1], atol=1e-15)


def test_zero_motion_is_the_global_shutter():
    still = RollingShutter(np.eye(3), np.zeros(3))
    assert still.is_zero()
    g = Camera("g", FRAME, _pose())
    r = Camera("r", FRAME, _pose(), rolling_shutter=still)
    px = _pixels(FRAME)
    og, dg = g.pixel_rays(px)
    orr, dr = r.pixel_rays(px)
    np.testing.assert_allclose(orr, og, atol=0)
    np.testing.assert_allclose(dr, dg, atol=1e-15)
    pts = og + 3.0 * dg
    np.testing.assert_array_equal(r.project(pts), g.project(pts))
    # And a vanishing motion converges to it continuously.
    tiny = RollingShutter(Rotation.from_rotvec([1e-9, 0, 0]).as_matrix(), np.array([1e-9, 0, 0]))
    np.testing.assert_allclose(Camera("t", FRAME, _pose(), rolling_shutter=tiny).project(pts), g.project(pts),
                               atol=1e-4)


def test_points_behind_stay_nan():
    cam = Camera("c", FRAME, _pose(), rolling_shutter=MOTION)
    behind = cam.center + 3.0 * cam.forward * -1
    assert np.isnan(cam.project(behind[None])).all()


def test_rolling_shutter_refuses_non_rotations():
    with pytest.raises(ValueError):
        RollingShutter(2 * np.eye(3), np.zeros(3))
    with pytest.raises(ValueError):
        RollingShutter(np.eye(3), np.zeros(2))


# -- readers and writers ---------------------------------------------------------------------------------
def _xml(sensor_prop: str = "", scale: float = 2.0) -> str:
    rot = " ".join(repr(float(v)) for v in MOTION.rotation.ravel())
    tr = " ".join(repr(float(v)) for v in MOTION.translation)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<document version="1.7.0">
  <chunk label="Chunk 1" enabled="true">
    <sensors>
      <sensor id="0" label="FC6310" type="frame">
        <resolution width="4000" height="3000"/>
        {sensor_prop}
        <calibration type="frame" class="adjusted">
          <resolution width="4000" height="3000"/><f>2900</f>
        </calibration>
      </sensor>
    </sensors>
    <cameras>
      <camera id="0" label="DJI_0001" sensor_id="0">
        <transform>1 0 0 0 0 -1 0 0 0 0 -1 3 0 0 0 1</transform>
        <rolling_shutter><rotation>{rot}</rotation><translation>{tr}</translation></rolling_shutter>
      </camera>
      <camera id="1" label="DJI_0002" sensor_id="0">
        <transform>1 0 0 1 0 -1 0 0 0 0 -1 3 0 0 0 1</transform>
      </camera>
    </cameras>
    <transform><rotation>1 0 0 0 1 0 0 0 1</rotation><translation>0 0 0</translation><scale>{scale!r}</scale></transform>
  </chunk>
</document>
"""


def test_metashape_rolling_shutter_is_read_in_world_units(tmp_path):
    path = tmp_path / "cameras.xml"
    path.write_text(_xml('<property name="rolling_shutter" value="true"/>', scale=2.0))
    cs = read_metashape_xml(path)
    rs = cs["DJI_0001"].rolling_shutter
    np.testing.assert_allclose(rs.rotation, MOTION.rotation, atol=1e-15)
    np.testing.assert_allclose(rs.translation, 2.0 * MOTION.translation, atol=1e-15)
    assert cs["DJI_0002"].rolling_shutter is None
    assert cs.sensors["0"]["rolling_shutter"] is True


def test_metashape_sensor_switched_off_ignores_camera_motion(tmp_path):
    path = tmp_path / "cameras.xml"
    path.write_text(_xml('<property name="rolling_shutter" value="false"/>'))
    cs = read_metashape_xml(path)
    assert cs["DJI_0001"].rolling_shutter is None and cs.sensors["0"]["rolling_shutter"] is False


def test_metashape_bad_rolling_shutter_names_the_element(tmp_path):
    path = tmp_path / "cameras.xml"
    path.write_text(_xml().replace("<rotation>", "<rotation>1 2 ", 1))  # 11 numbers
    with pytest.raises(InputError) as exc:
        read_metashape_xml(path)
    assert exc.value.element == "camera[label=DJI_0001]/rolling_shutter/rotation"


@pytest.mark.parametrize("chunk", [None, "scaled"])
def test_metashape_writer_round_trips_rolling_shutter(tmp_path, chunk):
    cams = CameraSet([Camera("a", FRAME, _pose(), "s", MOTION), Camera("b", FRAME, _pose(), "s")])
    T = None
    if chunk:
        T = np.eye(4)
        T[:3, :3] = 3.0 * Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
        T[:3, 3] = [10.0, -4.0, 2.0]
    write_metashape_xml(tmp_path / "c.xml", cams, chunk_transform=T)
    back = read_metashape_xml(tmp_path / "c.xml")
    np.testing.assert_allclose(back["a"].rolling_shutter.translation, MOTION.translation, atol=1e-14)
    np.testing.assert_allclose(back["a"].rolling_shutter.rotation, MOTION.rotation, atol=1e-14)
    assert back["b"].rolling_shutter is None
    px = _pixels(FRAME, 400)
    o, d = back["a"].pixel_rays(px)
    o0, d0 = cams["a"].pixel_rays(px)
    np.testing.assert_allclose(o, o0, atol=1e-9)
    np.testing.assert_allclose(d, d0, atol=1e-12)


def test_camera_json_round_trips_rolling_shutter(tmp_path):
    cams = CameraSet([Camera("a", FRAME, _pose(), "s", MOTION), Camera("b", FRAME, _pose(), "s")])
    write_camera_json(tmp_path / "c.json", cams)
    back = read_camera_json(tmp_path / "c.json")
    np.testing.assert_array_equal(back["a"].rolling_shutter.rotation, MOTION.rotation)
    np.testing.assert_array_equal(back["a"].rolling_shutter.translation, MOTION.translation)
    assert back["b"].rolling_shutter is None
    data = json.loads((tmp_path / "c.json").read_text())
    data["cameras"][0]["rolling_shutter"]["rotation"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    (tmp_path / "c.json").write_text(json.dumps(data))
    with pytest.raises(InputError) as exc:
        read_camera_json(tmp_path / "c.json")
    assert "rolling_shutter" in exc.value.element


def test_colmap_writer_refuses_rolling_shutter(tmp_path):
    with pytest.raises(InputError) as exc:
        write_colmap_model(tmp_path / "m", [Camera("a", FRAME, _pose(), "s", MOTION)])
    assert "rolling" in exc.value.problem and exc.value.element == "camera[label=a]/rolling_shutter"


# -- raycasting ------------------------------------------------------------------------------------------
def test_render_and_visibility_use_the_row_poses():
    mesh = wavy((0.0, 0.0, 0.0), n=60)
    rc = RayCaster(mesh)
    intr = Intrinsics(160, 90, 120, 118, 80.3, 44.8, 0.2, Distortion(k1=-0.25, k2=0.07))
    big = RollingShutter(Rotation.from_rotvec([0.05, 0.0, 0.03]).as_matrix(), np.array([0.3, 0.2, 0.0]))
    cam = Camera("c", intr, look_at([5, 5, 3], [5.5, 5, 0], up=[0, 1, 0]), rolling_shutter=big)
    ids = rc.render_face_ids(cam)
    o, d = cam.pixel_rays(cam.pixel_grid(1))
    hits = rc.cast(o, d)
    assert np.array_equal(hits.face_ids.reshape(90, 160), ids)
    glob = rc.render_face_ids(Camera("g", intr, cam.pose))
    assert (glob != ids).mean() > 0.2, "the motion is large enough to change what most pixels see"
    back = cam.project(hits.points)
    assert np.nanmax(np.abs(back - cam.pixel_grid(1))) < 1e-3
    # Every hit point is visible from the camera that rendered it.
    pts = hits.points[hits.hit]
    assert rc.visible(cam, pts, margin=0.0).mean() > 0.97


@pytest.mark.parametrize("shutter", [None, MOTION], ids=["global", "rolling"])
def test_large_inputs_project_in_blocks_with_the_same_values(shutter):
    cam = Camera("c", FRAME, _pose(), rolling_shutter=shutter)
    rng = np.random.default_rng(8)
    pts = np.column_stack([rng.uniform(-1, 5, 150_000), rng.uniform(-1, 3, 150_000), rng.uniform(-0.5, 0.5, 150_000)])
    whole = cam.project(pts)
    pieces = np.concatenate([cam.project(pts[i:i + 1000]) for i in range(0, len(pts), 1000)])
    np.testing.assert_array_equal(whole, pieces)
    assert np.isfinite(whole[:, 0]).mean() > 0.5


def test_fractional_powers_match_scipy_for_small_and_large_turns():
    rng = np.random.default_rng(11)
    v = rng.normal(size=(50, 3))
    power = rng.uniform(-1, 1, 50)
    for angle in (1e-9, 1e-4, 0.02, 1.0, 3.1):
        axis = rng.normal(size=3)
        rotvec = angle * axis / np.linalg.norm(axis)
        rs = RollingShutter(Rotation.from_rotvec(rotvec).as_matrix(), np.zeros(3))
        want = np.array([Rotation.from_rotvec(p * rotvec).apply(x) for p, x in zip(power, v)])
        np.testing.assert_allclose(rs.rotate(v, power), want, atol=1e-12)


def test_metashape_sensor_declaring_rolling_shutter_warns_for_cameras_without_motion(tmp_path):
    # The sensor layout of real 2.x exports: the switch and a flags property (value 63 as seen in public
    # files). No camera carries a motion block: the sensor is projected with a global shutter, which must
    # not pass silently.
    path = tmp_path / "cameras.xml"
    text = _xml('<property name="rolling_shutter" value="true"/>'
                '<property name="rolling_shutter_flags" value="63"/>')
    text = text.split("<rolling_shutter>")[0] + text.split("</rolling_shutter>")[1]
    path.write_text(text)
    cs = read_metashape_xml(path)
    assert cs["DJI_0001"].rolling_shutter is None and cs["DJI_0002"].rolling_shutter is None
    assert cs.sensors["0"]["rolling_shutter_flags"] == 63
    gaps = [w for w in cs.warnings if "rolling-shutter" in w]
    assert len(gaps) == 1 and "none of its 2" in gaps[0] and "DJI_0001" in gaps[0]


def test_metashape_sensor_with_some_camera_motion_raises_no_rolling_shutter_warning(tmp_path):
    path = tmp_path / "cameras.xml"
    path.write_text(_xml('<property name="rolling_shutter" value="true"/>'))
    cs = read_metashape_xml(path)
    assert cs["DJI_0001"].rolling_shutter is not None
    assert not [w for w in cs.warnings if "rolling-shutter" in w]
