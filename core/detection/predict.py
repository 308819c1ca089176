"""Inference over a survey's images, in batches, at the resolution the model was trained for.

Post-processing is torchvision's own (class-wise NMS at `nms_iou`, top `max_detections`), with its score
threshold lowered to the smallest per-class threshold; the per-class thresholds are applied after.
Boxes come back in the original image's pixels (xyxy, clipped to the frame).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import torch

from core.boxes import Detections2D
from core.errors import InputError
from core.io.coco import write_coco_results
from core.vocabulary import Vocabulary

from .checkpoint import Detector, check_vocabulary, load_detector
from .data import resized_image, to_tensor
from .models import set_inference_params
from .surveyview import SurveyLike, split_image_ids
from .train import Cancelled

ProgressFn = Callable[[float, str], None]
CancelFn = Callable[[], bool]


def class_thresholds(
    score_threshold: float | Mapping[int | str, float], vocabulary: Vocabulary, default: float = 0.05
) -> dict[int, float]:
    """{class_id: threshold} from one number or a mapping by class id or name (others get `default`)."""
    if isinstance(score_threshold, (int, float)):
        return {int(c): float(score_threshold) for c in vocabulary.ids}
    out = {int(c): float(default) for c in vocabulary.ids}
    for key, value in score_threshold.items():
        try:
            cid = int(key) if not isinstance(key, str) or key.isdigit() else vocabulary.id(key)
        except KeyError:
            raise InputError("arguments", "score_threshold", f"unknown class {key!r}") from None
        if cid not in out:
            raise InputError("arguments", "score_threshold", f"unknown class id {cid}")
        out[cid] = float(value)
    return out


def predict_images(
    detector: Detector,
    images: list[tuple[int, object]],
    batch_size: int = 2,
    score_threshold: float | Mapping[int | str, float] = 0.05,
    nms_iou: float = 0.5,
    max_detections: int = 100,
    progress: ProgressFn | None = None,
    should_cancel: CancelFn | None = None,
) -> Detections2D:
    """Detect on `images`: [(image_id, ImageInfo-like with path/width/height)] -> Detections2D (xyxy px)."""
    thr = class_thresholds(score_threshold, detector.vocabulary)
    set_inference_params(detector.model, min(thr.values()), nms_iou, max_detections)
    detector.model.eval()
    thr_by_label = np.array([np.inf] + [thr[c] for c in detector.label_map.class_ids], dtype=np.float64)
    dev = detector.device
    spec = detector.spec
    parts: list[tuple[np.ndarray, ...]] = []
    n = len(images)
    for start in range(0, n, batch_size):
        if should_cancel is not None and should_cancel():
            raise Cancelled(f"prediction cancelled after {start} of {n} images")
        chunk = images[start:start + batch_size]
        loaded = [resized_image(info, spec.min_size, spec.max_size) for _, info in chunk]
        batch = [to_tensor(img).to(dev) for img, _ in loaded]
        with torch.inference_mode():
            outputs = detector.model(batch)
        for (image_id, info), (_, s), o in zip(chunk, loaded, outputs):
            boxes = o["boxes"].detach().cpu().double().numpy() / s
            labels = o["labels"].detach().cpu().numpy()
            scores = o["scores"].detach().cpu().double().numpy()
            keep = scores >= thr_by_label[labels]
            boxes, labels, scores = boxes[keep], labels[keep], scores[keep]
            boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, info.width)
            boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, info.height)
            parts.append((np.full(len(scores), image_id, np.int64), detector.label_map.classes(labels), boxes, scores))
        if progress is not None:
            done = min(start + batch_size, n)
            progress(done / n, f"detected on {done}/{n} images")
    if not parts:
        return Detections2D.empty()
    return Detections2D(*(np.concatenate([p[i] for p in parts]) for i in range(4)))


def predict_survey(
    survey: SurveyLike,
    checkpoint: str | Path | Detector,
    split: str = "test",
    batch_size: int = 2,
    score_threshold: float | Mapping[int | str, float] = 0.05,
    nms_iou: float = 0.5,
    max_detections: int = 100,
    device: str | torch.device | None = None,
    progress: ProgressFn | None = None,
    should_cancel: CancelFn | None = None,
) -> Detections2D:
    """Detect on a split ("train", "test", "all") of the survey with a checkpoint file or loaded Detector.

    The checkpoint's vocabulary must equal the survey's (InputError otherwise).
    """
    if isinstance(checkpoint, Detector):
        detector = checkpoint
        check_vocabulary(detector.vocabulary, survey.vocabulary, detector.path or "checkpoint")
    else:
        detector = load_detector(checkpoint, device=device, vocabulary=survey.vocabulary)
    ids = split_image_ids(survey, split)
    return predict_images(detector, [(i, survey.images[i]) for i in ids], batch_size=batch_size,
                          score_threshold=score_threshold, nms_iou=nms_iou, max_detections=max_detections,
                          progress=progress, should_cancel=should_cancel)


def write_detections(path: str | Path, dets: Detections2D) -> None:
    """COCO results JSON: [{"image_id", "category_id", "bbox": [x, y, w, h], "score"}] (core.io.coco's writer)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_coco_results(path, dets)
