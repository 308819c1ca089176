"""A light copy of a survey mesh for viewing: decimation, with each kept facet's class carried over from
the original facet nearest to it (Open3D's decimation drops per-face attributes)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.mesh import Mesh


@dataclass(frozen=True)
class ViewMesh:
    """vertices : (V, 3) float32, relative to `origin`; faces : (F, 3) uint32; face_class : (F,) uint8 (0 where the
    source mesh has no labels); origin : (3,) float64 in the survey's mesh units; source_faces: the facet count
    before decimation; source_face : (F,) uint32, the survey mesh facet each kept facet stands for (its nearest;
    the identity when nothing was decimated), so a facet picked in the view names a survey facet."""

    vertices: np.ndarray
    faces: np.ndarray
    face_class: np.ndarray
    origin: np.ndarray
    source_faces: int
    source_face: np.ndarray | None = None


def decimate_for_view(mesh: Mesh, target_faces: int = 200_000) -> ViewMesh:
    """A copy of `mesh` with at most `target_faces` facets (a mesh already that small is kept as it is).

    Vertex clustering on a voxel grid sized from the surface area (about 1 s for 914K facets here, where
    Open3D's quadric decimation takes 40 s: bench/web.py), a second pass with the voxel rescaled when the first
    overshoots, then quadric decimation of the small remainder down to the budget. Classes move by nearest source
    facet: the closest point on the original surface to each kept facet's centroid (Open3D's exact closest-point
    query) names the facet whose label it takes."""
    import open3d as o3d

    if target_faces < 1:
        raise ValueError("target_faces must be >= 1")
    origin = mesh.bounds.mean(axis=0)
    local = mesh.vertices - origin
    if mesh.n_faces <= target_faces:
        vertices, faces = local, mesh.faces
    else:
        src = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(local),
                                        o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
        voxel = float(np.sqrt(2.0 * src.get_surface_area() / target_faces))
        small = src
        for _ in range(3):
            small = src.simplify_vertex_clustering(voxel_size=voxel)
            n = len(small.triangles)
            if n <= 1.05 * target_faces:
                break
            voxel *= float(np.sqrt(n / target_faces))
        if len(small.triangles) > target_faces:
            small = small.simplify_quadric_decimation(target_number_of_triangles=int(target_faces))
        small.remove_degenerate_triangles()
        small.remove_unreferenced_vertices()
        vertices = np.asarray(small.vertices)
        faces = np.asarray(small.triangles)
    face_class = np.zeros(len(faces), dtype=np.uint8)
    if faces is mesh.faces:
        nearest = np.arange(mesh.n_faces, dtype=np.int64)
    elif len(faces):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(local.astype(np.float32)),
                            o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        centroids = vertices[faces].mean(axis=1).astype(np.float32)
        nearest = scene.compute_closest_points(o3d.core.Tensor(centroids))["primitive_ids"].numpy().astype(np.int64)
    else:
        nearest = np.zeros(0, dtype=np.int64)
    if mesh.face_labels is not None and len(faces):
        face_class = np.clip(mesh.face_labels[nearest], 0, 255).astype(np.uint8)
    return ViewMesh(vertices=np.ascontiguousarray(vertices, dtype=np.float32),
                    faces=np.ascontiguousarray(faces, dtype=np.uint32), face_class=face_class,
                    origin=np.asarray(origin, dtype=np.float64), source_faces=mesh.n_faces,
                    source_face=nearest.astype(np.uint32))
