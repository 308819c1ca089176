"""Ray casting on a mesh with Open3D's BVH, kept exact for georeferenced coordinates.

Open3D casts in float32. A mesh at UTM-like coordinates (1e6-1e7 m) loses centimetres in float32, so
the scene is built relative to a float64 local origin and every ray is shifted into that frame; hit
points are reconstructed in float64 from the float64 ray and the hit distance.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import cv2
import numpy as np
import open3d as o3d

from core.cameras import Camera, Intrinsics
from core.mesh import Mesh

assert o3d.t.geometry.RaycastingScene.INVALID_ID == 2**32 - 1
# Rays per Open3D call in RayCaster.cast (2^15-2^18 measured with bench/raycast.py's rays on the 2-core
# machine: 2^16-2^17 fastest, and the ray buffer and Open3D's outputs are then reused pages).
_CAST_BLOCK = 1 << 17
_ZERO = (0.0, 0.0, 0.0, 0.0)  # an OpenCV scalar


@dataclass
class RayHits:
    """face_ids : (N,) int64, -1 on a miss. `distances` (N,) float64 along the ray (inf on a miss) and
    `points` (N, 3) float64 (NaN on a miss) are computed on first use: most callers need ids only.
    """

    face_ids: np.ndarray
    _t: np.ndarray  # hit parameter in units of the direction's length, as Open3D reports it
    _origins: np.ndarray
    _directions: np.ndarray
    _normals: np.ndarray | None = None

    @property
    def hit(self) -> np.ndarray:
        """(N,) bool."""
        return self.face_ids >= 0

    @cached_property
    def distances(self) -> np.ndarray:
        d = self._directions
        # A zero or NaN direction (a miss) gives inf * 0 = NaN here; that is the answer, quietly.
        with np.errstate(invalid="ignore"):
            return self._t * np.sqrt(np.einsum("ij,ij->i", d, d))

    @cached_property
    def points(self) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            p = self._origins + self._directions * self._t[:, None]
        p[~self.hit] = np.nan
        return p

    @property
    def normals(self) -> np.ndarray | None:
        """(N, 3) float32 face normals at the hits (zero on a miss), when requested."""
        return self._normals


@lru_cache(maxsize=16)
def _camera_frame_grid(intrinsics: Intrinsics, step: int) -> np.ndarray:
    """Undistorted unit directions in the camera frame for every `step`-th pixel centre, (H'*W', 3)."""
    cam = Camera("grid", intrinsics, np.eye(4))
    _, d = cam.pixel_rays(cam.pixel_grid(step))
    return d


def rotate_directions(d: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(N, 3) float64 `d @ rotation.T`, computed per row in float64 by `cv2.transform` (SIMD, no BLAS:
    OpenBLAS threads stall on a busy 2-core machine and a (N, 3) @ (3, 3) took ~80 ms for 1M rows)."""
    d = np.ascontiguousarray(d, dtype=np.float64)
    if len(d) == 0:
        return d @ rotation.T
    return cv2.transform(d.reshape(-1, 1, 3), np.ascontiguousarray(rotation, dtype=np.float64)).reshape(-1, 3)


