"""Pretrained weights: torchvision's COCO / ImageNet files from the torch hub cache, or a file of the user's.

Nothing here downloads. torchvision's own loaders (`weights.get_state_dict`, `load_state_dict_from_url`)
fetch a missing file from the internet; reeflift reads the file from where torchvision would have put it,
`torch.hub.get_dir()/checkpoints/<the file name of the Weights enum's url>` (TORCH_HOME moves it), with
`torch.load(weights_only=True)`, and a missing file is an InputError naming it and the folder.

Sources (`weights`):
    coco      torchvision's COCO detection weights for the architecture (retinanet_r50, fasterrcnn_r50,
              fasterrcnn_mobilenet_v3); the class head is re-initialised for the survey's vocabulary.
    imagenet  the trunk's ImageNet weights only (ResNet-50/18, MobileNetV3-Large); FPN and heads fresh.
    none      from scratch (GroupNorm layout, models.py).
    PATH      a torchvision state dict, a dict holding one under "model"/"state_dict", or a reeflift
              detector checkpoint; tensors that do not fit (another class count) keep their fresh
              initialisation and are listed.
    auto      coco when its file is in the cache, else none (`resolve_auto`).
"""
from __future__ import annotations

import hashlib
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import torch
from torch import nn

from core.errors import InputError

from .models import ARCHS
from core.io.torchfile import read_torch_file

SOURCES: tuple[str, ...] = ("coco", "imagenet", "none")

# The class-specific predictor of each family: re-initialised whenever the vocabulary changes.
CLASS_HEAD_PREFIXES: dict[str, tuple[str, ...]] = {
    "retinanet": ("head.classification_head.cls_logits.",),
    "fasterrcnn": ("roi_heads.box_predictor.",),
}


def _coco_enum(arch: str):
    from torchvision.models.detection import (
        FasterRCNN_MobileNet_V3_Large_FPN_Weights, FasterRCNN_ResNet50_FPN_Weights, RetinaNet_ResNet50_FPN_Weights,
    )

    return {
        "retinanet_r50": RetinaNet_ResNet50_FPN_Weights.COCO_V1,
        "fasterrcnn_r50": FasterRCNN_ResNet50_FPN_Weights.COCO_V1,
        "fasterrcnn_mobilenet_v3": FasterRCNN_MobileNet_V3_Large_FPN_Weights.COCO_V1,
    }.get(arch)


def _imagenet_enum(arch: str):
    # The backbone weights torchvision's detection builders default to (IMAGENET1K_V1 for each).
    from torchvision.models import MobileNet_V3_Large_Weights, ResNet18_Weights, ResNet50_Weights

    if arch.endswith("_r50"):
        return ResNet50_Weights.IMAGENET1K_V1
    if arch.endswith("_r18"):
        return ResNet18_Weights.IMAGENET1K_V1
    return MobileNet_V3_Large_Weights.IMAGENET1K_V1


def hub_checkpoints_dir() -> Path:
    """Where torchvision keeps downloaded weights: torch.hub.get_dir()/checkpoints."""
    return Path(torch.hub.get_dir()) / "checkpoints"


def torchvision_file(source: str, arch: str) -> Path | None:
    """The cache path torchvision would download `source` ("coco" | "imagenet") for `arch` to; None when
    torchvision publishes no such weights (COCO for the ResNet-18 variants)."""
    if arch not in ARCHS:
        raise InputError("arguments", "arch", f"unknown architecture {arch!r}; choose one of {', '.join(ARCHS)}")
    enum = _coco_enum(arch) if source == "coco" else _imagenet_enum(arch)
    if enum is None:
        return None
    return hub_checkpoints_dir() / os.path.basename(urlparse(enum.url).path)


def resolve_auto(arch: str) -> tuple[str, str]:
    """("coco" | "none", one line for the user saying which and why)."""
    path = torchvision_file("coco", arch)
    if path is None:
        return "none", f"weights: none (torchvision has no COCO weights for {arch}); training from scratch"
    if path.is_file():
        return "coco", f"weights: coco ({path})"
    return "none", (f"weights: none (no COCO weights for {arch} at {path}; put torchvision's "
                    f"{path.name} in {path.parent} to fine-tune them); training from scratch")


