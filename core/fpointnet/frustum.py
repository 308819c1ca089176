"""Frustums of mesh points behind 2D boxes, in a gravity-aligned frustum frame.

Frame (docs/fpointnet.md): the original Frustum PointNet rotates each frustum about the camera's vertical
(y) axis so that the frustum's centre ray lies in the y-z plane, keeping gravity along the camera's y axis.
Survey cameras look down, so gravity is along the optical axis instead; reeflift's frame is
  z = world up (+z; truth obbs have their heading about +z),
  x = the horizontal component of the undistorted ray through the 2D box centre (the frustum's heading),
      or the camera's x axis made horizontal when that ray is vertical (a nadir view of the image centre),
  y = z cross x,
  origin = the camera centre (as the original, which rotates the frustum but does not translate it).
Box headings in the frame are world headings minus the frame's azimuth atan2(x_y, x_x); box sizes and
heights are unchanged, so boxes stay gravity-aligned.

Vectorised: `project_cloud` projects the whole cloud through the distorted camera once per image and
keeps the points in front of the camera and inside the image; `ImageProjection.crop` then selects the
points of any box.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.cameras import Camera
from core.fpointnet.pointcloud import PointCloud

UP = np.array([0.0, 0.0, 1.0])
FRAME_DEFINITION: dict = {
    "name": "gravity-aligned-v1",
    "up": [0.0, 0.0, 1.0],
    "x": "horizontal component of the undistorted ray through the 2D box centre; "
         "the camera x axis made horizontal when that ray is vertical",
    "y": "up cross x",
    "origin": "camera centre (with a rolling shutter, the centre at the box centre's row)",
    "heading": "about +z, world heading minus the frame azimuth",
}
# Below this horizontal length the box-centre ray counts as vertical (its azimuth is noise).
_VERTICAL_TOL = 1e-6


@dataclass
class ImageProjection:
    """Cloud points seen by one camera: index (M,) int64 into the cloud, uv (M, 2) float64 pixels."""

    index: np.ndarray
    uv: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    def inside(self, box: np.ndarray) -> np.ndarray:
        """box : (4,) xyxy px -> (M,) bool, points inside the box (borders included)."""
        x0, y0, x1, y1 = (float(v) for v in box)
        u, v = self.uv[:, 0], self.uv[:, 1]
        return (u >= x0) & (u <= x1) & (v >= y0) & (v <= y1)

    def crop(self, box: np.ndarray) -> "ImageProjection":
        m = self.inside(box)
        return ImageProjection(self.index[m], self.uv[m])


def project_cloud(camera: Camera, points: np.ndarray, pad: float = 0.0) -> ImageProjection:
    """Project the cloud (P, 3) through the distorted camera once; keep points in front and in the image.

    `pad` px widens the image (boxes may reach slightly past its border after jitter).
    camera.project returns NaN behind the camera and past the lens model's valid field, so those drop.
    """
    points = np.asarray(points, dtype=np.float64)
    # Cheap pre-filter in the camera frame (in front) before the distortion polynomial.
    z = (points - camera.pose[:3, 3]) @ camera.pose[:3, 2]
    front = np.flatnonzero(z > 0)
    uv = camera.project(points[front])
    with np.errstate(invalid="ignore"):
        ok = ((uv[:, 0] >= -pad) & (uv[:, 0] <= camera.width + pad)
              & (uv[:, 1] >= -pad) & (uv[:, 1] <= camera.height + pad))
    return ImageProjection(front[ok], uv[ok])


def frustum_frames(camera: Camera, centers_px: np.ndarray, up: np.ndarray = UP) -> np.ndarray:
    """World-to-frustum rotations for boxes centred at centers_px (K, 2) -> (K, 3, 3), rows = x, y, z axes.

    The origin of each frame is the origin of the box centre's pixel ray (`frustum_poses`).
    """
    return frustum_poses(camera, centers_px, up)[0]


def frustum_poses(camera: Camera, centers_px: np.ndarray, up: np.ndarray = UP) -> tuple[np.ndarray, np.ndarray]:
    """World-to-frustum rotations (K, 3, 3) (rows = x, y, z axes) and frame origins (K, 3) world, for boxes
    centred at centers_px (K, 2).

    The origin is where the box centre's pixel ray starts: the camera centre, or with a rolling shutter the
    centre at the box centre's row (so the centre ray lies in the frame's x-z plane).
    """
    centers_px = np.asarray(centers_px, dtype=np.float64).reshape(-1, 2)
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    origins, d = camera.pixel_rays(centers_px)
    # Fallback azimuth: the camera's x axis made horizontal (defined for any camera not looking sideways
    # with x vertical; then use its y axis).
    cam_x = camera.rotation[:, 0] - np.dot(camera.rotation[:, 0], up) * up
    if np.linalg.norm(cam_x) < _VERTICAL_TOL:
        cam_x = camera.rotation[:, 1] - np.dot(camera.rotation[:, 1], up) * up
    cam_x = cam_x / np.linalg.norm(cam_x)
    h = d - (d @ up)[:, None] * up
    n = np.linalg.norm(h, axis=1)
    bad = ~np.isfinite(n) | (n < _VERTICAL_TOL)
    x = np.where(bad[:, None], cam_x, h / np.where(bad, 1.0, n)[:, None])
    y = np.cross(up, x)
    z = np.broadcast_to(up, x.shape)
    return np.stack([x, y, z], axis=1), origins


def to_frame(points: np.ndarray, rotation: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World points (N, 3) -> frustum frame (N, 3), rotation (3, 3) world-to-frame, origin (3,)."""
    return (np.asarray(points, dtype=np.float64) - origin) @ rotation.T


