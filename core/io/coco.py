"""COCO instances files (annotations) and COCO results files (detections)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.boxes import Detections2D, xywh_to_xyxy, xyxy_to_xywh
from core.errors import InputError
from core.io.detections import ImageRef, ImageTable, load_detection_entries, check_detections
from core.names import image_name_keys


@dataclass
class CocoDataset:
    """images: [{id, file_name, width, height}], categories: [{id, name}], annotations: [{id, image_id,
    category_id, bbox [x, y, w, h], area, iscrowd, colony_id?}]."""

    images: list[dict]
    categories: list[dict]
    annotations: list[dict]
    info: dict = field(default_factory=dict)

    def image_by_id(self) -> dict[int, dict]:
        return {int(im["id"]): im for im in self.images}

    def image_id_by_name(self) -> dict[str, int]:
        """file_name -> id, also by base name and by stem, so `IMG_1.jpg`, `images/IMG_1.jpg` and `IMG_1` match."""
        out: dict[str, int] = {}

        for im in self.images:
            for key in reversed(image_name_keys(im["file_name"])):  # a full name wins over a shorter key
                out[key] = int(im["id"])
        return out

    def boxes_for(self, image_ids=None) -> Detections2D:
        """Ground-truth boxes as Detections2D (score 1), optionally for some images only."""
        anns = self.annotations
        if image_ids is not None:
            keep = set(int(i) for i in image_ids)
            anns = [a for a in anns if int(a["image_id"]) in keep]
        if not anns:
            return Detections2D.empty()
        return Detections2D(
            [a["image_id"] for a in anns], [a["category_id"] for a in anns],
            xywh_to_xyxy(np.array([a["bbox"] for a in anns])), np.ones(len(anns)),
        )

    def colony_ids(self, image_ids=None) -> np.ndarray:
        anns = self.annotations
        if image_ids is not None:
            keep = set(int(i) for i in image_ids)
            anns = [a for a in anns if int(a["image_id"]) in keep]
        return np.array([int(a.get("colony_id", -1)) for a in anns], dtype=np.int64)

    def to_dict(self) -> dict:
        return {"info": self.info, "images": self.images, "categories": self.categories, "annotations": self.annotations}


def _load_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except OSError as exc:
        raise InputError(path, "file", f"cannot read: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise InputError(path, f"line {exc.lineno}", f"invalid JSON: {exc.msg}") from exc


def _check_box(path, where: str, bbox, width=None, height=None, tol: float = 2.0) -> None:
    if not isinstance(bbox, (list, tuple)) or len(bbox) != 4:
        raise InputError(path, f"{where}.bbox", "must be [x, y, width, height]")
    try:
        x, y, w, h = (float(v) for v in bbox)
    except (TypeError, ValueError):
        raise InputError(path, f"{where}.bbox", f"non-numeric value in {bbox!r}") from None
    if not all(np.isfinite([x, y, w, h])):
        raise InputError(path, f"{where}.bbox", "non-finite value")
    if w <= 0 or h <= 0:
        raise InputError(path, f"{where}.bbox", f"width and height must be positive, got {w} x {h}")
    if width is not None and (x < -tol or y < -tol or x + w > width + tol or y + h > height + tol):
        raise InputError(path, f"{where}.bbox", f"box {bbox} lies outside the {width}x{height} image")


def read_coco(path: str | Path) -> CocoDataset:
    """Read and validate a COCO instances file."""
    path = Path(path)
    data = _load_json(path)
    if not isinstance(data, dict):
        raise InputError(path, "root", "a COCO instances file is a JSON object")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise InputError(path, key, "missing or not a list")
    images = {}
    for i, im in enumerate(data["images"]):
        for key in ("id", "file_name"):
            if not isinstance(im, dict) or key not in im:
                raise InputError(path, f"images[{i}]", f"missing '{key}'")
        if int(im["id"]) in images:
            raise InputError(path, f"images[{i}].id", f"duplicate image id {im['id']}")
        images[int(im["id"])] = im
    cats = set()
    for i, c in enumerate(data["categories"]):
        if not isinstance(c, dict) or "id" not in c or "name" not in c:
            raise InputError(path, f"categories[{i}]", "needs 'id' and 'name'")
        cats.add(int(c["id"]))
    for i, a in enumerate(data["annotations"]):
        where = f"annotations[{i}]"
        if not isinstance(a, dict):
            raise InputError(path, where, "not an object")
        for key in ("image_id", "category_id", "bbox"):
            if key not in a:
                raise InputError(path, where, f"missing '{key}'")
        im = images.get(int(a["image_id"]))
        if im is None:
            raise InputError(path, f"{where}.image_id", f"names unknown image {a['image_id']}")
        if int(a["category_id"]) not in cats:
            raise InputError(path, f"{where}.category_id", f"unknown category {a['category_id']}")
        _check_box(path, where, a["bbox"], im.get("width"), im.get("height"))
        a.setdefault("id", i + 1)
    return CocoDataset(images=data["images"], categories=data["categories"], annotations=data["annotations"],
                       info=data.get("info", {}))


def write_coco(path: str | Path, dataset: CocoDataset) -> None:
    Path(path).write_text(json.dumps(dataset.to_dict(), indent=1))


def read_coco_results(path: str | Path, dataset: CocoDataset | None = None) -> Detections2D:
    """A COCO results file through the one detection reader (core.io.detections.read_detections).

    With `dataset`: images resolve through its ids and file names, categories must be its categories, and
    boxes must lie inside their image. Without: integer image ids are taken as they are (nothing to check
    them against) and any category is accepted. Surveys should use `ImageTable.from_survey`."""
    entries = load_detection_entries(path)
    if dataset is not None:
        table = ImageTable.from_coco_images(dataset.images)
        return check_detections(entries, table, [int(c["id"]) for c in dataset.categories], Path(path))
    ids = set()
    for d in entries:
        raw = d.get("image_id") if isinstance(d, dict) else None
        if isinstance(raw, int) and not isinstance(raw, bool):
            ids.add(raw)
    table = ImageTable((ImageRef(i, str(i)) for i in ids), "the file's own image ids (no annotations)")
    return check_detections(entries, table, None, Path(path))


def detections_to_coco_results(dets: Detections2D) -> list[dict]:
    xywh = xyxy_to_xywh(dets.boxes)
    return [
        {"image_id": int(i), "category_id": int(c), "bbox": [round(float(v), 3) for v in b], "score": round(float(s), 5)}
        for i, c, b, s in zip(dets.image_ids, dets.class_ids, xywh, dets.scores)
    ]


def write_coco_results(path: str | Path, dets: Detections2D) -> None:
    Path(path).write_text(json.dumps(detections_to_coco_results(dets)))
