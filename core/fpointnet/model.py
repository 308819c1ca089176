"""Frustum PointNet v1 (Qi et al. 2018) in PyTorch: instance segmentation, T-Net, amodal box estimation.

Layer sizes, BatchNorm placement and the output parameterisation follow the official v1 code:
  segmentation: shared MLP 64, 64, 64 (point features), 128, 1024; max-pool; one-hot appended to the global
      feature; per point [point feature, global] -> 512, 256, 128, 128, dropout 0.5, 2 logits;
  masking: predicted foreground points, centred on their mean, re-sampled to 512 (xyz only);
  T-Net: MLP 128, 128, 256, max-pool, + one-hot, FC 256, 128, 3 (residual centre);
  box net: MLP 128, 128, 256, 512, max-pool, + one-hot, FC 512, 256, 3 + 2 NH + 4 NS.
Every layer but the outputs is conv/linear + BatchNorm + ReLU, as the original's tf_util layers. Tensors are
channels-last, (B, N, C).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from core.fpointnet.encoding import class_to_angle


@dataclass
class ModelConfig:
    n_classes: int  # K: length of the one-hot class vector (the vocabulary's classes)
    n_channels: int = 3  # per-point input features (xyz, plus an optional label one-hot)
    n_heading_bins: int = 12  # NH
    n_size_clusters: int = 0  # NS; 0 means one cluster per class (NS = K)
    n_points: int = 1024  # frustum points
    n_object_points: int = 512  # masked points passed to the T-Net and the box net
    width: float = 1.0  # multiplies every hidden layer width; 1.0 is the original (smaller for fast tests)

    def __post_init__(self) -> None:
        if self.n_size_clusters <= 0:
            self.n_size_clusters = self.n_classes

    def to_dict(self) -> dict:
        return asdict(self)


class SharedMLP(nn.Module):
    """A 1x1 convolution over points + BatchNorm + ReLU, on channels-last (B, N, C) tensors.

    Same maths as the original's conv2d 1x1 layers; Linear on channels-last is about a third faster than
    Conv1d on CPU (measured here) and needs no transposes.
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.linear = nn.Linear(cin, cout)
        self.bn = nn.BatchNorm1d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.linear(x)
        shape = y.shape
        return torch.relu(self.bn(y.reshape(-1, shape[-1])).reshape(shape))


def _conv(cin: int, cout: int) -> SharedMLP:
    return SharedMLP(cin, cout)


def _fc(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, cout), nn.BatchNorm1d(cout), nn.ReLU(inplace=True))


def _w(n: int, width: float) -> int:
    return max(8, int(round(n * width)))


class InstanceSegNet(nn.Module):
    """(B, N, C) points, (B, K) one-hot -> (B, N, 2) logits."""

    def __init__(self, n_channels: int, n_classes: int, width: float = 1.0) -> None:
        super().__init__()
        w = lambda n: _w(n, width)
        self.point = nn.Sequential(_conv(n_channels, w(64)), _conv(w(64), w(64)), _conv(w(64), w(64)))
        self.global_ = nn.Sequential(_conv(w(64), w(128)), _conv(w(128), w(1024)))
        self.head = nn.Sequential(_conv(w(64) + w(1024) + n_classes, w(512)), _conv(w(512), w(256)),
                                  _conv(w(256), w(128)), _conv(w(128), w(128)), nn.Dropout(0.5), nn.Linear(w(128), 2))

    def forward(self, x: torch.Tensor, one_hot: torch.Tensor) -> torch.Tensor:
        point_feat = self.point(x)  # (B, N, 64)
        g = self.global_(point_feat).max(dim=1).values  # (B, 1024)
        g = torch.cat([g, one_hot], dim=1)
        g = g[:, None, :].expand(-1, x.shape[1], -1)
        return self.head(torch.cat([point_feat, g], dim=2))  # (B, N, 2)


class CenterRegressionNet(nn.Module):
    """T-Net: (B, M, 3) object points, (B, K) -> (B, 3) centre residual."""

    def __init__(self, n_classes: int, width: float = 1.0) -> None:
        super().__init__()
        w = lambda n: _w(n, width)
        self.mlp = nn.Sequential(_conv(3, w(128)), _conv(w(128), w(128)), _conv(w(128), w(256)))
        self.fc = nn.Sequential(_fc(w(256) + n_classes, w(256)), _fc(w(256), w(128)), nn.Linear(w(128), 3))

    def forward(self, x: torch.Tensor, one_hot: torch.Tensor) -> torch.Tensor:
        g = self.mlp(x).max(dim=1).values
        return self.fc(torch.cat([g, one_hot], dim=1))


class BoxEstimationNet(nn.Module):
    """(B, M, 3) object points in the T-Net frame, (B, K) -> (B, 3 + 2 NH + 4 NS) raw box output."""

    def __init__(self, n_classes: int, n_heading_bins: int, n_size_clusters: int, width: float = 1.0) -> None:
        super().__init__()
        w = lambda n: _w(n, width)
        self.mlp = nn.Sequential(_conv(3, w(128)), _conv(w(128), w(128)), _conv(w(128), w(256)), _conv(w(256), w(512)))
        self.fc = nn.Sequential(_fc(w(512) + n_classes, w(512)), _fc(w(512), w(256)),
                                nn.Linear(w(256), 3 + 2 * n_heading_bins + 4 * n_size_clusters))

    def forward(self, x: torch.Tensor, one_hot: torch.Tensor) -> torch.Tensor:
        g = self.mlp(x).max(dim=1).values
        return self.fc(torch.cat([g, one_hot], dim=1))


