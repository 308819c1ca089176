"""How files name a survey's images: one rule for every reader (detections, COCO, splits, cameras, the worker).

`images/IMG_1.jpg`, `IMG_1.jpg` and `IMG_1` (a camera label) all name the image IMG_1.jpg; a full name is
tried first, then the base name, then the base name without its extension."""
from __future__ import annotations


def image_name_keys(name: str) -> tuple[str, str, str]:
    """(name as given, base name, base name without extension); Windows separators count as folders."""
    name = str(name)
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    return name, base, base.rsplit(".", 1)[0] if "." in base else base