@dataclass
class WeightsReport:
    """Where a model's starting weights came from, stored in the checkpoint's train.weights."""

    source: str  # coco | imagenet | none | path
    file: str | None = None
    sha256: str | None = None
    loaded: int = 0  # model tensors taken from the file
    reinitialised: list[str] = field(default_factory=list)  # model tensors left at their fresh initialisation
    unused: int = 0  # file tensors that went into no model tensor
    note: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> "WeightsReport":
        if not d:
            return cls(source="none")
        return cls(**{k: d[k] for k in asdict(cls(source="none")) if k in d})

    def summary(self) -> str:
        """One line: source, file and what did not come from it."""
        if self.source == "none":
            return "weights: none (trained from scratch)"
        text = f"weights: {self.source} ({self.file}): {self.loaded} tensors loaded"
        if self.reinitialised:
            shown = ", ".join(self.reinitialised[:6]) + (", ..." if len(self.reinitialised) > 6 else "")
            text += f", {len(self.reinitialised)} re-initialised ({shown})"
        if self.note:
            text += f"; {self.note}"
        return text


def missing_file_error(path: Path, source: str, arch: str) -> InputError:
    return InputError(path, "file", f"{source} weights for {arch} are not in the torch hub cache: put "
                      f"torchvision's {path.name} in {path.parent} (nothing is downloaded), or pass "
                      "--weights none | PATH")


def read_weights_file(path: str | Path) -> dict:
    """The file's top-level object (tensors on the CPU), read with weights_only; InputError when unreadable."""
    obj = read_torch_file(path, "weights file")
    if not isinstance(obj, dict):
        raise InputError(path, "file", f"holds a {type(obj).__name__}, not a state dict")
    return obj


