"""The wire form of a `core.meshview.ViewMesh`, read by the web page's 3D view."""
from __future__ import annotations

import numpy as np

from core.meshview import ViewMesh

MAGIC = b"RLVM0002"


def pack_view_mesh(view: ViewMesh) -> bytes:
    """The wire form the web page reads: MAGIC, uint32 V, uint32 F, float64 origin[3], float32 vertices[V*3],
    uint32 faces[F*3], uint8 face_class[F], uint32 source_face[F] (little-endian; source_face: the survey mesh
    facet each view facet stands for)."""
    head = np.array([len(view.vertices), len(view.faces)], dtype="<u4").tobytes()
    source = view.source_face if view.source_face is not None else np.arange(len(view.faces))
    return b"".join([MAGIC, head, view.origin.astype("<f8").tobytes(), view.vertices.astype("<f4").tobytes(),
                     view.faces.astype("<u4").tobytes(), view.face_class.astype("u1").tobytes(),
                     np.asarray(source).astype("<u4").tobytes()])


def unpack_view_mesh(data: bytes, source_faces: int = -1) -> ViewMesh:
    """Inverse of `pack_view_mesh`."""
    if data[:8] != MAGIC:
        raise ValueError("not a reeflift view mesh")
    nv, nf = (int(x) for x in np.frombuffer(data, dtype="<u4", count=2, offset=8))
    off = 16
    origin = np.frombuffer(data, dtype="<f8", count=3, offset=off)
    off += 24
    vertices = np.frombuffer(data, dtype="<f4", count=nv * 3, offset=off).reshape(nv, 3)
    off += nv * 12
    faces = np.frombuffer(data, dtype="<u4", count=nf * 3, offset=off).reshape(nf, 3)
    off += nf * 12
    face_class = np.frombuffer(data, dtype="u1", count=nf, offset=off)
    off += nf
    source_face = np.frombuffer(data, dtype="<u4", count=nf, offset=off)
    return ViewMesh(vertices, faces, face_class, origin, source_faces, source_face)
