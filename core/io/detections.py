"""The one reader of detection files (COCO results), for `reeflift run`/`evaluate`, API uploads and the worker.

A file is a JSON list of entries `{"file_name" | "image_name" | "image_id", "category_id", "bbox": [x, y, w, h],
"score"?}` (or an object with that list under "annotations"). An entry names its image

- by `file_name` or `image_name`: the image's file name, base name or stem (camera label);
- by `image_id`: an id of the survey's annotations.json when it has one; without annotations, the id of
  the documented rule: the survey's image files sorted by file name get ids 1..N (docs/interfaces.md).
  A string `image_id` that is not a number is taken as a name.

A name wins over an id when an entry has both. A missing score counts as 1.0. Refused, each as
`InputError(file, "detections[i].field", problem)`: unknown image, category id not in the survey's classes,
bbox not four finite numbers or with zero/negative size, box outside its image by more than
max(2 px, 2 % of the side) (boxes within that are clipped), score NaN or outside [0, 1].
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Collection, Iterable

import numpy as np

from core.names import image_name_keys
from core.boxes import Detections2D
from core.errors import InputError

# Boxes from other tools may overshoot the frame by rounding or padding; beyond this they are wrong.
TOLERANCE_FRAC = 0.02
TOLERANCE_PX = 2.0


@dataclass(frozen=True)
class ImageRef:
    """One image a detection may name; width/height None when unknown (then boxes are not bounds-checked)."""

    id: int
    file_name: str
    width: float | None = None
    height: float | None = None


class ImageTable:
    """The images of a survey, by id and by name (full name, base name, stem); `id_rule` says where the ids
    come from, for error messages."""

    def __init__(self, images: Iterable[ImageRef], id_rule: str):
        self.by_id: dict[int, ImageRef] = {}
        self._by_key: dict[str, ImageRef] = {}
        self.id_rule = id_rule
        for im in images:
            self.by_id[int(im.id)] = im
        for im in self.by_id.values():  # exact names first, so a base name never shadows a full one
            self._by_key.setdefault(image_name_keys(im.file_name)[0], im)
        for im in self.by_id.values():
            for key in image_name_keys(im.file_name)[1:]:
                self._by_key.setdefault(key, im)

    def __len__(self) -> int:
        return len(self.by_id)

    def find(self, name: str) -> ImageRef | None:
        for key in image_name_keys(str(name)):
            if key in self._by_key:
                return self._by_key[key]
        return None

    @classmethod
    def by_name_rule(cls, names: Iterable[str], sizes: dict[str, tuple[float, float]] | None = None) -> "ImageTable":
        """The documented rule for surveys without annotations: images sorted by file name, ids 1..N.
        sizes: image name -> (width, height) where known."""
        sizes = sizes or {}
        ordered = sorted(set(names))
        return cls((ImageRef(i + 1, n, *sizes.get(n, (None, None))) for i, n in enumerate(ordered)),
                   "images sorted by file name, ids 1..N (no annotations.json)")

    @classmethod
    def from_coco_images(cls, images: list[dict], sizes: dict[str, tuple[float, float]] | None = None) -> "ImageTable":
        """Ids of a COCO instances file's `images` (sizes from it, else from `sizes` by file name)."""
        sizes = sizes or {}
        refs = []
        for im in images:
            name = str(im["file_name"])
            w, h = im.get("width"), im.get("height")
            if w is None or h is None:
                w, h = sizes.get(name, sizes.get(image_name_keys(name)[1], (None, None)))
            refs.append(ImageRef(int(im["id"]), name, w, h))
        return cls(refs, "the ids of annotations.json")

    @classmethod
    def from_survey(cls, survey) -> "ImageTable":
        """A core.survey.Survey's images: every image id (also images without an aligned camera, in
        `survey.image_names`), with the sizes of those in `survey.images`."""
        names = dict(getattr(survey, "image_names", None) or {})
        for iid, info in survey.images.items():
            names.setdefault(int(iid), str(info.file_name))
        refs = []
        for iid, name in names.items():
            info = survey.images.get(iid)
            refs.append(ImageRef(int(iid), name, *((info.width, info.height) if info is not None else (None, None))))
        rule = "the ids of annotations.json" if getattr(survey, "annotations", None) is not None \
            else "images sorted by file name, ids 1..N (no annotations.json)"
        return cls(refs, rule)


