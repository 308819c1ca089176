"""Training and inference data: COCO boxes by image, images at the model's size, augmentation.

Images are resized here (OpenCV, area interpolation) to the size the model's own transform would pick
(shorter side min_size, longer side at most max_size), so torchvision's resize becomes a no-op and a
1920x1080 JPEG is not pushed through bilinear interpolation on every epoch. Boxes follow the same scale.

Augmentation draws every random number from `np.random.default_rng([seed, epoch, index])`, so a sample's
augmentation depends only on (seed, epoch, index): an interrupted run that resumes at epoch e sees
exactly the images an uninterrupted run would have seen.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from core.errors import InputError
from core.vocabulary import Vocabulary

from .surveyview import SurveyLike

@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation for underwater survey images. Probabilities in [0, 1], magnitudes as +- fractions."""

    hflip: float = 0.5
    vflip: float = 0.5  # survey images are taken looking down: up/down carries no meaning
    scale_min: float = 0.75  # object scale factor range: < 1 pads (zoom out), > 1 crops (zoom in)
    scale_max: float = 1.33
    scale_prob: float = 0.5
    brightness: float = 0.25
    saturation: float = 0.3
    hue: float = 0.04  # fraction of the hue circle
    cast: float = 0.15  # blue-green cast: red absorbed, green/blue gained, by up to this fraction
    colour_prob: float = 0.8

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def none(cls) -> "AugmentConfig":
        return cls(hflip=0, vflip=0, scale_prob=0, colour_prob=0)


class LabelMap:
    """Vocabulary class ids <-> the model's contiguous labels 1..K (0 = background), in vocabulary order."""

    def __init__(self, vocabulary: Vocabulary):
        self.class_ids: tuple[int, ...] = tuple(int(i) for i in vocabulary.ids)
        self._label = {cid: k + 1 for k, cid in enumerate(self.class_ids)}
        self._class = np.array((0,) + self.class_ids, dtype=np.int64)

    def label(self, class_id: int) -> int:
        return self._label[int(class_id)]

    def classes(self, labels: np.ndarray) -> np.ndarray:
        """(N,) model labels -> (N,) vocabulary class ids."""
        return self._class[np.asarray(labels, dtype=np.int64)]


def collect_targets(survey: SurveyLike) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Every annotation grouped by image: {image_id: (boxes (N,4) xyxy f64 px, class_ids (N,))}.

    The boxes themselves were validated when the survey was loaded (`core.io.coco.read_coco`: unknown
    image ids and categories, malformed bboxes, non-positive sizes, boxes outside their image by more
    than 2 px, each an InputError naming annotations.json, `annotations[i]...` and the problem). Checked
    here is only what read_coco cannot know: that the survey has annotations at all, and that every
    category is in the survey's vocabulary. Boxes (within read_coco's tolerance) are clipped to the
    image; crowd annotations (`iscrowd` = 1) and annotations of images the survey left out (a full
    survey drops images without an aligned camera, with a warning) are skipped.
    """
    source = Path(survey.root) / "annotations.json"
    if survey.annotations is None:
        raise InputError(source, "file", "the survey has no 2D annotations to train or evaluate on")
    known = set(int(i) for i in survey.vocabulary.ids)
    grouped: dict[int, tuple[list, list]] = {int(i): ([], []) for i in survey.images}
    for i, ann in enumerate(survey.annotations.annotations):
        image_id, class_id = int(ann["image_id"]), int(ann["category_id"])
        if ann.get("iscrowd", 0) or image_id not in grouped:
            continue
        if class_id not in known:
            raise InputError(source, f"annotations[{i}].category_id",
                             f"category_id {class_id} is not in the vocabulary {sorted(known)}")
        x, y, w, h = (float(v) for v in ann["bbox"])
        info = survey.images[image_id]
        grouped[image_id][0].append((max(x, 0.0), max(y, 0.0), min(x + w, float(info.width)), min(y + h, float(info.height))))
        grouped[image_id][1].append(class_id)
    return {
        k: (np.asarray(b, dtype=np.float64).reshape(-1, 4), np.asarray(c, dtype=np.int64)) for k, (b, c) in grouped.items()
    }


def model_scale(width: int, height: int, min_size: int, max_size: int) -> float:
    """The factor torchvision's GeneralizedRCNNTransform would resize a width x height image by."""
    return min(min_size / min(width, height), max_size / max(width, height))


