"""Bodies of the review loop's routes (services/api/edits.py, services/api/review.py): one typed request per edit
kind, told apart by `kind`, and the stored edit record."""
from __future__ import annotations

from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.api.pages import Page
from services.api.schemas import ColonyOut, Name, Text, UtcDateTime, _In

FaceId = Annotated[int, Field(ge=0, le=2**31 - 1)]
Faces = Annotated[list[FaceId], Field(max_length=5_000_000)]
Coordinate = Annotated[float, Field(allow_inf_nan=False)]


class ColonyRef(_In):
    id: int = Field(..., ge=1, le=2**63 - 1, description="colony id")
    version: int = Field(..., ge=1, le=2**31 - 1, description="the colony's `version` as the reviewer saw it")


Refs = Annotated[list[ColonyRef], Field(min_length=1, max_length=1000)]


class _Edit(_In):
    note: Text(2000) | None = None  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _distinct(self):
        ids = [c.id for c in getattr(self, "colonies", [])]
        if len(ids) != len(set(ids)):
            raise ValueError("colonies: a colony is listed twice")
        return self


class ConfirmEdit(_Edit):
    kind: Literal["confirm"]
    colonies: Refs


class RejectEdit(_Edit):
    kind: Literal["reject"]
    colonies: Refs


class ReclassifyEdit(_Edit):
    kind: Literal["reclassify"]
    colonies: Refs
    class_name: Name  # type: ignore[valid-type]


class MergeEdit(_Edit):
    kind: Literal["merge"]
    colonies: Annotated[list[ColonyRef], Field(min_length=2, max_length=1000)]
    class_name: Name | None = None  # type: ignore[valid-type]


class SplitEdit(_Edit):
    kind: Literal["split"]
    colonies: Annotated[list[ColonyRef], Field(min_length=1, max_length=1)]
    parts: Annotated[list[Faces], Field(min_length=2, max_length=1000)] | None = Field(
        None, description="disjoint facet sets inside the colony, one per new colony")
    cut: Annotated[list[tuple[Coordinate, Coordinate]], Field(min_length=2, max_length=10_000)] | None = Field(
        None, description="a polyline [[x, y], ...] in the outline's frame (survey units) cutting the colony")

    @model_validator(mode="after")
    def _one_way(self):
        if (self.parts is None) == (self.cut is None):
            raise ValueError("give exactly one of `parts` (facet sets) or `cut` (a line)")
        return self


class BoxOnImage(_In):
    image: Text(500, 1)  # type: ignore[valid-type]
    bbox: tuple[Coordinate, Coordinate, Coordinate, Coordinate] = Field(
        ..., description="[x, y, w, h] in pixels (COCO)")

    @model_validator(mode="after")
    def _positive(self):
        if self.bbox[2] <= 0 or self.bbox[3] <= 0:
            raise ValueError("bbox: width and height must be > 0")
        return self


class AddEdit(_Edit):
    kind: Literal["add"]
    colonies: Annotated[list[ColonyRef], Field(max_length=0)] = []
    class_name: Name  # type: ignore[valid-type]
    faces: Annotated[list[FaceId], Field(min_length=1, max_length=5_000_000)] | None = None
    box: BoxOnImage | None = None

    @model_validator(mode="after")
    def _one_way(self):
        if (self.faces is None) == (self.box is None):
            raise ValueError("give exactly one of `faces` (facets picked on the mesh) or `box` (drawn on an image)")
        return self


class ReshapeEdit(_Edit):
    kind: Literal["reshape"]
    colonies: Annotated[list[ColonyRef], Field(min_length=1, max_length=1)]
    add_faces: Faces = []
    remove_faces: Faces = []

    @model_validator(mode="after")
    def _something(self):
        if not self.add_faces and not self.remove_faces:
            raise ValueError("give `add_faces` or `remove_faces`")
        return self


EditRequest = Annotated[Union[ConfirmEdit, RejectEdit, ReclassifyEdit, MergeEdit, SplitEdit, AddEdit, ReshapeEdit],
                        Field(discriminator="kind")]


class EditOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 5, "kind": "reject", "survey_id": 3, "job_id": 7, "key_id": 2, "lab": "reef-lab",
        "created_at": "2026-12-22T01:00:00Z", "params": {"colonies": [{"id": 12, "version": 1}]}, "note": None,
        "before": [], "after": [], "undone_at": None, "undone_by_key_id": None, "carried_from_id": None}]})
    id: int
    kind: str
    survey_id: int
    job_id: int | None = Field(description="the result the edit was made on")
    key_id: int | None
    lab: str | None
    created_at: UtcDateTime
    params: dict[str, Any] = Field(description="what was asked (the request body)")
    note: str | None = None
    before: list[ColonyOut] = Field(description="the colonies acted on, as they were")
    after: list[ColonyOut] = Field(description="the colonies the edit left changed or made (none for reject)")
    undone_at: UtcDateTime | None = None
    undone_by_key_id: int | None = None
    carried_from_id: int | None = Field(None, description="the edit of another result this one re-applied")


class EditPage(Page[EditOut]):
    """Edits newest first."""


class ReviewProgress(BaseModel):
    reviewed: int = Field(description="colonies a reviewer confirmed, edited, made or rejected")
    total: int = Field(description="colonies of the reviewed result, plus those rejected")


class ReviewPage(Page[ColonyOut]):
    """A page of the review queue, with the progress of the whole review."""
    progress: ReviewProgress
