"""The thesis's published tables (Kathirvelu, Bhandarkar & Hopkinson 2021; percent; Florida Keys data), in
one place: core/evaluation/thesis_tables.json, shipped with the package and read via importlib.resources.

Keys: `classes` (the order of every per-class list), `table_3_1_map2d_by_iou`, `table_3_2_map3d`,
`table_3_3_ap_per_class`, `table_4_2_frustum_pointnet_ap`."""
from __future__ import annotations

import copy
import json
from functools import lru_cache
from importlib import resources

RESOURCE = "thesis_tables.json"
# detection profile / detector architecture -> thesis table key
THESIS_MODEL = {"thesis-retinanet": "retinanet_r50", "thesis-faster-rcnn": "faster_rcnn_r50",
                "retinanet_r50": "retinanet_r50", "fasterrcnn_r50": "faster_rcnn_r50"}


@lru_cache(maxsize=1)
def _load() -> dict:
    return json.loads(resources.files("core.evaluation").joinpath(RESOURCE).read_text(encoding="utf-8"))


def thesis_tables() -> dict:
    """A copy of every table (callers may change it freely)."""
    return copy.deepcopy(_load())


def ap2d_per_class(model: str) -> tuple[float, ...]:
    """Table 3.3's AP_2D row (IoU 0.5, percent) of `model` (a profile or architecture name), class order."""
    return tuple(_load()["table_3_3_ap_per_class"][THESIS_MODEL[model]]["AP_2D"])


def map2d_by_iou(model: str) -> list[float]:
    """Table 3.1: mAP_2D (percent) at IoU 0.2 .. 0.8 of `model`."""
    return list(_load()["table_3_1_map2d_by_iou"][THESIS_MODEL[model]])


def table_2d(arch: str) -> dict:
    """{"map": Table 3.1 row, "ap50": {class name: Table 3.3 AP_2D}} of a detector architecture."""
    return {"map": map2d_by_iou(arch), "ap50": dict(zip(_load()["classes"], ap2d_per_class(arch)))}
