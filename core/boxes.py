"""2D detections and box geometry (2D xyxy pixel boxes, 3D axis-aligned world boxes)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Detections2D:
    """image_ids : (N,) int64; class_ids : (N,) int64; boxes : (N, 4) float64 xyxy pixels; scores : (N,) float64."""

    image_ids: np.ndarray
    class_ids: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray

    def __post_init__(self) -> None:
        self.image_ids = np.asarray(self.image_ids, dtype=np.int64).reshape(-1)
        self.class_ids = np.asarray(self.class_ids, dtype=np.int64).reshape(-1)
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        n = len(self.image_ids)
        if not (len(self.class_ids) == len(self.boxes) == len(self.scores) == n):
            raise ValueError("Detections2D arrays differ in length")

    def __len__(self) -> int:
        return len(self.image_ids)

    @classmethod
    def empty(cls) -> "Detections2D":
        return cls(np.zeros(0), np.zeros(0), np.zeros((0, 4)), np.zeros(0))

    def subset(self, mask_or_index) -> "Detections2D":
        return Detections2D(self.image_ids[mask_or_index], self.class_ids[mask_or_index],
                            self.boxes[mask_or_index], self.scores[mask_or_index])

    def for_images(self, image_ids) -> "Detections2D":
        return self.subset(np.isin(self.image_ids, np.asarray(list(image_ids), dtype=np.int64)))

    @staticmethod
    def concatenate(parts: list["Detections2D"]) -> "Detections2D":
        if not parts:
            return Detections2D.empty()
        return Detections2D(*(np.concatenate([getattr(p, f) for p in parts])
                              for f in ("image_ids", "class_ids", "boxes", "scores")))

# The 12 edges of a box's 8 corners as `aabb_corners` numbers them (corner pairs differing in one bit).
AABB_EDGES = np.array([[0, 1], [0, 2], [0, 4], [1, 3], [1, 5], [2, 3], [2, 6], [3, 7], [4, 5], [4, 6], [5, 7], [6, 7]])


def aabb_corners(boxes: np.ndarray) -> np.ndarray:
    """Axis-aligned boxes (M, 6) [x0, y0, z0, x1, y1, z1] -> corners (M, 8, 3) float64; corner k takes x from bit 2,
    y from bit 1, z from bit 0 (the max side where the bit is set)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
    k = np.arange(8)
    x = np.where((k >> 2) & 1, b[:, None, 3], b[:, None, 0])
    y = np.where((k >> 1) & 1, b[:, None, 4], b[:, None, 1])
    z = np.where(k & 1, b[:, None, 5], b[:, None, 2])
    return np.stack([x, y, z], axis=-1)


def xywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    """(N, 4) [x, y, w, h] -> (N, 4) [x0, y0, x1, y1]."""
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    return np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]], axis=1)


def xyxy_to_xywh(b: np.ndarray) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    return np.concatenate([b[:, :2], b[:, 2:] - b[:, :2]], axis=1)


def iou_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of xyxy boxes. a : (N, 4), b : (M, 4) -> (N, M) float64 (0 for empty boxes)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def box3d_volume(b: np.ndarray) -> np.ndarray:
    """(N, 6) [xmin, ymin, zmin, xmax, ymax, zmax] -> (N,) volume."""
    b = np.asarray(b, dtype=np.float64).reshape(-1, 6)
    return np.prod(np.clip(b[:, 3:] - b[:, :3], 0, None), axis=1)


def intersection_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise intersection volume of axis-aligned boxes. a : (N, 6), b : (M, 6) -> (N, M)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 6)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 6)
    lo = np.maximum(a[:, None, :3], b[None, :, :3])
    hi = np.minimum(a[:, None, 3:], b[None, :, 3:])
    return np.prod(np.clip(hi - lo, 0, None), axis=2)


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise 3D IoU of axis-aligned boxes, (N, 6) x (M, 6) -> (N, M)."""
    inter = intersection_3d(a, b)
    union = box3d_volume(a)[:, None] + box3d_volume(b)[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
