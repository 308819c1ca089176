"""Consumers of rays start them where a rolling-shutter camera was when it read the row: frustums, shading."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from core.cameras import Camera, Distortion, Intrinsics, RollingShutter, look_at
from core.fpointnet.frustum import FrustumBuilder, project_cloud, to_frame
from core.fpointnet.pointcloud import PointCloud
from core.raycast import RayCaster
from core.synth.render import Renderer, face_appearance
from tests.test_raycast import wavy

INTR = Intrinsics(160, 90, 120, 118, 80.3, 44.8, 0.2, Distortion(k1=-0.25, k2=0.07))
# A fast pass: 30 cm of sideways travel and 3 degrees of turn from the middle row to the last.
FAST = RollingShutter(Rotation.from_rotvec([0.05, 0.0, 0.03]).as_matrix(), np.array([0.3, 0.2, 0.0]))


def _camera() -> Camera:
    return Camera("c", INTR, look_at([5, 5, 3], [5.5, 5, 0], up=[0, 1, 0]), rolling_shutter=FAST)


def test_frustum_origin_is_the_row_centre_of_the_box_centre():
    """Points on the ray through the box centre lie in the frame's x-z plane (y = 0) only when the frame
    starts where that ray starts; the middle row's centre is 11 cm off for a box near the image bottom."""
    cam = _camera()
    box = np.array([60.0, 70.0, 90.0, 86.0])  # near the bottom: sigma about 0.73
    centre = 0.5 * (box[:2] + box[2:])
    o, d = cam.pixel_rays(centre[None])
    on_ray = o[0] + np.linspace(1.0, 4.0, 8)[:, None] * d[0]
    rng = np.random.default_rng(3)
    cloud = np.concatenate([on_ray, on_ray[:4] + rng.normal(0, 0.01, (4, 3))])
    proj = project_cloud(cam, cloud)
    assert len(proj.index) == len(cloud)
    fr = FrustumBuilder(PointCloud(cloud, np.zeros(len(cloud), np.int64)), n_points=12).build(
        cam, proj, box[None], np.random.default_rng(0))[0]
    np.testing.assert_allclose(fr.origin, o[0], atol=1e-12)
    xyz = to_frame(on_ray, fr.rotation, fr.origin)
    assert np.abs(xyz[:, 1]).max() < 1e-9 and (xyz[:, 0] > 0).all()
    # The middle row's centre (what frustums used before) is off that plane by centimetres.
    assert np.linalg.norm(fr.origin - cam.center) > 0.1
    assert np.abs(to_frame(on_ray, fr.rotation, cam.center)[:, 1]).max() > 0.01


def test_shading_of_a_rolling_shutter_row_is_the_shading_from_that_rows_pose():
    """Each row of a moving camera is shaded as a still camera at that row's pose shades it: the texture is
    looked up at the hit point, which starts at the row's centre."""
    mesh = wavy((0.0, 0.0, 0.0), n=60)
    rng = np.random.default_rng(0)
    f = mesh.n_faces
    app = face_appearance(rng, mesh, np.zeros(f, np.int64), np.full(f, -1), np.zeros(f, np.int64))
    renderer = Renderer(mesh, app, np.random.default_rng(1), sensor_noise=0.0, caster=RayCaster(mesh), threads=1)
    cam = _camera()
    o, d = renderer.caster.camera_rays(cam)
    hits = renderer.caster.cast(o, d)
    rolling = renderer.shade(o, hits.face_ids, hits._t, d)
    for v in (2.5, 80.5):  # rows far from the middle, where the centre moved most
        row = np.flatnonzero(np.isclose(cam.pixel_grid(1)[:, 1], v))
        sigma = (v - 45.0) / 45.0
        rs = np.eye(4)
        rs[:3, :3] = Rotation.from_rotvec(-sigma * Rotation.from_matrix(FAST.rotation).as_rotvec()).as_matrix()
        rs[:3, 3] = sigma * FAST.translation
        still = Camera("s", INTR, cam.pose @ rs)
        so, sd = still.pixel_rays(still.pixel_grid(1)[row])
        np.testing.assert_allclose(so[0], o[row[0]], atol=1e-12)
        np.testing.assert_allclose(sd, d[row], atol=1e-9)
        sh = renderer.caster.cast(so, sd)
        want = renderer.shade(so[0], sh.face_ids, sh._t, sd)
        assert np.array_equal(sh.face_ids, hits.face_ids[row])
        np.testing.assert_allclose(rolling[row], want, atol=2e-6)
        # Shaded from the middle row's centre instead, the texture lookups move and the row changes.
        wrong = renderer.shade(cam.center, hits.face_ids[row], hits._t[row], d[row])
        assert np.abs(wrong - want).max() > 0.02


def test_render_uses_the_per_pixel_origins():
    mesh = wavy((0.0, 0.0, 0.0), n=60)
    f = mesh.n_faces
    app = face_appearance(np.random.default_rng(0), mesh, np.zeros(f, np.int64), np.full(f, -1), np.zeros(f, np.int64))
    cam = _camera()
    moving = Renderer(mesh, app, np.random.default_rng(1), sensor_noise=0.0, threads=1).render(cam, None)[0]
    # The same renderer on the rays it should use, shaded by hand and finished the same way, is the image.
    r = Renderer(mesh, app, np.random.default_rng(1), sensor_noise=0.0, threads=1)
    o, d = r.caster.camera_rays(cam)
    hits = r.caster.cast(o, d)
    lin = r.shade(o, hits.face_ids, hits._t, d) * r._vignette(cam).ravel()[:, None]
    import cv2
    lin = np.clip(cv2.GaussianBlur(lin.reshape(90, 160, 3), (0, 0), 0.6), 0, 1)
    want = cv2.convertScaleAbs(cv2.pow(lin, 1 / 2.2), alpha=255.0)
    assert np.array_equal(moving, want)
    still = r.render(Camera("g", INTR, cam.pose), None)[0]
    assert (np.abs(still.astype(int) - moving.astype(int)).max(axis=2) > 8).mean() > 0.2


def test_exported_cameras_keep_their_row_rays_under_a_scaled_registration():
    """A survey drawn in another's frame (core/exchange/export.py): every pixel ray of a moving camera is
    the transformed ray, so the readout travel scales with the registration."""
    from core.exchange.export import _camera_in

    cam = _camera()
    T = np.eye(4)
    T[:3, :3] = 2.5 * Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    T[:3, 3] = [4.0, -1.0, 0.5]
    moved = _camera_in(cam, T)
    px = cam.pixel_grid(13)
    o, d = cam.pixel_rays(px)
    o2, d2 = moved.pixel_rays(px)
    np.testing.assert_allclose(o2, o @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(d2, d @ (T[:3, :3] / 2.5).T, atol=1e-12)
