"""Newton's start for the undistortion (core/cameras/intrinsics.py): the lens's grid of exact inverses (start
"grid", what the lift casts with) gives the rays Newton gives from the distorted pixel (the default), within the
1e-9 px criterion, with NaN where there is no ray, near the fold of strong lenses included."""
from __future__ import annotations

import numpy as np
import pytest

from core.cameras import Camera, Distortion, Intrinsics
from core.cameras.intrinsics import _start_grid

W, H = 1352, 762

# Strong lenses whose radial polynomial folds inside the image's corners (so the grid has cells without
# rays), a Brown lens that does not fold there, and fisheyes; tangential, rational and thin-prism terms.
LENSES = {
    "brown strong": Intrinsics(W, H, 676.0, 676.0, W / 2 + 3.7, H / 2 - 2.1, 0.0,
                               Distortion(k1=-0.25, k2=0.08, k3=-0.004, p1=0.0006, p2=-0.0004)),
    "brown folding": Intrinsics(W, H, 560.0, 566.0, W / 2 - 8.0, H / 2 + 5.0, 0.4,
                                Distortion(k1=-0.42, k2=0.06, p1=0.002, p2=-0.0015)),
    "brown rational": Intrinsics(W, H, 600.0, 600.0, W / 2, H / 2, 0.0,
                                 Distortion(k1=-0.3, k2=0.05, d1=0.1, p1=0.001, p2=0.001, p3=0.02)),
    "fisheye folding": Intrinsics(W, H, 300.0, 301.0, W / 2 + 4.0, H / 2 - 3.0, 0.0,
                                  Distortion(k1=-0.12, k2=0.01, p1=0.0005, p2=-0.0003, sx1=0.001, sy1=-0.0005),
                                  "equidistant"),
    "equisolid": Intrinsics(W, H, 380.0, 380.0, W / 2, H / 2, 0.0,
                            Distortion(k1=0.05, k2=-0.01, p1=0.0002), "equisolid"),
}
TOL_PX = 1e-9


def _fold_radius_px(intr: Intrinsics) -> float:
    """Distorted radius (px, along x) of the fold: the largest radius the radial terms reach."""
    d = intr.distortion
    r = np.sqrt(intr.max_valid_r2)
    rd, _ = Distortion(d.k1, d.k2, d.k3, d.k4, d.d1, d.d2, d.d3).apply(np.array([r]), np.zeros(1))
    return float(rd[0] * intr.fx)


def _pixels(intr: Intrinsics) -> np.ndarray:
    """(N, 2): random pixels over and around the image, the grid's nodes and cell edges, and pixels on rays from
    the principal point just inside and just past the fold."""
    rng = np.random.default_rng(7)
    grid = _start_grid(intr)
    nv, nu = grid.cell_ok.shape
    gu, gv = np.meshgrid(grid.u0 + grid.h * np.arange(nu + 1), grid.v0 + grid.h * np.arange(nv + 1))
    nodes = np.stack([gu.ravel(), gv.ravel()], axis=1)
    rand = rng.uniform([-0.1 * W, -0.1 * H], [1.1 * W, 1.1 * H], (20000, 2))
    ang = rng.uniform(0, 2 * np.pi, 400)
    rf = _fold_radius_px(intr)
    scales = np.array([0.9, 0.99, 0.999, 0.99999, 1.00001, 1.001, 1.01, 1.1])
    fold = (np.array([intr.cx, intr.cy]) + rf * scales[:, None, None]
            * np.stack([np.cos(ang), np.sin(ang)], axis=1)[None]).reshape(-1, 2)
    return np.concatenate([rand, nodes, nodes + [0.5 * grid.h, 0.0], nodes + [0.0, 1e-9], fold,
                           [[np.nan, 10.0], [np.inf, 0.0]]])


def _reprojection_px(intr: Intrinsics, x: np.ndarray, y: np.ndarray, px: np.ndarray) -> np.ndarray:
    xd, yd = intr.distortion.apply(x, y)
    return np.hypot(intr.cx + intr.fx * xd + intr.skew * yd - px[:, 0], intr.cy + intr.fy * yd - px[:, 1])


