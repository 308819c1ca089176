"""One image's camera (`Camera`: intrinsics, camera-to-world pose, optional rolling shutter) and `look_at`.

Conventions: core/cameras/__init__.py.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from core.cameras.intrinsics import Intrinsics
from core.cameras.rolling_shutter import RollingShutter, project_on_rows

# Points per block in Camera.project, global and rolling shutter (measured best with bench/raycast.py:
# 2^16 on a 2-core Xeon; 2^15 on a 2-core AMD EPYC, 512 KiB L2 a core: 2^14 took ~7 % more, 2^13 ~30 %).
_PROJECT_BLOCK = 1 << 16
_ROLLING_BLOCK = 1 << 15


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
        if self.rolling_shutter is not None:
            # The rolling-shutter solve has several times the temporaries: smaller blocks keep them in
            # cache, and each block's camera frame is made there too (the whole array's two (N, 3)
            # temporaries would leave the cache before the solve reads them; the same values per row).
            pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
            out = np.empty((len(pts), 2))
            for start in range(0, len(pts), _ROLLING_BLOCK):
                blk = pts[start:start + _ROLLING_BLOCK]
                out[start:start + len(blk)] = self._project_camera_frame(self.world_to_camera(blk))
            return out
        pc = self.world_to_camera(points_world)
        if len(pc) <= _PROJECT_BLOCK:
            return self._project_camera_frame(pc)
        # Blocks keep the many temporaries in cache (whole-array temporaries cost page faults on a busy
        # machine); element-wise arithmetic gives the same values either way.
        out = np.empty((len(pc), 2))
        for start in range(0, len(pc), _PROJECT_BLOCK):
            out[start:start + _PROJECT_BLOCK] = self._project_camera_frame(pc[start:start + _PROJECT_BLOCK])
        return out

    def _project_camera_frame(self, pc: np.ndarray) -> np.ndarray:
        if self.rolling_shutter is None or self.rolling_shutter.is_zero():
            return self.intrinsics.project(pc)
        return project_on_rows(self, pc)

    def _sigma(self, v: np.ndarray) -> np.ndarray:
        half = 0.5 * self.height
        return (v - half) / half

    def centres_at_rows(self, v: np.ndarray) -> np.ndarray:
        """Camera centre (N, 3) world at image rows v (N,) (the same centre for a global shutter)."""
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        if self.rolling_shutter is None:
            return np.broadcast_to(self.pose[:3, 3], (len(v), 3)).copy()
        t = self._sigma(v)[:, None] * self.rolling_shutter.translation
        return self.pose[:3, 3] + t @ self.pose[:3, :3].T

    def pixel_rays(self, pixels: np.ndarray, start: str = "distorted") -> tuple[np.ndarray, np.ndarray]:
        """Rays through pixels, undistorted exactly.

        pixels : (N, 2) float -> origins (N, 3) float64 (the camera centre; with a rolling shutter the
        centre at the pixel's row), directions (N, 3) float64 unit, in world coordinates. Directions are
        NaN where the pixel has no valid ray. start: Newton's start (`Intrinsics.undistort_pixels`).
        """
        xn, yn = self.intrinsics.undistort_pixels(pixels, start=start)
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