class RayCaster:
    """Build once per mesh (the BVH is built on the first query), then cast any number of rays."""

    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        lo, hi = mesh.bounds
        self.origin = 0.5 * (lo + hi)  # float64 local origin
        self.scale = float(np.linalg.norm(hi - lo)) or 1.0
        self._scene = o3d.t.geometry.RaycastingScene()
        verts = (mesh.vertices - self.origin).astype(np.float32)
        self._scene.add_triangles(
            o3d.core.Tensor(verts), o3d.core.Tensor(mesh.faces.astype(np.uint32))
        )

    def cast(self, origins: np.ndarray, directions: np.ndarray, normals: bool = False) -> RayHits:
        """First hits of rays.

        origins : (N, 3) or (3,) float64 world; directions : (N, 3) float64, any non-zero length.
        Rays with NaN or zero directions miss (Open3D reports them as misses).
        """
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        n = len(directions)
        origins = np.asarray(origins, dtype=np.float64)
        t = np.empty(n)
        face_ids = np.empty(n, dtype=np.int64)
        nrm = np.empty((n, 3), dtype=np.float32) if normals else None
        rays = np.empty((min(n, _CAST_BLOCK), 6), dtype=np.float32)
        single = origins.shape != (n, 3)  # one origin for all rays
        if single:
            rays[:, :3] = origins - self.origin
            origins = np.broadcast_to(origins, (n, 3))
        # Blocks of rays, not one call: the float32 rays, Open3D's answers and their float64 / int64
        # copies stay in cache, and no call faults in fresh pages (one call over 2M rays faulted in ~60 MB
        # for the float32 rays and the copies). Each ray's answer does not depend on its block.
        local = (*self.origin, 0.0)  # an OpenCV scalar
        for s in range(0, n, _CAST_BLOCK):
            e = min(s + _CAST_BLOCK, n)
            r = rays[:e - s]
            # float64 - local origin, rounded to float32, straight into the interleaved rays: OpenCV
            # computes mixed depths in the wider one, like numpy, at half numpy's time for this strided
            # copy. Directions go through "- 0", which keeps -0.0 (Embree inverts directions: a zero's
            # sign picks its infinity).
            r2 = r.reshape(-1, 2, 3)
            if not single:
                cv2.subtract(np.ascontiguousarray(origins[s:e]).reshape(-1, 1, 3), local, dst=r2[:, :1],
                             dtype=cv2.CV_32F)
            cv2.subtract(np.ascontiguousarray(directions[s:e]).reshape(-1, 1, 3), _ZERO, dst=r2[:, 1:],
                         dtype=cv2.CV_32F)
            ans = self._scene.cast_rays(o3d.core.Tensor.from_numpy(r))
            t[s:e] = ans["t_hit"].numpy()
            # A miss is t = inf and the invalid id 2**32 - 1, which reads as -1 in int32.
            face_ids[s:e] = ans["primitive_ids"].numpy().view(np.int32)
            if normals:
                nrm[s:e] = ans["primitive_normals"].numpy()
        return RayHits(face_ids=face_ids, _t=t, _origins=origins, _directions=directions, _normals=nrm)

    def camera_rays(self, camera: Camera, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """World rays through every `step`-th pixel centre (row-major), reusing the undistortion per sensor.

        -> origins ((3,) for a global shutter, (N, 3) per row with a rolling shutter), directions (N, 3)."""
        d_cam = _camera_frame_grid(camera.intrinsics, step)
        if camera.rolling_shutter is not None:  # the same undistorted grid, turned and moved row by row
            return camera.row_rays(d_cam, camera.pixel_grid(step)[:, 1])
        return camera.center, rotate_directions(d_cam, camera.rotation)

    def render_face_ids(self, camera: Camera, step: int = 1) -> np.ndarray:
        """(ceil(H/step), ceil(W/step)) int64 id of the face seen at each pixel centre, -1 where nothing."""
        o, d = self.camera_rays(camera, step)
        h = len(np.arange(0, camera.height, step))
        w = len(np.arange(0, camera.width, step))
        return self.cast(o, d).face_ids.reshape(h, w)

    def visible(self, camera: Camera, points: np.ndarray, tol: float | None = None, margin: float = 0.0) -> np.ndarray:
        """Which world points the camera sees unoccluded.

        points : (N, 3) float64 -> (N,) bool: in front of the camera, projecting inside the image (with
        `margin` px), and the first mesh hit along the ray is at the point within `tol` (default: 0.2% of
        the range plus 1e-5 of the scene size, which absorbs float32 hit error and the point lying on a
        facet).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        px = camera.project(points)
        inside = camera.in_image(px, margin)
        out = np.zeros(len(points), dtype=bool)
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            return out
        # With a rolling shutter the point was seen from the centre at its own row.
        c = camera.center if camera.rolling_shutter is None else camera.centres_at_rows(px[idx, 1])
        vec = points[idx] - c
        dist = np.linalg.norm(vec, axis=1)
        hits = self.cast(np.broadcast_to(c, vec.shape), vec)
        allowed = (0.002 * dist + 1e-5 * self.scale) if tol is None else tol
        out[idx] = hits.distances >= dist - allowed
        return out

    def visible_faces(self, camera: Camera, face_ids: np.ndarray | None = None, step: int = 1) -> np.ndarray:
        """Unique ids of faces seen at any `step`-th pixel (optionally restricted to `face_ids`)."""
        seen = np.unique(self.render_face_ids(camera, step))
        seen = seen[seen >= 0]
        if face_ids is not None:
            seen = np.intersect1d(seen, face_ids)
        return seen