def load_detection_entries(path: str | Path) -> list:
    """The raw entries of a detection file (a JSON list, or an object with the list under "annotations")."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise InputError(path, "file", f"cannot read: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise InputError(path, "file", f"not a text (JSON) file: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise InputError(path, f"line {exc.lineno}", f"invalid JSON: {exc.msg}") from exc
    if isinstance(data, dict) and isinstance(data.get("annotations"), list):
        data = data["annotations"]
    if not isinstance(data, list):
        raise InputError(path, "top level", "a COCO results file is a JSON list of detections")
    return data


def read_detections(path: str | Path, images: ImageTable, class_ids: Collection[int] | None) -> Detections2D:
    """Read and check a detection file -> Detections2D (xyxy pixels, image ids of `images`).

    class_ids: the survey's classes (its vocabulary ids); None accepts any integer category."""
    return check_detections(load_detection_entries(path), images, class_ids, Path(path))


def check_detections(entries: list, images: ImageTable, class_ids: Collection[int] | None,
                     source: str | Path) -> Detections2D:
    """Check parsed entries (see the module docstring) -> Detections2D; InputError(source, ...) on the first
    bad entry. The worker passes a stored detection set's rows here as entries with `image_name`."""
    known = None if class_ids is None else {int(c) for c in class_ids}
    n = len(entries)
    image_ids = np.zeros(n, np.int64)
    cls = np.zeros(n, np.int64)
    boxes = np.zeros((n, 4), np.float64)
    scores = np.ones(n, np.float64)
    for i, d in enumerate(entries):
        where = f"detections[{i}]"
        if not isinstance(d, dict):
            raise InputError(source, where, "not a JSON object")
        im = _resolve_image(source, where, d, images)
        cls[i] = _category(source, where, d, known)
        boxes[i] = _box(source, where, d.get("bbox"), im)
        if "score" in d:
            scores[i] = _score(source, where, d["score"])
        image_ids[i] = im.id
    return Detections2D(image_ids, cls, boxes, scores)


def _resolve_image(source, where: str, d: dict, images: ImageTable) -> ImageRef:
    for key in ("file_name", "image_name"):
        if key in d:
            name = d[key]
            if not isinstance(name, str) or not name:
                raise InputError(source, f"{where}.{key}", f"not an image file name: {name!r}")
            im = images.find(name)
            if im is None:
                raise InputError(source, f"{where}.{key}", f"{name!r} names no image of the survey "
                                 f"({len(images)} images{_examples(images)})")
            return im
    if "image_id" not in d:
        raise InputError(source, where, "missing 'image_id' (or 'file_name' / 'image_name')")
    raw = d["image_id"]
    if isinstance(raw, str) and not raw.strip().lstrip("-").isdigit():
        im = images.find(raw)
        if im is None:
            raise InputError(source, f"{where}.image_id", f"{raw!r} names no image of the survey")
        return im
    if isinstance(raw, bool) or (isinstance(raw, float) and not raw.is_integer()):
        raise InputError(source, f"{where}.image_id", f"not an image id: {raw!r}")
    try:
        image_id = int(raw)
    except (TypeError, ValueError):
        raise InputError(source, f"{where}.image_id", f"not an image id: {raw!r}") from None
    im = images.by_id.get(image_id)
    if im is None:
        ids = sorted(images.by_id)
        span = f"ids {ids[0]}..{ids[-1]}" if ids else "no images"
        raise InputError(source, f"{where}.image_id", f"unknown image id {image_id} ({len(ids)} images, {span}; "
                         f"ids are {images.id_rule})")
    return im


def _examples(images: ImageTable) -> str:
    names = [im.file_name for im in list(images.by_id.values())[:3]]
    return f", e.g. {', '.join(names)}" if names else ""


