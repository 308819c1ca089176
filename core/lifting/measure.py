"""Colony measurements ecologists report, from a colony's facet set (docs/lifting.md)."""
from __future__ import annotations

from typing import Iterable

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from core.cameras import Camera
from core.mesh import Mesh

# The planar footprint is rasterised on a grid of this many cells along its longer side.
RASTER_CELLS = 128


def estimate_up(cameras: Iterable[Camera] | None = None, override=None, camera_set_up=None) -> np.ndarray:
    """(3,) unit "up": `override` if given, else the camera set's `up` (pass `CameraSet.up`), else the
    mean of the cameras' -forward (survey cameras look down at the reef), else +z."""
    for v in (override, camera_set_up):
        if v is not None:
            v = np.asarray(v, dtype=np.float64).reshape(3)
            return v / np.linalg.norm(v)
    if cameras is not None:
        f = np.array([c.forward for c in cameras])
        if len(f):
            m = -np.sort(f, axis=0).mean(axis=0)  # summed in value order: the same for any camera order
            if np.linalg.norm(m) > 1e-9:
                return m / np.linalg.norm(m)
    return np.array([0.0, 0.0, 1.0])


def up_frame(up: np.ndarray) -> np.ndarray:
    """(3, 3) rows e1, e2, up: an orthonormal frame whose third axis is `up`."""
    u = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - u * (a @ u)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(u, e1), u])


def raster_triangles(tri2d: np.ndarray, lo: np.ndarray, h: float, nx: int, ny: int) -> np.ndarray:
    """(ny, nx) bool grid: cell (iy, ix), centre lo + ((ix, iy) + 0.5) * h, is inside some triangle of
    tri2d (T, 3, 2) (edges included)."""
    grid = np.zeros(ny * nx, dtype=bool)
    if len(tri2d) == 0:
        return grid.reshape(ny, nx)
    t = (np.asarray(tri2d, dtype=np.float64) - lo) / h - 0.5  # cell (i, j) centre at integer coords
    # min / max of the 3 corners pairwise: a reduction over an axis of length 3 costs several times more
    tmin = np.maximum(np.ceil(np.minimum(np.minimum(t[:, 0], t[:, 1]), t[:, 2])), 0).astype(np.int64)
    tmax = np.minimum(np.floor(np.maximum(np.maximum(t[:, 0], t[:, 1]), t[:, 2])).astype(np.int64), [nx - 1, ny - 1])
    cnt = np.maximum(tmax - tmin + 1, 0)
    n_per = cnt[:, 0] * cnt[:, 1]
    some = n_per > 0
    t, tmin, cnt, n_per = t[some], tmin[some], cnt[some], n_per[some]
    total = int(n_per.sum())
    if total == 0:
        return grid.reshape(ny, nx)
    # per candidate cell, its triangle's values by np.repeat (candidates are grouped by triangle)
    rep = lambda v: np.repeat(v, n_per)  # noqa: E731
    start = np.r_[0, np.cumsum(n_per)[:-1]]
    local = np.arange(total) - rep(start)
    w = rep(cnt[:, 0])
    cy, cx = np.divmod(local, w)
    cx += rep(tmin[:, 0])
    cy += rep(tmin[:, 1])
    # Edge functions e(p) = A x + B y + C per triangle edge, evaluated at the candidate cell centres.
    px, py = cx.astype(np.float64), cy.astype(np.float64)
    eps = 1e-12
    neg = np.zeros(total, dtype=bool)
    pos = np.zeros(total, dtype=bool)
    for i, k in ((0, 1), (1, 2), (2, 0)):
        u, v = t[:, i], t[:, k]
        d = rep(v[:, 0] - u[:, 0]) * (py - rep(u[:, 1])) - rep(v[:, 1] - u[:, 1]) * (px - rep(u[:, 0]))
        neg |= d < -eps
        pos |= d > eps
    inside = ~(neg & pos)
    grid[cy[inside] * nx + cx[inside]] = True
    return grid.reshape(ny, nx)


