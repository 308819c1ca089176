"""The thesis's refinements of merged boxes, using the labelled mesh (section 3.5).

Refinement 1 (3D1): the facets whose centroid lies in the box and whose label is the box's class; the
box becomes their aabb (vertices, not centroids, so it encloses the facets).
Refinement 2 (3D2): of those facets, the largest edge-connected component (ties: smallest face id).
A box that contains no facet of its class keeps its base box and gets no facet set (documented).

The "in the box" test uses the box's column along the world axis closest to up (`up_axis`; None for
the literal box): a corner-only base box on a flat seabed has no height at all (every corner lies on
the substrate), so the literal test would find no colony facet above it. The thesis's real meshes had
relief and merged oblique views, which gave its boxes height; the column is the robust equivalent.
"""
from __future__ import annotations

import weakref

import numpy as np

from core.mesh import Mesh

_INDEX: "weakref.WeakKeyDictionary[Mesh, dict]" = weakref.WeakKeyDictionary()


_CELLS = 256  # grid cells along the longer horizontal side of the mesh (class index)


def _class_index(mesh: Mesh, class_id: int | None):
    """Per-class 2D bucket index over (x, y) of the facet centroids (built once per mesh and class; None:
    every facet, labelled or not): (face ids sorted by cell, cell starts (nx*ny+1,), lo (2,), cell size, nx, ny)."""
    per = _INDEX.setdefault(mesh, {})
    if class_id not in per:
        if class_id is None:
            ids = np.arange(mesh.n_faces, dtype=np.int64)
        elif mesh.face_labels is None:
            ids = np.zeros(0, dtype=np.int64)
        else:
            ids = np.flatnonzero(mesh.face_labels == class_id)
        lo, hi = (b[:2] for b in mesh.bounds)
        h = max(float((hi - lo).max()) / _CELLS, 1e-12)
        nx, ny = int((hi[0] - lo[0]) / h) + 1, int((hi[1] - lo[1]) / h) + 1
        xy = mesh.face_centroids[ids, :2]
        cx = np.clip(((xy[:, 0] - lo[0]) / h).astype(np.int64), 0, nx - 1)
        cy = np.clip(((xy[:, 1] - lo[1]) / h).astype(np.int64), 0, ny - 1)
        cell = cy * nx + cx
        order = np.argsort(cell, kind="stable")
        starts = np.searchsorted(cell[order], np.arange(nx * ny + 1))
        per[class_id] = (ids[order], starts, lo, h, nx, ny)
    return per[class_id]


def faces_in_box(mesh: Mesh, box: np.ndarray, class_id: int | None) -> np.ndarray:
    """Sorted (K,) int64 ids of facets with label `class_id` (any label if None) whose centroid is in `box`."""
    box = np.asarray(box, dtype=np.float64).reshape(6)
    ids, starts, lo, h, nx, ny = _class_index(mesh, None if class_id is None else int(class_id))
    if ids.size == 0 or not np.all(np.isfinite(box)):
        return np.zeros(0, dtype=np.int64)
    x0, x1 = (np.clip(np.floor((box[[0, 3]] - lo[0]) / h), 0, nx - 1)).astype(np.int64)
    y0, y1 = (np.clip(np.floor((box[[1, 4]] - lo[1]) / h), 0, ny - 1)).astype(np.int64)
    rows = np.arange(y0, y1 + 1) * nx
    a, b = starts[rows + x0], starts[rows + x1 + 1]
    if (b - a).sum() == 0:
        return np.zeros(0, dtype=np.int64)
    cand = np.concatenate([ids[i:j] for i, j in zip(a, b)])
    c = mesh.face_centroids[cand]
    m = np.all((c >= box[:3]) & (c <= box[3:]), axis=1)
    return np.sort(cand[m])


def faces_aabb(mesh: Mesh, face_ids: np.ndarray) -> np.ndarray:
    """(6,) aabb of the vertices of the facets."""
    v = mesh.vertices[np.unique(mesh.faces[np.asarray(face_ids, dtype=np.int64)])]
    return np.concatenate([v.min(axis=0), v.max(axis=0)])


def column_box(mesh: Mesh, box: np.ndarray, up_axis: int | None) -> np.ndarray:
    """The box extended over the mesh's whole range along `up_axis` (unchanged for None)."""
    b = np.asarray(box, dtype=np.float64).reshape(6).copy()
    if up_axis is not None:
        lo, hi = mesh.bounds
        b[up_axis], b[3 + up_axis] = min(b[up_axis], lo[up_axis]), max(b[3 + up_axis], hi[up_axis])
    return b


def up_axis_of(up: np.ndarray | None) -> int | None:
    """World axis index within ~25 degrees of `up`, else None (an oblique up: literal box test)."""
    if up is None:
        return None
    u = np.abs(np.asarray(up, dtype=np.float64)) / np.linalg.norm(up)
    return int(np.argmax(u)) if u.max() >= 0.9 else None


def refine_box(mesh: Mesh, box: np.ndarray, class_id: int, largest_component: bool = False,
               up_axis: int | None = 2) -> tuple[np.ndarray, np.ndarray | None]:
    """Refinement 1 (largest_component=False) or 1+2 (True) of one box.

    Returns (box (6,), face_ids (K,) or None when the box holds no facet of the class: base box kept).
    """
    faces = faces_in_box(mesh, column_box(mesh, box, up_axis), class_id)
    if faces.size == 0:
        return np.asarray(box, dtype=np.float64).copy(), None
    if largest_component:
        faces = mesh.connected_components(faces)[0]
    return faces_aabb(mesh, faces), faces