def state_dict_of(obj: dict, path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a torchvision state dict, or of one held under "model" / "state_dict"."""
    for key in ("model", "state_dict"):
        if isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    tensors = {str(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        raise InputError(path, "file", "holds no tensors: not a state dict or checkpoint")
    return tensors


_RETINA_V1 = re.compile(r"^(head\.(?:classification|regression)_head\.conv\.)(\d+)\.(weight|bias)$")


def upgrade_legacy_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """torchvision's pre-0.13 key names -> today's, as its modules' _load_from_state_dict would rename them.

    The published COCO files predate the renaming: RetinaNet's head convs `conv.{2i}` -> `conv.{i}.0`,
    the RPN head's `rpn.head.conv` -> `rpn.head.conv.0.0`. Keys already in today's form pass unchanged.
    """
    out: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        m = _RETINA_V1.match(k)
        if m and int(m.group(2)) % 2 == 0:
            k = f"{m.group(1)}{int(m.group(2)) // 2}.0.{m.group(3)}"
        elif k in ("rpn.head.conv.weight", "rpn.head.conv.bias"):
            k = "rpn.head.conv.0.0." + k.rsplit(".", 1)[1]
        out[k] = v
    return out


def imagenet_to_detector_keys(state: dict[str, torch.Tensor], arch: str) -> dict[str, torch.Tensor]:
    """A classification network's state dict -> the detector's trunk keys (`backbone.body.`), classifier dropped."""
    out = {}
    for k, v in state.items():
        if arch == "fasterrcnn_mobilenet_v3":
            if k.startswith("features."):
                out["backbone.body." + k[len("features."):]] = v
        elif not k.startswith("fc."):
            out["backbone.body." + k] = v
    return out


def class_head_prefixes(arch: str) -> tuple[str, ...]:
    return CLASS_HEAD_PREFIXES["retinanet" if arch.startswith("retinanet") else "fasterrcnn"]


def fit_state_dict(
    model: nn.Module, state: dict[str, torch.Tensor], reset_prefixes: tuple[str, ...] = (),
    scope: str = "",
) -> tuple[int, list[str], int]:
    """Copy every tensor of `state` whose key and shape match the model's into the model.

    Tensors under `reset_prefixes` are never copied (a class head of another vocabulary). `scope`: only
    model keys under this prefix count as expected (ImageNet: the trunk); the others are fresh by design.
    Returns (tensors loaded, model keys in scope left at their initialisation, file tensors not used).
    `num_batches_tracked` counters are not weights and are ignored on both sides.
    """
    target = model.state_dict()
    merged = dict(target)
    loaded, used = 0, set()
    for k, v in state.items():
        if k.endswith("num_batches_tracked") or k.startswith(reset_prefixes):
            continue
        if k in target and tuple(target[k].shape) == tuple(v.shape):
            merged[k] = v.to(dtype=target[k].dtype)
            loaded += 1
            used.add(k)
    model.load_state_dict(merged)
    fresh = [k for k in target if k.startswith(scope) and k not in used and not k.endswith("num_batches_tracked")]
    unused = sum(1 for k in state if k not in used and not k.endswith("num_batches_tracked"))
    return loaded, fresh, unused


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _published_hash_note(path: Path, sha: str) -> str | None:
    # torchvision names its files <name>-<first 8 hex digits of the file's sha256>.pth.
    m = re.search(r"-([0-9a-f]{8,})\.pth$", path.name)
    if m and not sha.startswith(m.group(1)):
        return f"the file's sha256 does not start with {m.group(1)}: it is not torchvision's published file"
    return None


def load_pretrained(model: nn.Module, arch: str, source: str, path: Path | None = None,
                    reset_class_head: bool = True) -> WeightsReport:
    """Load `source` weights into `model` (built with norm "frozen" for coco/imagenet/torchvision files).

    coco / imagenet read torchvision's file from the hub cache (InputError naming it and the folder when
    absent) and must fit entirely, the class head excepted (coco); PATH keeps what fits and lists the
    rest, and fails only when nothing fits. reset_class_head: PATH from a reeflift checkpoint of the
    survey's own vocabulary passes False.
    """
    if source in ("coco", "imagenet"):
        path = torchvision_file(source, arch)
        if path is None:
            raise InputError("arguments", "weights", f"torchvision publishes no {source} weights for {arch}; "
                             "use imagenet, none or a file")
        if not path.is_file():
            raise missing_file_error(path, source, arch)
    assert path is not None
    path = Path(path)
    state = state_dict_of(read_weights_file(path), path)
    if source == "imagenet":
        state, scope, reset = imagenet_to_detector_keys(state, arch), "backbone.body.", ()
    else:
        state, scope = upgrade_legacy_keys(state), ""
        reset = class_head_prefixes(arch) if (source == "coco" or reset_class_head) else ()
    loaded, fresh, unused = fit_state_dict(model, state, reset, scope)
    report = WeightsReport(source="path" if source not in SOURCES else source, file=str(path.resolve()),
                           loaded=loaded, reinitialised=fresh, unused=unused)
    if loaded == 0:
        raise InputError(path, "file", f"no tensor of the file fits {arch} (another architecture?)")
    if source in ("coco", "imagenet"):
        misfit = [k for k in fresh if not k.startswith(reset)]
        if misfit:
            raise InputError(path, "file", f"{len(misfit)} tensors of {arch} do not fit this file (e.g. "
                             f"{', '.join(misfit[:3])}): not torchvision's {source} file for this architecture")
    report.sha256 = file_sha256(path)
    report.note = _published_hash_note(path, report.sha256)
    return report


def frozen_bn_eps(source: str, arch: str, path: Path | None = None) -> float | None:
    """FrozenBatchNorm2d's eps for these weights: 0.0 for torchvision's COCO_V1 ResNet-50 files (trained
    that way; torchvision's builders call overwrite_eps(model, 0.0) on them), else None (the default)."""
    if arch not in ("retinanet_r50", "fasterrcnn_r50"):
        return None
    coco = torchvision_file("coco", arch)
    if source == "coco" or (path is not None and coco is not None and Path(path).name == coco.name):
        return 0.0
    return None
