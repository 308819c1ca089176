"""Colony boxes in a test image, and the test image's face-id render cast only where scored colonies reach.

`project_boxes` is the thesis protocol's box projection (core/evaluation/protocol.py). `box_reach` also says
where in the image anything inside each box can show, so that the occlusion-aware projection, which reads
only the render pixels of the scored colonies' facets, casts the render there and nowhere else
(`visible_faces`): on a survey of several plots most of a test image shows substrate no colony box covers.

Why the pixels left out cannot hold a scored facet: a facet lies inside its colony's facet box, and a point
seen at a pixel lies on that pixel's ray (global shutter: its x/z, y/z in the camera frame are the ray's).
So a box whose part in front of the camera has x/z, y/z outside the extent of the image's rays shows nowhere;
a box wholly in front and inside the lens model shows only within the bbox of its projected edges (sampled;
a distorted edge bulges between samples by far less than the pad); any other box, only at the pixels whose
rays' x/z, y/z fall in the box's. A pixel cast holds what a full render holds there (the same ray).
"""
from __future__ import annotations

import weakref
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from core.boxes import AABB_EDGES, aabb_corners
from core.cameras import Camera
from core.cameras.intrinsics import Intrinsics
from core.raycast import _camera_frame_grid

_EDGE_SAMPLES = 9
# Near plane: fraction of the box-to-camera scale below which points count as behind the camera.
_NEAR = 1e-3
# Render pixels added around a box's projected bbox (`Render.reach_mask`).
_REACH_PAD = 2
# Up to this many rectangles `Render.reach_mask` sets one by one, above it sums their corners.
_FEW_RECTANGLES = 64
# Slack of the tests in x/z, y/z (about radians): rays and facets are cast in float32.
_RAY_SLACK = 1e-4

# box_reach codes
NOWHERE, IN_BBOX, ON_RAYS, ANYWHERE = 0, 1, 2, 3


class RaySlopes(NamedTuple):
    """x/z, y/z of the rays of every `step`-th pixel in the camera frame (the grid the render casts,
    core.raycast), row-major: uv (H'*W', 2), u and v (H'*W',) contiguous copies of its columns, lo and hi (2,)
    their extent, row_lo and row_hi (H', 2) each grid row's; width W'."""

    uv: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    u: np.ndarray
    v: np.ndarray
    row_lo: np.ndarray
    row_hi: np.ndarray
    width: int

    def within(self, lo: np.ndarray, hi: np.ndarray) -> tuple[int, int, np.ndarray]:
        """The pixels whose x/z, y/z lie in [lo, hi] (2,), 2, as (a, b, flags (b - a,) bool of pixels a..b-1):
        none outside the rows whose extent meets [lo, hi]."""
        rows = np.flatnonzero((self.row_lo <= hi).all(axis=1) & (self.row_hi >= lo).all(axis=1))
        if rows.size == 0:
            return 0, 0, np.zeros(0, dtype=bool)
        a, b = int(rows[0]) * self.width, (int(rows[-1]) + 1) * self.width
        u, v = self.u[a:b], self.v[a:b]
        return a, b, (u >= lo[0]) & (u <= hi[0]) & (v >= lo[1]) & (v <= hi[1])


@lru_cache(maxsize=16)
def _ray_slopes(intrinsics: Intrinsics, step: int) -> RaySlopes | None:
    """The render rays' x/z, y/z (`RaySlopes`); None when some ray does not point forward (a lens wider
    than 180 degrees)."""
    d = _camera_frame_grid(intrinsics, step)
    if len(d) == 0 or not (d[:, 2] > 0).all():
        return None
    uv = d[:, :2] / d[:, 2:]
    w = len(range(0, intrinsics.width, step))
    rows = uv.reshape(-1, w, 2)
    return RaySlopes(uv, uv.min(axis=0), uv.max(axis=0), np.ascontiguousarray(uv[:, 0]),
                     np.ascontiguousarray(uv[:, 1]), rows.min(axis=1), rows.max(axis=1), w)


