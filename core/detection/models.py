"""Detector architectures: torchvision RetinaNet / Faster R-CNN on ResNet-50, ResNet-18 and MobileNetV3 FPNs.

Two layouts, told apart by `ModelSpec.norm`:
- "group" (default) / "batch": for training from scratch. Normalisation layers must train: GroupNorm
  (batch sizes of 2-8 on a CPU make BatchNorm statistics noisy, and GroupNorm behaves the same in train
  and eval mode, which matters when a model is scored on the images it just overfitted), or BatchNorm2d;
  RetinaNet's head carries GroupNorm too (as torchvision's v2); anchors add thin 1:4 / 4:1 boxes.
- "frozen": torchvision's own layout for pretrained weights (core/detection/pretrained.py), so that its
  COCO and ImageNet files fit tensor for tensor: FrozenBatchNorm2d in the backbone (the statistics of the
  pretraining data are kept, as torchvision fine-tunes them), RetinaNet v1's head without normalisation,
  and torchvision's anchor counts per location (sizes scaled with the input size as below).
Weights are never downloaded here: every module is built with weights=None, weights_backbone=None.

A `ModelSpec` is everything needed to rebuild the module; it is stored in checkpoints as a plain dict.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Callable

import torch
from torch import nn
from torchvision.models import mobilenet_v3_large, resnet18, resnet50
from torchvision.models.detection import FasterRCNN, RetinaNet
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import _mobilenet_extractor, _resnet_fpn_extractor
from torchvision.models.detection.retinanet import RetinaNetHead
from torchvision.ops.feature_pyramid_network import LastLevelP6P7
from torchvision.ops.misc import FrozenBatchNorm2d

ARCHS: tuple[str, ...] = (
    "retinanet_r50",
    "fasterrcnn_r50",
    "fasterrcnn_mobilenet_v3",
    "retinanet_r18",
    "fasterrcnn_r18",
)
LIGHT_ARCHS: tuple[str, ...] = ("fasterrcnn_mobilenet_v3", "retinanet_r18", "fasterrcnn_r18")

# Height/width ratios (torchvision's convention: aspect = h / w). 4.0 and 0.25 cover thin sea fans and
# sea rods seen upright or lying across the frame; 1.0 the massive corals.
DEFAULT_ASPECT_RATIOS: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)
# torchvision's, which its pretrained RPN and RetinaNet regression heads were trained with.
TORCHVISION_ASPECT_RATIOS: tuple[float, ...] = (0.5, 1.0, 2.0)
NORMS: tuple[str, ...] = ("group", "batch", "frozen")


@dataclass(frozen=True)
class AnchorConfig:
    """Anchor sizes (px in the resized image) per feature map, and aspect ratios (h/w) shared by all maps."""

    sizes: tuple[tuple[float, ...], ...]
    aspect_ratios: tuple[float, ...] = DEFAULT_ASPECT_RATIOS

    def to_dict(self) -> dict:
        return {"sizes": [list(s) for s in self.sizes], "aspect_ratios": list(self.aspect_ratios)}

    @classmethod
    def from_dict(cls, d: dict) -> "AnchorConfig":
        return cls(sizes=tuple(tuple(float(v) for v in s) for s in d["sizes"]),
                   aspect_ratios=tuple(float(v) for v in d["aspect_ratios"]))

    @property
    def per_location(self) -> int:
        return len(self.sizes[0]) * len(self.aspect_ratios)


def default_anchors(arch: str, max_size: int, norm: str = "group") -> AnchorConfig:
    """Anchors scaled with the input size: torchvision's 32..512 px at max_size 1333, never below half that.

    The largest anchors reach about the frame's long side, for plates (A. palmata) that fill or exceed
    the frame; the smallest (stride-8 level) a few cm of a fan's width at survey distance.
    norm "frozen" (pretrained layout): torchvision's anchor counts per location (RetinaNet 3 scales x 3
    ratios, Faster R-CNN FPN 1 x 3, MobileNetV3 5 x 3), so the pretrained RPN / box regression heads fit.
    """
    f = max(max_size / 1333.0, 0.5)
    base = [round(s * f, 1) for s in (32, 64, 128, 256, 512)]
    if norm == "frozen":
        if arch.startswith("retinanet"):
            sizes = tuple(tuple(round(b * 2 ** (k / 3), 1) for k in range(3)) for b in base)
        elif arch == "fasterrcnn_mobilenet_v3":
            sizes = (tuple(base),) * 3
        else:
            sizes = tuple((b,) for b in base)
        return AnchorConfig(sizes=sizes, aspect_ratios=TORCHVISION_ASPECT_RATIOS)
    if arch.startswith("retinanet"):
        # RetinaNet: three octave scales per level (the paper's 2^0, 2^1/3, 2^2/3).
        sizes = tuple(tuple(round(b * 2 ** (k / 3), 1) for k in range(3)) for b in base)
    elif arch == "fasterrcnn_mobilenet_v3":
        # Three maps (stride 16, 32, 64), each with every size, as torchvision's mobilenet model does,
        # plus one size above the top for frame-filling colonies.
        all_sizes = tuple(base) + (round(base[-1] * 1.6, 1),)
        sizes = (all_sizes,) * 3
    else:
        # Faster R-CNN FPN: five maps (stride 4..64), two scales each.
        sizes = tuple((b, round(b * 2**0.5, 1)) for b in base)
    return AnchorConfig(sizes=sizes)


@dataclass(frozen=True)
class ModelSpec:
    """What rebuilds a detector. `num_classes` counts the classes without background; labels are 1..K."""

    arch: str
    num_classes: int
    min_size: int = 800
    max_size: int = 1333
    anchors: AnchorConfig | None = None
    norm: str = "group"  # "group" | "batch" | "frozen" (torchvision's pretrained layout)
    extra: dict = field(default_factory=dict)  # per-arch knobs (e.g. box_batch_size_per_image, frozen_bn_eps)

    def resolved_anchors(self) -> AnchorConfig:
        return self.anchors or default_anchors(self.arch, self.max_size, self.norm)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["anchors"] = self.resolved_anchors().to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelSpec":
        return cls(
            arch=str(d["arch"]),
            num_classes=int(d["num_classes"]),
            min_size=int(d["min_size"]),
            max_size=int(d["max_size"]),
            anchors=AnchorConfig.from_dict(d["anchors"]) if d.get("anchors") else None,
            norm=str(d.get("norm", "group")),
            extra=dict(d.get("extra", {})),
        )


def _norm_factory(norm: str, groups: int, frozen_eps: float = 1e-5) -> Callable[[int], nn.Module]:
    if norm == "batch":
        return nn.BatchNorm2d
    if norm == "frozen":
        return partial(FrozenBatchNorm2d, eps=frozen_eps)
    if norm == "group":
        return partial(nn.GroupNorm, groups)
    raise ValueError(f"norm must be one of {', '.join(NORMS)}, not {norm!r}")


def _check_arch(arch: str) -> None:
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; choose one of {', '.join(ARCHS)}")


def build_model(spec: ModelSpec, trainable_backbone_layers: int | None = None) -> nn.Module:
    """A torchvision detector for `spec`, randomly initialised (weights=None, weights_backbone=None).

    trainable_backbone_layers: torchvision's meaning (ResNet 0..5, MobileNetV3 0..6, counted from the
    last stage; 0 freezes the whole trunk); None = all trainable. Frozen trunk parameters get
    requires_grad False, which changes nothing at inference.
    Input: list of (3, H, W) float tensors in [0, 1]; the model resizes to min_size/max_size itself.
    Output in eval mode: per image {"boxes": (N, 4) xyxy, "labels": (N,) in 1..K, "scores": (N,)}.
    """
    _check_arch(spec.arch)
    tv = spec.norm == "frozen"
    eps = float(spec.extra.get("frozen_bn_eps", 1e-5))
    anchors = spec.resolved_anchors()
    gen = AnchorGenerator(sizes=anchors.sizes, aspect_ratios=(anchors.aspect_ratios,) * len(anchors.sizes))
    n_labels = spec.num_classes + 1  # torchvision counts background as label 0 for both families
    common = dict(min_size=spec.min_size, max_size=spec.max_size)
    x = spec.extra
    if spec.arch in ("retinanet_r50", "retinanet_r18"):
        trunk = (resnet50 if spec.arch == "retinanet_r50" else resnet18)(
            weights=None, norm_layer=_norm_factory(spec.norm, 32, eps)
        )
        # P6/P7 from P5 (256 channels), as torchvision's v1 builds them: its COCO weights fit.
        backbone = _resnet_fpn_extractor(trunk, _layers(trainable_backbone_layers, 5), returned_layers=[2, 3, 4],
                                         extra_blocks=LastLevelP6P7(256, 256))
        if len(anchors.sizes) != 5:
            raise ValueError("RetinaNet has 5 feature maps: anchors.sizes needs 5 entries")
        # torchvision's v1 head (its COCO weights) has no normalisation; from scratch GroupNorm trains better.
        head = RetinaNetHead(backbone.out_channels, anchors.per_location, n_labels,
                             norm_layer=None if tv else partial(nn.GroupNorm, 32))
        model = RetinaNet(backbone, n_labels, anchor_generator=gen, head=head,
                          topk_candidates=int(x.get("topk_candidates", 1000)), **common)
    elif spec.arch in ("fasterrcnn_r50", "fasterrcnn_r18"):
        trunk = (resnet50 if spec.arch == "fasterrcnn_r50" else resnet18)(
            weights=None, norm_layer=_norm_factory(spec.norm, 32, eps)
        )
        backbone = _resnet_fpn_extractor(trunk, _layers(trainable_backbone_layers, 5))
        if len(anchors.sizes) != 5:
            raise ValueError("Faster R-CNN FPN has 5 feature maps: anchors.sizes needs 5 entries")
        model = FasterRCNN(backbone, n_labels, rpn_anchor_generator=gen, **_frcnn_knobs(x), **common)
    else:  # fasterrcnn_mobilenet_v3
        # MobileNetV3 channel counts (16, 24, 40, 72, ...) are all multiples of 8, not of 32.
        trunk = mobilenet_v3_large(weights=None, norm_layer=_norm_factory(spec.norm, 8, eps))
        backbone = _mobilenet_extractor(trunk, True, _layers(trainable_backbone_layers, 6))
        if len(anchors.sizes) != 3:
            raise ValueError("Faster R-CNN MobileNetV3-FPN has 3 feature maps: anchors.sizes needs 3 entries")
        knobs = _frcnn_knobs(x)
        if tv:
            knobs.setdefault("rpn_score_thresh", 0.05)  # as torchvision's COCO model was trained and run
        model = FasterRCNN(backbone, n_labels, rpn_anchor_generator=gen, **knobs, **common)
    return model


def _layers(trainable: int | None, all_layers: int) -> int:
    if trainable is None:
        return all_layers
    if not 0 <= int(trainable) <= all_layers:
        raise ValueError(f"trainable backbone layers must lie in 0..{all_layers}, not {trainable}")
    return int(trainable)


def backbone_layer_count(arch: str) -> int:
    """torchvision's count of trunk stages that `trainable_backbone_layers` ranges over."""
    _check_arch(arch)
    return 6 if arch == "fasterrcnn_mobilenet_v3" else 5


