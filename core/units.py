"""Survey scale: colonies are measured in mesh (model) units; outputs convert with metres per model unit.

A survey's `metres_per_unit` s is a float > 0 when known (the camera file's scale, or the user's), None
when unknown. Known: lengths and coordinates are multiplied by s, areas by s^2, volumes by s^3, and the
output says `units: "m"`. Unknown: figures stay in model units and say `units: "model"`; nothing
unscaled is ever labelled metres. Counts and ratios (rugosity, n_faces, score) never scale.

One table of which field is a length, an area or a volume, shared by `reeflift run`, the API and exports.
"""
from __future__ import annotations

import math
from typing import Any

# Power of the scale each field carries (1 length/coordinate, 2 area, 3 volume). Names from
# core.lifting.measure (measure_colony) and from the store's colony columns (services/store/models.py).
POWERS: dict[str, int] = {
    # coordinates (world box, centroid, footprint polygon)
    "xmin": 1, "ymin": 1, "zmin": 1, "xmax": 1, "ymax": 1, "zmax": 1, "cx": 1, "cy": 1, "cz": 1,
    "box": 1, "centroid": 1, "footprint": 1,
    # lengths
    "outline": 1, "perimeter": 1, "outline_area": 2,
    "height": 1, "max_diameter": 1, "width": 1, "perpendicular_width": 1, "equivalent_diameter": 1,
    # areas
    "surface_area": 2, "planar_area": 2,
    # volumes
    "hemi_ellipsoid_volume": 3, "convex_hull_volume": 3,
}

UNIT_SUFFIX = {1: "", 2: "^2", 3: "^3"}


# The scales a survey may have, in metres per model unit: from a micrometre to a thousand kilometres per unit.
# Outside it a figure scaled for output (areas by the square, volumes by the cube) can overflow a float.
MIN_METRES_PER_UNIT = 1e-6
MAX_METRES_PER_UNIT = 1e6


def check_metres_per_unit(value: Any, source: str = "metres_per_unit") -> float | None:
    """None, or a finite float in [MIN_METRES_PER_UNIT, MAX_METRES_PER_UNIT]; ValueError naming `source`
    otherwise (a boolean is not a number here)."""
    if value is None:
        return None
    if isinstance(value, bool):
        raise ValueError(f"{source}: not a number: {value!r}")
    try:
        s = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: not a number: {value!r}") from None
    if not math.isfinite(s) or not MIN_METRES_PER_UNIT <= s <= MAX_METRES_PER_UNIT:
        raise ValueError(f"{source}: must be a finite number from {MIN_METRES_PER_UNIT:g} to "
                         f"{MAX_METRES_PER_UNIT:g} (metres per model unit), got {value!r}")
    return s


def units_name(metres_per_unit: float | None) -> str:
    """"m" when the scale is known, "model" when not."""
    return "m" if metres_per_unit is not None else "model"


def scale_sentence(metres_per_unit: float | None, source: str | None) -> str:
    """One plain sentence: the scale and where it came from ("0.25 m per model unit, set by the user")."""
    src = (source or "").strip()
    if metres_per_unit is None:
        why = src[len("unknown"):].lstrip(" :;,") if src.lower().startswith("unknown") else src
        return "unknown, so lengths stay in model units" + (f": {why}" if why else "")
    if src in ("user", ""):
        src = "set by the user" if src == "user" else "where it came from is not recorded"
    elif src.startswith("cameras:"):
        src = "from the camera file: " + src[len("cameras:"):]
    elif src == "cameras":
        src = "from the camera file"
    return f"{metres_per_unit:.6g} m per model unit, {src}"


def unit_label(power: int, metres_per_unit: float | None) -> str:
    """Column label of a field of `power`: "m", "m^2", "m^3" or "model", "model^2", "model^3"."""
    return units_name(metres_per_unit) + UNIT_SUFFIX[power]


def _scaled(value: Any, factor: float) -> Any:
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, (int, float)):
        return float(value) * factor
    if isinstance(value, (list, tuple)):
        return [_scaled(v, factor) for v in value]
    if isinstance(value, dict) and "coordinates" in value:  # a GeoJSON geometry (a colony's outline)
        return {**value, "coordinates": _scaled(value["coordinates"], factor)}
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return _scaled(value.tolist(), factor)
    return value


def scale_value(name: str, value: Any, metres_per_unit: float | None) -> Any:
    """`value` of field `name` (number, nested list or None) in output units."""
    power = POWERS.get(name)
    if power is None or metres_per_unit is None:
        return value
    return _scaled(value, float(metres_per_unit) ** power)


def scale_fields(fields: dict, metres_per_unit: float | None) -> dict:
    """A copy of `fields` with every length/area/volume/coordinate in output units and `units` added."""
    out = {k: scale_value(k, v, metres_per_unit) for k, v in fields.items()}
    out["units"] = units_name(metres_per_unit)
    return out


def unknown_scale_warning(what: str) -> str:
    """The one warning shown per survey whose scale is unknown."""
    return (f"{what}: scale unknown (no metres_per_unit): lengths, areas and volumes are in model units, "
            "not metres; set metres_per_unit to convert them")