def _slope_box(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) lo, hi of x/z, y/z over the part in front of the camera of each box, given as its edges' ends
    a, b (M, 12, 3) in the camera frame: that part is convex, so the bbox of its corners in front and of its
    edges' crossings of a plane just in front of the centre bounds it (inf, -inf: nothing in front)."""
    za, zb = a[..., 2], b[..., 2]
    eps = 1e-9 * max(float(np.abs(a).max()), 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = a + ((eps - za) / (zb - za))[..., None] * (b - a)  # where an edge crosses z = eps
    pts = np.concatenate([a, b, cross], axis=1)  # (M, 36, 3)
    front = np.concatenate([za >= eps, zb >= eps, (za < eps) != (zb < eps)], axis=1)
    uv = pts[..., :2] / np.where(front, pts[..., 2], 1.0)[..., None]
    return (np.where(front[..., None], uv, np.inf).min(axis=1),
            np.where(front[..., None], uv, -np.inf).max(axis=1))


def box_reach(camera: Camera, boxes: np.ndarray, near: float | None = None,
              slopes: tuple | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Boxes (M, 6) in an image: (M, 4) bbox x0, y0, x1, y1 px of the projected edge samples, unclipped (0
    for a box with none), (M,) bool some sample, (M,) int8 reach code and (M, 4) x/z, y/z bbox lo, hi of the
    box's part in front of the camera. Reach: NOWHERE nothing inside the box can show in the image, IN_BBOX
    only inside that bbox, ON_RAYS only at pixels whose rays' x/z, y/z lie in the box's, ANYWHERE unknown.
    slopes: the render rays' x/z, y/z (`RaySlopes`, `_ray_slopes`; None: no ray test, rolling shutter)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
    m = len(boxes)
    if m == 0:
        return np.zeros((0, 4)), np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int8), np.zeros((0, 4))
    cor = aabb_corners(boxes)
    pc = camera.world_to_camera(cor.reshape(-1, 3)).reshape(m, 8, 3)
    if near is None:
        near = _NEAR * max(float(np.abs(pc).max()), 1e-9)
    a, b = pc[:, AABB_EDGES[:, 0]], pc[:, AABB_EDGES[:, 1]]  # (M, 12, 3)
    za, zb = a[..., 2], b[..., 2]
    keep = (za >= near) | (zb >= near)
    a2, b2 = a, b
    if (za < near).any() or (zb < near).any():
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (near - za) / (zb - za)
            # move the endpoint behind the near plane onto it
            a2 = np.where(((za < near) & keep)[..., None], a + t[..., None] * (b - a), a)
            b2 = np.where(((zb < near) & keep)[..., None], a + t[..., None] * (b - a), b)
    s = np.linspace(0.0, 1.0, _EDGE_SAMPLES)
    pts = a2[:, :, None, :] + s[None, None, :, None] * (b2 - a2)[:, :, None, :]  # (M, 12, S, 3)
    # back to world for Camera.project (which applies the distortion model)
    world = pts.reshape(-1, 3) @ camera.rotation.T + camera.center
    px = camera.project(world)
    u, v = px[:, 0].reshape(m, -1), px[:, 1].reshape(m, -1)  # (M, 12 S) each
    finite = np.isfinite(u) & np.isfinite(v)
    good = np.repeat(keep, _EDGE_SAMPLES, axis=1) & finite
    out = np.zeros((m, 4))
    some = good.any(axis=1)
    if some.any():  # the extent of the good samples (a NaN-free min and max: the same values as nanmin, nanmax)
        g, u, v = good[some], u[some], v[some]
        out[some] = np.stack([np.where(g, u, np.inf).min(axis=1), np.where(g, v, np.inf).min(axis=1),
                              np.where(g, u, -np.inf).max(axis=1), np.where(g, v, -np.inf).max(axis=1)], axis=1)
    z = pc[..., 2]
    reach = np.full(m, ANYWHERE, dtype=np.int8)
    with np.errstate(invalid="ignore"):
        ulo, uhi = _slope_box(a, b)
    if slopes is not None:
        reach[:] = ON_RAYS
        frame_lo, frame_hi = slopes.lo, slopes.hi
        meets = ((ulo <= frame_hi + _RAY_SLACK) & (uhi >= frame_lo - _RAY_SLACK)).all(axis=1)
        reach[~meets] = NOWHERE
    sure = (z >= near).all(axis=1) & finite.all(axis=1)
    reach[sure & (reach != NOWHERE)] = IN_BBOX
    reach[(z <= 0).all(axis=1)] = NOWHERE
    return out, some, reach, np.concatenate([ulo, uhi], axis=1)


def clip_to_image(camera: Camera, xy: np.ndarray, some: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projected bboxes (M, 4) clipped to the image, and valid (M,): some sample and positive area inside."""
    out = xy.copy()
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, camera.width)
    out[:, [1, 3]] = out[:, [1, 3]].clip(0, camera.height)
    return out, some & (out[:, 2] > out[:, 0]) & (out[:, 3] > out[:, 1])


def project_boxes(camera: Camera, boxes: np.ndarray, near: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Project axis-aligned 3D boxes into an image.

    boxes : (M, 6) -> xyxy (M, 4) clipped to the image, valid (M,) bool (positive area in the image
    with some of the box in front of the near plane z_cam >= near).
    """
    xy, some, _, _ = box_reach(camera, boxes, near)
    return clip_to_image(camera, xy, some)


def facet_boxes(mesh, m: int, k: np.ndarray, col: np.ndarray) -> np.ndarray:
    """(m, 6) aabb of each facet set's vertices, from (set index, facet id) pairs (P,), (P,) sorted by set;
    NaN for a set without facets."""
    out = np.full((m, 6), np.nan)
    if len(k) == 0:
        return out
    tri = mesh.triangles[col]  # (P, 3, 3)
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    out[k[start], :3] = np.minimum.reduceat(np.minimum(np.minimum(tri[:, 0], tri[:, 1]), tri[:, 2]), start)
    out[k[start], 3:] = np.maximum.reduceat(np.maximum(np.maximum(tri[:, 0], tri[:, 1]), tri[:, 2]), start)
    return out


class Render:
    """A test image's face-id render at `step`, cast where asked (`cover`); -1 elsewhere, as where nothing is
    seen. `stats` (`visible_faces`) are those of the pixels cast so far."""

    def __init__(self, survey, image_id: int, step: int):
        self.caster, self.cam, self.step = survey.caster, survey.camera(image_id), step
        self.shape = (len(range(0, self.cam.height, step)), len(range(0, self.cam.width, step)))
        self.ids = np.full(self.shape[0] * self.shape[1], -1, dtype=np.int64)
        self.cast = np.zeros(len(self.ids), dtype=bool)
        self.stats: tuple | None = None
        self.slopes = _ray_slopes(self.cam.intrinsics, step) if self.cam.rolling_shutter is None else None

    def box_reach(self, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`box_reach` of boxes (M, 6) in this image, with the render's rays."""
        return box_reach(self.cam, boxes, slopes=self.slopes)

    def cover(self, need: np.ndarray | None = None) -> None:
        """Cast the pixels of `need` (H'*W',) bool (None: all) not cast yet."""
        new = ~self.cast if need is None else need & ~self.cast
        if not new.any():
            return
        o, d = self.caster.camera_rays(self.cam, self.step)
        if new.all():
            self.ids = self.caster.cast(o, d).face_ids
        else:
            idx = np.flatnonzero(new)
            self.ids[idx] = self.caster.cast(o if o.ndim == 1 else o[idx], d[idx]).face_ids
        self.cast |= new
        self.stats = None

    def reach_mask(self, xy: np.ndarray, reach: np.ndarray, slope_box: np.ndarray) -> np.ndarray | None:
        """(H'*W',) bool: the render pixels where something inside boxes with `box_reach` results xy (M, 4),
        reach (M,) and slope_box (M, 4) can show; None: anywhere."""
        if (reach == ANYWHERE).any():
            return None
        h, w = self.shape
        sel = reach == IN_BBOX
        # render pixel (r, c) has its centre at (c * step + 0.5, r * step + 0.5)
        lo = np.maximum(np.floor((xy[sel, :2] - 0.5) / self.step).astype(np.int64) - _REACH_PAD, 0)
        hi = np.minimum(np.ceil((xy[sel, 2:] - 0.5) / self.step).astype(np.int64) + _REACH_PAD, [w - 1, h - 1])
        inside = (hi >= lo).all(axis=1)
        lo, hi = lo[inside], hi[inside]
        if len(lo) <= _FEW_RECTANGLES:  # set each rectangle: a few cost less than the sums over the grid
            grid = np.zeros((h, w), dtype=bool)
            for (x0, y0), (x1, y1) in zip(lo.tolist(), hi.tolist()):
                grid[y0:y1 + 1, x0:x1 + 1] = True
            mask = grid.ravel()
        else:  # the union of the rectangles: +1 / -1 at their corners, summed along both axes
            acc = np.zeros((h + 1, w + 1), dtype=np.int32)
            np.add.at(acc, (lo[:, 1], lo[:, 0]), 1)
            np.add.at(acc, (lo[:, 1], hi[:, 0] + 1), -1)
            np.add.at(acc, (hi[:, 1] + 1, lo[:, 0]), -1)
            np.add.at(acc, (hi[:, 1] + 1, hi[:, 0] + 1), 1)
            mask = (acc.cumsum(axis=0).cumsum(axis=1)[:h, :w] > 0).ravel()
        for sb in slope_box[reach == ON_RAYS]:
            a, b, flags = self.slopes.within(sb[:2] - _RAY_SLACK, sb[2:] + _RAY_SLACK)
            mask[a:b] |= flags
        return mask


_RENDERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def render_step(camera: Camera, target_width: int = 480) -> int:
    return max(1, int(round(camera.width / target_width)))


def render_of(survey, image_id: int, step: int | None = None) -> Render:
    """The test image's `Render` at `step` (default `render_step`), cached per survey mesh."""
    cache = _RENDERS.setdefault(survey.mesh, {})
    step = step or render_step(survey.camera(image_id))
    key = (int(image_id), step)
    if key not in cache:
        cache[key] = Render(survey, image_id, step)
    return cache[key]


def face_render(survey, image_id: int, step: int | None = None) -> tuple[np.ndarray, int]:
    """(H', W') face-id render of a test image, all of it (cached per survey), and its pixel step."""
    r = render_of(survey, image_id, step)
    r.cover()
    return r.ids.reshape(r.shape), r.step


def visible_faces(survey, image_id: int, step: int | None = None, need: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """What a test image's face-id render shows, per facet (cached per survey): faces (U,) sorted ids
    of the visible facets, and for each its pixel count and pixel bbox x0, y0, x1, y1 (U,) (render
    pixels, inclusive), all int32. Every colony's visible box in that image is made from these.
    need: (H'*W',) bool render pixels to cast first (`Render.reach_mask`; None: all). The figures are those of
    the pixels cast so far: complete for every facet that shows only inside them."""
    r = render_of(survey, image_id, step)
    r.cover(need)
    if r.stats is None:
        flat = r.ids
        pix = np.flatnonzero(flat >= 0)
        # the seen pixels by facet (then pixel): one sort of int64 keys, about half an argsort's time
        n = np.int64(len(flat))
        key = np.sort(flat[pix] * n + pix)
        faces = key // n
        py, px = np.divmod(key - faces * n, r.shape[1])
        start = np.flatnonzero(np.r_[True, faces[1:] != faces[:-1]]) if len(faces) else np.zeros(0, np.int64)
        uniq = faces[start]
        cnt = np.diff(np.r_[start, len(faces)])
        red = lambda op, v: op.reduceat(v, start) if len(start) else v[:0]  # noqa: E731
        r.stats = tuple(np.asarray(v, dtype=np.int32) for v in (
            uniq, cnt, red(np.minimum, px), red(np.minimum, py), red(np.maximum, px), red(np.maximum, py)))
    return r.stats
