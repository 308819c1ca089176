"""Where two same-class mounds were fused into one colony: the valley between them.

Touching colonies of one class share a label region, and a claim that follows it (a box over both, or a
border-cut box's stretch out of frame) takes both. The mesh says where one ends: between two mounds the
surface dips to a saddle well below both tops. A colony's facets are flooded from the top down
(a watershed on facet heights above the ground, relief.relief_fields); neighbours are facets whose
centroids lie within `NEIGHBOUR_EDGES` typical facet edges, by distance, not by shared mesh edges, so the
split works the same on a welded SfM mesh, where neighbouring colonies are one surface. Two basins meeting
at a saddle stay apart when the saddle lies below `saddle` x the lower top's height above the ground and
each basin's cap above the saddle holds at least `min_part` of the colony's facets; otherwise they merge
(a knob on one coral, a branch, a rough patch).
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from core.lifting.relief import relief_fields
from core.mesh import Mesh

NEIGHBOUR_EDGES = 1.5  # facets closer than this x the typical facet edge are neighbours for the flood


def split_mounds(mesh: Mesh, faces: np.ndarray, up: np.ndarray, saddle: float, min_part: float) -> list[np.ndarray]:
    """Sorted (K_i,) int64 facet sets, one per mound of `faces` (K,) sorted unique; [faces] when it is one
    mound or saddle <= 0."""
    faces = np.asarray(faces, dtype=np.int64)
    if saddle <= 0 or faces.size < 2:
        return [faces]
    pre = relief_fields(mesh, up)
    h = pre["height"][faces]
    if not np.isfinite(h).all():
        return [faces]
    pairs = cKDTree(mesh.face_centroids[faces]).query_pairs(NEIGHBOUR_EDGES * pre["size"], output_type="ndarray")
    nbrs = [[] for _ in range(faces.size)]
    for a, b in pairs.tolist():
        nbrs[a].append(b)
        nbrs[b].append(a)
    basin = _flood(h, nbrs, saddle, min_part * faces.size)
    # Parts the flood never joined lie apart, not across a valley (a colony of separate parts, grouped
    # upstream): each such part joins the basin of its nearest facet in a part that was split.
    g = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(faces.size,) * 2)
    _, part = csgraph.connected_components(g, directed=False)
    basins_per_part = np.array([len(np.unique(basin[part == p])) for p in range(part.max() + 1)])
    split = basins_per_part[part] > 1
    if not split.any():
        return [faces]
    if not split.all():
        cents = mesh.face_centroids[faces]
        _, near = cKDTree(cents[split]).query(cents[~split])
        basin[~split] = basin[split][near]
    return [faces[basin == b] for b in np.unique(basin)]


def _flood(h: np.ndarray, nbrs: list, saddle: float, min_cap: float) -> np.ndarray:
    """(K,) basin label per facet: heights h (K,) flooded from the top, neighbour lists nbrs."""
    parent = np.full(h.size, -1)
    peak = h.copy()
    size = np.zeros(h.size, dtype=np.int64)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for v in np.argsort(-h, kind="stable").tolist():
        roots = sorted({find(u) for u in nbrs[v] if parent[u] >= 0}, key=lambda r: -peak[r])
        if not roots:
            parent[v], size[v] = v, 1
            continue
        top = roots[0]
        parent[v] = top
        size[top] += 1
        for r in roots[1:]:
            low_top = min(peak[r], peak[top])
            deep = low_top > 0 and h[v] <= saddle * low_top
            if not (deep and size[r] >= min_cap and size[top] >= min_cap):
                parent[r] = top
                size[top] += size[r]
    return np.array([find(k) for k in range(h.size)])
