"""Which torch device a run uses: one rule for the detectors and Frustum PointNet."""
from __future__ import annotations

import torch

from core.errors import InputError


def resolve_device(device: str | torch.device | None) -> torch.device:
    """None / "auto": CUDA when present, else the CPU. "cpu" / "cuda" / "cuda:N" as asked; "cuda" without a
    CUDA device is an InputError, not a crash in the first forward pass."""
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InputError("arguments", "device", f"auto, cpu or cuda, not {device!r}") from exc
    if dev.type not in ("cpu", "cuda"):
        raise InputError("arguments", "device", f"auto, cpu or cuda, not {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError("arguments", "device", "cuda was asked for but torch sees no CUDA device")
    return dev
