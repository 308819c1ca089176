"""The fast rolling-shutter row solve (core/cameras/rolling_shutter.py): exact to 1e-9 px, engaged for drone-like
readouts, handing what it cannot certify to the general solve."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.cameras import rolling_shutter
from core.cameras import Camera, Distortion, Intrinsics, RollingShutter, look_at
from core.cameras.rolling_shutter import _sin_versin

FRAME = Intrinsics(4000, 3000, 2900.0, 2905.0, 2011.5, 1493.0, 0.4,
                   Distortion(k1=-0.12, k2=0.03, k3=-0.004, k4=0.0005, p1=0.0006, p2=-0.0004))
DRONE = RollingShutter(Rotation.from_rotvec([0.012, -0.02, 0.008]).as_matrix(), np.array([0.03, -0.04, 0.005]))
# 11 degrees of turn and half a metre of travel from the middle row to the last: a whip pan.
FAST = RollingShutter(Rotation.from_rotvec([0.2, 0.1, 0.0]).as_matrix(), np.array([0.5, 0.0, 0.0]))
# Half a turn of 70 degrees: beyond what the float32 steps certify for the far rows.
WILD = RollingShutter(Rotation.from_rotvec([0.6, 0.9, 0.3]).as_matrix(), np.array([2.0, 1.0, 0.0]))


def _scene(n: int, seed: int) -> tuple[Camera, np.ndarray]:
    """Points over the image of a camera 10 m above them and up to about an image width beyond it on
    every side, 6 to 11 m away. (Rows tens of heights off the sensor are left to the general solve:
    float32 cannot place them to 1e-9 px.)"""
    pose = look_at(np.array([0.0, 0.0, 10.0]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-7, 7, n), rng.uniform(-5.5, 5.5, n), rng.uniform(-1, 4, n)])
    return Camera("c", FRAME, pose), pts


def _row_residual(cam: Camera, pts: np.ndarray, px: np.ndarray) -> np.ndarray:
    """|pixel through the pose of the output's own row - output| (N,): about the output's error."""
    pc = cam.world_to_camera(pts)
    u, v = rolling_shutter.rolling_pixels(cam, *(np.ascontiguousarray(pc[:, i]) for i in range(3)), (px[:, 1] - 1500.0) / 1500.0)
    return np.hypot(u - px[:, 0], v - px[:, 1])


def test_drone_readout_is_solved_fast_to_1e9_px():
    plain, pts = _scene(60_000, 0)
    cam = Camera("c", plain.intrinsics, plain.pose, rolling_shutter=DRONE)
    pc = cam.world_to_camera(pts)
    u, v, bad = rolling_shutter.solve_rows(cam, *(np.ascontiguousarray(pc[:, i]) for i in range(3)))
    seen = np.isfinite(plain.project(pts)[:, 0])
    assert seen.mean() > 0.5
    # The fast solve certifies practically every imaged point (the general one costs twice as much).
    assert bad[seen].mean() < 1e-3
    px = np.column_stack([u, v])
    assert _row_residual(cam, pts, px)[~bad].max() < 1e-9
    # Through Camera.project, with whatever went to the general solve.
    out = cam.project(pts)
    ok = np.isfinite(out[:, 0])
    assert abs(ok.mean() - seen.mean()) < 0.01  # the motion moves the lens's field edge a little
    assert _row_residual(cam, pts[ok], out[ok]).max() < 1e-9
    np.testing.assert_array_equal(out[~bad], px[~bad])


@pytest.mark.parametrize("motion", [FAST, WILD], ids=["whip-pan", "wild"])
def test_fast_motions_are_solved_and_what_is_not_certified_falls_back(motion):
    plain, pts = _scene(20_000, 1)
    cam = Camera("c", plain.intrinsics, plain.pose, rolling_shutter=motion)
    pc = cam.world_to_camera(pts)
    u, v, bad = rolling_shutter.solve_rows(cam, *(np.ascontiguousarray(pc[:, i]) for i in range(3)))
    out = cam.project(pts)
    ok = np.isfinite(out[:, 0])
    assert ok.mean() > 0.5
    res = _row_residual(cam, pts[ok], out[ok])
    fast = ~bad[ok]
    assert fast.mean() > 0.5 and res[fast].max() < 1e-9
    np.testing.assert_array_equal(out[ok][fast], np.column_stack([u, v])[ok][fast])
    if motion is WILD:  # the general solve took the rest; its own error estimate is looser
        assert (~fast).sum() > 100 and res[~fast].max() < 1e-7


def test_points_the_middle_row_cannot_image_stay_nan():
    plain, _ = _scene(10, 2)
    cam = Camera("c", plain.intrinsics, plain.pose, rolling_shutter=DRONE)
    behind = np.array([[0.0, 0.0, 11.0], [0.5, 0.2, 20.0], [np.nan, 0.0, 0.0], [500.0, 0.0, 9.0]])
    assert np.isnan(cam.project(behind)).all()


@pytest.mark.parametrize("intr", [
    Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0),
    Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0, distortion=Distortion(k1=-0.05, d1=0.02)),
    Intrinsics(640, 480, 300.0, 300.0, 320.0, 240.0, distortion=Distortion(k1=0.02), projection="equidistant"),
], ids=["pinhole", "rational", "fisheye"])
def test_models_outside_the_fast_solve_still_project_on_their_row(intr):
    cam = Camera("c", intr, look_at([0, 0, 3.0], [0.1, 0, 0], up=[0, 1, 0]), rolling_shutter=DRONE)
    grid = cam.pixel_grid(37)
    o, d = cam.pixel_rays(grid)
    back = cam.project(o + 2.5 * d)
    assert np.abs(back - grid).max() < 1e-6
    assert rolling_shutter.handles(intr) == (intr.projection == "perspective" and not intr.distortion.d1)


def test_series_sine_and_versine_are_exact_to_the_last_bits():
    a = np.concatenate([np.linspace(-0.25, 0.25, 2001), [1e-9, 0.0, 0.3, -2.0, 3.1, np.nan]])
    s, g = _sin_versin(a)
    np.testing.assert_allclose(s, np.sin(a), rtol=3e-16, atol=0)
    # 1 - cos loses digits to cancellation for small angles (as numpy's branch, past a quarter radian,
    # does); 2 sin^2(a/2) does not.
    series = np.abs(a) <= 0.25
    np.testing.assert_allclose(g[series], 2 * np.sin(a[series] / 2) ** 2, rtol=6e-16, atol=0)
    np.testing.assert_allclose(g[~series], 2 * np.sin(a[~series] / 2) ** 2, rtol=1e-14, atol=0)
    assert np.isnan(s[-1]) and np.isnan(g[-1])