def read_image(info: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB, checked against the size the survey records for it."""
    if info.path is None:
        raise InputError(info.file_name, "file", "image file is missing from the survey's images/ folder")
    path = Path(info.path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "file", "missing or not a readable image")
    h, w = img.shape[:2]
    if (w, h) != (int(info.width), int(info.height)):
        raise InputError(path, "size", f"image is {w}x{h} but the annotations say {info.width}x{info.height}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resized_image(info: Any, min_size: int, max_size: int) -> tuple[np.ndarray, float]:
    """The image at the model's input size: ((h, w, 3) uint8 RGB, scale applied)."""
    img = read_image(info)
    s = model_scale(img.shape[1], img.shape[0], min_size, max_size)
    if abs(s - 1.0) > 1e-6:
        size = (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s)))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    return img, s


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)


class DetectionDataset(torch.utils.data.Dataset):
    """(image (3,H,W) f32 [0,1], target {"boxes": (N,4) f32 xyxy, "labels": (N,) i64}, image_id) per item."""

    def __init__(
        self,
        survey: SurveyLike,
        image_ids: list[int],
        targets: dict[int, tuple[np.ndarray, np.ndarray]],
        label_map: LabelMap,
        min_size: int,
        max_size: int,
        augment: AugmentConfig | None = None,
        seed: int = 0,
        cache_bytes: int = 2 << 30,
    ):
        self.survey = survey
        self.image_ids = list(image_ids)
        self.targets = targets
        self.label_map = label_map
        self.min_size, self.max_size = int(min_size), int(max_size)
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        for image_id in self.image_ids:
            info = survey.images[image_id]
            if info.path is None or not Path(info.path).is_file():
                raise InputError(info.path or info.file_name, "file", "image listed in the split is missing")
        # Keep decoded, resized images in memory when they fit: tiny and small surveys train much faster.
        est = sum(self._size_bytes(i) for i in self.image_ids)
        self._cache: dict[int, tuple[np.ndarray, float]] | None = {} if est <= cache_bytes else None

    def _size_bytes(self, image_id: int) -> int:
        info = self.survey.images[image_id]
        s = model_scale(info.width, info.height, self.min_size, self.max_size)
        return int(info.width * s * info.height * s * 3)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.image_ids)

    def _load(self, image_id: int) -> tuple[np.ndarray, float]:
        if self._cache is not None and image_id in self._cache:
            return self._cache[image_id]
        item = resized_image(self.survey.images[image_id], self.min_size, self.max_size)
        if self._cache is not None:
            self._cache[image_id] = item
        return item

    def __getitem__(self, key: int | tuple[int, int]) -> tuple[torch.Tensor, dict[str, torch.Tensor], int]:
        """key: an index (augmented for `self.epoch`) or (epoch, index): the form `EpochBatches` sends to
        DataLoader worker processes, whose copies of the dataset never see set_epoch."""
        epoch, index = (int(key[0]), int(key[1])) if isinstance(key, tuple) else (self.epoch, int(key))
        image_id = self.image_ids[index]
        img, s = self._load(image_id)
        boxes, class_ids = self.targets.get(image_id, (np.zeros((0, 4)), np.zeros((0,), np.int64)))
        boxes = boxes * s
        labels = np.array([self.label_map.label(c) for c in class_ids], dtype=np.int64)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, epoch, index])
            img, boxes, labels = augment_sample(img, boxes, labels, self.augment, rng)
        target = {
            "boxes": torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 4),
            "labels": torch.as_tensor(labels, dtype=torch.int64),
        }
        return to_tensor(img), target, image_id


def collate(batch: list) -> tuple[list[torch.Tensor], list[dict], list[int]]:
    images, targets, ids = zip(*batch)
    return list(images), list(targets), list(ids)


