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
