"""A colony's facet ids as stored in colonies.face_ids: zlib-compressed little-endian int32, sorted."""
from __future__ import annotations

import zlib

import numpy as np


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