@pytest.mark.parametrize("name", sorted(LENSES))
def test_grid_start_gives_the_rays_of_the_distorted_start(name):
    intr = LENSES[name]
    px = _pixels(intr)
    x0, y0 = intr.undistort_pixels(px)
    x1, y1 = intr.undistort_pixels(px, start="grid")
    nan0, nan1 = np.isnan(x0), np.isnan(x1)
    np.testing.assert_array_equal(nan0, nan1)
    np.testing.assert_array_equal(nan1, np.isnan(y1))
    ok = ~nan1
    assert ok.sum() > 15000
    # both meet the criterion, so they differ by no more than it allows: 2e-9 px through the lens's Jacobian
    assert _reprojection_px(intr, x1[ok], y1[ok], px[ok]).max() < TOL_PX
    assert _reprojection_px(intr, x0[ok], y0[ok], px[ok]).max() < TOL_PX
    a, b, c, d = intr.distortion.jacobian(x1[ok], y1[ok])
    s_min = np.linalg.svd(np.stack([np.stack([a, b], -1), np.stack([c, d], -1)], -2), compute_uv=False)[:, -1]
    diff = np.hypot(x1[ok] - x0[ok], y1[ok] - y0[ok]) * min(intr.fx, intr.fy)
    assert (diff * s_min <= 2 * TOL_PX * (1 + 1e-6) + 1e-15).all()
    cam = Camera("c", intr, np.eye(4))
    _, d0 = cam.pixel_rays(px[ok])
    _, d1 = cam.pixel_rays(px[ok], start="grid")
    np.testing.assert_array_equal(d1, cam.pixel_rays(px[ok], start="grid")[1])  # deterministic
    assert np.abs(d1 - d0).max() < 1e-9  # unit directions: radians
    # past the fold there is no ray, whichever the start: pixels whose distorted radius is beyond the fold's
    # by more than the tangential and thin-prism terms can move a point there
    dist = intr.distortion
    yd = (px[:, 1] - intr.cy) / intr.fy
    xd = (px[:, 0] - intr.cx - intr.skew * yd) / intr.fx
    with np.errstate(invalid="ignore"):
        beyond = np.hypot(xd, yd) > 1.001 * _fold_radius_px(intr) / intr.fx + intr.max_valid_r2 * (
            3 * (abs(dist.p1) + abs(dist.p2)) + abs(dist.sx1) + abs(dist.sy1))
    if name in ("brown folding", "brown rational"):
        assert beyond.sum() > 1000
    assert nan1[beyond].all() and nan0[beyond].all(), name


@pytest.mark.parametrize("name", ["brown folding", "fisheye folding"])
def test_folding_lenses_exercise_cells_without_rays(name):
    intr = LENSES[name]
    grid = _start_grid(intr)
    assert grid.cell_ok.any() and not grid.cell_ok.all()
    corners = np.array([[0.0, 0.0], [W, 0.0], [0.0, H], [W, H]])
    assert np.isnan(intr.undistort_pixels(corners, start="grid")[0]).all()  # the corners are past the fold


@pytest.mark.parametrize("name", sorted(LENSES))
def test_grid_start_is_close_to_the_ray(name):
    """The interpolated start is near the ray inside cells with rays (on the survey's GoPro-like lens within 1e-4,
    normalised: Newton then takes two steps where it takes five from the distorted pixel); worse only near a
    fold, where Newton still meets its criterion (above)."""
    intr = LENSES[name]
    grid = _start_grid(intr)
    rng = np.random.default_rng(3)
    px = rng.uniform([0, 0], [W, H], (5000, 2))
    x, y = np.full(len(px), np.nan), np.full(len(px), np.nan)
    grid.start(px, x, y)
    xr, yr = intr.undistort_pixels(px, start="grid")
    both = np.isfinite(x) & np.isfinite(xr)
    assert both.sum() > 1000
    err = np.maximum(np.abs(x - xr), np.abs(y - yr))[both]
    assert np.median(err) < 2e-4
    if name == "brown strong":
        assert err.max() < 1e-4
    outside = np.array([[-5.0 * W, 0.0], [0.0, 9.0 * H]])
    x, y = np.full(2, 0.25), np.full(2, 0.5)
    grid.start(outside, x, y)
    assert (x == 0.25).all() and (y == 0.5).all()  # beyond the grid: the start is left as it was


def test_unknown_start_is_refused():
    with pytest.raises(ValueError, match="start"):
        LENSES["brown strong"].undistort_pixels(np.zeros((1, 2)), start="pinhole")
