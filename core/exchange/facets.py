"""One colony's facets as a mesh of their own (vertices renumbered), written as PLY or OBJ.

Coordinates stay in the survey mesh's units and frame (so the piece overlays the survey mesh); the files
say the unit in a header comment, since neither format has a field for it."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.mesh import Mesh
from core.io.ply import write_ply


def facet_submesh(mesh: Mesh, face_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V', 3) vertices, (K, 3) faces renumbered into them, (K,) the facets' ids in `mesh` (sorted, unique)."""
    face_ids = np.unique(np.asarray(face_ids, dtype=np.int64).reshape(-1))
    if len(face_ids) and (face_ids[0] < 0 or face_ids[-1] >= mesh.n_faces):
        raise ValueError(f"facet ids {face_ids[0]}..{face_ids[-1]} outside the mesh's {mesh.n_faces} faces")
    tri = mesh.faces[face_ids]
    used, inverse = np.unique(tri.reshape(-1), return_inverse=True)
    return mesh.vertices[used], inverse.reshape(-1, 3).astype(np.int64), face_ids


def write_facets_ply(path: str | Path, mesh: Mesh, face_ids: np.ndarray, comments: list[str]) -> int:
    """Binary PLY of the facets with face properties `face_id` (id in the survey mesh) and `label` (when the
    mesh has labels). Returns the number of faces."""
    verts, faces, ids = facet_submesh(mesh, face_ids)
    props = {"face_id": ids}
    if mesh.face_labels is not None:
        props["label"] = mesh.face_labels[ids]
    write_ply(path, verts, faces, face_properties=props, comments=comments)
    return len(faces)


def write_facets_obj(path: str | Path, mesh: Mesh, face_ids: np.ndarray, comments: list[str]) -> int:
    """Wavefront OBJ of the facets (`v` and 1-based `f` lines; `# ` comments first). Returns the face count."""
    verts, faces, _ = facet_submesh(mesh, face_ids)
    with open(path, "w", encoding="utf-8") as fh:
        fh.writelines(f"# {c}\n" for c in comments)
        fh.writelines(f"v {x!r} {y!r} {z!r}\n" for x, y, z in verts.tolist())
        fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces.tolist())
    return len(faces)


def face_ids_of(n_faces: int, colonies, track_of: dict[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(F,) colony id and (F,) track id per facet (-1 none); a facet claimed by two colonies goes to the
    higher-scoring one (the colonies' order after sorting by score)."""
    colony = np.full(n_faces, -1, np.int64)
    track = np.full(n_faces, -1, np.int64)
    for c in sorted(colonies, key=lambda c: c.score):  # best last, so it wins
        if c.face_ids is None:
            continue
        colony[c.face_ids] = c.id
        if track_of is not None and c.id in track_of:
            track[c.face_ids] = track_of[c.id]
    return colony, track
