"""Where a colony rises from the substrate: trimming a colony's facet set back to its relief.

A segmenter's labels bleed: substrate facets next to a colony take its class (core/synth/labels.py models
it; real multi-view CNN labels do it too), and a claim that follows same-label facets takes them in. The
box is the aabb of the facets, so a rim of bled substrate a facet or two wide grows a 30 cm colony's box
by a third and costs it its match at IoU 0.5. The mesh says where the colony ends: bled facets lie flat
on the ground (normal near up) at the substrate's height, while a colony's surface stands above it or
rises steeply from it. So facets that are low and flat are peeled from the colony's outline inwards, a
few rings at most (an encrusting colony is low and flat all over: peeling stops at `rings`, and a colony
that would lose more than half of its facets keeps them all).

The ground height under a facet is the median height of the `K_GROUND` nearest substrate-labelled
facets (label 0) in the horizontal plane; heights are along `up`.
"""
from __future__ import annotations

import weakref

import numpy as np
from scipy.spatial import cKDTree

from core.mesh import Mesh

K_GROUND = 8  # substrate facets whose median height is the ground under a facet
KEEP_AT_LEAST = 0.25  # a trim that would leave less than this fraction of the facets is not made
_BLOCK = 1 << 20  # facets per block of the ground-height query

_CACHE: "weakref.WeakKeyDictionary[Mesh, dict]" = weakref.WeakKeyDictionary()


def _frame(up: np.ndarray) -> np.ndarray:
    """(3, 3) rows: two horizontal axes and up."""
    u = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    a = np.eye(3)[int(np.argmin(np.abs(u)))]
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(u, e1), u])


def _prepared(mesh: Mesh, up: np.ndarray) -> dict:
    """Per mesh and up: what the facet heights above the ground are made of (`_ground_heights`) and the
    typical facet size (sqrt of twice the median area: an edge length)."""
    key = tuple(np.round(np.asarray(up, dtype=np.float64), 9))
    per = _CACHE.setdefault(mesh, {})
    if key not in per:
        f = mesh.n_faces
        local = mesh.face_centroids @ _frame(up).T
        labels = mesh.face_labels if mesh.face_labels is not None else np.zeros(f, dtype=np.int64)
        sub = np.flatnonzero(labels == 0)
        # no substrate facet known: nothing counts as low (inf); else NaN until `_ground_heights` asks
        height = np.full(f, np.nan if sub.size else np.inf)
        tree = cKDTree(local[sub, :2]) if sub.size else None
        per[key] = {"height": height, "local": local, "tree": tree, "ground_z": local[sub, 2],
                    "k": min(K_GROUND, sub.size), "nup": mesh.face_normals @ _frame(up)[2],
                    "size": float(np.sqrt(2.0 * np.median(mesh.face_areas))) if f else 0.0}
    return per[key]


def _ground_heights(pre: dict, faces: np.ndarray) -> np.ndarray:
    """(K,) float64 heights above the ground of facets `faces` (K,) int64: the facet's height less the
    median height of its K_GROUND nearest substrate facets (horizontally). Made for the facets asked
    (the trims' colonies), not all F: the neighbour query of 6M facets was most of consensus's facet step;
    a query is per point, so the heights are those of one query over all facets."""
    h = pre["height"]
    todo = np.unique(faces[np.isnan(h[faces])])
    for a in range(0, len(todo), _BLOCK):  # blocks bound the (n, k) neighbour arrays
        b = todo[a:a + _BLOCK]
        _, j = pre["tree"].query(pre["local"][b, :2], k=pre["k"])
        h[b] = pre["local"][b, 2] - np.median(pre["ground_z"][j.reshape(len(b), -1)], axis=1)
    return h[faces]


def trim_to_relief(mesh: Mesh, faces: np.ndarray, up: np.ndarray, height: float, flat_cos: float,
                   rings: int) -> np.ndarray:
    """Sorted (K',) int64: `faces` (K,) sorted unique without the low flat facets reachable from its
    outline within `rings` rings (low: less than `height` x the typical facet size above the ground;
    flat: normal . up >= flat_cos). rings 0, or a trim leaving less than KEEP_AT_LEAST of the facets:
    `faces` unchanged."""
    faces = np.asarray(faces, dtype=np.int64)
    if rings <= 0 or faces.size == 0:
        return faces
    pre = _prepared(mesh, up)
    # heights only where the facet is flat: the neighbour query is most of a trim's time and a steep
    # facet is never ground-like whatever its height (one query per point: the same heights either way)
    ground_like = pre["nup"][faces] >= flat_cos
    if ground_like.any():
        ground_like[ground_like] = _ground_heights(pre, faces[ground_like]) < height * pre["size"]
    if not ground_like.any():
        return faces
    # All work is on the set's own facets (positions in `ids`), never on arrays of all F: one colony's
    # trim costs its size, not the mesh's (with a colony count that grows with the mesh, that was F^2).
    ids, at = np.unique(faces, return_inverse=True)
    keep = np.ones(len(ids), dtype=bool)
    cand = np.zeros(len(ids), dtype=bool)
    cand[at[ground_like]] = True
    for _ in range(rings):
        rows = np.flatnonzero(cand & keep)
        if rows.size == 0:
            break
        cnt, nb, w = mesh.adjacency_rows(ids[rows])  # the rows' neighbours, row after row
        pos = np.minimum(np.searchsorted(ids, nb), len(ids) - 1)
        kept = (ids[pos] == nb) & keep[pos]
        per_row = np.repeat(np.arange(len(rows)), cnt)
        inside = np.bincount(per_row, weights=w * kept, minlength=len(rows))
        on_outline = inside < np.maximum(cnt, 3)  # a neighbour outside the set, or a mesh border edge
        if not on_outline.any():
            break
        keep[rows[on_outline]] = False
    out = ids[keep]
    # most of the colony low and flat: an encrusting colony, not a bled rim
    return out if out.size >= KEEP_AT_LEAST * faces.size else faces
