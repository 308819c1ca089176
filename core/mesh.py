"""Triangle mesh with per-face labels and properties, and the topology the lifting stage needs."""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph


@dataclass(eq=False)
class Mesh:
    """vertices : (V, 3) float64; faces : (F, 3) int64; face_labels : (F,) int64 or None (0 = substrate);
    face_properties : other per-face integer arrays by name (e.g. "instance"), each (F,).
    `source_face` : (F,) int64 index of the original polygon each triangle came from (identity for
    triangle-only files), so that per-polygon labels survive triangulation.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray | None = None
    face_properties: dict[str, np.ndarray] = field(default_factory=dict)
    source_face: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.face_labels is not None:
            self.face_labels = np.ascontiguousarray(self.face_labels, dtype=np.int64).reshape(-1)
            if len(self.face_labels) != len(self.faces):
                raise ValueError(f"{len(self.face_labels)} face labels for {len(self.faces)} faces")
        self.face_properties = {
            k: np.ascontiguousarray(v, dtype=np.int64).reshape(-1) for k, v in self.face_properties.items()
        }
        if self.source_face is None:
            self.source_face = np.arange(len(self.faces), dtype=np.int64)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @cached_property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64: min and max corner. Like every cached array here, it assumes the mesh's
        arrays are not modified in place after construction (build a new Mesh instead)."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @cached_property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float64 vertex coordinates of each face."""
        return self.vertices[self.faces]

    @cached_property
    def face_centroids(self) -> np.ndarray:
        """(F, 3) float64."""
        return self.triangles.mean(axis=1)

    @cached_property
    def _face_cross(self) -> np.ndarray:
        t = self.triangles
        return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(F,) float64."""
        return 0.5 * np.linalg.norm(self._face_cross, axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float64 unit normals (zero for degenerate faces)."""
        c = self._face_cross
        n = np.linalg.norm(c, axis=1, keepdims=True)
        return np.divide(c, n, out=np.zeros_like(c), where=n > 0)

    @cached_property
    def face_adjacency(self) -> np.ndarray:
        """(P, 2) int64 pairs of faces that share an edge (non-manifold edges link every face to the first)."""
        f = self.faces
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        edges.sort(axis=1)
        owner = np.tile(np.arange(len(f), dtype=np.int64), 3)
        key = edges[:, 0] * (int(edges.max(initial=0)) + 1) + edges[:, 1]
        order = np.argsort(key, kind="stable")
        key, owner = key[order], owner[order]
        starts = np.r_[True, key[1:] != key[:-1]]
        group = np.cumsum(starts) - 1
        first = owner[starts][group]
        pairs = np.stack([first, owner], axis=1)[~starts]
        return pairs[pairs[:, 0] != pairs[:, 1]]

    @cached_property
    def adjacency_matrix(self) -> sparse.csr_matrix:
        """(F, F) int8 csr, symmetric: 1 where two faces share an edge (`face_adjacency` both ways)."""
        p = self.face_adjacency
        n = len(self.faces)
        m = sparse.coo_matrix((np.ones(len(p), dtype=np.int8), (p[:, 0], p[:, 1])), shape=(n, n))
        return (m + m.T).tocsr()

    def adjacency_rows(self, face_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows `face_ids` (K,) int64 of `adjacency_matrix`: ((K,) int64 neighbour count per row, (E,) int32
        neighbour faces row after row, (E,) int8 entries), what slicing the csr gives, gathered with numpy
        (the sparse slice's overhead was most of a small colony's trim and component labelling)."""
        a = self.adjacency_matrix
        rows = np.asarray(face_ids, dtype=np.int64)
        start = a.indptr[rows].astype(np.int64)
        cnt = a.indptr[rows + 1] - start
        at = np.repeat(start - np.r_[0, np.cumsum(cnt)[:-1]], cnt) + np.arange(int(cnt.sum()))
        return cnt, a.indices[at], a.data[at]

    def component_labels(self, face_ids: np.ndarray) -> tuple[int, np.ndarray]:
        """Edge-connected components of a sorted unique face subset.

        face_ids : (K,) int64 sorted unique -> (count, (K,) int64 component label per face). Rows of the
        adjacency are sliced and columns mapped by binary search, O(K log K): slicing columns of the
        (F, F) matrix would cost O(F) per call.
        """
        face_ids = np.asarray(face_ids, dtype=np.int64)
        k = face_ids.size
        if k <= 1:
            return k, np.zeros(k, dtype=np.int64)
        cnt, cols, _ = self.adjacency_rows(face_ids)
        pos = np.minimum(np.searchsorted(face_ids, cols), k - 1)
        ok = face_ids[pos] == cols
        rows = np.repeat(np.arange(k), cnt)
        # csr straight from the kept entries (grouped by row already, no duplicates): no coo round trip
        indptr = np.r_[0, np.cumsum(np.bincount(rows[ok], minlength=k))]
        g = sparse.csr_matrix((np.ones(int(ok.sum()), dtype=np.int8), pos[ok], indptr), shape=(k, k))
        n, lab = csgraph.connected_components(g, directed=False)
        return int(n), lab.astype(np.int64)

    def connected_components(self, face_ids: np.ndarray) -> list[np.ndarray]:
        """Split a face subset into edge-connected components.

        face_ids : (K,) int -> list of (k_i,) int64 sorted arrays, largest first (ties by smallest face id).
        """
        face_ids = np.unique(np.asarray(face_ids, dtype=np.int64))
        if face_ids.size == 0:
            return []
        n, lab = self.component_labels(face_ids)
        if n == 1:
            return [face_ids]
        order = np.argsort(lab, kind="stable")
        edges = np.searchsorted(lab[order], np.arange(n + 1))
        comps = [face_ids[order[edges[i]:edges[i + 1]]] for i in range(n)]
        comps.sort(key=lambda c: (-len(c), int(c[0])))
        return comps

    def vertex_normals(self) -> np.ndarray:
        """(V, 3) area-weighted unit vertex normals."""
        vn = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], self._face_cross)
        n = np.linalg.norm(vn, axis=1, keepdims=True)
        return np.divide(vn, n, out=np.zeros_like(vn), where=n > 0)

    def submesh(self, face_ids: np.ndarray) -> "Mesh":
        """The faces `face_ids` with only the vertices they use (labels and properties carried)."""
        face_ids = np.asarray(face_ids, dtype=np.int64)
        faces = self.faces[face_ids]
        used, inverse = np.unique(faces, return_inverse=True)
        return Mesh(
            vertices=self.vertices[used],
            faces=inverse.reshape(-1, 3),
            face_labels=None if self.face_labels is None else self.face_labels[face_ids],
            face_properties={k: v[face_ids] for k, v in self.face_properties.items()},
            source_face=self.source_face[face_ids],
        )
