"""Pieces of a synthetic reef (substrate patches, colony bodies) gathered into one labelled mesh."""
from __future__ import annotations

import numpy as np

from core.mesh import Mesh


class MeshParts:
    """Appends pieces in order, renumbering each piece's faces past the vertices before it.

    add(vertices (V, 3), faces (F, 3) local to the piece, labels (F,) class ids, colony (F,) colony ids or -1)."""

    def __init__(self) -> None:
        self.vertices: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        self.colony: list[np.ndarray] = []
        self.offset = 0

    def add(self, vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, colony: np.ndarray) -> None:
        self.vertices.append(vertices)
        self.faces.append(faces + self.offset)
        self.offset += len(vertices)
        self.labels.append(np.asarray(labels, dtype=np.int64))
        self.colony.append(np.asarray(colony, dtype=np.int64))

    def add_substrate(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        """A piece of seafloor: class 0, no colony."""
        self.add(vertices, faces, np.zeros(len(faces), np.int64), np.full(len(faces), -1, np.int64))

    def build(self) -> tuple[Mesh, np.ndarray, np.ndarray]:
        """(mesh, labels (F,) int64, colony (F,) int64)."""
        return (Mesh(np.concatenate(self.vertices), np.concatenate(self.faces)), np.concatenate(self.labels),
                np.concatenate(self.colony))
