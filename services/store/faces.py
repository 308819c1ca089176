"""A colony's facet ids as stored in colonies.face_ids: zlib-compressed little-endian int32, sorted."""
from __future__ import annotations

import zlib

import numpy as np
from core.lifting.colony import Colony


def encode_face_ids(face_ids) -> bytes | None:
    """(N,) integer facet ids -> bytes for the column (None stays None: a box-only colony has no facets)."""
    if face_ids is None:
        return None
    ids = np.unique(np.asarray(face_ids, dtype=np.int64))
    if len(ids) and (ids[0] < 0 or ids[-1] > np.iinfo(np.int32).max):
        raise ValueError(f"facet ids out of int32 range: {ids[0]}..{ids[-1]}")
    return zlib.compress(ids.astype("<i4").tobytes(), 6)


def decode_face_ids(blob: bytes | None) -> np.ndarray | None:
    """The column's bytes -> (N,) int64 sorted facet ids, or None."""
    if blob is None:
        return None
    return np.frombuffer(zlib.decompress(blob), dtype="<i4").astype(np.int64)


def core_colony(row, faces: np.ndarray | None = None):
    """A stored colony row (services.store.models.Colony) as a core Colony: id = colonies.id, mesh units, facets
    decoded (or `faces` when already decoded), no detections (the row keeps only their count of views)."""
    return Colony(id=int(row.id), class_id=int(row.class_id), class_name=row.class_name, score=float(row.score),
                  box=np.array([row.xmin, row.ymin, row.zmin, row.xmax, row.ymax, row.zmax]),
                  face_ids=decode_face_ids(row.face_ids) if faces is None else faces,
                  detection_indices=np.zeros(0, np.int64), image_ids=np.zeros(0, np.int64))
