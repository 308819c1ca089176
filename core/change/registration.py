"""Rigid-plus-scale registration of one survey's mesh onto another's, refined on stable substrate.

ICP (Open3D, point-to-point with scale) runs coarse to fine on area-weighted samples of the meshes'
surfaces, first on everything, then on the facets both surveys label substrate (colonies change,
the substrate does not). The residual is the exact distance of the moved substrate samples to the
target mesh's surface (Open3D's RaycastingScene), in mesh units.

When both surveys' camera files carry markers (coded targets, ground control) with the same labels,
three or more of them triangulated in both and not collinear, `register_surveys` starts from the markers'
similarity instead (Umeyama, fitted robustly as core/georef.py fits references: a marker that moved or
was mislabelled between surveys is dropped and flagged by its residual) and, unless told not to, refines
it by the ICP above from that start.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from core.errors import InputError
from core.markers import Marker, collinear, robust_similarity
from core.mesh import Mesh

COARSE_TO_FINE = (0.4, 0.2, 0.1, 0.05)   # ICP correspondence distances, fractions of 1 m-scale (mesh units)
FINE = (0.03, 0.015)


@dataclass
class Registration:
    """transform : (4, 4) similarity mapping the moving mesh's frame onto the fixed one's;
    residual_rms / residual_median : distances (mesh units) of moved substrate samples to the fixed
    surface; n_points : samples used; scale : the transform's scale."""

    transform: np.ndarray
    residual_rms: float
    residual_median: float
    residual_p90: float
    n_points: int
    scale: float
    method: str = "icp"  # "icp", "markers" or "markers+icp"
    markers: "MarkerFit | None" = None  # the shared markers' fit, when markers were used or tried
    note: str = ""  # why the method is what it is (e.g. too few shared markers: ICP)

    def to_json(self) -> dict:
        out = {"transform": self.transform.tolist(), "residual_rms": self.residual_rms,
               "residual_median": self.residual_median, "residual_p90": self.residual_p90,
               "n_points": self.n_points, "scale": self.scale, "method": self.method, "method_note": self.note}
        if self.markers is not None:
            out["markers"] = self.markers.to_json(self.transform)
        return out


MIN_SHARED_MARKERS = 3
MARKER_FLOOR_M = 0.01  # a marker is an outlier only with a residual over 1 cm: triangulated targets are good to mm
METHODS = ("auto", "icp", "markers")


@dataclass
class MarkerFit:
    """The similarity (4, 4) mapping the moving survey's markers onto the fixed survey's, by label:
    `moving` / `fixed` (K, 3) positions, `residuals` (K,) distances under the fit (fixed mesh units),
    `used` (K,) bool (False: dropped as an outlier), `rms` over the used ones."""

    transform: np.ndarray
    labels: list[str]
    moving: np.ndarray
    fixed: np.ndarray
    residuals: np.ndarray
    used: np.ndarray

    @property
    def rms(self) -> float:
        r = self.residuals[self.used]
        return float(np.sqrt(np.mean(r ** 2)))

    def to_json(self, final: np.ndarray | None = None) -> dict:
        """With `final` (the registration's transform, e.g. after ICP): each marker's residual under it too."""
        after = None if final is None else np.linalg.norm(apply(final, self.moving) - self.fixed, axis=1)
        rows = []
        for k, label in enumerate(self.labels):
            row = {"label": label, "residual": float(self.residuals[k]), "used": bool(self.used[k])}
            if after is not None:
                row["residual_final"] = float(after[k])
            rows.append(row)
        out = {"n_shared": len(self.labels), "n_used": int(self.used.sum()), "rms": self.rms,
               "dropped": [l for l, u in zip(self.labels, self.used) if not u], "per_marker": rows}
        if after is not None:
            out["rms_final"] = float(np.sqrt(np.mean(after[self.used] ** 2)))
        return out


