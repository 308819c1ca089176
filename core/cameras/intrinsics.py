"""Camera intrinsics: image size, focal lengths, principal point, distortion and the projection.

`Intrinsics.projection` says how a camera-frame point (X, Y, Z) becomes (x, y) before the distortion.
With rho = sqrt(X^2 + Y^2) and theta = atan2(rho, Z), the angle off the optical axis:

    perspective  (x, y) = (X, Y) / Z                         radius tan(theta), theta < 90 deg
    equidistant  (x, y) = (X, Y) / rho * theta               radius theta, theta < 180 deg
    equisolid    (x, y) = (X, Y) / rho * 2 sin(theta / 2)    radius 2 sin(theta/2), theta < 180 deg

Equidistant is Metashape's `fisheye` / `equidistant_fisheye` and COLMAP's and OpenCV's (cv2.fisheye)
fisheye models: their polynomial theta (1 + k1 theta^2 + ...) is this model's radial term on radius theta.
Equisolid is Metashape's `equisolid_fisheye`. The formulas are written in theta, so fisheye rays beyond
90 degrees off-axis (Z < 0) project and unproject; the field of view ends where the radial distortion
stops growing (`Intrinsics.max_valid_r2`) or at 180 degrees.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from core.cameras.distortion import Distortion

# Newton undistortion stops when the pixel residual is below this (the contract is 1e-6 px).
_UNDISTORT_TOL_PX = 1e-9
_UNDISTORT_MAX_ITER = 60
# Newton's start `undistort_pixels(start="grid")`: the exact inverses on a grid of this many cells along the
# image's longer side (and a cell beyond each edge), interpolated; a start a few 1e-5 off takes two Newton
# steps where the distorted pixel takes five at k1 = -0.25.
_START_GRID_CELLS = 128
PROJECTIONS = ("perspective", "equidistant", "equisolid")
# Largest normalised radius each projection reaches (theta -> 180 degrees); perspective scans to 4
# (76 deg), as before, when it has distortion.
_PROJECTION_MAX_RADIUS = {"perspective": 4.0, "equidistant": np.pi, "equisolid": 2.0}


@dataclass(frozen=True)
class Intrinsics:
    """Image size in pixels, focal lengths and principal point in pixels (project convention), distortion."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    skew: float = 0.0
    distortion: Distortion = field(default_factory=Distortion)
    projection: str = "perspective"

    def __post_init__(self) -> None:
        if self.projection not in PROJECTIONS:
            raise ValueError(f"projection must be one of {PROJECTIONS}, found {self.projection!r}")

    @property
    def is_fisheye(self) -> bool:
        return self.projection != "perspective"

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix in the project's pixel convention."""
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def normalise(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) -> undistorted normalised (x, y), each (N,), and valid (N,) bool.

        Invalid: at or behind the camera plane (perspective), straight behind or at the centre
        (fisheye), or beyond the lens's field of view (`max_valid_r2`).
        """
        return self.normalise_xyz(points_cam[:, 0], points_cam[:, 1], points_cam[:, 2])

    def normalise_xyz(self, X: np.ndarray, Y: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`normalise` on the coordinates as separate (N,) arrays."""
        # Points on or behind the camera plane divide by ~0; they are marked invalid.
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if self.projection == "perspective":
                x, y = X / Z, Y / Z
                valid = (Z > 0) & ~((x * x + y * y) > self.max_valid_r2)
                return x, y, valid
            rho = np.hypot(X, Y)
            theta = np.arctan2(rho, Z)
            radius = theta if self.projection == "equidistant" else 2.0 * np.sin(0.5 * theta)
            on_axis = rho == 0
            factor = np.where(on_axis, 0.0, radius / np.where(on_axis, 1.0, rho))
            x, y = X * factor, Y * factor
            valid = ((Z > 0) | ~on_axis) & (radius * radius <= self.max_valid_r2)
        return x, y, valid

    def directions(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Undistorted normalised (x, y), each (N,) -> camera-frame unit directions (N, 3); NaN in, NaN out.

        The exact inverse of `normalise`'s projection.
        """
        if self.projection == "perspective":
            d = np.stack([x, y, np.ones_like(x)], axis=-1)
            return d / np.linalg.norm(d, axis=1, keepdims=True)
        r = np.hypot(x, y)
        with np.errstate(invalid="ignore", divide="ignore"):
            theta = r if self.projection == "equidistant" else 2.0 * np.arcsin(r / 2.0)
            s = np.where(r > 0, np.sin(theta) / np.where(r > 0, r, 1.0), 1.0)
        return np.stack([x * s, y * s, np.cos(theta)], axis=-1)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) -> pixels (N, 2) float64; NaN where `normalise` finds them invalid."""
        xn, yn, valid = self.normalise(points_cam)
        with np.errstate(invalid="ignore", over="ignore"):
            out = self.distort_pixels(xn, yn)
        out[~valid] = np.nan
        return out

    def distort_pixels(self, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
        """Normalised undistorted coordinates (N,), (N,) -> pixels (N, 2)."""
        xd, yd = self.distortion.apply(xn, yn)
        return np.stack([self.cx + self.fx * xd + self.skew * yd, self.cy + self.fy * yd], axis=-1)

    def undistort_pixels(self, pixels: np.ndarray, start: str = "distorted") -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) -> normalised undistorted (x, y), each (N,); NaN where Newton did not converge.

        Newton's method on the 2x2 Jacobian, iterated until the reprojection error is below 1e-9 px
        (OpenCV's default 5 fixed-point iterations leave over a pixel at k1 = -0.3). start "distorted":
        Newton starts from the distorted point. "grid": from the lens's grid of exact inverses (`_start_grid`),
        interpolated, inside a grid cell whose four corners have rays (elsewhere from the distorted point):
        about half the time for a batch of pixels on a strong lens, the same criterion, so the same rays to
        within it, not bit for bit. The default stays "distorted" so that what is made from rays bit for bit
        (synthetic surveys, renders) does not change; a caller that casts many pixels once asks for "grid".
        """
        if start not in ("grid", "distorted"):
            raise ValueError(f"start must be 'grid' or 'distorted', not {start!r}")
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        yd = (pixels[:, 1] - self.cy) / self.fy
        xd = (pixels[:, 0] - self.cx - self.skew * yd) / self.fx
        dist = self.distortion
        if dist.is_zero():
            if self.is_fisheye:  # past 180 degrees a fisheye radius has no ray
                far = (xd * xd + yd * yd) > self.max_valid_r2
                xd[far], yd[far] = np.nan, np.nan
            return xd, yd
        x, y = xd.copy(), yd.copy()
        grid = _start_grid(self) if start == "grid" else None
        if grid is not None:
            grid.start(pixels, x, y)
        tol = _UNDISTORT_TOL_PX / max(abs(self.fx), abs(self.fy))
        active = np.ones(len(x), dtype=bool)
        # Pixels with no physical ray can make Newton diverge; they end up NaN below, quietly.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            x, y, active = self._newton(x, y, xd, yd, tol, active)
        bad = active.copy()
        # Points that ran out of iterations get a last check: accept if already within tolerance.
        if bad.any():
            with np.errstate(over="ignore", invalid="ignore"):
                fx_, fy_ = dist.apply(x[bad], y[bad])
                ok = np.hypot(fx_ - xd[bad], fy_ - yd[bad]) < tol
            bad[np.flatnonzero(bad)[ok]] = False
        bad |= ~np.isfinite(x) | ~np.isfinite(y)
        # A solution past the fold of the distortion polynomial is not the physical ray.
        with np.errstate(invalid="ignore"):
            bad |= (x * x + y * y) > self.max_valid_r2
        x[bad] = np.nan
        y[bad] = np.nan
        return x, y

    def _newton(self, x, y, xd, yd, tol, active):
        """Newton steps on the points still `active` until within `tol` (normalised): x, y (N,) the start,
        updated in place; returns x, y and active (those that ran out of iterations). The points in play
        are kept packed, so each step reads and writes only theirs."""
        dist = self.distortion
        idx = np.flatnonzero(active)
        xa, ya, xda, yda = x[idx], y[idx], xd[idx], yd[idx]
        for _ in range(_UNDISTORT_MAX_ITER):
            if idx.size == 0:
                break
            fx_, fy_ = dist.apply(xa, ya)
            ex, ey = fx_ - xda, fy_ - yda
            done = np.hypot(ex, ey) < tol
            if done.any():
                x[idx[done]], y[idx[done]] = xa[done], ya[done]
                keep = ~done
                idx, xa, ya, xda, yda, ex, ey = (v[keep] for v in (idx, xa, ya, xda, yda, ex, ey))
            a, b, c, d = dist.jacobian(xa, ya)
            det = a * d - b * c
            with np.errstate(divide="ignore", invalid="ignore"):
                sx = (d * ex - b * ey) / det
                sy = (-c * ex + a * ey) / det
            xa = xa - sx
            ya = ya - sy
        x[idx], y[idx] = xa, ya
        active[:] = False
        active[idx] = True
        return x, y, active

    @cached_property
    def max_valid_r2(self) -> float:
        """Largest squared normalised radius up to which the radial distortion is monotone.

        Beyond it the polynomial folds back, and a point far outside the field of view would project
        into the image; such points are treated as not imaged.
        """
        dist = self.distortion
        r_max = _PROJECTION_MAX_RADIUS[self.projection]
        if dist.is_zero():
            return np.inf if self.projection == "perspective" else r_max**2
        r = np.linspace(0.0, r_max, 8001)[1:]
        rd, _ = Distortion(dist.k1, dist.k2, dist.k3, dist.k4, dist.d1, dist.d2, dist.d3).apply(r, np.zeros_like(r))
        decreasing = np.flatnonzero(np.diff(rd) <= 0)
        return float(r[decreasing[0]] ** 2) if decreasing.size else float(r[-1] ** 2)


@dataclass(frozen=True)
class _StartGrid:
    """Exact undistorted x and y at pixels (u0 + i h, v0 + j h), i < nu, j < nv, as nodes (2, nv * nu) row-major
    (NaN where a node has no ray), and which cells (nv - 1, nu - 1) have rays at all four corners."""

    u0: float
    v0: float
    h: float
    nodes: np.ndarray
    cell_ok: np.ndarray

    def start(self, pixels: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
        """Overwrite x, y (N,) with the bilinear interpolation of the nodes at pixels (N, 2) inside a cell with
        rays at its corners; other entries are left as they are."""
        g = (pixels - (self.u0, self.v0)) / self.h  # (N, 2) in cells
        nv, nu = self.cell_ok.shape
        with np.errstate(invalid="ignore"):
            inside = (g[:, 0] >= 0) & (g[:, 0] < nu) & (g[:, 1] >= 0) & (g[:, 1] < nv)  # False for NaN
        if not inside.all():
            idx = np.flatnonzero(inside)
            g = g[idx]
        cell = np.minimum(g.astype(np.int64), (nu - 1, nv - 1))
        ok = self.cell_ok[cell[:, 1], cell[:, 0]]
        if not ok.all():
            idx = np.flatnonzero(inside)[ok] if inside.all() else idx[ok]
            g, cell = g[ok], cell[ok]
        elif inside.all():
            idx = slice(None)
        fu, fv = g[:, 0] - cell[:, 0], g[:, 1] - cell[:, 1]
        flat = cell[:, 1] * (nu + 1) + cell[:, 0]
        for nodes, out in zip(self.nodes, (x, y)):
            c00, c01 = nodes.take(flat), nodes.take(flat + 1)
            c10, c11 = nodes.take(flat + (nu + 1)), nodes.take(flat + (nu + 2))
            top = c00 + fu * (c01 - c00)
            out[idx] = top + fv * (c10 + fu * (c11 - c10) - top)


@lru_cache(maxsize=16)
def _start_grid(intrinsics: Intrinsics) -> _StartGrid:
    """The lens's `_StartGrid`: `_START_GRID_CELLS` square cells along the image's longer side, one more
    beyond each edge, its nodes undistorted from the distorted point (`Intrinsics.undistort_pixels`)."""
    h = max(intrinsics.width, intrinsics.height, 1) / _START_GRID_CELLS
    nu = int(np.ceil(intrinsics.width / h)) + 3
    nv = int(np.ceil(intrinsics.height / h)) + 3
    u = -h + h * np.arange(nu)
    v = -h + h * np.arange(nv)
    gu, gv = np.meshgrid(u, v)
    x, y = intrinsics.undistort_pixels(np.stack([gu.ravel(), gv.ravel()], axis=1), start="distorted")
    fin = (np.isfinite(x) & np.isfinite(y)).reshape(nv, nu)
    cell_ok = fin[:-1, :-1] & fin[:-1, 1:] & fin[1:, :-1] & fin[1:, 1:]
    return _StartGrid(float(u[0]), float(v[0]), float(h), np.stack([x, y]), cell_ok)
