"""Same, grow or shrink for one matched colony pair, from the two registered surfaces and their labels.

Predicted facet sets of one colony differ between surveys by far more than a year's growth (label
bleed, confusion patches, segmentation, holes where one survey's cameras saw too little), so their
area ratio alone cannot tell a 20 % change from noise. Steadier signals are used instead:

1. Geometry: the fraction of the second survey's colony surface (facets labelled its class) farther
   than `delta` from the first survey's mesh (new tissue, `moved_b`), and the converse (`moved_a`, lost
   tissue). A point whose closest point on the other mesh lies on a hole's rim (a boundary facet) says
   nothing: the other survey did not reconstruct that surface. Repeat surfaces of an unchanged colony
   coincide within the registration residual, so a fraction above MOVED_MIN is change: grow if
   moved_b >= moved_a, else shrink.
2. Labels on the colony's body, where the geometry stayed (partial mortality leaves the skeleton
   standing): in one fixed region (both colonies' surfaces dilated by REGION_TOL), the surface standing
   more than RAISED off the ground (`ground_heights`) that both surveys reconstructed. Label bleed lies
   on the ground around a colony, dead skeleton on its body: `loss` is the share of that body the first
   survey labels coral and the second substrate, `gain` the converse. Shrink when loss >= LOSS_MIN and
   loss >= GAIN_VETO x gain. A colony too flat for a body (fewer than MIN_BODY points) falls back to
   the coral-labelled area of the whole region: ratio below 1 / LABEL_RATIO is shrink. Labels alone
   never make a grow: colonies grow by extension, which the geometry sees.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.change.registration import sample_surface
from core.mesh import Mesh

DELTA = 0.015        # mesh units: surface displacement that counts as changed geometry (>> registration residual)
MOVED_MIN = 0.045    # fraction of a colony's surface displaced by more than DELTA (tuned on small seed 0: unchanged colonies reach 0.038, filled-in overhangs and label bleed)
LABEL_RATIO = 1.33   # flat colonies: coral-labelled area ratio within the region below 1 / LABEL_RATIO is shrink
REGION_TOL = 0.04    # mesh units
N_POINTS = 3000
RAISED = 0.08        # mesh units off the ground: a colony's body, above label bleed and filled-in overhangs
GROUND_CELL = 0.02   # mesh units: grid of the ground filter
GROUND_RADIUS = 0.2  # mesh units: the ground filter cuts off what rises less than 2 x this wide
LOSS_MIN = 0.05      # share of the body turned from coral to substrate that is tissue loss
GAIN_VETO = 2.0      # ... unless the converse turn is at least 1 / GAIN_VETO of it (label noise both ways)
MIN_BODY = 100       # sample points on the body below which a colony counts as flat
BODY_SHARE = 0.2     # a colony has a body when this share of its labelled surface stands off the ground


class SurfaceIndex:
    """Closest-point queries on one mesh (Open3D RaycastingScene around a float64 local origin)."""

    def __init__(self, mesh: Mesh, up: np.ndarray | None = None):
        import open3d as o3d

        self.mesh = mesh
        self.up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
        self._height = None
        # facets with an edge no other facet shares: a hole's rim or the mesh's border
        e = np.sort(np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]]), axis=1)
        _, inv, cnt = np.unique(e, axis=0, return_inverse=True, return_counts=True)
        self.rim = np.zeros(mesh.n_faces, bool)
        self.rim[np.flatnonzero(cnt[inv.ravel()] == 1) % mesh.n_faces] = True
        self.origin = mesh.vertices.mean(axis=0)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor((mesh.vertices - self.origin).astype(np.float32)),
                                 o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        self._tree = None

    @property
    def height(self) -> np.ndarray:
        """(F,) facet heights above the ground (`ground_heights`), computed once."""
        if self._height is None:
            self._height = ground_heights(self.mesh, self.up)
        return self._height

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) distances and (N,) face ids of the closest surface points to points (N, 3)."""
        import open3d as o3d

        if len(points) == 0:
            return np.zeros(0), np.zeros(0, np.int64)
        r = self.scene.compute_closest_points(o3d.core.Tensor((points - self.origin).astype(np.float32)))
        d = np.linalg.norm(r["points"].numpy().astype(np.float64) + self.origin - points, axis=1)
        return d, r["primitive_ids"].numpy().astype(np.int64)

    def region_faces(self, points: np.ndarray, tol: float) -> np.ndarray:
        """Facets whose centroid lies within tol of any of points (N, 3)."""
        m = self.mesh
        lo, hi = points.min(axis=0) - tol, points.max(axis=0) + tol
        sel = np.flatnonzero(np.all((m.face_centroids >= lo) & (m.face_centroids <= hi), axis=1))
        if len(sel) == 0:
            return sel
        d, _ = cKDTree(points).query(m.face_centroids[sel], distance_upper_bound=tol)
        return sel[np.isfinite(d)]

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


