"""Rigid-plus-scale registration of one survey's mesh onto another's, refined on stable substrate.

ICP (Open3D, point-to-point with scale) runs coarse to fine on area-weighted samples of the meshes'
surfaces, first on everything, then on the facets both surveys label substrate (colonies change,
the substrate does not). The residual is the exact distance of the moved substrate samples to the
target mesh's surface (Open3D's RaycastingScene), in mesh units.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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

    def to_json(self) -> dict:
        return {"transform": self.transform.tolist(), "residual_rms": self.residual_rms,
                "residual_median": self.residual_median, "residual_p90": self.residual_p90,
                "n_points": self.n_points, "scale": self.scale}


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

    def stable(mesh, given):
        if given is not None:
            return np.asarray(given, dtype=np.int64)
        if mesh.face_labels is not None:
            return np.flatnonzero(mesh.face_labels == 0)
        return np.arange(mesh.n_faces)

    ms, fs = stable(moving, moving_stable), stable(fixed, fixed_stable)
    src_all = sample_surface(moving, np.arange(moving.n_faces), n_samples, rng)
    dst_all = sample_surface(fixed, np.arange(fixed.n_faces), 2 * n_samples, rng)
    T = _icp(src_all, dst_all, np.eye(4) if init is None else np.asarray(init, dtype=np.float64), COARSE_TO_FINE)
    src = sample_surface(moving, ms, n_samples, rng)
    dst = sample_surface(fixed, fs, 3 * n_samples, rng)
    T = _icp(src, dst, T, FINE)
    check = sample_surface(moving, ms, min(n_samples, 20000), rng)
    d = surface_distance(fixed, apply(T, check))
    d = d[d < FINE[0] * 3]  # substrate seen by one survey only (edges, newly bare ground) is not a residual
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    return Registration(T, float(np.sqrt(np.mean(d ** 2))) if len(d) else float("nan"),
                        float(np.median(d)) if len(d) else float("nan"),
                        float(np.percentile(d, 90)) if len(d) else float("nan"), int(len(src)), s)


def transform_error(estimated: np.ndarray, true: np.ndarray, points: np.ndarray) -> dict:
    """RMS and max displacement (mesh units) between two transforms over points (N, 3)."""
    e = np.linalg.norm(apply(estimated, points) - apply(true, points), axis=1)
    return {"rms": float(np.sqrt(np.mean(e ** 2))), "max": float(e.max()) if len(e) else 0.0}
