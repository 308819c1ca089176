"""Fisheye lenses (equidistant, equisolid): round trips, hand-built angles, OpenCV, readers and writers."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from core.cameras import Camera, CameraSet, Distortion, Intrinsics, look_at
from core.errors import InputError
from core.io.camjson import read_camera_json, write_camera_json
from core.io.cameras import load_cameras
from core.io.colmap import intrinsics_from_params, read_colmap_model, write_colmap_model
from core.io.metashape import read_metashape_xml, write_metashape_xml

W, H = 2704, 2028

# A GoPro-like equidistant fisheye with rays past 90 degrees (f*theta reaches the corners beyond pi/2),
# an equisolid lens, and every COLMAP fisheye model.
LENSES = {
    "equidistant": Intrinsics(W, H, 760.0, 758.5, W / 2 + 6.5, H / 2 - 4.25, 0.3,
                              Distortion(k1=0.05, k2=-0.01, k3=0.002, k4=-0.0002, p1=0.0004, p2=-0.0003,
                                         p3=0.01), "equidistant"),
    "equisolid": Intrinsics(W, H, 900.0, 900.0, W / 2 - 3.0, H / 2 + 2.0, 0.0,
                            Distortion(k1=0.02, k2=-0.004, p1=0.0002, p2=0.0001), "equisolid"),
    "SIMPLE_RADIAL_FISHEYE": intrinsics_from_params("SIMPLE_RADIAL_FISHEYE", W, H, [900, 1352, 1014, 0.03]),
    "RADIAL_FISHEYE": intrinsics_from_params("RADIAL_FISHEYE", W, H, [900, 1352, 1014, 0.03, -0.004]),
    "OPENCV_FISHEYE": intrinsics_from_params("OPENCV_FISHEYE", W, H,
                                             [901, 899, 1350, 1016, 0.03, -0.004, 0.001, -0.0002]),
    "THIN_PRISM_FISHEYE": intrinsics_from_params(
        "THIN_PRISM_FISHEYE", W, H, [901, 899, 1350, 1016, 0.03, -0.004, 0.0003, -0.0002, 0.001, -0.0002,
                                     0.0005, -0.0004]),
}


def _pixels(intr: Intrinsics, step: int = 52) -> np.ndarray:
    """(N, 2) a grid over the whole image plus its corners and edge midpoints."""
    cam = Camera("c", intr, np.eye(4))
    w, h = intr.width, intr.height
    edges = np.array([[0, 0], [w, 0], [0, h], [w, h], [w / 2, 0], [w / 2, h], [0, h / 2], [w, h / 2]], float)
    return np.concatenate([cam.pixel_grid(step), edges])


def _pose() -> np.ndarray:
    return look_at(np.array([1.0, -2.0, 3.0]), np.array([0.5, 0.2, 0.0]), up=np.array([0.0, 1.0, 0.0]))


@pytest.mark.parametrize("name", sorted(LENSES))
def test_pixel_ray_pixel_round_trip_across_the_image(name):
    cam = Camera("c", LENSES[name], _pose())
    px = _pixels(cam.intrinsics)
    origins, dirs = cam.pixel_rays(px)
    assert np.all(np.isfinite(dirs)), "every pixel of these lenses has a ray"
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    for depth in (0.3, 7.0):
        back = cam.project(origins + depth * dirs)
        assert np.abs(back - px).max() < 1e-6, name


@pytest.mark.parametrize("name", sorted(LENSES))
def test_project_then_pixel_rays_returns_the_direction(name):
    cam = Camera("c", LENSES[name], _pose())
    rng = np.random.default_rng(4)
    theta = rng.uniform(0, np.radians(85), 500)
    phi = rng.uniform(-np.pi, np.pi, 500)
    d_cam = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    d = d_cam @ cam.rotation.T
    px = cam.project(cam.center + 2.5 * d)
    keep = cam.in_image(px)
    assert keep.sum() > 300
    _, back = cam.pixel_rays(px[keep])
    np.testing.assert_allclose(back, d[keep], atol=1e-9)


def test_rays_beyond_90_degrees_round_trip():
    """A 200-degree equidistant lens: corner pixels look backwards (camera z < 0) and project back."""
    for projection, f in (("equidistant", 700.0), ("equisolid", 620.0)):
        intr = Intrinsics(2000, 2000, f, f, 1000.0, 1000.0, projection=projection)
        cam = Camera("c", intr, _pose())
        _, d = cam.pixel_rays(_pixels(intr, 40))
        d_cam = d @ cam.rotation
        ok = np.isfinite(d_cam[:, 2])
        assert (d_cam[ok, 2] < -0.1).any(), projection
        px = _pixels(intr, 40)[ok]
        back = cam.project(cam.center + 3.0 * d[ok])
        assert np.abs(back - px).max() < 1e-6


def test_hand_built_angles_land_at_the_known_radius():
    f = 500.0
    theta = np.radians([0.0, 10.0, 45.0, 89.0, 100.0, 150.0])
    pts = np.column_stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)])  # along +x
    k1 = 0.02
    cases = {
        ("equidistant", 0.0): f * theta,
        ("equidistant", k1): f * theta * (1 + k1 * theta**2),
        ("equisolid", 0.0): f * 2 * np.sin(theta / 2),
        ("equisolid", k1): f * 2 * np.sin(theta / 2) * (1 + k1 * (2 * np.sin(theta / 2)) ** 2),
    }
    for (projection, k), radius in cases.items():
        cam = Camera("c", Intrinsics(3000, 3000, f, f, 1500.0, 1500.0, 0.0, Distortion(k1=k), projection),
                     np.eye(4))
        px = cam.project(pts)
        np.testing.assert_allclose(px[:, 0] - 1500.0, radius, atol=1e-9)
        np.testing.assert_allclose(px[:, 1], 1500.0, atol=1e-9)
    # A perspective camera of the same focal length puts 45 degrees at f * tan(45) = f.
    persp = Camera("c", Intrinsics(3000, 3000, f, f, 1500.0, 1500.0), np.eye(4))
    np.testing.assert_allclose(persp.project(pts[2:3])[0, 0] - 1500.0, f, atol=1e-9)


def test_point_straight_behind_and_beyond_the_field_of_view_do_not_project():
    intr = Intrinsics(1000, 1000, 300.0, 300.0, 500.0, 500.0, projection="equidistant")
    cam = Camera("c", intr, np.eye(4))
    px = cam.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [1e-9, 0.0, -1.0], [0.0, 0.0, 2.0]]))
    assert np.isnan(px[:2]).all() and np.isfinite(px[2:]).all()
    # A lens whose polynomial folds at theta_f: points past it are not imaged (no fold-back into the image).
    folding = Intrinsics(1000, 1000, 300.0, 300.0, 500.0, 500.0, 0.0, Distortion(k1=-0.2), "equidistant")
    theta_f = np.sqrt(folding.max_valid_r2)
    assert 1.2 < theta_f < 1.35  # d/dtheta theta (1 - 0.2 theta^2) = 0 at theta = 1.29
    cam = Camera("c", folding, np.eye(4))
    t = np.array([theta_f - 0.05, theta_f + 0.05])
    px = cam.project(np.column_stack([np.sin(t), np.zeros(2), np.cos(t)]))
    assert np.isfinite(px[0]).all() and np.isnan(px[1]).all()
    # Pixels past the lens's 180 degrees have no ray.
    _, d = Camera("c", intr, np.eye(4)).pixel_rays(np.array([[500.0 + 300.0 * np.pi * 1.01, 500.0]]))
    assert np.isnan(d).all()


def test_equidistant_matches_opencv_fisheye():
    cv2 = pytest.importorskip("cv2")
    k = np.array([0.05, -0.01, 0.002, -0.0002])
    fx, fy, cx, cy = 760.0, 758.5, 1358.5, 1009.75
    intr = Intrinsics(W, H, fx, fy, cx, cy, 0.0, Distortion(k1=k[0], k2=k[1], k3=k[2], k4=k[3]), "equidistant")
    cam = Camera("c", intr, np.eye(4))
    rng = np.random.default_rng(1)
    theta = rng.uniform(0, np.radians(88), 400)
    phi = rng.uniform(-np.pi, np.pi, 400)
    pts = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)]) * 3.0
    # OpenCV's first pixel centre is (0, 0): its cx, cy are ours less 0.5.
    K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, k)
    ref = ref.reshape(-1, 2) + 0.5
    np.testing.assert_allclose(cam.project(pts), ref, atol=1e-6)
    # And OpenCV's inverse (with a strict termination criterion) gives our rays where it converges:
    # measured here, cv2.fisheye.undistortPoints is up to 0.07 off near 85-88 degrees, where our own
    # project(pixel_rays) round trip above still holds to 1e-6 px.
    px = cam.project(pts[theta < np.radians(75)])
    und = cv2.fisheye.undistortPoints((px - 0.5).reshape(-1, 1, 2), K, k,
                                      criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14))
    und = und.reshape(-1, 2)
    d_cv = np.column_stack([und, np.ones(len(und))])
    d_cv /= np.linalg.norm(d_cv, axis=1, keepdims=True)
    _, d = cam.pixel_rays(px)
    np.testing.assert_allclose(d, d_cv, atol=1e-7)


# -- Metashape -------------------------------------------------------------------------------------------
METASHAPE_2X = """<?xml version="1.0" encoding="UTF-8"?>
<document version="2.1.0">
  <chunk version="2.1.0" label="Chunk 1" enabled="true">
    <sensors next_id="1">
      <sensor id="0" label="HERO11 Black (2.92mm)" type="{type}">
        <resolution width="5312" height="3984"/>
        <property name="pixel_width" value="0.00155"/>
        <property name="focal_length" value="2.92"/>
        <calibration type="{type}" class="initial">
          <resolution width="5312" height="3984"/>
          <f>1883.8709677419356</f>
        </calibration>
        <calibration type="{type}" class="adjusted">
          <resolution width="5312" height="3984"/>
          <f>1650.25</f><cx>12.5</cx><cy>-8.75</cy><b1>1.5</b1><b2>0.25</b2>
          <k1>0.031</k1><k2>-0.0042</k2><k3>0.0011</k3><p1>0.0002</p1><p2>-0.0001</p2>
        </calibration>
      </sensor>
    </sensors>
    <components next_id="1" active_id="0">
      <component id="0" label="Component 1">
        <transform>
          <rotation locked="true">1 0 0 0 1 0 0 0 1</rotation>
          <translation locked="true">0 0 0</translation>
          <scale locked="true">1</scale>
        </transform>
      </component>
    </components>
    <cameras next_id="2" next_group_id="0">
      <camera id="0" sensor_id="0" component_id="0" label="GX010001">
        <transform>1 0 0 0 0 -1 0 0 0 0 -1 2 0 0 0 1</transform>
      </camera>
      <camera id="1" sensor_id="0" component_id="0" label="GX010002">
        <transform>1 0 0 0.5 0 -1 0 0 0 0 -1 2 0 0 0 1</transform>
      </camera>
    </cameras>
  </chunk>
