"""Same, grow or shrink for one matched colony pair, from the two registered surfaces and their labels.

Predicted facet sets of one colony differ between surveys by far more than a year's growth (label
bleed, confusion patches, segmentation), so their area ratio alone cannot tell a 20 % change from noise.
Two steadier signals are used instead:

1. Geometry: the fraction of the second survey's colony surface (facets labelled its class) farther
   than `delta` from the first survey's mesh (new tissue, `moved_b`), and the converse (`moved_a`, lost
   tissue). Repeat surfaces of an unchanged colony coincide within the registration residual, so a
   fraction above MOVED_MIN is change: grow if moved_b >= moved_a, else shrink.
2. Labels, where the geometry stayed (partial mortality leaves the skeleton standing): the area of
   facets labelled coral (any class) in one fixed region (both colonies' surfaces dilated by
   REGION_TOL), in each survey. Their ratio beyond LABEL_RATIO is grow / shrink.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.change.registration import sample_surface
from core.mesh import Mesh

DELTA = 0.015        # mesh units: surface displacement that counts as changed geometry (>> registration residual)
MOVED_MIN = 0.02     # fraction of a colony's surface displaced by more than DELTA
LABEL_RATIO = 1.33   # class-labelled area ratio within the common region, where the geometry stayed
REGION_TOL = 0.04    # mesh units
N_POINTS = 3000


class SurfaceIndex:
    """Closest-point queries on one mesh (Open3D RaycastingScene around a float64 local origin)."""

    def __init__(self, mesh: Mesh):
        import open3d as o3d

        self.mesh = mesh
        self.origin = mesh.vertices.mean(axis=0)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor((mesh.vertices - self.origin).astype(np.float32)),
                                 o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        self._tree = None

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) distances and (N,) face ids of the closest surface points to points (N, 3)."""
        import open3d as o3d

        if len(points) == 0:
            return np.zeros(0), np.zeros(0, np.int64)
        r = self.scene.compute_closest_points(o3d.core.Tensor((points - self.origin).astype(np.float32)))
        d = np.linalg.norm(r["points"].numpy().astype(np.float64) + self.origin - points, axis=1)
        return d, r["primitive_ids"].numpy().astype(np.int64)

    def region_label_area(self, points: np.ndarray, class_id: int | None, tol: float) -> float:
        """Area of facets labelled class_id (any coral class for None) whose centroid lies within tol of
        any of points (N, 3)."""
        m = self.mesh
        if len(points) == 0 or m.face_labels is None:
            return 0.0
        lo, hi = points.min(axis=0) - tol, points.max(axis=0) + tol
        cen = m.face_centroids
        labelled = (m.face_labels != 0) if class_id is None else (m.face_labels == class_id)
        sel = np.flatnonzero(np.all((cen >= lo) & (cen <= hi), axis=1) & labelled)
        if len(sel) == 0:
            return 0.0
        d, _ = cKDTree(points).query(cen[sel], distance_upper_bound=tol)
        return float(m.face_areas[sel[np.isfinite(d)]].sum())


def pair_change(index_a: SurfaceIndex, index_b: SurfaceIndex, faces_a: np.ndarray, faces_b: np.ndarray,
                class_id: int, rng: np.random.Generator, delta: float = DELTA) -> dict:
    """{"type": same|grow|shrink, "moved_a", "moved_b", "label_ratio"} for colony facets faces_a of
    index_a's mesh and faces_b of index_b's (both meshes in one frame)."""
    ma, mb = index_a.mesh, index_b.mesh

    def live(m, f):
        f = np.asarray(f, dtype=np.int64)
        return f[m.face_labels[f] == class_id] if m.face_labels is not None else f

    pa = sample_surface(ma, live(ma, faces_a), N_POINTS, rng)
    pb = sample_surface(mb, live(mb, faces_b), N_POINTS, rng)
    da, _ = index_b.closest(pa)
    db, _ = index_a.closest(pb)
    moved_a = float(np.mean(da > delta)) if len(da) else 0.0
    moved_b = float(np.mean(db > delta)) if len(db) else 0.0
    both = np.concatenate([pa, pb])
    # any coral label, not only the colony's class: a labeller's confusions between similar classes
    # are not tissue loss, while dead tissue reads as substrate
    area_a = index_a.region_label_area(both, None, REGION_TOL)
    area_b = index_b.region_label_area(both, None, REGION_TOL)
    ratio = area_b / area_a if area_a > 0 else float("inf")
    if max(moved_a, moved_b) >= MOVED_MIN:
        kind = "grow" if moved_b >= moved_a else "shrink"
    elif ratio > LABEL_RATIO:
        kind = "grow"
    elif ratio < 1.0 / LABEL_RATIO:
        kind = "shrink"
    else:
        kind = "same"
    return {"type": kind, "moved_a": moved_a, "moved_b": moved_b, "label_ratio": float(ratio)}