def gather_object_points(xyz: torch.Tensor, mask: torch.Tensor, n_object_points: int,
                         generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked points centred on their mean and re-sampled to a fixed count.

    xyz : (B, N, 3), mask : (B, N) bool -> object points (B, M, 3) relative to the mask mean, mean (B, 3).
    Sampling as the original (all masked points once, then random repeats; a random subset when there are
    more than M). Deviation: where nothing is predicted foreground, the whole frustum is used (the official
    code takes point 0 repeated and a zero mean, i.e. the camera centre).
    """
    B, N, _ = xyz.shape
    dev = xyz.device
    empty = mask.sum(dim=1) == 0
    mask = mask | empty[:, None]
    m = mask.to(xyz.dtype)
    mean = (xyz * m[..., None]).sum(dim=1) / m.sum(dim=1, keepdim=True)
    # Random keys: masked points get keys in [0, 1), others 2; sorting puts masked points first in a random
    # order. The first M slots wrap around the masked points (repeats when fewer than M).
    keys = torch.rand(B, N, device=dev, generator=generator) if generator is not None else torch.rand(B, N, device=dev)
    keys = torch.where(mask, keys, torch.full_like(keys, 2.0))
    order = keys.argsort(dim=1)
    count = mask.sum(dim=1)  # (B,) >= 1
    slots = torch.arange(n_object_points, device=dev)[None, :] % count[:, None]
    idx = order.gather(1, slots)  # (B, M)
    obj = xyz.gather(1, idx[..., None].expand(-1, -1, 3)) - mean[:, None, :]
    return obj, mean


class FrustumPointNetV1(nn.Module):
    """The v1 network. mean_sizes : (NS, 3) cluster mean sizes [l, w, h] (a buffer, saved with the weights)."""

    def __init__(self, config: ModelConfig, mean_sizes: np.ndarray | torch.Tensor) -> None:
        super().__init__()
        self.config = config
        k, nh, ns = config.n_classes, config.n_heading_bins, config.n_size_clusters
        ms = torch.as_tensor(np.asarray(mean_sizes, dtype=np.float32)).reshape(ns, 3)
        self.register_buffer("mean_sizes", ms)
        self.seg = InstanceSegNet(config.n_channels, k, config.width)
        self.center = CenterRegressionNet(k, config.width)
        self.box = BoxEstimationNet(k, nh, ns, config.width)

    def forward(self, points: torch.Tensor, one_hot: torch.Tensor,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """points : (B, N, C) frustum-frame features (xyz first), one_hot : (B, K) float.

        Returns mask_logits (B, N, 2), mask (B, N) bool, mask_mean (B, 3), stage1_center (B, 3),
        center (B, 3), heading_scores (B, NH), heading_residuals_normalized (B, NH), heading_residuals (B, NH),
        size_scores (B, NS), size_residuals_normalized (B, NS, 3), size_residuals (B, NS, 3).
        """
        cfg = self.config
        nh, ns = cfg.n_heading_bins, cfg.n_size_clusters
        logits = self.seg(points, one_hot)
        mask = logits[..., 1] > logits[..., 0]
        xyz = points[..., :3]
        obj, mean = gather_object_points(xyz, mask.detach(), cfg.n_object_points, generator)
        delta = self.center(obj, one_hot)
        stage1 = delta + mean
        obj = obj - delta[:, None, :]
        raw = self.box(obj, one_hot)
        center = raw[:, :3] + stage1
        o = 3
        heading_scores = raw[:, o:o + nh]; o += nh
        heading_res_n = raw[:, o:o + nh]; o += nh
        size_scores = raw[:, o:o + ns]; o += ns
        size_res_n = raw[:, o:o + 3 * ns].reshape(-1, ns, 3)
        return {
            "mask_logits": logits, "mask": mask, "mask_mean": mean, "stage1_center": stage1, "center": center,
            "heading_scores": heading_scores, "heading_residuals_normalized": heading_res_n,
            "heading_residuals": heading_res_n * (np.pi / nh),
            "size_scores": size_scores, "size_residuals_normalized": size_res_n,
            "size_residuals": size_res_n * self.mean_sizes[None],
        }

    def set_bn_momentum(self, momentum: float) -> None:
        """Set every BatchNorm's momentum (torch's momentum = 1 - TF's decay)."""
        for m in self.modules():
            if isinstance(m, nn.BatchNorm1d):
                m.momentum = momentum


def bn_momentum(samples_seen: int, init: float = 0.5, rate: float = 0.5, step: int = 200_000,
                floor: float = 0.01) -> float:
    """The original's BatchNorm schedule: TF decay 1 - 0.5 * 0.5^(samples / 200k), capped at 0.99 (staircase)."""
    return max(floor, init * rate ** (samples_seen // step))


def decode_boxes(out: dict[str, torch.Tensor], n_heading_bins: int, mean_sizes: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Network output -> centre (B, 3), heading (B,) in [-pi, pi), size (B, 3), from the argmax bins."""
    hc = out["heading_scores"].argmax(dim=1)
    hr = out["heading_residuals"].gather(1, hc[:, None])[:, 0]
    sc = out["size_scores"].argmax(dim=1)
    sr = out["size_residuals"][torch.arange(len(sc)), sc]
    heading = class_to_angle(hc.to(hr.dtype), hr, n_heading_bins)
    size = mean_sizes[sc] + sr
    return out["center"], heading, size
