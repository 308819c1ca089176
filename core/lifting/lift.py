"""Back-projection of 2D detection boxes onto the mesh (the thesis's base step, section 3.5).

All rays of all detections are cast in one `RayCaster.cast` call: pixels are built per image (each
image has its own pose and possibly lens), undistorted exactly with `Camera.pixel_rays`, then stacked.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from core.boxes import Detections2D
from core.cameras import Camera
from core.raycast import RayCaster

# Unit-box sample layout of the base method: 4 corners, 4 corners inset by 10% (fallback 1), 5x5 grid
# inset by 10% (fallback 2 and robust depth reference).
_CORNERS = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
_INSET = 0.1
_GRID_N = 5
# A corner hit is "far away" (through a gap, onto a distant surface) when its range differs from the
# median range of the box's grid hits by more than this factor.
_DEPTH_FACTOR = 2.0


def grid_offsets(n: int, inset: float) -> np.ndarray:
    """(n*n, 2) unit-box coordinates of an n x n grid whose outer samples sit `inset` inside the box."""
    t = np.linspace(inset, 1.0 - inset, n) if n > 1 else np.array([0.5])
    gx, gy = np.meshgrid(t, t)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def detection_cameras(cameras: Mapping[int, Camera], dets: Detections2D) -> np.ndarray:
    """(N,) bool: the detection's image has a camera."""
    return np.array([int(i) in cameras for i in dets.image_ids], dtype=bool)


def cast_box_samples(caster: RayCaster, cameras: Mapping[int, Camera], dets: Detections2D,
                     offsets: np.ndarray, pixel_inset: float = 0.5, want_points: bool = True):
    """Cast one ray per (detection, unit-box offset).

    offsets : (K, 2) in [0, 1]^2 (0 = box's left/top edge). Pixels are kept `pixel_inset` px inside the box
    so a corner sample is the centre of the box's corner pixel. Detections without a camera miss.
    Returns face_ids (N, K) int64 (-1 miss), distances (N, K) float64 (inf miss), points (N, K, 3) or None.
    """
    n, k = len(dets), len(offsets)
    face_ids = np.full((n, k), -1, dtype=np.int64)
    dist = np.full((n, k), np.inf)
    points = np.full((n, k, 3), np.nan) if want_points else None
    if n == 0:
        return face_ids, dist, points
    b = dets.boxes
    lo = b[:, :2] + pixel_inset
    hi = np.maximum(b[:, 2:] - pixel_inset, lo)
    pix = lo[:, None, :] + offsets[None, :, :] * (hi - lo)[:, None, :]  # (N, K, 2)
    origins, dirs, rows = [], [], []
    for image_id in np.unique(dets.image_ids):
        cam = cameras.get(int(image_id))
        if cam is None:
            continue
        idx = np.flatnonzero(dets.image_ids == image_id)
        o, d = cam.pixel_rays(pix[idx].reshape(-1, 2), start="grid")  # the lens's grid start: half the time
        origins.append(o)
        dirs.append(d)
        rows.append(idx)
    if not rows:
        return face_ids, dist, points
    rows_all = np.concatenate(rows)
    hits = caster.cast(np.concatenate(origins), np.concatenate(dirs))
    face_ids[rows_all] = hits.face_ids.reshape(-1, k)
    dist[rows_all] = hits.distances.reshape(-1, k)
    if want_points:
        points[rows_all] = hits.points.reshape(-1, k, 3)
    return face_ids, dist, points


@dataclass
class BaseLift:
    """boxes : (N, 6) per-detection 3D boxes (NaN where dropped); valid : (N,) bool;
    source : (N,) int8 what the box came from: 0 corners, 1 corners with inset fallbacks, 2 grid, -1 dropped."""

    boxes: np.ndarray
    valid: np.ndarray
    source: np.ndarray


def lift_base(caster: RayCaster, cameras: Mapping[int, Camera], dets: Detections2D) -> BaseLift:
    """The thesis's base back-projection: min/max of the hit points of the box's four corner rays.

    Misses and outliers (documented in docs/lifting.md): a corner ray that misses, or whose range is
    more than `_DEPTH_FACTOR` times off the median range of the box's 5x5 grid hits (it went through a gap
    onto a far surface), is replaced by the same corner inset by 10% of the box. When a corner is still unusable the box is the min/max of the usable
    corners and the grid hits; with no hit at all the detection is dropped.
    """
    offs = np.concatenate([_CORNERS, _INSET + (1 - 2 * _INSET) * _CORNERS, grid_offsets(_GRID_N, _INSET)])
    fid, dist, pts = cast_box_samples(caster, cameras, dets, offs)
    n = len(dets)
    c_hit, i_hit, g_hit = fid[:, :4] >= 0, fid[:, 4:8] >= 0, fid[:, 8:] >= 0
    gd = np.where(g_hit, dist[:, 8:], np.nan)
    with warnings.catch_warnings():  # all-NaN rows (no grid hit) are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(gd, axis=1) if n else np.zeros(0)

    def plausible(d: np.ndarray, hit: np.ndarray) -> np.ndarray:
        ok = hit.copy()
        ref = med[:, None]
        has_ref = np.isfinite(ref)
        with np.errstate(invalid="ignore"):
            in_range = (d <= ref * _DEPTH_FACTOR) & (d >= ref / _DEPTH_FACTOR)
        return ok & (~has_ref | in_range)

    c_ok = plausible(dist[:, :4], c_hit)
    i_ok = plausible(dist[:, 4:8], i_hit)
    use_inset = ~c_ok & i_ok
    corner_pts = np.where(use_inset[:, :, None], pts[:, 4:8], pts[:, :4])
    corner_ok = c_ok | use_inset
    n_ok = corner_ok.sum(axis=1)
    boxes = np.full((n, 6), np.nan)
    source = np.full(n, -1, dtype=np.int8)
    from_corners = n_ok == 4
    cp = np.where(corner_ok[:, :, None], corner_pts, np.nan)
    gp = np.where(g_hit[:, :, None], pts[:, 8:], np.nan)
    from_grid = ~from_corners & g_hit.any(axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if from_corners.any():
            p = cp[from_corners]
            boxes[from_corners] = np.concatenate([np.nanmin(p, axis=1), np.nanmax(p, axis=1)], axis=1)
        if from_grid.any():
            p = np.concatenate([gp[from_grid], cp[from_grid]], axis=1)
            boxes[from_grid] = np.concatenate([np.nanmin(p, axis=1), np.nanmax(p, axis=1)], axis=1)
    source[from_corners] = np.where(use_inset[from_corners].any(axis=1), 1, 0)
    source[from_grid] = 2
    return BaseLift(boxes=boxes, valid=source >= 0, source=source)


def survey_cameras(survey) -> dict[int, Camera]:
    """image id -> Camera for every image of the survey that has one."""
    out = {}
    for image_id, info in survey.images.items():
        cam = survey.cameras.get(info.camera_label)
        if cam is not None:
            out[int(image_id)] = cam
    return out
