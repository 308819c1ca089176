"""A top-down orthographic image of a survey on a ground-plane pixel grid shared by several surveys.

Each pixel's ground point is found by casting a ray straight down (along -up) onto the mesh; its colour
is sampled from the survey image of the nearest camera (by ground position) that sees the point
unoccluded, else the next of the KNN_CAMERAS nearest. Pixels no camera sees keep the label colour of
the facet (the vocabulary's), shaded by its normal; pixels off the mesh are black.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.lifting.measure import up_frame
from core.mesh import Mesh
from core.raycast import RayCaster
from core.vocabulary import Vocabulary

KNN_CAMERAS = 4


@dataclass(frozen=True)
class OrthoGrid:
    """Pixel (col, row) has its centre at ground (u0 + (col + 0.5) res, v0 - (row + 0.5) res); `up` (3,)
    gives the ground frame (core.lifting.measure.up_frame). res in mesh units per pixel."""

    up: tuple[float, float, float]
    u0: float
    v0: float
    res: float
    width: int
    height: int

    @property
    def frame(self) -> np.ndarray:
        return up_frame(np.array(self.up))

    def to_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Ground (N, 2) -> pixel coordinates (N, 2) with pixel centres at integers (TagLab's convention)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        return np.stack([(uv[:, 0] - self.u0) / self.res - 0.5, (self.v0 - uv[:, 1]) / self.res - 0.5], axis=1)

    def centres(self) -> np.ndarray:
        """(H*W, 3) world points on the ground plane (height 0 along up) of every pixel centre, row-major."""
        cols, rows = np.meshgrid(np.arange(self.width), np.arange(self.height))
        u = self.u0 + (cols.ravel() + 0.5) * self.res
        v = self.v0 - (rows.ravel() + 0.5) * self.res
        f = self.frame
        return u[:, None] * f[0] + v[:, None] * f[1]


def grid_for(meshes: list[Mesh], up: np.ndarray, res: float) -> OrthoGrid:
    """The grid covering every mesh (all in one frame) at `res` units per pixel."""
    f = up_frame(up)
    uv = np.concatenate([m.vertices @ f[:2].T for m in meshes])
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    w = int(np.ceil((hi[0] - lo[0]) / res))
    h = int(np.ceil((hi[1] - lo[1]) / res))
    return OrthoGrid(tuple(float(x) for x in np.asarray(up, dtype=np.float64) / np.linalg.norm(up)),
                     float(lo[0]), float(hi[1]), float(res), max(w, 1), max(h, 1))


@dataclass
class DownCast:
    """What vertical rays found below a set of ground points: `rgb` (N, 3) uint8, `face_ids` (N,) int64 (-1:
    off the mesh), `points` (N, 3) world hit points (nan off the mesh)."""

    rgb: np.ndarray
    face_ids: np.ndarray
    points: np.ndarray


def orthomosaic(mesh: Mesh, grid: OrthoGrid, cameras=None, image_loader=None, vocabulary=None) -> np.ndarray:
    """(H, W, 3) uint8. mesh in the grid's frame; cameras: Camera objects in that frame with
    image_loader(camera) -> (h, w, 3) uint8 array or None."""
    cast = cast_down(mesh, grid.centres(), grid.frame[2], cameras, image_loader, vocabulary)
    return cast.rgb.reshape(grid.height, grid.width, 3)


def cast_down(mesh: Mesh, ground: np.ndarray, up: np.ndarray, cameras=None, image_loader=None,
              vocabulary=None) -> DownCast:
    """Cast a ray down (along -up (3,)) through each of `ground` (N, 3) world points onto the mesh and colour
    the hits (module docstring): the pixels of an orthographic map whatever its pixel grid."""
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    ground = np.asarray(ground, dtype=np.float64).reshape(-1, 3)
    f = up_frame(up)
    top = float((mesh.vertices @ up).max() - (ground @ up).min()) + 1.0
    origins = ground + top * up
    caster = RayCaster(mesh)
    hits = caster.cast(origins, np.broadcast_to(-up, origins.shape))
    fid = hits.face_ids
    hit = fid >= 0
    out = np.zeros((len(ground), 3), np.uint8)
    vocab = vocabulary or Vocabulary.default()
    labels = mesh.face_labels if mesh.face_labels is not None else np.zeros(mesh.n_faces, np.int64)
    lut = {int(c): np.array(vocab.colour(int(c)), np.float64) for c in np.unique(labels)}
    if hit.any():
        shade = 0.45 + 0.55 * np.abs(mesh.face_normals[fid[hit]] @ f[2])
        base = np.array([lut[int(l)] for l in labels[fid[hit]]]) * shade[:, None]
        out[hit] = np.clip(base, 0, 255).astype(np.uint8)
    if cameras and image_loader is not None and hit.any():
        from scipy.spatial import cKDTree

        cams = list(cameras)
        centres = np.array([c.center @ f[:2].T for c in cams])
        pts = hits.points[hit]
        _, order = cKDTree(centres).query(pts @ f[:2].T, k=min(KNN_CAMERAS, len(cams)))
        order = order.reshape(len(pts), -1)
        todo = np.ones(len(pts), bool)
        idx_hit = np.flatnonzero(hit)
        for rank in range(order.shape[1]):
            for ci in np.unique(order[todo, rank]):
                sel = np.flatnonzero(todo & (order[:, rank] == ci))
                cam = cams[int(ci)]
                img = image_loader(cam)
                if img is None:
                    continue
                vis = caster.visible(cam, pts[sel])
                sel = sel[vis]
                if len(sel) == 0:
                    continue
                px = cam.project(pts[sel])
                x = np.clip(np.floor(px[:, 0] * img.shape[1] / cam.width).astype(int), 0, img.shape[1] - 1)
                y = np.clip(np.floor(px[:, 1] * img.shape[0] / cam.height).astype(int), 0, img.shape[0] - 1)
                out[idx_hit[sel]] = img[y, x]
                todo[sel] = False
    points = np.full((len(ground), 3), np.nan)
    points[hit] = hits.points[hit]
    return DownCast(out, np.where(hit, fid, -1).astype(np.int64), points)


def image_loader(survey):
    """camera -> its survey image as (H, W, 3) uint8 RGB, or None; one image held at a time."""
    import cv2  # here, not at the top: maps without images never load OpenCV

    paths = {im.camera_label: im.path for im in survey.images.values() if im.path is not None}
    cache: dict[str, np.ndarray | None] = {}

    def load(cam):
        if cam.label not in cache:
            p = paths.get(cam.label)
            img = cv2.imread(str(p), cv2.IMREAD_COLOR) if p is not None else None
            cache.clear()  # one image in memory at a time: callers go camera by camera
            cache[cam.label] = None if img is None else img[:, :, ::-1]
        return cache[cam.label]

    return load
