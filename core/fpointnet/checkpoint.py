"""Checkpoints: weights plus everything prediction needs to rebuild frustums the same way.

A checkpoint is a plain dict saved with torch.save and loadable with weights_only=True (tensors, lists,
numbers and strings only): format, model config, state dict, class vocabulary (ids, names), mean sizes,
frame definition, feature options, the training images' file names, epoch, optimizer and scheduler state, RNG states, train config,
loss history.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from core.errors import InputError
from core.fpointnet.frustum import FRAME_DEFINITION
from core.fpointnet.model import FrustumPointNetV1, ModelConfig
from core.io.torchfile import read_torch_file

FORMAT = "reeflift-fpointnet-v1"


@dataclass
class CheckpointMeta:
    """What a checkpoint says besides the weights."""

    config: ModelConfig
    class_ids: list[int]
    class_names: list[str]
    mean_sizes: np.ndarray  # (NS, 3)
    frame: dict = field(default_factory=lambda: dict(FRAME_DEFINITION))
    label_channel: bool = False
    epoch: int = 0
    samples_seen: int = 0
    train_config: dict = field(default_factory=dict)
    history: list[dict] = field(default_factory=list)
    # file names of the images the network was trained on (None: a checkpoint from before they were recorded)
    train_images: list[str] | None = None


def save_checkpoint(path: str | Path, model: FrustumPointNetV1, meta: CheckpointMeta,
                    optimizer: torch.optim.Optimizer | None = None, scheduler=None,
                    rng_state: dict | None = None) -> None:
    """Write atomically (a temporary file renamed), so a cancelled run never leaves half a checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "format": FORMAT,
        "config": meta.config.to_dict(),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "class_ids": [int(c) for c in meta.class_ids],
        "class_names": [str(n) for n in meta.class_names],
        "mean_sizes": np.asarray(meta.mean_sizes, dtype=np.float64).tolist(),
        "frame": dict(meta.frame),
        "label_channel": bool(meta.label_channel),
        "epoch": int(meta.epoch),
        "samples_seen": int(meta.samples_seen),
        "train_config": dict(meta.train_config),
        "history": list(meta.history),
        "train_images": None if meta.train_images is None else sorted(str(n) for n in meta.train_images),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "rng": rng_state or {},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def read_checkpoint(path: str | Path) -> dict:
    """The raw checkpoint dict (on CPU)."""
    state = read_torch_file(path, "Frustum PointNet checkpoint")
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise InputError(path, "format", f"not a Frustum PointNet checkpoint (expected format {FORMAT!r})")
    return state


def meta_from_state(state: dict) -> CheckpointMeta:
    return CheckpointMeta(
        config=ModelConfig(**state["config"]), class_ids=list(state["class_ids"]),
        class_names=list(state["class_names"]), mean_sizes=np.asarray(state["mean_sizes"], dtype=np.float64),
        frame=dict(state["frame"]), label_channel=bool(state["label_channel"]), epoch=int(state["epoch"]),
        samples_seen=int(state.get("samples_seen", 0)), train_config=dict(state.get("train_config", {})),
        history=list(state.get("history", [])),
        train_images=None if state.get("train_images") is None else list(state["train_images"]))


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu"
                    ) -> tuple[FrustumPointNetV1, CheckpointMeta, dict]:
    """-> (model in eval mode on `device`, meta, raw state dict for optimizer/scheduler/RNG resume)."""
    state = read_checkpoint(path)
    meta = meta_from_state(state)
    if meta.frame.get("name") != FRAME_DEFINITION["name"]:
        raise InputError(path, "frame", f"frustum frame {meta.frame.get('name')!r} is not supported by this "
                                        f"version ({FRAME_DEFINITION['name']!r})")
    model = FrustumPointNetV1(meta.config, meta.mean_sizes)
    model.load_state_dict(state["model"])
    model.to(device).eval()
    return model, meta, state
