"""Exact frame-camera model: pinhole intrinsics, Brown-Conrady / OpenCV distortion, camera-to-world pose.

Conventions (see README "Conventions"):
- pixel coordinates: the image's top-left corner is (0, 0), x right, y down, the first pixel centre is
  (0.5, 0.5) (Metashape's and COLMAP's convention; OpenCV's first pixel centre is (0, 0));
- camera frame: x right, y down, z forward;
- poses are camera-to-world 4x4 float64.

One internal distortion model covers what Metashape and OpenCV write. On normalised coordinates
(x, y) = (X/Z, Y/Z), r2 = x^2 + y^2:

    radial = (1 + k1 r2 + k2 r2^2 + k3 r2^3 + k4 r2^4) / (1 + d1 r2 + d2 r2^2 + d3 r2^3)
    scale  = 1 + p3 r2 + p4 r2^2
    xd = x radial + (2 p1 x y + p2 (r2 + 2 x^2)) scale
    yd = y radial + (p1 (r2 + 2 y^2) + 2 p2 x y) scale
    xd += sx1 r2,   yd += sy1 r2          (thin prism, COLMAP's THIN_PRISM_FISHEYE)
    u = cx + fx xd + skew yd,   v = cy + fy yd

p1, p2 are in OpenCV's order; Metashape 1.4+'s P1 is this model's p2 and its P2 is p1.
OpenCV's rational k4..k6 are d1..d3 here; Metashape's k4 is an r^8 numerator term (k4 here).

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

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from core import shutter_rows

# Newton undistortion stops when the pixel residual is below this (the contract is 1e-6 px).
_UNDISTORT_TOL_PX = 1e-9
_UNDISTORT_MAX_ITER = 60
PROJECTIONS = ("perspective", "equidistant", "equisolid")
# Largest normalised radius each projection reaches (theta -> 180 degrees); perspective scans to 4
# (76 deg), as before, when it has distortion.
_PROJECTION_MAX_RADIUS = {"perspective": 4.0, "equidistant": np.pi, "equisolid": 2.0}


@dataclass(frozen=True)
class Distortion:
    """Lens distortion terms of the internal model (module docstring). All zero means a pinhole."""

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    d1: float = 0.0
    d2: float = 0.0
    d3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    p3: float = 0.0
    p4: float = 0.0
    sx1: float = 0.0
    sy1: float = 0.0

    def is_zero(self) -> bool:
        return not any(getattr(self, n) for n in self.__dataclass_fields__)

    def terms_in_use(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in self.__dataclass_fields__ if getattr(self, n) != 0.0}

    def apply(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distort normalised coordinates. x, y : (N,) float64 -> xd, yd : (N,) float64."""
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * (self.k3 + r2 * self.k4)))
        # Terms that are zero are skipped: the result is bitwise the same (x / 1.0, x * 1.0), and faster.
        if self.d1 or self.d2 or self.d3:
            radial = radial / (1.0 + r2 * (self.d1 + r2 * (self.d2 + r2 * self.d3)))
        xd = x * radial
        yd = y * radial
        if self.p1 or self.p2:
            xy = x * y
            tx = 2.0 * self.p1 * xy + self.p2 * (r2 + 2.0 * x * x)
            ty = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * xy
            if self.p3 or self.p4:
                scale = 1.0 + r2 * (self.p3 + r2 * self.p4)
                tx, ty = tx * scale, ty * scale
            xd = xd + tx
            yd = yd + ty
        if self.sx1 or self.sy1:
            xd = xd + self.sx1 * r2
            yd = yd + self.sy1 * r2
        return xd, yd

    def jacobian(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Partial derivatives (dxd/dx, dxd/dy, dyd/dx, dyd/dy) of `apply`, each (N,)."""
        r2 = x * x + y * y
        num = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * (self.k3 + r2 * self.k4)))
        dnum = self.k1 + r2 * (2.0 * self.k2 + r2 * (3.0 * self.k3 + r2 * 4.0 * self.k4))
        den = 1.0 + r2 * (self.d1 + r2 * (self.d2 + r2 * self.d3))
        dden = self.d1 + r2 * (2.0 * self.d2 + r2 * 3.0 * self.d3)
        radial = num / den
        dradial = (dnum * den - num * dden) / (den * den)  # d radial / d r2
        scale = 1.0 + r2 * (self.p3 + r2 * self.p4)
        dscale = self.p3 + 2.0 * self.p4 * r2
        tx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        ty = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        dtx_dx = 2.0 * self.p1 * y + 6.0 * self.p2 * x
        dtx_dy = 2.0 * self.p1 * x + 2.0 * self.p2 * y
        dty_dx = 2.0 * self.p1 * x + 2.0 * self.p2 * y
        dty_dy = 6.0 * self.p1 * y + 2.0 * self.p2 * x
        a = radial + 2.0 * x * x * dradial + dtx_dx * scale + 2.0 * x * tx * dscale
        b = 2.0 * x * y * dradial + dtx_dy * scale + 2.0 * y * tx * dscale
        c = 2.0 * x * y * dradial + dty_dx * scale + 2.0 * x * ty * dscale
        d = radial + 2.0 * y * y * dradial + dty_dy * scale + 2.0 * y * ty * dscale
        if self.sx1 or self.sy1:
            a = a + 2.0 * self.sx1 * x
            b = b + 2.0 * self.sx1 * y
            c = c + 2.0 * self.sy1 * x
            d = d + 2.0 * self.sy1 * y
        return a, b, c, d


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

    def distort_pixels(self, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
        """Normalised undistorted coordinates (N,), (N,) -> pixels (N, 2)."""
        xd, yd = self.distortion.apply(xn, yn)
        return np.stack([self.cx + self.fx * xd + self.skew * yd, self.cy + self.fy * yd], axis=-1)

    def undistort_pixels(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) -> normalised undistorted (x, y), each (N,); NaN where Newton did not converge.

        Newton's method on the 2x2 Jacobian, iterated until the reprojection error is below 1e-9 px
        (OpenCV's default 5 fixed-point iterations leave over a pixel at k1 = -0.3).
        """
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
        dist = self.distortion
        for _ in range(_UNDISTORT_MAX_ITER):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            xa, ya = x[idx], y[idx]
            fx_, fy_ = dist.apply(xa, ya)
            ex, ey = fx_ - xd[idx], fy_ - yd[idx]
            done = np.hypot(ex, ey) < tol
            active[idx[done]] = False
            keep = ~done
            idx, xa, ya, ex, ey = idx[keep], xa[keep], ya[keep], ex[keep], ey[keep]
            a, b, c, d = dist.jacobian(xa, ya)
            det = a * d - b * c
            with np.errstate(divide="ignore", invalid="ignore"):
                sx = (d * ex - b * ey) / det
                sy = (-c * ex + a * ey) / det
            x[idx] = xa - sx
            y[idx] = ya - sy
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


# Points per block in Camera.project, global and rolling shutter (measured best on a 2-core Xeon with
# bench/raycast.py: 2^16 and 2^14).
_PROJECT_BLOCK = 1 << 16
_ROLLING_BLOCK = 1 << 14
# Rodrigues turns of at most this angle use the Taylor series of sin and 1 - cos (exact in float64 to
# the last bit there, and several times cheaper than numpy's float64 sin and cos). A quarter radian
# covers the rows a perspective lens images for readouts of up to ~3 degrees.
_SERIES_MAX_ANGLE = 0.25
# Rolling-shutter projection: fixed-point then secant steps on the row until it moves less than this.
_SHUTTER_TOL_PX = 1e-9
_SHUTTER_MAX_ITER = 30


@dataclass(frozen=True, eq=False)
class RollingShutter:
    """The camera's motion while the sensor is read out, row by row (Metashape's `<rolling_shutter>`).

    rotation : (3, 3) R_rs, translation : (3,) t_rs in the camera frame, world units. The pose of image
    row v is pose @ [R_rs^(-sigma) | sigma t_rs] with sigma = (v - h/2) / (h/2): the middle row has the
    camera's own pose, the first and last rows sigma = -1, +1.
    """

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))):
            raise ValueError("rolling shutter needs a finite (3, 3) rotation and (3,) translation")
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
            raise ValueError("rolling shutter rotation is not a rotation (orthonormal, det +1)")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)
        # Axis-angle of R_rs (the principal logarithm), for fractional powers R_rs^sigma.
        # atan2 of (sin, cos) stays accurate for the small angles of a readout (arccos would not).
        w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
        angle = float(np.arctan2(0.5 * np.linalg.norm(w), 0.5 * (np.trace(r) - 1.0)))
        if angle == 0.0:
            axis = np.zeros(3)
        elif np.pi - angle < 1e-6:  # near 180 degrees w vanishes: the axis is the +1 eigenvector
            vals, vecs = np.linalg.eigh(0.5 * (r + r.T))
            axis = vecs[:, np.argmax(vals)]
        else:
            axis = w / np.linalg.norm(w)
        object.__setattr__(self, "_axis", axis)
        object.__setattr__(self, "_angle", angle)

    def is_zero(self) -> bool:
        return self._angle == 0.0 and not np.any(self.translation)

    def rotate(self, v: np.ndarray, power: np.ndarray) -> np.ndarray:
        """R_rs^power applied to each row: v (N, 3), power (N,) -> (N, 3) (Rodrigues, per row)."""
        return np.stack(self.rotate_xyz(v[:, 0], v[:, 1], v[:, 2], power), axis=-1)

    def to_row_frame(self, X: np.ndarray, Y: np.ndarray, Z: np.ndarray, sigma: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Middle-row camera-frame coordinates (N,) each -> the frame of row pose sigma (N,):
        R_rs^sigma (p - sigma t_rs), the inverse of that row's [R_rs^(-sigma) | sigma t_rs]."""
        x, y, z = (sigma * -t for t in self.translation)
        x += X
        y += Y
        z += Z
        return self.rotate_xyz(x, y, z, sigma)

    def rotate_xyz(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, power: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`rotate` on coordinates as separate (N,) arrays (numpy is slow on a 3-long inner axis)."""
        if self._angle == 0.0:
            return x.copy(), y.copy(), z.copy()
        a = np.asarray(power, dtype=np.float64) * self._angle
        kx, ky, kz = self._axis
        s, g = _sin_versin(a)
        # Rodrigues, x c + (k x v) s + k (k . v)(1 - c), written in place (half the memory traffic).
        along = kx * x
        along += ky * y
        along += kz * z
        along *= g
        c = np.subtract(1.0, g, out=g)
        out = []
        for v, cross, k in ((x, ky * z - kz * y, kx), (y, kz * x - kx * z, ky), (z, kx * y - ky * x, kz)):
            cross *= s
            cross += v * c
            cross += k * along
            out.append(cross)
        return out[0], out[1], out[2]


def _sin_versin(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sin(a) and 1 - cos(a), a (N,) float64 radians: Taylor series up to a^11 / a^12 where |a| is at
    most _SERIES_MAX_ANGLE (the first terms left out are below 1e-17 relative there), numpy's sin and
    cos elsewhere (per element, so a value does not depend on its neighbours)."""
    a = np.asarray(a, dtype=np.float64)
    big = np.abs(a) > _SERIES_MAX_ANGLE  # NaN stays in the series: NaN either way
    a2 = a * a
    s, g = a2 * (-1 / 39916800), a2 * (-1 / 479001600)  # Horner in a^2, in place
    for cs, cg in ((1 / 362880, 1 / 3628800), (-1 / 5040, -1 / 40320), (1 / 120, 1 / 720), (-1 / 6, -1 / 24)):
        s += cs
        s *= a2
        g += cg
        g *= a2
    s += 1.0
    s *= a
    g += 0.5
    g *= a2
    if big.any():
        s[big] = np.sin(a[big])
        g[big] = 1.0 - np.cos(a[big])
    return s, g


@dataclass(frozen=True, eq=False)
class Camera:
    """One image's camera: `label` (image name without extension), intrinsics, camera-to-world pose (4, 4).

    With `rolling_shutter` each image row has its own pose (`RollingShutter`); `pose`, `center` and
    `rotation` are then the middle row's, and `project` / `pixel_rays` use the row's pose exactly.
    """

    label: str
    intrinsics: Intrinsics
    pose: np.ndarray
    sensor: str = ""
    rolling_shutter: RollingShutter | None = None

    def __post_init__(self) -> None:
        pose = np.asarray(self.pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"camera {self.label!r}: pose must be a finite 4x4 matrix")
        object.__setattr__(self, "pose", pose)

    # -- basic properties ------------------------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.intrinsics.width

    @property
    def height(self) -> int:
        return self.intrinsics.height

    @property
    def center(self) -> np.ndarray:
        """(3,) float64 camera centre in world coordinates."""
        return self.pose[:3, 3].copy()

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64 camera-to-world rotation (columns: camera x, y, z axes in world)."""
        return self.pose[:3, :3]

    @property
    def forward(self) -> np.ndarray:
        """(3,) unit viewing direction (camera +z) in world coordinates."""
        return self.pose[:3, 2] / np.linalg.norm(self.pose[:3, 2])

    def with_pose(self, pose: np.ndarray) -> "Camera":
        return replace(self, pose=np.asarray(pose, dtype=np.float64))

    # -- geometry --------------------------------------------------------------------------------------
    def world_to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """points_world : (N, 3) float -> (N, 3) float64 in the camera frame."""
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        return (pts - self.pose[:3, 3]) @ self.pose[:3, :3]

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Project world points to pixels.

        points_world : (N, 3) float -> (N, 2) float64 pixel coordinates; NaN for points at or behind the
        camera plane and for points outside the lens model's valid field of view. With a rolling shutter
        the row is solved for (the row whose pose images the point on that row, to 1e-9 px).
        """
        pc = self.world_to_camera(points_world)
        # The rolling-shutter solve has several times the temporaries: smaller blocks keep them in cache.
        block = _PROJECT_BLOCK if self.rolling_shutter is None else _ROLLING_BLOCK
        if len(pc) <= block:
            return self._project_camera_frame(pc)
        # Blocks keep the many temporaries in cache (whole-array temporaries cost page faults on a busy
        # machine); element-wise arithmetic gives the same values either way.
        out = np.empty((len(pc), 2))
        for start in range(0, len(pc), block):
            out[start:start + block] = self._project_camera_frame(pc[start:start + block])
        return out

    def _project_camera_frame(self, pc: np.ndarray) -> np.ndarray:
        if self.rolling_shutter is None or self.rolling_shutter.is_zero():
            return self._camera_frame_to_pixels(pc)
        if not shutter_rows.handles(self.intrinsics):
            return self._project_rolling(pc, self._camera_frame_to_pixels(pc))
        # The fast solve (core/shutter_rows.py); the points it cannot certify to 1e-9 px take the general one.
        X, Y, Z = (np.ascontiguousarray(pc[:, i]) for i in range(3))
        u, v, bad = shutter_rows.solve_rows(self, X, Y, Z)
        out = np.empty((len(pc), 2))
        out[:, 0], out[:, 1] = u, v
        if bad.any():
            # Points the middle row does not image stay NaN, as in the general solve (it starts there).
            idx = np.flatnonzero(bad)
            px0 = self._camera_frame_to_pixels(pc[idx])
            seen = np.isfinite(px0[:, 1])
            idx, px0 = idx[seen], px0[seen]
            if len(idx):
                out[idx] = self._project_rolling(pc[idx], px0)
        return out

    def _camera_frame_to_pixels(self, pc: np.ndarray) -> np.ndarray:
        xn, yn, valid = self.intrinsics.normalise(pc)
        with np.errstate(invalid="ignore", over="ignore"):
            out = self.intrinsics.distort_pixels(xn, yn)
        out[~valid] = np.nan
        return out

    def _sigma(self, v: np.ndarray) -> np.ndarray:
        half = 0.5 * self.height
        return (v - half) / half

    def _rolling_pixels(self, X, Y, Z, sigma) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (u, v), each (N,), of middle-row camera-frame points (X, Y, Z) seen from row poses sigma."""
        intr = self.intrinsics
        x, y, z = self.rolling_shutter.to_row_frame(X, Y, Z, sigma)
        xn, yn, valid = intr.normalise_xyz(x, y, z)
        with np.errstate(invalid="ignore", over="ignore"):
            xd, yd = intr.distortion.apply(xn, yn)
        u = intr.cx + intr.fx * xd + intr.skew * yd
        v = intr.cy + intr.fy * yd
        u[~valid] = np.nan
        v[~valid] = np.nan
        return u, v

    def _project_rolling(self, pc: np.ndarray, px0: np.ndarray) -> np.ndarray:
        """Solve sigma = sigma(row of the point seen from the pose at sigma), per point, vectorised: the
        general solve, for the lenses core/shutter_rows.py does not handle and the points it leaves.

        pc : (N, 3) camera-frame points of the middle row's pose; px0 : (N, 2) their projection there.
        One fixed-point step from sigma = 0, then secant steps on r(sigma) = sigma(v(sigma)) - sigma. A point
        is done when its pixel is within 1e-9 px of the solution, estimated as |d px / d sigma| times the
        distance |r / (dr/dsigma)| to the root, both from the last two steps. A drone's readout needs three
        evaluations for most points, so three run on every point before the first test (no bookkeeping),
        and the rest only on the points that need more.
        """
        half = 0.5 * self.height
        X, Y, Z = (np.ascontiguousarray(pc[:, i]) for i in range(3))
        s_prev, u_prev, v_prev = np.zeros(len(pc)), px0[:, 0], px0[:, 1]
        r_prev = (v_prev - half) / half
        s_cur = r_prev.copy()
        out = np.full((len(pc), 2), np.nan)
        idx = None  # indices of the points still iterating, once some are done
        with np.errstate(divide="ignore", invalid="ignore"):
            for it in range(_SHUTTER_MAX_ITER):
                u, v = self._rolling_pixels(X, Y, Z, s_cur)
                r_cur = (v - half) / half - s_cur
                step = s_cur - s_prev
                slope = (r_cur - r_prev) / step
                if it >= 2:
                    motion = np.maximum(np.abs(u - u_prev), np.abs(v - v_prev)) / np.abs(step)
                    done = (motion * np.abs(r_cur / slope) < _SHUTTER_TOL_PX) | (r_cur == 0) | (step == 0)
                    done &= np.isfinite(v)
                    if idx is None:  # the first test, on every point: contiguous writes, no gathers
                        out[:, 0], out[:, 1] = u, v
                        out[~done] = np.nan  # filled again if those converge later
                        idx = np.arange(len(pc))
                    else:
                        out[idx[done], 0] = u[done]
                        out[idx[done], 1] = v[done]
                    keep = np.flatnonzero(~done & np.isfinite(r_cur))
                    if keep.size == 0:
                        break
                    idx, X, Y, Z = idx[keep], X[keep], Y[keep], Z[keep]
                    s_cur, r_cur, slope, u, v = s_cur[keep], r_cur[keep], slope[keep], u[keep], v[keep]
                secant = s_cur - r_cur / slope
                s_prev, r_prev, u_prev, v_prev = s_cur, r_cur, u, v
                s_cur = np.where(np.isfinite(secant), secant, s_cur + r_cur)
        return out

    def centres_at_rows(self, v: np.ndarray) -> np.ndarray:
        """Camera centre (N, 3) world at image rows v (N,) (the same centre for a global shutter)."""
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        if self.rolling_shutter is None:
            return np.broadcast_to(self.pose[:3, 3], (len(v), 3)).copy()
        t = self._sigma(v)[:, None] * self.rolling_shutter.translation
        return self.pose[:3, 3] + t @ self.pose[:3, :3].T

    def pixel_rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays through pixels, undistorted exactly.

        pixels : (N, 2) float -> origins (N, 3) float64 (the camera centre; with a rolling shutter the
        centre at the pixel's row), directions (N, 3) float64 unit, in world coordinates. Directions are
        NaN where the pixel has no valid ray.
        """
        xn, yn = self.intrinsics.undistort_pixels(pixels)
        rot = self.pose[:3, :3]
        if self.rolling_shutter is not None:
            v = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)[:, 1]
            return self.row_rays(self.intrinsics.directions(xn, yn), v)
        if self.intrinsics.projection == "perspective":
            d_cam = np.stack([xn, yn, np.ones_like(xn)], axis=-1)
            d_world = d_cam @ rot.T
            d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
        else:
            d_world = self.intrinsics.directions(xn, yn) @ rot.T
        origins = np.broadcast_to(self.pose[:3, 3], d_world.shape).copy()
        return origins, d_world

    def row_rays(self, d_cam: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rays (origins (N, 3), directions (N, 3)) of camera-frame unit directions d_cam (N, 3) seen
        on image rows v (N,): row v's pose is pose @ [R_rs^(-sigma) | sigma t_rs], so the ray turns by
        R_rs^(-sigma) and starts at the row's centre (the plain pose without a rolling shutter)."""
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        if self.rolling_shutter is not None:
            d_cam = self.rolling_shutter.rotate(d_cam, -self._sigma(v))
        return self.centres_at_rows(v), d_cam @ self.pose[:3, :3].T

    def in_image(self, pixels: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """pixels : (N, 2) -> (N,) bool, inside [margin, size - margin] on both axes (NaN is outside)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        with np.errstate(invalid="ignore"):
            return (
                (px[:, 0] >= margin)
                & (px[:, 0] <= self.width - margin)
                & (px[:, 1] >= margin)
                & (px[:, 1] <= self.height - margin)
            )

    def pixel_grid(self, step: int = 1) -> np.ndarray:
        """(H/step * W/step, 2) pixel centres, row-major (y outer), at every `step`-th pixel."""
        xs = np.arange(0, self.width, step, dtype=np.float64) + 0.5
        ys = np.arange(0, self.height, step, dtype=np.float64) + 0.5
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx.ravel(), gy.ravel()], axis=-1)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world (4, 4) pose at `eye` looking at `target`; the image's top points along `up`.

    For a camera looking straight down, pass the heading as `up` (the direction the image top faces).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    upv = np.asarray(up, dtype=np.float64)
    upv = upv / np.linalg.norm(upv)
    if abs(float(np.dot(z, upv))) > 0.999:
        upv = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = -(upv - np.dot(upv, z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


class CameraSet(dict):
    """Mapping image label -> `Camera`, plus the labels that could not be used.

    `unaligned`: cameras the SfM could not place (no pose). `disabled`: cameras switched off in the project.
    `sensors`: sensor id -> description (for `reeflift cameras info`). `source`: the file read.
    `up`: the world "up" direction when the file's reference system defines one, else None.
    `metres_per_unit`: metres per unit of the world frame the poses are in (which is the frame of a mesh
    exported with them), None when the file does not say; `metres_per_unit_source` says where it came
    from (a short phrase, for `reeflift cameras info` and the survey record).
    """

    def __init__(self, cameras=(), *, unaligned=(), disabled=(), sensors=None, source: str = "", up=None,
                 format: str = "", format_version: str = "", metres_per_unit: float | None = None,
                 metres_per_unit_source: str = ""):
        super().__init__()
        if metres_per_unit is not None and not (np.isfinite(metres_per_unit) and metres_per_unit > 0):
            raise ValueError(f"metres_per_unit must be a finite number > 0 or None, found {metres_per_unit!r}")
        self.metres_per_unit = None if metres_per_unit is None else float(metres_per_unit)
        self.metres_per_unit_source = metres_per_unit_source
        # Filled by readers that have them (core/markers.py): marker id -> Marker, [ScaleBar], the chunk's
        # CRS as written (WKT), and what the reader wants the user to know.
        self.markers: dict = {}
        self.scale_bars: list = []
        self.crs: str = ""
        self.warnings: list[str] = []
        # Metashape projects: camera label -> photo path as the project stores it; the mesh's member path.
        self.photos: dict[str, str] = {}
        self.mesh_member: str | None = None
        # Markers with references: a core.georef.Georeference (world -> the chunk's CRS), its summary line.
        self.georeference = None
        self.georeference_summary: str = ""
        # Metashape projects: world <- chunk internal frame (4, 4), for the project's own mesh; the chunk label.
        self.chunk_to_world: np.ndarray | None = None
        self.chunk_label: str | None = None
        self.format = format
        self.format_version = format_version
        for cam in cameras:
            self[cam.label] = cam
        self.unaligned: list[str] = list(unaligned)
        self.disabled: list[str] = list(disabled)
        self.sensors: dict[str, dict] = dict(sensors or {})
        self.source = source
        self.up = None if up is None else np.asarray(up, dtype=np.float64)

    def find(self, image_name: str) -> Camera | None:
        """The camera of an image file name: exact label, else the name without its extension."""
        if image_name in self:
            return self[image_name]
        no_ext = image_name.rsplit(".", 1)[0] if "." in image_name.rsplit("/", 1)[-1] else image_name
        if no_ext in self:
            return self[no_ext]
        base = image_name.rsplit("/", 1)[-1]
        if base in self:
            return self[base]
        stem = base.rsplit(".", 1)[0]
        return self.get(stem)