def _frcnn_knobs(x: dict) -> dict:
    keys = ("rpn_pre_nms_top_n_train", "rpn_post_nms_top_n_train", "rpn_pre_nms_top_n_test",
            "rpn_post_nms_top_n_test", "box_batch_size_per_image", "rpn_batch_size_per_image")
    out: dict = {k: int(x[k]) for k in keys if k in x}
    if "rpn_score_thresh" in x:
        out["rpn_score_thresh"] = float(x["rpn_score_thresh"])
    return out


def set_inference_params(model: nn.Module, score_thresh: float, nms_iou: float, max_detections: int) -> None:
    """Point the model's own post-processing at our thresholds (the lowest per-class one; the rest is ours)."""
    if isinstance(model, RetinaNet):
        model.score_thresh = score_thresh
        model.nms_thresh = nms_iou
        model.detections_per_img = max_detections
    elif isinstance(model, FasterRCNN):
        model.roi_heads.score_thresh = score_thresh
        model.roi_heads.nms_thresh = nms_iou
        model.roi_heads.detections_per_img = max_detections
    else:  # pragma: no cover
        raise TypeError(f"not a torchvision detector: {type(model).__name__}")


def no_frozen_norm(model: nn.Module) -> bool:
    """True when no FrozenBatchNorm2d is left (everything can train from scratch)."""
    return not any(isinstance(m, FrozenBatchNorm2d) for m in model.modules())
