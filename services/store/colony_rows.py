"""A core Colony as the column values of a stored colony (services.store.models.Colony): one mapping for the
pipeline's results (services/worker/results.py) and the reviewer's edits (services/store/edits.py)."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.store.faces import encode_face_ids

# Colony column <- accepted measurement keys (first present wins).
_MEASURES = {
    "surface_area": ("surface_area", "area_3d", "surface"),
    "planar_area": ("planar_area", "area_2d", "planar"),
    "height": ("height",),
    "max_diameter": ("max_diameter", "diameter"),
    "perpendicular_width": ("perpendicular_width", "width"),
    "hemi_ellipsoid_volume": ("hemi_ellipsoid_volume", "hemiellipsoid_volume"),
    "convex_hull_volume": ("convex_hull_volume", "hull_volume"),
    "rugosity": ("rugosity",),
    "n_faces": ("n_faces",),
    "footprint": ("footprint", "footprint_ring"),
    "outline": ("outline",),
    "outline_area": ("outline_area",),
    "perimeter": ("perimeter",),
}
_NOT_NULL = {"surface_area", "planar_area", "height"}


def _num(v: Any) -> float | None:
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def colony_row(c, *, survey_id: int, site_id: int, job_id: int, method: str) -> dict:
    """A core Colony -> column values of services.store.models.Colony."""
    box = np.asarray(c.box, dtype=np.float64).reshape(6)
    m = dict(getattr(c, "measurements", {}) or {})
    row: dict = {
        "survey_id": survey_id, "site_id": site_id, "job_id": job_id, "method": method,
        "class_id": int(c.class_id), "class_name": str(c.class_name)[:200], "score": _num(c.score) or 0.0,
        "xmin": float(box[0]), "ymin": float(box[1]), "zmin": float(box[2]),
        "xmax": float(box[3]), "ymax": float(box[4]), "zmax": float(box[5]),
        "cx": float((box[0] + box[3]) / 2), "cy": float((box[1] + box[4]) / 2), "cz": float((box[2] + box[5]) / 2),
        "n_views": int(len(np.unique(np.asarray(c.image_ids)))) if getattr(c, "image_ids", None) is not None else None,
        "face_ids": encode_face_ids(getattr(c, "face_ids", None)),
    }
    for col, keys in _MEASURES.items():
        val = next((m[k] for k in keys if k in m), None)
        if col in ("footprint", "outline"):
            row[col] = _plain(val) if val is not None else None
        elif col == "n_faces":
            if val is None and getattr(c, "face_ids", None) is not None:
                val = len(c.face_ids)
            row[col] = int(val) if val is not None else None
        else:
            v = _num(val)
            row[col] = (v if v is not None else 0.0) if col in _NOT_NULL else v
    if row["height"] == 0.0 and "height" not in m:
        row["height"] = float(box[5] - box[2])
    review = getattr(c, "review", None)  # core/review/confidence.py, filled by the pipeline
    if review:
        row["confidence"] = _num(review.get("confidence"))
        row["doubts"] = [{"code": str(d.get("code")), "text": str(d.get("text"))} for d in review.get("doubts") or []]
    return row