def rasterised_area(tri2d: np.ndarray, cells: int = RASTER_CELLS) -> float:
    """Area of the union of 2D triangles (T, 3, 2), by counting grid-cell centres inside any triangle."""
    if len(tri2d) == 0:
        return 0.0
    lo = tri2d.reshape(-1, 2).min(axis=0)
    hi = tri2d.reshape(-1, 2).max(axis=0)
    size = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    if size <= 0:
        return 0.0
    h = size / cells
    nx = int(np.ceil((hi[0] - lo[0]) / h)) + 1
    ny = int(np.ceil((hi[1] - lo[1]) / h)) + 1
    return float(raster_triangles(tri2d, lo, h, nx, ny).sum() * h * h)


def _hull_volume(points: np.ndarray) -> float:
    if len(points) < 4:
        return 0.0
    try:
        return float(ConvexHull(points).volume)
    except (QhullError, ValueError):  # flat or degenerate: no volume
        return 0.0


def _diameter_width(p2: np.ndarray) -> tuple[float, float]:
    """Maximum diameter of 2D points and their width perpendicular to it."""
    if len(p2) < 2:
        return 0.0, 0.0
    try:
        hv = p2[ConvexHull(p2).vertices]
    except (QhullError, ValueError):
        hv = p2
    if len(hv) > 600:
        hv = hv[np.linspace(0, len(hv) - 1, 600).astype(int)]
    d = np.linalg.norm(hv[:, None] - hv[None], axis=2)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    length = float(d[i, j])
    if length == 0:
        return 0.0, 0.0
    axis = (hv[j] - hv[i]) / length
    perp = np.array([-axis[1], axis[0]])
    proj = p2 @ perp
    return length, float(proj.max() - proj.min())


def measure_colony(mesh: Mesh, face_ids: np.ndarray, up: np.ndarray, n_views: int = 0) -> dict:
    """Measurements of one facet set (world units: area u^2, volume u^3).

    Keys: surface_area, planar_area, height, max_diameter, width, hemi_ellipsoid_volume,
    convex_hull_volume, rugosity, equivalent_diameter, centroid [x, y, z], n_faces, n_views.
    """
    face_ids = np.asarray(face_ids, dtype=np.int64)
    frame = up_frame(up)
    tri = mesh.triangles[face_ids]
    verts = mesh.vertices[np.unique(mesh.faces[face_ids])]
    areas = mesh.face_areas[face_ids]
    surface = float(areas.sum())
    local = verts @ frame.T
    height = float(local[:, 2].max() - local[:, 2].min()) if len(local) else 0.0
    planar = rasterised_area((tri @ frame.T)[:, :, :2])
    length, width = _diameter_width(local[:, :2])
    cen = (mesh.face_centroids[face_ids] * areas[:, None]).sum(axis=0) / max(surface, 1e-300)
    return {
        "surface_area": surface,
        "planar_area": planar,
        "height": height,
        "max_diameter": length,
        "width": width,
        "hemi_ellipsoid_volume": float(2.0 / 3.0 * np.pi * (length / 2) * (width / 2) * height),
        "convex_hull_volume": _hull_volume(verts),
        "rugosity": float(surface / planar) if planar > 0 else float("nan"),
        "equivalent_diameter": float(2.0 * np.sqrt(planar / np.pi)),
        "centroid": [float(v) for v in cen],
        "n_faces": int(len(face_ids)),
        "n_views": int(n_views),
    }


def measure_colonies(mesh: Mesh, colonies, up: np.ndarray) -> None:
    """Fill `measurements` of every colony that has a facet set (in place)."""
    for c in colonies:
        if c.face_ids is not None and len(c.face_ids):
            c.measurements.update(measure_colony(mesh, c.face_ids, up, c.n_views))
        else:
            c.measurements.setdefault("n_views", c.n_views)
