"""Heading-bin and size-cluster encodings of Frustum PointNet v1, in numpy and torch.

Heading: NH bins of width 2*pi/NH centred on k*2*pi/NH; an angle becomes (bin, residual) with the residual
in [-pi/NH, pi/NH). Size: one cluster per class (NS = number of classes), mean sizes from the training
truth; a size becomes (cluster, size - mean[cluster]). The network predicts residuals normalised by pi/NH
and by the cluster's mean size, as in the original.
"""
from __future__ import annotations

import numpy as np
import torch

TWO_PI = 2.0 * np.pi


def wrap_angle(a):
    """Wrap angles to [-pi, pi). Works on floats, numpy arrays and torch tensors."""
    return (a + np.pi) % TWO_PI - np.pi


def angle_to_class(angle: np.ndarray, n_heading: int) -> tuple[np.ndarray, np.ndarray]:
    """angle : (...) radians -> (bin (...) int64, residual (...) float64 in [-pi/NH, pi/NH))."""
    angle = np.asarray(angle, dtype=np.float64) % TWO_PI
    width = TWO_PI / n_heading
    shifted = (angle + width / 2.0) % TWO_PI
    cls = np.floor(shifted / width).astype(np.int64)
    cls = np.minimum(cls, n_heading - 1)  # guards shifted == 2*pi after rounding
    residual = shifted - (cls * width + width / 2.0)
    return cls, residual


def class_to_angle(cls, residual, n_heading: int, wrap: bool = True):
    """(bin, residual) -> angle; wrapped to [-pi, pi) when `wrap`. numpy or torch inputs."""
    width = TWO_PI / n_heading
    angle = cls * width + residual
    return wrap_angle(angle) if wrap else angle


def size_to_class(size: np.ndarray, cls: np.ndarray, mean_sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """size : (..., 3), cls : (...) cluster index, mean_sizes : (NS, 3) -> (cls (...) int64, residual (..., 3))."""
    size = np.asarray(size, dtype=np.float64)
    cls = np.asarray(cls, dtype=np.int64)
    return cls, size - np.asarray(mean_sizes, dtype=np.float64)[cls]


def class_to_size(cls, residual, mean_sizes):
    """(cluster (...), residual (..., 3)) -> size (..., 3). numpy or torch (mean_sizes of the same kind)."""
    return mean_sizes[cls] + residual


def box_corners(center, heading, size):
    """Corners of gravity-aligned boxes (heading about +z; l along the heading, w across it, h along z).

    center : (..., 3), heading : (...), size : (..., 3) [l, w, h] -> (..., 8, 3). numpy or torch.
    Corner order: x sign (+,+,-,-,+,+,-,-), y sign (+,-,-,+,+,-,-,+), z sign (+,+,+,+,-,-,-,-).
    """
    is_torch = isinstance(center, torch.Tensor)
    lib = torch if is_torch else np
    sx = [1, 1, -1, -1, 1, 1, -1, -1]
    sy = [1, -1, -1, 1, 1, -1, -1, 1]
    sz = [1, 1, 1, 1, -1, -1, -1, -1]
    if is_torch:
        signs = torch.tensor([sx, sy, sz], dtype=center.dtype, device=center.device).T  # (8, 3)
    else:
        signs = np.array([sx, sy, sz], dtype=np.float64).T
        center, heading, size = (np.asarray(v, dtype=np.float64) for v in (center, heading, size))
    local = 0.5 * size[..., None, :] * signs  # (..., 8, 3)
    c, s = lib.cos(heading)[..., None], lib.sin(heading)[..., None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    rot = lib.stack([x, y, local[..., 2]], -1) if is_torch else np.stack([x, y, local[..., 2]], axis=-1)
    return rot + center[..., None, :]
