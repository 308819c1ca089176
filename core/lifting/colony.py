"""The `Colony` record every lifting method produces, and its JSON form."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Colony:
    """One individual colony in 3D.

    box : (6,) float64 [xmin, ymin, zmin, xmax, ymax, zmax] world; face_ids : (K,) int64 facets of the
    colony, or None for box-only methods (base); detection_indices : (D,) int64 rows of the input
    Detections2D that support it; image_ids : (V,) int64 the views those detections come from.
    review: None, or {"confidence": float in [0, 1], "doubts": [{"code", "text"}, ...]} from
    `core.review.confidence.colony_confidence` (docs/review.md).
    """

    id: int
    class_id: int
    class_name: str
    score: float
    box: np.ndarray
    face_ids: np.ndarray | None
    detection_indices: np.ndarray
    image_ids: np.ndarray
    measurements: dict = field(default_factory=dict)
    review: dict | None = None

    def __post_init__(self) -> None:
        self.box = np.asarray(self.box, dtype=np.float64).reshape(6)
        if self.face_ids is not None:
            self.face_ids = np.asarray(self.face_ids, dtype=np.int64).reshape(-1)
        self.detection_indices = np.asarray(self.detection_indices, dtype=np.int64).reshape(-1)
        self.image_ids = np.asarray(self.image_ids, dtype=np.int64).reshape(-1)

    @property
    def n_views(self) -> int:
        return int(len(np.unique(self.image_ids)))


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def colonies_to_json(colonies: list[Colony]) -> list[dict]:
    """JSON-ready list; face_ids null for box-only colonies."""
    return [
        {
            "id": int(c.id), "class_id": int(c.class_id), "class_name": c.class_name, "score": float(c.score),
            "box": [float(v) for v in c.box],
            "face_ids": None if c.face_ids is None else c.face_ids.tolist(),
            "detection_indices": c.detection_indices.tolist(), "image_ids": c.image_ids.tolist(),
            "measurements": _plain(c.measurements),
            "review": None if c.review is None else _plain(c.review),
        }
        for c in colonies
    ]


def colonies_from_json(data: list[dict]) -> list[Colony]:
    return [
        Colony(id=int(d["id"]), class_id=int(d["class_id"]), class_name=str(d["class_name"]),
               score=float(d["score"]), box=np.array(d["box"], dtype=np.float64),
               face_ids=None if d.get("face_ids") is None else np.array(d["face_ids"], dtype=np.int64),
               detection_indices=np.array(d.get("detection_indices", []), dtype=np.int64),
               image_ids=np.array(d.get("image_ids", []), dtype=np.int64),
               measurements=dict(d.get("measurements", {})),
               review=None if d.get("review") is None else dict(d["review"]))
        for d in data
    ]