def sample_surface(mesh: Mesh, face_ids: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniformly distributed over the area of facets `face_ids`."""
    face_ids = np.asarray(face_ids, dtype=np.int64)
    if len(face_ids) == 0 or n <= 0:
        return np.zeros((0, 3))
    w = mesh.face_areas[face_ids]
    if w.sum() <= 0:
        return mesh.face_centroids[face_ids][:n]
    pick = face_ids[rng.choice(len(face_ids), size=n, p=w / w.sum())]
    u, v = rng.uniform(0, 1, (2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = mesh.triangles[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points (N, 3) -> (N, 3) under a (4, 4) transform."""
    return np.asarray(points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]


def transform_mesh(mesh: Mesh, transform: np.ndarray) -> Mesh:
    return Mesh(apply(transform, mesh.vertices), mesh.faces, face_labels=mesh.face_labels,
                face_properties=dict(mesh.face_properties))


def _icp(src: np.ndarray, dst: np.ndarray, init: np.ndarray, distances) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    ps, pd = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    ps.points = o3d.utility.Vector3dVector(src)
    pd.points = o3d.utility.Vector3dVector(dst)
    T = init.copy()
    for d in distances:
        res = reg.registration_icp(ps, pd, d, T, reg.TransformationEstimationPointToPoint(with_scaling=True),
                                   reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9,
                                                              max_iteration=30))
        T = np.asarray(res.transformation)
    return T


