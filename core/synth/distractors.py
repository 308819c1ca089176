"""Non-colony patches a real detector keeps mistaking for a coral in every view (a sponge, a shadow, a
rubble pile): patches of substrate facets chosen at generation time, with their visible extent in each
image (`truth/distractors.json`), so simulated false positives can persist across views without the mesh.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def place_distractors(rng: np.random.Generator, centroids: np.ndarray, colony: np.ndarray, plot_bounds: list,
                      density: float, radius: tuple[float, float] = (0.08, 0.3), tries: int = 40) -> list[dict]:
    """Patches of substrate facets clear of every colony, `density` per m^2 of plot.

    centroids : (F, 3) facet centroids of the rendered reef, colony : (F,) int64 (-1 substrate).
    Returns [{"id", "center" (3,), "radius", "faces" (K,) int64}]."""
    if density <= 0:
        return []
    is_sub = colony < 0
    col = np.flatnonzero(~is_sub)
    tree_xy = cKDTree(centroids[:, :2])
    col_tree = cKDTree(centroids[col, :2]) if len(col) else None
    out = []
    for b in plot_bounds:
        n = int(rng.poisson(density * (b[2] - b[0]) * (b[3] - b[1])))
        for _ in range(n):
            for _ in range(tries):
                xy = rng.uniform([b[0], b[1]], [b[2], b[3]])
                r = float(rng.uniform(*radius))
                if col_tree is not None and col_tree.query_ball_point(xy, r + 0.1):
                    continue
                near = np.asarray(tree_xy.query_ball_point(xy, r), dtype=np.int64)
                # the sorted substrate facets among them (a mask, not np.intersect1d with every substrate
                # facet: that made the placement quadratic in the reef's area)
                near = np.sort(near[is_sub[near]])
                if len(near) < 3:
                    continue
                z = float(np.median(centroids[near, 2]))
                out.append({"id": len(out), "center": [float(xy[0]), float(xy[1]), z], "radius": r, "faces": near})
                break
    return out


def patch_lut(n_faces: int, patches: list[dict]) -> np.ndarray:
    """(F + 1,) int64 patch id per facet (-1 none; the last entry maps a miss, -1, to -1)."""
    lut = np.full(n_faces + 1, -1, np.int64)
    for p in patches:
        lut[p["faces"]] = p["id"]
    return lut
