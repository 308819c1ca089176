"""What the 2D detector needs of a survey, and the loader it uses.

The detector uses five attributes of `core.survey.Survey`: `root`, `vocabulary`, `images`
({image_id: ImageInfo}), `annotations` (CocoDataset or None) and `split` ({"train": [...], "test": [...]}).
Any object with them works (`SurveyLike`). `load_image_survey` is `core.survey.load_survey(root,
geometry=False)`: images, annotations, split and vocabulary without the mesh and cameras, so a detector
can be trained on a folder of annotated photos, and detector commands do not pay for loading a mesh.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from core.errors import InputError
from core.survey import Survey, load_survey
from core.vocabulary import Vocabulary
from core.names import image_name_keys


class SurveyLike(Protocol):
    root: Path
    vocabulary: Vocabulary
    images: dict[int, Any]
    annotations: Any
    split: dict[str, list[str]]


def load_image_survey(root: str | Path) -> Survey:
    """The image half of a survey folder (Survey.mesh None, no cameras): see `core.survey.load_survey`."""
    return load_survey(root, geometry=False)


def open_survey(root: str | Path, full: bool = False) -> Survey:
    """The image-only view (fast, needs no mesh or cameras), or with `full` the whole survey."""
    return load_survey(root, geometry=full)


def split_image_ids(survey: SurveyLike, split: str) -> list[int]:
    """Image ids of a split ("train", "test", or "all"), in the split file's order.

    Raises InputError when the split is missing, empty, or names a file the survey has no image for.
    """
    by_key: dict[str, set[int]] = {}
    for image_id, info in survey.images.items():
        for key in image_name_keys(info.file_name):
            by_key.setdefault(key, set()).add(image_id)
    source = Path(survey.root) / "split.json"
    if split == "all":
        ids = sorted(survey.images)
        if not ids:
            raise InputError(Path(survey.root) / "annotations.json", "images", "the survey has no images")
        return ids
    names = survey.split.get(split) if survey.split else None
    if names is None:
        raise InputError(source, split, f"no {split!r} split (splits: {sorted(survey.split or {})})")
    if not names:
        raise InputError(source, split, f"the {split!r} split is empty")
    ids = []
    for k, name in enumerate(names):
        # the file name, its base name or a bare stem (some tools write camera labels instead of file names)
        hits = next((by_key[key] for key in image_name_keys(name) if key in by_key), set())
        if len(hits) != 1:
            raise InputError(source, f"{split}[{k}]", f"{name!r} is not an image of the survey"
                             + (" (it names several)" if hits else ""))
        ids.append(next(iter(hits)))
    return ids