def surface_distance(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    """(N,) exact distances of points (N, 3) to the mesh surface (float64 around a local origin)."""
    import open3d as o3d

    origin = mesh.vertices.mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((mesh.vertices - origin).astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    q = o3d.core.Tensor((np.asarray(points) - origin).astype(np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def register_meshes(moving: Mesh, fixed: Mesh, moving_stable: np.ndarray | None = None,
                    fixed_stable: np.ndarray | None = None, n_samples: int = 60000, seed: int = 0,
                    init: np.ndarray | None = None) -> Registration:
    """Register `moving` onto `fixed`. *_stable : facet ids of stable substrate (default: facets labelled 0).

    Distances are in mesh units; the coarse schedule assumes surveys of a few metres to tens of metres
    whose frames differ by at most a few decimetres and degrees (repeat SfM surveys of one plot): a
    rough `init` (4, 4) handles larger offsets."""
    rng = np.random.default_rng(seed)
    ms, fs = _stable(moving, moving_stable), _stable(fixed, fixed_stable)
    src_all = sample_surface(moving, np.arange(moving.n_faces), n_samples, rng)
    dst_all = sample_surface(fixed, np.arange(fixed.n_faces), 2 * n_samples, rng)
    T = _icp(src_all, dst_all, np.eye(4) if init is None else np.asarray(init, dtype=np.float64), COARSE_TO_FINE)
    src = sample_surface(moving, ms, n_samples, rng)
    dst = sample_surface(fixed, fs, 3 * n_samples, rng)
    T = _icp(src, dst, T, FINE)
    return evaluate(moving, fixed, T, ms, min(n_samples, 20000), rng, n_points=len(src))


def _stable(mesh: Mesh, given) -> np.ndarray:
    if given is not None:
        return np.asarray(given, dtype=np.int64)
    if mesh.face_labels is not None:
        return np.flatnonzero(mesh.face_labels == 0)
    return np.arange(mesh.n_faces)


def evaluate(moving: Mesh, fixed: Mesh, transform: np.ndarray, moving_stable: np.ndarray | None = None,
             n_check: int = 20000, rng: np.random.Generator | None = None, n_points: int = 0, **fields
             ) -> Registration:
    """The Registration of `transform` (4, 4): residuals of `n_check` moved stable-substrate samples of
    `moving` against `fixed`'s surface (mesh units). fields: method, markers, note."""
    rng = rng if rng is not None else np.random.default_rng(0)
    check = sample_surface(moving, _stable(moving, moving_stable), n_check, rng)
    d = surface_distance(fixed, apply(transform, check))
    d = d[d < FINE[0] * 3]  # substrate seen by one survey only (edges, newly bare ground) is not a residual
    s = float(np.cbrt(np.linalg.det(transform[:3, :3])))
    nan = float("nan")
    return Registration(transform, float(np.sqrt(np.mean(d ** 2))) if len(d) else nan,
                        float(np.median(d)) if len(d) else nan, float(np.percentile(d, 90)) if len(d) else nan,
                        int(n_points or len(check)), s, **fields)


def shared_markers(moving: dict[int, Marker], fixed: dict[int, Marker]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Markers of both sets with one label, triangulated in both -> (labels, moving (K, 3), fixed (K, 3)),
    sorted by label. A label used twice within one set names no one marker and is left out."""
    def by_label(markers):
        seen: dict[str, list] = {}
        for m in markers.values():
            seen.setdefault(m.label, []).append(m)
        return {k: v[0].position for k, v in seen.items() if len(v) == 1 and v[0].position is not None}

    a, b = by_label(moving or {}), by_label(fixed or {})
    labels = sorted(set(a) & set(b))
    return labels, np.array([a[k] for k in labels]).reshape(-1, 3), np.array([b[k] for k in labels]).reshape(-1, 3)


def register_by_markers(moving: dict[int, Marker], fixed: dict[int, Marker], floor: float = MARKER_FLOOR_M
                        ) -> tuple[MarkerFit | None, str]:
    """The similarity of the shared markers (moving's positions onto fixed's), robust to a marker that moved
    or carries another's label (core.markers.robust_similarity, outliers over `floor` fixed mesh units)
    -> (fit, summary) or (None, why not: fewer than 3 shared triangulated markers, or collinear)."""
    labels, src, dst = shared_markers(moving, fixed)
    if len(labels) < MIN_SHARED_MARKERS:
        return None, (f"{len(labels)} marker label(s) triangulated in both surveys "
                      f"({MIN_SHARED_MARKERS} needed)")
    if collinear(src) or collinear(dst):
        return None, f"the {len(labels)} shared markers are collinear"
    s, r, t, keep, res = robust_similarity(src, dst, floor)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s * r, t
    fit = MarkerFit(T, labels, src, dst, res, keep)
    dropped = [l for l, k in zip(labels, keep) if not k]
    return fit, (f"{int(keep.sum())} of {len(labels)} shared markers (RMS {fit.rms:.3g} mesh units"
                 + (f"; dropped as moved or mislabelled: {', '.join(dropped)}" if dropped else "") + ")")


def register_surveys(moving, fixed, method: str = "auto", refine: bool = True, seed: int = 0) -> Registration:
    """Register survey `moving` onto survey `fixed` (core.survey.Survey: mesh, cameras with markers,
    metres_per_unit). method: "icp" (meshes only), "markers" (the shared markers' similarity, InputError when
    there are too few), "auto" (markers when shared, else ICP, saying why in `note`). refine: with markers,
    ICP on the meshes from the markers' similarity (method "markers+icp"); without, the markers' as is."""
    if method not in METHODS:
        raise ValueError(f"registration method must be one of {', '.join(METHODS)}, not {method!r}")
    if method == "icp":
        return replace(register_meshes(moving.mesh, fixed.mesh, seed=seed), note="ICP on the meshes (asked for)")
    mpu = getattr(fixed, "metres_per_unit", None)
    fit, summary = register_by_markers(getattr(moving.cameras, "markers", {}), getattr(fixed.cameras, "markers", {}),
                                       MARKER_FLOOR_M / (mpu or 1.0))
    if fit is None:
        if method == "markers":
            raise InputError(getattr(moving.cameras, "source", "") or moving.root, "markers",
                             f"registration by markers needs shared markers: {summary}")
        return replace(register_meshes(moving.mesh, fixed.mesh, seed=seed), note=f"ICP on the meshes: {summary}")
    if refine:
        reg = register_meshes(moving.mesh, fixed.mesh, seed=seed, init=fit.transform)
        return replace(reg, method="markers+icp", markers=fit, note=f"ICP from the similarity of {summary}")
    return evaluate(moving.mesh, fixed.mesh, fit.transform, rng=np.random.default_rng(seed), method="markers",
                    markers=fit, note=f"similarity of {summary}")


def transform_error(estimated: np.ndarray, true: np.ndarray, points: np.ndarray) -> dict:
    """RMS and max displacement (mesh units) between two transforms over points (N, 3)."""
    e = np.linalg.norm(apply(estimated, points) - apply(true, points), axis=1)
    return {"rms": float(np.sqrt(np.mean(e ** 2))), "max": float(e.max()) if len(e) else 0.0}
