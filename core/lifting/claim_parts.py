"""The consensus lift's claims (step 1 of core/lifting/consensus.py) computed in parts, for a lift that fans out
over several processes or machines (services/worker/lift_fanout.py).

A detection's claim depends on that detection, its image's camera and the mesh only (its rays, then the region
grown over the same-label components its seeds hit, projected into its own view), so the claims of the
detections of disjoint sets of images, stacked back into detection order, are the claims matrix of the whole
set, exactly: `combine_claims(claim_images(...) per chunk)` equals `claim_facets(...)` on all detections.
An image's detections stay in one part, so each image's candidate facets are projected as one array, as in
the unsplit lift.
"""
from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np
from scipy import sparse

from core.boxes import Detections2D
from core.cameras import Camera
from core.lifting.consensus import claim_facets
from core.lifting.consensus_params import ConsensusParams
from core.mesh import Mesh
from core.raycast import RayCaster


def image_chunks(image_ids: np.ndarray, per_chunk: int) -> list[np.ndarray]:
    """image_ids : (N,) int detections' images -> ceil(N / per_chunk) chunks of distinct image ids (ascending,
    contiguous runs of the sorted ids, each (K,) int64) holding about N / n_chunks detections each; an image
    is never split. Fewer chunks when there are fewer images than chunks. [] for no detections."""
    if per_chunk < 1:
        raise ValueError(f"per_chunk must be >= 1, got {per_chunk}")
    ids, counts = np.unique(np.asarray(image_ids, dtype=np.int64), return_counts=True)
    n = int(counts.sum())
    if n == 0:
        return []
    n_chunks = min(len(ids), -(-n // per_chunk))
    # chunk k takes the images whose detections start in [k n / n_chunks, (k + 1) n / n_chunks)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    which = np.minimum((starts * n_chunks) // n, n_chunks - 1)
    return [ids[which == k] for k in range(n_chunks) if (which == k).any()]


def claim_images(mesh: Mesh, caster: RayCaster, cameras: Mapping[int, Camera], dets: Detections2D,
                 params: ConsensusParams, image_ids: np.ndarray, comp: np.ndarray | None = None,
                 progress: Callable[[float], None] | None = None) -> tuple[np.ndarray, sparse.csr_matrix]:
    """The claims of the detections of images `image_ids` (K,): (rows (R,) int64 ascending, the rows of `dets`
    on those images; claims (R, F) binary csr, row r the claim of detection rows[r])."""
    rows = np.flatnonzero(np.isin(dets.image_ids, np.asarray(image_ids, dtype=np.int64)))
    return rows, claim_facets(mesh, caster, cameras, dets.subset(rows), params, comp, progress=progress)


def combine_claims(parts: Sequence[tuple[np.ndarray, sparse.csr_matrix]], n: int, n_faces: int) -> sparse.csr_matrix:
    """(n, n_faces) csr claims of all detections from parts (rows (R,) int64, claims (R, n_faces) csr) of
    `claim_images` on disjoint image sets covering every detection. ValueError when a part has another
    facet count, or the parts leave out or repeat a row."""
    for k, (rows, claims) in enumerate(parts):
        if claims.shape != (len(rows), n_faces):
            raise ValueError(f"claims part {k}: shape {claims.shape}, expected ({len(rows)}, {n_faces})")
    rows = np.concatenate([np.asarray(r, dtype=np.int64) for r, _ in parts]) if parts else np.zeros(0, np.int64)
    if rows.size and (rows.min() < 0 or rows.max() >= n):
        raise ValueError(f"claims parts name detection rows outside 0..{n - 1}")
    count = np.bincount(rows, minlength=n)
    if (count != 1).any():
        missing, twice = np.flatnonzero(count == 0), np.flatnonzero(count > 1)
        raise ValueError(f"claims parts do not cover the detections once each: {len(missing)} missing "
                         f"(first {missing[:5].tolist()}), {len(twice)} repeated (first {twice[:5].tolist()})")
    if n == 0:
        return sparse.csr_matrix((0, n_faces), dtype=np.float32)
    stacked = sparse.vstack([c for _, c in parts], format="csr", dtype=np.float32)
    at = np.empty(n, dtype=np.int64)
    at[rows] = np.arange(n)
    out = stacked[at]
    out.sort_indices()
    return out
