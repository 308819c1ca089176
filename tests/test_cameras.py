"""Property tests of the camera model (core/cameras/): round trips, behind-camera, a worked example, OpenCV."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.cameras import Camera, Distortion, Intrinsics, look_at

SETTINGS = settings(max_examples=50, deadline=None)


def _rotation(a: float, b: float, c: float) -> np.ndarray:
    """(3, 3) rotation from three angles (z-y-x), enough to cover all orientations for these tests."""
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rx = np.array([[1, 0, 0], [0, cc, -sc], [0, sc, cc]])
    return rz @ ry @ rx


@st.composite
def cameras(draw, tangential: bool = True, rational: bool = False, skew: bool = True) -> Camera:
    """A realistic frame camera: |k1| <= 0.3, moderate k2, k3, |p| <= 0.005, fx 0.5-1.2 x width,
    principal point within 5% of the image centre, a random pose."""
    w = draw(st.integers(200, 4000))
    h = int(round(w * draw(st.floats(0.56, 1.0))))
    fx = w * draw(st.floats(0.5, 1.2))
    fy = fx * draw(st.floats(0.95, 1.05))
    cx = w / 2 + w * draw(st.floats(-0.05, 0.05))
    cy = h / 2 + h * draw(st.floats(-0.05, 0.05))
    p = st.floats(-0.005, 0.005) if tangential else st.just(0.0)
    dist = Distortion(
        k1=draw(st.floats(-0.3, 0.3)), k2=draw(st.floats(-0.1, 0.1)), k3=draw(st.floats(-0.05, 0.05)),
        d1=draw(st.floats(-0.05, 0.05)) if rational else 0.0, p1=draw(p), p2=draw(p),
    )
    sk = draw(st.floats(-1.0, 1.0)) if skew else 0.0
    intr = Intrinsics(w, h, fx, fy, cx, cy, sk, dist)
    angles = [draw(st.floats(-np.pi, np.pi)) for _ in range(3)]
    pose = np.eye(4)
    pose[:3, :3] = _rotation(*angles)
    pose[:3, 3] = [draw(st.floats(-100, 100)) for _ in range(3)]
    return Camera("cam", intr, pose)


def _whole_image_has_rays(cam: Camera) -> bool:
    """The radial model stays monotone (with a margin) out to the farthest image corner.

    Lenses whose polynomial folds inside the image are not physical; the model marks such pixels NaN.
    """
    intr = cam.intrinsics
    corner = max(np.hypot((u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy)
                 for u in (0, intr.width) for v in (0, intr.height))
    d = intr.distortion
    if not np.isfinite(intr.max_valid_r2):
        return True  # no distortion: every pixel has a ray
    r_max = np.sqrt(intr.max_valid_r2)
    rd, _ = Distortion(d.k1, d.k2, d.k3, d.k4, d.d1, d.d2, d.d3).apply(np.array([r_max]), np.zeros(1))
    return bool(rd[0] > 1.1 * corner)


def _test_pixels(cam: Camera) -> np.ndarray:
    """(N, 2) pixels over the whole image: a grid, the four corners and the edge midpoints."""
    w, h = cam.width, cam.height
    grid = cam.pixel_grid(step=max(1, min(w, h) // 25))
    edges = np.array([[0, 0], [w, 0], [0, h], [w, h], [w / 2, 0], [w / 2, h], [0, h / 2], [w, h / 2]], float)
    return np.concatenate([grid, edges])


@SETTINGS
@given(cameras())
def test_pixel_rays_then_project_returns_the_pixel(cam):
    assume(_whole_image_has_rays(cam))
    px = _test_pixels(cam)
    origins, dirs = cam.pixel_rays(px)
    assert np.all(np.isfinite(dirs)), "every pixel of a realistic lens has a ray"
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(origins, np.broadcast_to(cam.center, origins.shape))
    back = cam.project(origins + 7.5 * dirs)
    err = np.abs(back - px).max()
    assert err < 1e-6, f"round trip error {err} px"


@SETTINGS
@given(cameras(), st.integers(0, 2**32 - 1))
def test_project_then_pixel_rays_is_parallel(cam, seed):
    assume(_whole_image_has_rays(cam))
    rng = np.random.default_rng(seed)
    half = 0.6 * max(cam.width / cam.intrinsics.fx, cam.height / cam.intrinsics.fy)
    xn = rng.uniform(-half, half, (400, 2))
    depth = rng.uniform(0.1, 50.0, 400)
    pc = np.column_stack([xn * depth[:, None], depth])
    pts = pc @ cam.rotation.T + cam.center
    px = cam.project(pts)
    inside = cam.in_image(px)
    assume(inside.sum() >= 20)
    _, dirs = cam.pixel_rays(px[inside])
    want = pts[inside] - cam.center
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    sin_angle = np.linalg.norm(np.cross(dirs, want), axis=1)
    assert np.all(np.einsum("ij,ij->i", dirs, want) > 0)
    assert sin_angle.max() < 1e-9


@SETTINGS
@given(cameras(), st.integers(0, 2**32 - 1))
def test_points_behind_or_on_the_camera_plane_are_nan(cam, seed):
    rng = np.random.default_rng(seed)
    pc = rng.uniform(-5, 5, (50, 3))
    pc[:, 2] = -np.abs(pc[:, 2]) - 1e-3
    pc[0, 2] = 0.0  # on the camera plane
    with np.errstate(all="ignore"):  # z = 0 divides by zero inside project (documented NaN result)
        px = cam.project(pc @ cam.rotation.T + cam.center)
    assert np.all(np.isnan(px))
    assert not cam.in_image(px).any()


def test_hand_worked_projection():
    # Camera at C, image x along world +y, image y along world -x, looking along world +z.
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pose[:3, 3] = [1.0, 2.0, 3.0]
    intr = Intrinsics(1280, 960, 1000.0, 1000.0, 640.0, 480.0, 0.0, Distortion(k1=0.1, p1=0.001))
    cam = Camera("hand", intr, pose)
    # X - C = (0.2, 0.4, 2) -> camera frame (0.4, -0.2, 2) -> normalised (0.2, -0.1), r2 = 0.05.
    # radial = 1.005; xd = 0.201 + 2*0.001*0.2*(-0.1) = 0.20096; yd = -0.1005 + 0.001*(0.05 + 0.02) = -0.10043
    px = cam.project(np.array([[1.2, 2.4, 5.0]]))
    np.testing.assert_allclose(px, [[640 + 200.96, 480 - 100.43]], atol=1e-9)
    # Pinhole, no distortion: the principal point is the image of the optical axis.
    pin = Camera("pin", Intrinsics(100, 80, 50.0, 50.0, 50.0, 40.0), look_at([0, 0, 0], [0, 0, 10], up=[0, -1, 0]))
    np.testing.assert_allclose(pin.project(np.array([[0.0, 0.0, 10.0]])), [[50.0, 40.0]], atol=1e-12)
    origins, dirs = pin.pixel_rays(np.array([[50.0, 40.0]]))
    np.testing.assert_allclose(dirs, [[0.0, 0.0, 1.0]], atol=1e-12)


def test_look_at_points_the_camera_at_the_target():
    pose = look_at([1.0, 2.0, 10.0], [1.0, 2.0, 0.0], up=[0.0, 1.0, 0.0])
    cam = Camera("down", Intrinsics(100, 100, 80.0, 80.0, 50.0, 50.0), pose)
    np.testing.assert_allclose(cam.forward, [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(cam.project(np.array([[1.0, 2.0, 0.0]])), [[50.0, 50.0]], atol=1e-9)
    # The image top faces +y: a point further along +y lands above the centre (smaller v).
    assert cam.project(np.array([[1.0, 3.0, 0.0]]))[0, 1] < 50.0


@SETTINGS
@given(cameras(skew=False, rational=True), st.integers(0, 2**32 - 1))
def test_project_matches_opencv(cam, seed):
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(seed)
    half = 0.6 * max(cam.width / cam.intrinsics.fx, cam.height / cam.intrinsics.fy)
    depth = rng.uniform(0.5, 30.0, 200)
    pc = np.column_stack([rng.uniform(-half, half, (200, 2)) * depth[:, None], depth])
    pts = pc @ cam.rotation.T + cam.center
    ours = cam.project(pts)
    ok = np.isfinite(ours).all(axis=1)
    assume(ok.sum() >= 20)
    intr, d = cam.intrinsics, cam.intrinsics.distortion
    # OpenCV's first pixel centre is (0, 0), the project's (0.5, 0.5).
    k_cv = np.array([[intr.fx, 0.0, intr.cx - 0.5], [0.0, intr.fy, intr.cy - 0.5], [0.0, 0.0, 1.0]])
    coeffs = np.array([d.k1, d.k2, d.p1, d.p2, d.k3, d.d1, d.d2, d.d3])
    r_wc = cam.rotation.T
    # cv2.Rodrigues(matrix) loses ~1e-9 rad near the identity (1e-5 px at 0.5 m): use scipy's rotvec.
    rvec = Rotation.from_matrix(r_wc).as_rotvec()
    tvec = -r_wc @ cam.center
    theirs, _ = cv2.projectPoints(pts[ok].reshape(-1, 1, 3), rvec, tvec, k_cv, coeffs)
    theirs = theirs.reshape(-1, 2) + 0.5
    np.testing.assert_allclose(ours[ok], theirs, atol=1e-6 * max(1.0, np.abs(theirs).max() / 1e3))
