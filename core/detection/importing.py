"""Detections made elsewhere (COCO results JSON), checked against a survey before anything lifts them.

Accepted: a JSON list of {"image_id" | "image_name" | "file_name", "category_id", "bbox": [x, y, w, h],
"score"?}, or an object with such a list under "annotations". An image may be named by id, by file
name, or by file stem (camera label). A missing score counts as 1.0 (ground truth used as an oracle
detector). Every problem is an InputError naming the file, the detection's index and what is wrong.
"""
from __future__ import annotations

from pathlib import Path

from core.boxes import Detections2D
from .surveyview import SurveyLike
from core.io.detections import ImageTable, read_detections


def import_detections(path: str | Path, survey: SurveyLike) -> Detections2D:
    """Read and check a detections file against the survey's images and vocabulary -> Detections2D (xyxy).

    The one reader, core.io.detections.read_detections (its docstring lists what is refused)."""
    return read_detections(path, ImageTable.from_survey(survey), survey.vocabulary.ids)
