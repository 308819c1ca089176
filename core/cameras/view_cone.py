"""A conservative bound on what a camera can image: a cone around its optical axis (`ViewCone`), and the
test of world spheres against it (`may_image_spheres`), to skip exact projections of far-away points.

Every point `Camera.project` places inside the image (with `in_image`'s margin 0) lies inside the cone;
the converse does not hold (the cone is round, the image is not). The half-angle is the largest angle
off the axis of the image border's rays (border pixels undistorted exactly, 64 per side plus the
corners), widened by 1% + 1 mrad because the border is sampled, and never wider than the lens model's
valid field of view (`Intrinsics.max_valid_r2`), past which `project` gives NaN whatever the pixel.
That the border bounds the inside assumes the distortion is one-to-one up to `max_valid_r2` (the fold
is what that radius marks); when a border pixel has no ray (the image reaches past the fold), or when one
of a grid of rays past the cone projects into the image (a fold the radial scan misses: tangential or
thin-prism terms), only the valid field of view is used, and a pinhole or perspective lens with no such
bound gets no cone.

Rolling shutter: row s in [-1, 1] sees from centre + R (s t_rs), turned by R_rs^(-s); the cone's apex
therefore moves by up to |t_rs| (added to each sphere's radius) and its axis turns by up to the
angle of R_rs (added to the half-angle).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.cameras.camera import Camera
from core.cameras.intrinsics import Intrinsics

_BORDER_SAMPLES = 64      # pixels per image side whose rays bound the cone
_REL_MARGIN = 0.01        # widen the sampled half-angle by 1% ...
_ABS_MARGIN = 1e-3        # ... plus 1 mrad
_FOLD_RINGS, _FOLD_AZIMUTHS = 64, 720  # rays past the cone that must not reach the image (else: no cone)


@dataclass(frozen=True)
class ViewCone:
    """Apex (3,) world, unit axis (3,) world, half-angle (rad; pi: everything), apex travel (world units)."""

    apex: np.ndarray
    axis: np.ndarray
    half_angle: float
    travel: float


def _angle_of_radius(intr: Intrinsics, r: np.ndarray | float) -> np.ndarray | float:
    """Angle off the axis (rad) of undistorted normalised radius r (intrinsics.py's projections)."""
    if intr.projection == "perspective":
        return np.arctan(r)
    if intr.projection == "equidistant":
        return r
    return 2.0 * np.arcsin(np.minimum(np.asarray(r) / 2.0, 1.0))


def _border_pixels(width: int, height: int, n: int = _BORDER_SAMPLES) -> np.ndarray:
    """(4 n, 2) pixels along the image's edges, corners included."""
    xs, ys = np.linspace(0.0, width, n), np.linspace(0.0, height, n)
    return np.concatenate([np.stack([xs, np.zeros(n)], 1), np.stack([xs, np.full(n, float(height))], 1),
                           np.stack([np.zeros(n), ys], 1), np.stack([np.full(n, float(width)), ys], 1)])


def intrinsics_half_angle(intr: Intrinsics) -> float:
    """Half-angle (rad) of a cone about the optical axis holding every ray the image shows; pi when none
    is known (module docstring)."""
    cap = np.pi if not np.isfinite(intr.max_valid_r2) else float(_angle_of_radius(intr, np.sqrt(intr.max_valid_r2)))
    x, y = intr.undistort_pixels(_border_pixels(intr.width, intr.height))
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        return cap
    sampled = float(np.max(_angle_of_radius(intr, np.hypot(x, y))))
    a = min(cap, sampled * (1.0 + _REL_MARGIN) + _ABS_MARGIN)
    return a if a >= cap or not _folds_into_image(intr, a, cap) else cap


def _folds_into_image(intr: Intrinsics, a: float, cap: float) -> bool:
    """Whether a ray between a and cap rad off the axis (a grid of them) projects into the image: the
    check of the border's assumption that the distortion is one-to-one (tangential and thin-prism
    terms can fold the image where the radial scan of `max_valid_r2` does not see it)."""
    top = min(cap, 0.5 * np.pi - 1e-6) if intr.projection == "perspective" else min(cap, np.pi - 1e-6)
    if top <= a:
        return False
    theta, phi = np.meshgrid(np.linspace(a, top, _FOLD_RINGS), np.linspace(0.0, 2.0 * np.pi, _FOLD_AZIMUTHS,
                                                                             endpoint=False))
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1).reshape(-1, 3)
    px = intr.project(rays)
    with np.errstate(invalid="ignore"):
        inside = (px[:, 0] >= 0) & (px[:, 0] <= intr.width) & (px[:, 1] >= 0) & (px[:, 1] <= intr.height)
    return bool(inside.any())


def view_cone(camera: Camera, half_angle: float | None = None) -> ViewCone:
    """The camera's cone; `half_angle` (from `intrinsics_half_angle` of its intrinsics) saves the
    border undistortion when many cameras share intrinsics."""
    a = intrinsics_half_angle(camera.intrinsics) if half_angle is None else half_angle
    travel = 0.0
    rs = camera.rolling_shutter
    if rs is not None:
        r = rs.rotation
        turn = float(np.arctan2(0.5 * np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
                                0.5 * (np.trace(r) - 1.0)))
        a = min(np.pi, a + turn)
        travel = float(np.linalg.norm(rs.translation))
    return ViewCone(camera.center, camera.forward, float(a), travel)


def may_image_spheres(cone: ViewCone, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """centers (M, 3) float64 world, radii (M,) float64 -> (M,) bool: the sphere may hold a point the camera
    images (False only where no point of it can project into the image)."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    if cone.half_angle >= np.pi:
        return np.ones(len(centers), dtype=bool)
    # 1e-9 of the distance absorbs the rounding of the arithmetic below
    d = centers - cone.apex
    dist = np.linalg.norm(d, axis=1)
    rad = np.asarray(radii, dtype=np.float64) + cone.travel + 1e-9 * (dist + 1.0)
    inside = dist <= rad
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.clip((d @ cone.axis) / dist, -1.0, 1.0)
        widen = np.arcsin(np.clip(rad / dist, 0.0, 1.0))
    return inside | (np.arccos(cos) <= cone.half_angle + widen + 1e-9)