def ground_heights(mesh: Mesh, up: np.ndarray, cell: float = GROUND_CELL, radius: float = GROUND_RADIUS) -> np.ndarray:
    """(F,) height of each facet's centroid above the ground, the grey opening (disc of `radius`) of the
    lowest surface per `cell` of a grid across `up`: as ground filters do for elevation models, what
    rises less than 2 x radius wide (a colony) is cut off; the substrate's larger relief is kept."""
    from scipy import ndimage

    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    c = mesh.face_centroids
    xy, z = np.stack([c @ e1, c @ e2], axis=1), c @ up
    ij = np.floor((xy - xy.min(axis=0)) / cell).astype(np.int64)
    low = np.full(ij.max(axis=0) + 1, np.inf)
    np.minimum.at(low, (ij[:, 0], ij[:, 1]), z)
    _, (ii, jj) = ndimage.distance_transform_edt(~np.isfinite(low), return_indices=True)
    r = max(1, int(round(radius / cell)))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    ground = ndimage.grey_opening(low[ii, jj], footprint=xx ** 2 + yy ** 2 <= r * r)
    return z - ground[ij[:, 0], ij[:, 1]]


def mutual_labels(index_a: SurfaceIndex, index_b: SurfaceIndex, faces_a: np.ndarray, n: int, delta: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (K, 3) sampled over faces_a of a's mesh where b's surface lies within delta (both
    surveys reconstructed it: no hole), with a's label (K,) and b's label (K,) at each."""
    pts = sample_surface(index_a.mesh, faces_a, n, rng)
    if len(pts) == 0:
        return pts, np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, fa = cKDTree(index_a.mesh.face_centroids[faces_a]).query(pts)
    d, fb = index_b.closest(pts)
    ok = d < delta
    return pts[ok], index_a.mesh.face_labels[faces_a[fa[ok]]], index_b.mesh.face_labels[fb[ok]]


def pair_change(index_a: SurfaceIndex, index_b: SurfaceIndex, faces_a: np.ndarray, faces_b: np.ndarray,
                class_id: int, rng: np.random.Generator, delta: float = DELTA) -> dict:
    """{"type": same|grow|shrink, "moved_a", "moved_b", "loss", "gain", "label_ratio"} for colony facets
    faces_a of index_a's mesh and faces_b of index_b's (both meshes in one frame)."""
    ma, mb = index_a.mesh, index_b.mesh

    def live(m, f):
        f = np.asarray(f, dtype=np.int64)
        return f[m.face_labels[f] == class_id] if m.face_labels is not None else f

    def moved(points, other):
        d, f = other.closest(points)
        # a closest point on the rim of a hole in the other survey (a boundary facet it does not label as
        # the colony's class, unlike a fan's own edge) says nothing: that survey has no surface there
        seen = ~(other.rim[f] & (other.mesh.face_labels[f] != class_id)) | (d <= delta)
        return float(np.mean(d[seen] > delta)) if seen.any() else 0.0

    def body_first(index, f):
        # the colony's body when it has one: label bleed and holes lie on the ground around it
        up = f[index.height[f] > RAISED]
        return up if index.mesh.face_areas[up].sum() >= BODY_SHARE * index.mesh.face_areas[f].sum() else f

    pa = sample_surface(ma, body_first(index_a, live(ma, faces_a)), N_POINTS, rng)
    pb = sample_surface(mb, body_first(index_b, live(mb, faces_b)), N_POINTS, rng)
    moved_a = moved(pa, index_b) if len(pa) else 0.0
    moved_b = moved(pb, index_a) if len(pb) else 0.0
    both = np.concatenate([pa, pb])
    out = {"moved_a": moved_a, "moved_b": moved_b}
    if ma.face_labels is None or mb.face_labels is None or len(both) == 0:
        kind = "same" if max(moved_a, moved_b) < MOVED_MIN else "grow" if moved_b >= moved_a else "shrink"
        return {"type": kind, **out}
    body = []
    for idx in (index_a, index_b):
        f = idx.region_faces(both, REGION_TOL)
        body.append(f[idx.height[f] > RAISED])
    _, la1, lb1 = mutual_labels(index_a, index_b, body[0], N_POINTS, delta, rng)
    _, lb2, la2 = mutual_labels(index_b, index_a, body[1], N_POINTS, delta, rng)
    la, lb = np.concatenate([la1, la2]) != 0, np.concatenate([lb1, lb2]) != 0
    loss = float(np.sum(la & ~lb) / max(np.sum(la), 1))
    gain = float(np.sum(lb & ~la) / max(np.sum(lb), 1))
    # any coral label, not only the colony's class: a labeller's confusions between similar classes
    # are not tissue loss, while dead tissue reads as substrate
    area_a = index_a.region_label_area(both, None, REGION_TOL)
    area_b = index_b.region_label_area(both, None, REGION_TOL)
    ratio = area_b / area_a if area_a > 0 else float("inf")
    out.update(loss=loss, gain=gain, label_ratio=float(ratio), body_points=int(np.sum(la | lb)))
    if max(moved_a, moved_b) >= MOVED_MIN:
        kind = "grow" if moved_b >= moved_a else "shrink"
    elif out["body_points"] >= MIN_BODY:
        kind = "shrink" if loss >= LOSS_MIN and loss >= GAIN_VETO * gain else "same"
    else:
        kind = "shrink" if ratio < 1.0 / LABEL_RATIO else "same"
    return {"type": kind, **out}