def from_frame(points: np.ndarray, rotation: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Frustum-frame points (N, 3) -> world (N, 3)."""
    return np.asarray(points, dtype=np.float64) @ rotation + origin


def frame_azimuth(rotation: np.ndarray) -> float:
    """Azimuth of the frame's x axis about +z (radians)."""
    return float(np.arctan2(rotation[0, 1], rotation[0, 0]))


def jitter_boxes(boxes: np.ndarray, rng: np.random.Generator, shift: float = 0.1,
                 scale: tuple[float, float] = (0.9, 1.1)) -> np.ndarray:
    """The original's 2D box augmentation: centre moved by up to +-shift of the box size per axis,
    width and height scaled independently by U(scale). boxes (K, 4) xyxy -> (K, 4)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    cx = 0.5 * (b[:, 0] + b[:, 2]) + w * shift * rng.uniform(-1, 1, len(b))
    cy = 0.5 * (b[:, 1] + b[:, 3]) + h * shift * rng.uniform(-1, 1, len(b))
    w2 = w * rng.uniform(scale[0], scale[1], len(b))
    h2 = h * rng.uniform(scale[0], scale[1], len(b))
    return np.stack([cx - w2 / 2, cy - h2 / 2, cx + w2 / 2, cy + h2 / 2], axis=1)


def jitter_envelope(box: np.ndarray, shift: float = 0.1, max_scale: float = 1.1) -> np.ndarray:
    """The box (4,) grown to contain every jitter of it (candidate points for augmentation)."""
    x0, y0, x1, y1 = (float(v) for v in box)
    w, h = x1 - x0, y1 - y0
    gx, gy = w * (shift + (max_scale - 1) / 2), h * (shift + (max_scale - 1) / 2)
    return np.array([x0 - gx, y0 - gy, x1 + gx, y1 + gy])


def resample(n_available: int, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Indices (n_points,) into n_available points: without replacement when there are enough, else all
    of them once plus random repeats (so no point of a small frustum is lost), shuffled."""
    if n_available <= 0:
        raise ValueError("cannot resample an empty frustum")
    if n_available >= n_points:
        return rng.choice(n_available, n_points, replace=False)
    extra = rng.integers(0, n_available, n_points - n_available)
    return rng.permutation(np.concatenate([np.arange(n_available), extra]))


@dataclass
class Frustum:
    """One frustum ready for the network.

    features : (N, C) float32 (xyz in the frustum frame, then the optional label one-hot);
    cloud_index : (N,) int64 point of the cloud behind each row; rotation : (3, 3) world-to-frame;
    origin : (3,) world; n_in_box : points found in the box before resampling; box : (4,) xyxy px.
    """

    features: np.ndarray
    cloud_index: np.ndarray
    rotation: np.ndarray
    origin: np.ndarray
    n_in_box: int
    box: np.ndarray


class FrustumBuilder:
    """Turns (camera, boxes) into `Frustum`s over one point cloud.

    label_index : optional (P,) int64 per-point channel index in [0, n_label_channels) (the facet's predicted
    class: 0 substrate, then the vocabulary's classes in order); when given, features gain a one-hot of it.
    """

    def __init__(self, cloud: PointCloud, n_points: int = 1024, label_index: np.ndarray | None = None,
                 n_label_channels: int = 0, up: np.ndarray = UP) -> None:
        self.cloud = cloud
        self.n_points = int(n_points)
        self.label_index = label_index
        self.n_label_channels = int(n_label_channels) if label_index is not None else 0
        self.up = np.asarray(up, dtype=np.float64)

    @property
    def n_channels(self) -> int:
        return 3 + self.n_label_channels

    def project(self, camera: Camera, pad: float = 0.0) -> ImageProjection:
        return project_cloud(camera, self.cloud.points, pad=pad)

    def build(self, camera: Camera, projection: ImageProjection, boxes: np.ndarray,
              rng: np.random.Generator, min_points: int = 1) -> list[Frustum | None]:
        """Frustums of boxes (K, 4) from a projection of this camera; None where a box holds fewer than
        `min_points` points."""
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        if len(boxes) == 0:
            return []
        centers = 0.5 * (boxes[:, :2] + boxes[:, 2:])
        rots, origins = frustum_poses(camera, centers, self.up)
        out: list[Frustum | None] = []
        for k, box in enumerate(boxes):
            origin = origins[k]
            idx = projection.index[projection.inside(box)]
            if len(idx) < max(1, min_points):
                out.append(None)
                continue
            chosen = idx[resample(len(idx), self.n_points, rng)]
            out.append(Frustum(self.features(chosen, rots[k], origin), chosen, rots[k], origin, len(idx), box))
        return out

    def features(self, cloud_index: np.ndarray, rotation: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """(N,) cloud indices -> (N, C) float32 features."""
        xyz = to_frame(self.cloud.points[cloud_index], rotation, origin)
        if not self.n_label_channels:
            return xyz.astype(np.float32)
        onehot = np.zeros((len(cloud_index), self.n_label_channels), dtype=np.float32)
        onehot[np.arange(len(cloud_index)), self.label_index[cloud_index]] = 1.0
        return np.concatenate([xyz.astype(np.float32), onehot], axis=1)


def point_label_index(cloud: PointCloud, face_labels: np.ndarray | None, class_ids: list[int]) -> np.ndarray:
    """(P,) int64 label channel per point: 0 for substrate/unknown, 1 + position of the facet's class."""
    out = np.zeros(len(cloud), dtype=np.int64)
    if face_labels is None:
        return out
    lut = {int(c): i + 1 for i, c in enumerate(class_ids)}
    lab = cloud.face_values(np.asarray(face_labels, dtype=np.int64), fill=0)
    for c, i in lut.items():
        out[lab == c] = i
    return out