def _category(source, where: str, d: dict, known: set[int] | None) -> int:
    if "category_id" not in d:
        raise InputError(source, where, "missing 'category_id'")
    raw = d["category_id"]
    if isinstance(raw, bool) or (isinstance(raw, float) and not raw.is_integer()):
        raise InputError(source, f"{where}.category_id", f"not an integer: {raw!r}")
    try:
        cid = int(raw)
    except (TypeError, ValueError):
        raise InputError(source, f"{where}.category_id", f"not an integer: {raw!r}") from None
    if known is not None and cid not in known:
        raise InputError(source, f"{where}.category_id",
                         f"category {cid} is not in the survey's vocabulary (ids {sorted(known)})")
    return cid


def _box(source, where: str, bbox, im: ImageRef) -> tuple[float, float, float, float]:
    if not isinstance(bbox, (list, tuple)) or len(bbox) != 4:
        raise InputError(source, f"{where}.bbox", f"must be [x, y, width, height], got {bbox!r}")
    try:
        x, y, w, h = (float(v) for v in bbox)
    except (TypeError, ValueError):
        raise InputError(source, f"{where}.bbox", f"non-numeric value in {bbox!r}") from None
    if not all(math.isfinite(v) for v in (x, y, w, h)):
        raise InputError(source, f"{where}.bbox", f"non-finite value in {bbox!r}")
    if w <= 0 or h <= 0:
        raise InputError(source, f"{where}.bbox", f"negative or zero size: width {w}, height {h}")
    if im.width is None or im.height is None:
        return x, y, x + w, y + h
    W, H = float(im.width), float(im.height)
    tx, ty = max(TOLERANCE_PX, TOLERANCE_FRAC * W), max(TOLERANCE_PX, TOLERANCE_FRAC * H)
    if x < -tx or y < -ty or x + w > W + tx or y + h > H + ty:
        raise InputError(source, f"{where}.bbox", f"box {list(bbox)} lies outside image {im.file_name} "
                         f"({W:g}x{H:g}) by more than {tx:.0f}x{ty:.0f} px")
    return max(x, 0.0), max(y, 0.0), min(x + w, W), min(y + h, H)


def _score(source, where: str, raw) -> float:
    if isinstance(raw, bool):
        raise InputError(source, f"{where}.score", f"not a number: {raw!r}")
    try:
        s = float(raw)
    except (TypeError, ValueError):
        raise InputError(source, f"{where}.score", f"not a number: {raw!r}") from None
    if not math.isfinite(s):
        raise InputError(source, f"{where}.score", f"non-finite score {raw!r}")
    if not 0.0 <= s <= 1.0:
        raise InputError(source, f"{where}.score", f"score {s:g} outside [0, 1]")
    return s


def require_liftable(dets: Detections2D, survey, source: str | Path) -> int:
    """Number of detections on images with an aligned camera; InputError when that is none (a job or
    `reeflift run` that would 'succeed' with 0 colonies because its inputs left nothing to lift)."""
    if len(dets) == 0:
        raise InputError(source, "detections", "the detection set is empty: nothing to lift")
    n = int(np.isin(dets.image_ids, np.fromiter(survey.images, dtype=np.int64, count=len(survey.images))).sum())
    if n == 0:
        raise InputError(source, "detections", f"none of the {len(dets)} detections is on an image with an aligned "
                         "camera: nothing to lift")
    return n


def check_stored_detections(image_names, class_ids, boxes_xyxy, scores, survey, source: str) -> Detections2D:
    """A stored detection set (the API's `detections` rows: image name, class id, xyxy box, score) checked
    against a loaded survey like a file: InputError(source, "detections[i].field", ...) for an image or class
    the survey lacks, a box outside its image, a bad score; then require_liftable. For the worker.

    image_names : (N,) str; class_ids : (N,) int; boxes_xyxy : (N, 4) float pixels; scores : (N,) float."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    entries = [{"image_name": str(n), "category_id": int(c), "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]],
                "score": float(s)} for n, c, b, s in zip(image_names, class_ids, boxes.tolist(), scores)]
    dets = check_detections(entries, ImageTable.from_survey(survey), survey.vocabulary.ids, source)
    require_liftable(dets, survey, source)
    return dets