class EpochBatches(torch.utils.data.Sampler):
    """Batch sampler: the batches of one epoch as lists of (epoch, index) keys, images in the order
    np.random.default_rng([seed, epoch]).permutation(n). It runs in the main process (DataLoader sends
    the keys to its workers), so `set_epoch` reaches persistent workers and every sample is the same with
    or without them."""

    def __init__(self, n: int, batch_size: int, seed: int):
        self.n, self.batch_size, self.seed = int(n), int(batch_size), int(seed)
        self.epoch, self.n_batches = 0, -(-self.n // self.batch_size)

    def set_epoch(self, epoch: int, n_batches: int) -> None:
        self.epoch, self.n_batches = int(epoch), int(n_batches)

    def __len__(self) -> int:
        return self.n_batches

    def __iter__(self):
        order = np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
        for b in range(self.n_batches):
            yield [(self.epoch, int(i)) for i in order[b * self.batch_size:(b + 1) * self.batch_size]]


# ---------------------------------------------------------------------------------------------- augmentation


def augment_sample(
    img: np.ndarray, boxes: np.ndarray, labels: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flips, scale jitter and underwater colour jitter. img (H,W,3) u8, boxes (N,4) xyxy px, labels (N,)."""
    h, w = img.shape[:2]
    boxes = boxes.copy()
    if rng.random() < cfg.hflip:
        img = img[:, ::-1]
        boxes[:, [0, 2]] = w - boxes[:, [2, 0]]
    if rng.random() < cfg.vflip:
        img = img[::-1]
        boxes[:, [1, 3]] = h - boxes[:, [3, 1]]
    if rng.random() < cfg.scale_prob:
        img, boxes, labels = _scale_jitter(img, boxes, labels, cfg, rng)
    if rng.random() < cfg.colour_prob:
        img = _colour_jitter(img, cfg, rng)
    return np.ascontiguousarray(img), boxes, labels


def _scale_jitter(img, boxes, labels, cfg: AugmentConfig, rng: np.random.Generator):
    """Object scale x f at the same output size: f > 1 crops a window (zoom in), f < 1 pads (zoom out).

    The model resizes every input to min_size/max_size, so resizing the whole image would be undone;
    cropping or padding at the image's aspect ratio is what actually changes the size of the colonies.
    """
    h, w = img.shape[:2]
    f = float(np.exp(rng.uniform(np.log(cfg.scale_min), np.log(cfg.scale_max))))
    if f >= 1.0:
        cw, ch = max(1, round(w / f)), max(1, round(h / f))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        crop = img[y0 : y0 + ch, x0 : x0 + cw]
        out = cv2.resize(np.ascontiguousarray(crop), (w, h), interpolation=cv2.INTER_LINEAR)
        b = boxes - np.array([x0, y0, x0, y0], dtype=np.float64)
        area0 = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        b[:, [0, 2]] = b[:, [0, 2]].clip(0, cw)
        b[:, [1, 3]] = b[:, [1, 3]].clip(0, ch)
        area1 = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        # A colony cut to under a quarter of its box is no longer recognisable as a whole colony.
        keep = (area1 >= 0.25 * np.maximum(area0, 1e-9)) & (b[:, 2] - b[:, 0] >= 2 / f) & (b[:, 3] - b[:, 1] >= 2 / f)
        b = b[keep] * np.array([w / cw, h / ch, w / cw, h / ch])
        return out, b, labels[keep]
    cw, ch = round(w / f), round(h / f)
    x0, y0 = int(rng.integers(0, cw - w + 1)), int(rng.integers(0, ch - h + 1))
    fill = img.reshape(-1, 3).mean(axis=0).astype(np.uint8)
    canvas = np.empty((ch, cw, 3), dtype=np.uint8)
    canvas[:] = fill
    canvas[y0 : y0 + h, x0 : x0 + w] = img
    out = cv2.resize(canvas, (w, h), interpolation=cv2.INTER_AREA)
    b = (boxes + np.array([x0, y0, x0, y0], dtype=np.float64)) * np.array([w / cw, h / ch, w / cw, h / ch])
    return out, b, labels


def _colour_jitter(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Brightness, saturation, hue, and a water-column cast (red absorbed; green or blue raised)."""
    x = img.astype(np.float32) / 255.0
    x *= rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    grey = x @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    s = rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    x = grey[..., None] + s * (x - grey[..., None])
    if cfg.hue > 0:
        hsv = cv2.cvtColor(np.clip(x, 0, 1), cv2.COLOR_RGB2HSV)  # float32: H in degrees [0, 360)
        hsv[..., 0] = (hsv[..., 0] + 360.0 * rng.uniform(-cfg.hue, cfg.hue)) % 360.0
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if cfg.cast > 0:
        strength = rng.uniform(0, cfg.cast)
        towards_green = rng.uniform(0, 1)  # 0 = blue water, 1 = green (turbid, coastal) water
        gains = np.array(
            [1 - strength, 1 + strength * towards_green, 1 + strength * (1 - towards_green)], dtype=np.float32
        )
        x = x * gains
    return (np.clip(x, 0, 1) * 255.0 + 0.5).astype(np.uint8)