</document>
"""


@pytest.mark.parametrize("stype,projection", [("equisolid_fisheye", "equisolid"), ("fisheye", "equidistant"),
                                              ("equidistant_fisheye", "equidistant")])
def test_metashape_2x_fisheye_sensor_loads(tmp_path, stype, projection):
    path = tmp_path / "cameras.xml"
    path.write_text(METASHAPE_2X.format(type=stype))
    cs = load_cameras(path)
    intr = cs["GX010001"].intrinsics
    assert intr.projection == projection
    assert (intr.fx, intr.fy, intr.skew, intr.cx, intr.cy) == (1651.75, 1650.25, 0.25, 2668.5, 1983.25)
    # Metashape's P1 is the internal p2 (the same swap as frame sensors).
    assert intr.distortion == Distortion(k1=0.031, k2=-0.0042, k3=0.0011, p1=-0.0001, p2=0.0002)
    cam = cs["GX010001"]
    px = _pixels(intr, 64)
    o, d = cam.pixel_rays(px)
    assert np.all(np.isfinite(d))
    assert np.abs(cam.project(o + 1.7 * d) - px).max() < 1e-6
    # The manual's formula by hand for one point: radius m(theta), frame distortion, u = w/2 + cx + x'(f+b1) + y' b2.
    X = np.array([0.4, -0.3, 1.2])
    pc = X.copy()
    rho, theta = np.hypot(pc[0], pc[1]), np.arctan2(np.hypot(pc[0], pc[1]), pc[2])
    m = theta if projection == "equidistant" else 2 * np.sin(theta / 2)
    x, y = pc[0] / rho * m, pc[1] / rho * m
    r2 = x * x + y * y
    rad = 1 + 0.031 * r2 - 0.0042 * r2**2 + 0.0011 * r2**3
    P1, P2 = 0.0002, -0.0001
    xd = x * rad + P1 * (r2 + 2 * x * x) + 2 * P2 * x * y
    yd = y * rad + P2 * (r2 + 2 * y * y) + 2 * P1 * x * y
    u = 5312 / 2 + 12.5 + xd * 1650.25 + xd * 1.5 + yd * 0.25
    v = 3984 / 2 - 8.75 + yd * 1650.25
    world = cam.pose[:3, :3] @ X + cam.pose[:3, 3]
    np.testing.assert_allclose(cam.project(world[None])[0], [u, v], atol=1e-9)


def test_metashape_contradicting_calibration_type_is_refused(tmp_path):
    text = METASHAPE_2X.format(type="equisolid_fisheye").replace('type="equisolid_fisheye" class="adjusted"',
                                                                 'type="frame" class="adjusted"')
    path = tmp_path / "cameras.xml"
    path.write_text(text)
    with pytest.raises(InputError) as exc:
        read_metashape_xml(path)
    assert "contradicts" in exc.value.problem and "equisolid_fisheye" in exc.value.problem


@pytest.mark.parametrize("name", ["equidistant", "equisolid", "OPENCV_FISHEYE"])
def test_metashape_writer_round_trips_fisheye(tmp_path, name):
    intr = LENSES[name]
    cams = [Camera("a", intr, _pose(), "s")]
    write_metashape_xml(tmp_path / "c.xml", cams)
    text = (tmp_path / "c.xml").read_text()
    assert ('type="equisolid_fisheye"' if intr.projection == "equisolid" else 'type="fisheye"') in text
    back = read_metashape_xml(tmp_path / "c.xml")["a"]
    assert back.intrinsics == intr
    np.testing.assert_allclose(back.pose, cams[0].pose, atol=1e-12)


def test_metashape_writer_refuses_thin_prism(tmp_path):
    with pytest.raises(InputError) as exc:
        write_metashape_xml(tmp_path / "c.xml", [Camera("a", LENSES["THIN_PRISM_FISHEYE"], _pose())])
    assert "sx1" in exc.value.problem


# -- COLMAP ----------------------------------------------------------------------------------------------
def test_colmap_fisheye_models_read_text_and_binary(tmp_path):
    rows = {
        1: ("SIMPLE_RADIAL_FISHEYE", 8, [900.0, 1352.0, 1014.0, 0.03]),
        2: ("RADIAL_FISHEYE", 9, [900.0, 1352.0, 1014.0, 0.03, -0.004]),
        3: ("OPENCV_FISHEYE", 5, [901.0, 899.0, 1350.0, 1016.0, 0.03, -0.004, 0.001, -0.0002]),
        4: ("THIN_PRISM_FISHEYE", 10, [901.0, 899.0, 1350.0, 1016.0, 0.03, -0.004, 0.0003, -0.0002, 0.001,
                                       -0.0002, 0.0005, -0.0004]),
    }
    expected = {
        1: Distortion(k1=0.03),
        2: Distortion(k1=0.03, k2=-0.004),
        3: Distortion(k1=0.03, k2=-0.004, k3=0.001, k4=-0.0002),
        4: Distortion(k1=0.03, k2=-0.004, k3=0.001, k4=-0.0002, p1=0.0003, p2=-0.0002, sx1=0.0005, sy1=-0.0004),
    }
    t = tmp_path / "t"
    t.mkdir()
    (t / "cameras.txt").write_text("".join(f"{cid} {name} {W} {H} {' '.join(map(repr, p))}\n"
                                           for cid, (name, _, p) in rows.items()))
    (t / "images.txt").write_text("".join(f"{cid} 1 0 0 0 0 0 0 {cid} im{cid}.jpg\n\n" for cid in rows))
    b = tmp_path / "b"
    b.mkdir()
    with open(b / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", len(rows)))
        for cid, (_, mid, p) in rows.items():
            f.write(struct.pack("<iiQQ", cid, mid, W, H) + struct.pack("<" + "d" * len(p), *p))
    with open(b / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(rows)))
        for cid in rows:
            f.write(struct.pack("<i7di", cid, 1, 0, 0, 0, 0, 0, 0, cid) + f"im{cid}.jpg".encode() + b"\0")
            f.write(struct.pack("<Q", 0))
    for folder in (t, b):
        cs = read_colmap_model(folder)
        for cid, (name, _, p) in rows.items():
            intr = cs[f"im{cid}"].intrinsics
            assert intr.projection == "equidistant" and intr.distortion == expected[cid], name
            assert cs.sensors[str(cid)]["model"] == name


@pytest.mark.parametrize("name", ["SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "OPENCV_FISHEYE",
                                  "THIN_PRISM_FISHEYE", "equidistant"])
@pytest.mark.parametrize("binary", [False, True])
def test_colmap_writer_round_trips_fisheye(tmp_path, name, binary):
    intr = LENSES[name]
    if name == "equidistant":  # COLMAP holds no skew or p3: drop them
        intr = Intrinsics(W, H, intr.fx, intr.fy, intr.cx, intr.cy, 0.0,
                          Distortion(k1=0.05, k2=-0.01, k3=0.002, k4=-0.0002, p1=0.0004), "equidistant")
    cams = [Camera("a", intr, _pose())]
    write_colmap_model(tmp_path / "m", cams, binary=binary)
    back = read_colmap_model(tmp_path / "m")["a"]
    assert back.intrinsics == intr
    if name != "equidistant":
        assert read_colmap_model(tmp_path / "m").sensors["1"]["model"] == name
    np.testing.assert_allclose(back.pose, cams[0].pose, atol=1e-12)


def test_colmap_writer_refuses_equisolid(tmp_path):
    with pytest.raises(InputError) as exc:
        write_colmap_model(tmp_path / "m", [Camera("a", LENSES["equisolid"], _pose())])
    assert "equisolid" in exc.value.problem


# -- camera JSON -----------------------------------------------------------------------------------------
def test_camera_json_round_trips_fisheye(tmp_path):
    cams = CameraSet([Camera(n.lower(), LENSES[n], _pose(), n) for n in LENSES])
    write_camera_json(tmp_path / "c.json", cams)
    back = read_camera_json(tmp_path / "c.json")
    for n in LENSES:
        assert back[n.lower()].intrinsics == LENSES[n]
    text = (tmp_path / "c.json").read_text()
    assert '"projection": "equisolid"' in text and '"sx1"' in text


def test_camera_json_unknown_projection_is_refused(tmp_path):
    import json

    write_camera_json(tmp_path / "c.json", [Camera("a", LENSES["equisolid"], _pose())])
    data = json.loads((tmp_path / "c.json").read_text())
    data["sensors"]["0"]["projection"] = "spherical"
    (tmp_path / "c.json").write_text(json.dumps(data))
    with pytest.raises(InputError) as exc:
        read_camera_json(tmp_path / "c.json")
    assert exc.value.element == "sensors[0]/projection" and "spherical" in exc.value.problem


# -- raycasting, rendering, survey planning through a fisheye -------------------------------------------
def _box_room(half: float = 5.0):
    """A closed cube around the origin (12 triangles), normals irrelevant: every ray from inside hits."""
    from core.mesh import Mesh

    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return Mesh(v, np.array(faces))


def test_raycasting_through_a_200_degree_lens_sees_behind_the_camera_plane():
    from core.raycast import RayCaster

    intr = Intrinsics(320, 320, 50.0, 50.0, 160.0, 160.0, 0.0, Distortion(k1=0.01), "equidistant")
    cam = Camera("c", intr, look_at([0.3, -0.2, 0.1], [0.3, -0.2, 5.0], up=[0, 1.0, 0]))
    rc = RayCaster(_box_room())
    ids = rc.render_face_ids(cam)
    o, d = cam.pixel_rays(cam.pixel_grid(1))
    ok = np.isfinite(d[:, 0])
    hits = rc.cast(o[ok], d[ok])
    assert hits.hit.all(), "inside a closed box every ray hits"
    assert np.array_equal(ids.ravel()[ok], hits.face_ids) and (ids.ravel()[~ok] == -1).all()
    behind = (hits.points - cam.center) @ cam.forward < -0.5
    assert behind.sum() > 100, "pixels past 90 degrees see the wall behind the camera plane"
    back = cam.project(hits.points)
    assert np.abs(back - cam.pixel_grid(1)[ok]).max() < 1e-3  # float32 hit points
    assert rc.visible(cam, hits.points[behind][:50], margin=0.0).all()


def test_synthetic_render_through_a_fisheye_matches_the_ray_cast():
    from core.raycast import RayCaster
    from core.synth.render import Appearance, Renderer
    from core.synth.survey_plan import footprint, gopro_intrinsics

    intr = gopro_intrinsics(200, 150, 0.45, (0.02, -0.003, 0.0, 0.0, 0.0), projection="equisolid")
    assert intr.projection == "equisolid"
    across, along = footprint(intr, 2.0)
    persp_across, _ = footprint(gopro_intrinsics(200, 150, 0.45, (0.0,) * 5), 2.0)
    assert across > persp_across, "a fisheye of the same focal length covers more ground"
    mesh = _box_room()
    f = mesh.n_faces
    app = Appearance(np.full((f, 3), 0.5, np.float32), mesh.face_normals.astype(np.float32),
                     np.argmax(np.abs(mesh.face_normals), axis=1).astype(np.int8), np.full(f, 0.3, np.float32))
    cam = Camera("c", intr, look_at([0.0, 0.0, 2.0], [0.0, 0.0, -5.0], up=[1.0, 0, 0]))
    rc = RayCaster(mesh)
    rgb, fid = Renderer(mesh, app, np.random.default_rng(0), caster=rc, threads=1).render(cam, np.random.default_rng(1))
    assert rgb.shape == (150, 200, 3) and rgb.std() > 0
    np.testing.assert_array_equal(fid, rc.render_face_ids(cam))
