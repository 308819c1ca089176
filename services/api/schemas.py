"""Request and response bodies (pydantic v2), with OpenAPI examples."""
from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, PlainSerializer, computed_field

from core.units import MAX_METRES_PER_UNIT, MIN_METRES_PER_UNIT
from services.api.pages import Page
from services.jobkinds import KINDS, JobCreate, PUBLIC_KINDS  # noqa: F401 - JobCreate: one typed params model per job kind

JobKind = Literal[PUBLIC_KINDS]  # type: ignore[valid-type]
JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
Method = Literal["base", "refine1", "refine2", "consensus", "fpointnet"]


def _no_nul(v: str) -> str:
    if "\x00" in v:
        raise ValueError("NUL characters are not allowed")
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("a lone surrogate (\\ud800-\\udfff) is not a character") from None
    return v


def Text(max_length: int, min_length: int = 0):  # noqa: N802 - a type factory
    return Annotated[str, Field(min_length=min_length, max_length=max_length), AfterValidator(_no_nul)]


def _not_blank(v: str) -> str:
    if not v.strip():
        raise ValueError("must contain a character other than white space")
    return v


Name = Annotated[Text(200, 1), AfterValidator(_not_blank)]


def Number(ge: float, le: float, default=None, **kw):  # noqa: N802 - a field factory
    """A finite number in [ge, le]; a boolean is refused (`true` is not 1.0)."""
    return Field(default, ge=ge, le=le, strict=True, allow_inf_nan=False, **kw)


def utc_iso(value: dt.datetime) -> str:
    """ISO 8601 in UTC with `Z`. A naive value is UTC already (SQLite keeps no zone; the store writes UTC)."""
    if value.tzinfo is None:
        value = value.replace(tzinfo=dt.timezone.utc)
    return value.astimezone(dt.timezone.utc).isoformat().replace("+00:00", "Z")


# Every timestamp a response carries: UTC, `Z`, whichever database it came from.
UtcDateTime = Annotated[dt.datetime, PlainSerializer(utc_iso, return_type=str, when_used="json")]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# ------------------------------------------------------------------------------------------ sites
class SiteCreate(_In):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={
        "examples": [{"name": "Looe Key", "region": "Florida Keys", "latitude": 24.546, "longitude": -81.406}]})
    name: Name
    region: Text(200) | None = None
    latitude: float | None = Number(-90, 90)
    longitude: float | None = Number(-180, 180)


class SiteUpdate(_In):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [{"region": "Lower Keys"}]})
    name: Name | None = None
    region: Text(200) | None = None
    latitude: float | None = Number(-90, 90)
    longitude: float | None = Number(-180, 180)


class SiteOut(_Out):
    model_config = ConfigDict(from_attributes=True, json_schema_extra={"examples": [{
        "id": 1, "name": "Looe Key", "region": "Florida Keys", "latitude": 24.546, "longitude": -81.406,
        "created_at": "2024-05-01T12:00:00Z"}]})
    id: int
    name: str
    region: str | None
    latitude: float | None
    longitude: float | None
    created_at: UtcDateTime


# ---------------------------------------------------------------------------------------- surveys
_date = Annotated[dt.date, Field(ge=dt.date(1900, 1, 1), le=dt.date(2999, 12, 31))]
MetresPerUnit = Annotated[float | None, Number(
    MIN_METRES_PER_UNIT, MAX_METRES_PER_UNIT,
    description=f"metres per mesh (model) unit, from {MIN_METRES_PER_UNIT:g} to {MAX_METRES_PER_UNIT:g}; null = "
                "unknown (outputs then say units \"model\"). Overrides the scale read from the camera file.")]


class SurveyCreate(_In):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"name": "2024 spring", "date": "2024-05-01", "plot": "plot 3", "notes": "12 m depth",
                      "metres_per_unit": 0.25}]})
    name: Name
    date: _date
    plot: Name | None = Field(None, description="the plot (transect, quadrat) the survey covers, as the lab names "
                                                "it: on every exported row, so repeat surveys of one plot line up")
    notes: Text(10000) | None = None
    metres_per_unit: MetresPerUnit = None


class SurveyUpdate(_In):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"notes": "re-aligned", "archived": False}]})
    name: Name | None = None
    date: _date | None = None
    plot: Name | None = None
    notes: Text(10000) | None = None
    archived: bool | None = None
    metres_per_unit: MetresPerUnit = None


class SurveyOut(_Out):
    model_config = ConfigDict(from_attributes=True, json_schema_extra={"examples": [{
        "id": 3, "site_id": 1, "name": "2024 spring", "date": "2024-05-01", "plot": "plot 3", "notes": None,
        "archived": False,
        "metres_per_unit": 0.25, "metres_per_unit_source": "user", "units": "m",
        "created_at": "2024-05-01T12:00:00Z"}]})
    id: int
    site_id: int
    name: str
    date: dt.date
    plot: str | None = None
    notes: str | None
    archived: bool
    metres_per_unit: float | None = Field(None, description="metres per mesh unit; null = unknown")
    metres_per_unit_source: str | None = Field(
        None, description='"user" (set on the API), "cameras:..." (read from the camera file) or null')
    created_at: UtcDateTime

    @computed_field(description='"m" when the scale is known, "model" when not: the unit of every colony figure')
    @property
    def units(self) -> Literal["m", "model"]:
        return "m" if self.metres_per_unit is not None else "model"


class CurrentResultChoice(_In):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"job_id": 7}]})
    job_id: int | None = Field(..., ge=1, le=2**31 - 1,
                               description="a succeeded pipeline job of the survey; null: its latest (the default)")
    carry_edits: bool | None = Field(None, description="when the current result has reviewers' edits: true "
                                     "re-applies them to the new result by facet overlap, false leaves them with the "
                                     "old result; null (default) answers 409 with how many edits would be left behind")


class CurrentResult(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"survey_id": 3, "job_id": 7, "chosen": False,
                                                               "n_colonies": 44}]})
    survey_id: int
    job_id: int | None = Field(description="the job whose colonies are the survey's result; null: no result yet")
    chosen: bool = Field(description="true: picked with PUT; false: the latest succeeded pipeline job")
    n_colonies: int = Field(description="colonies of its reviewed result")
    edits: int = Field(0, description="reviewers' edits in force on it")
    edits_carried: list[dict[str, int]] | None = Field(
        None, description='PUT with carry_edits: the edits re-applied, [{"edit": old id, "as": new id}]')
    edits_not_carried: list[dict[str, Any]] | None = Field(
        None, description='PUT with carry_edits: those that could not be, [{"edit", "kind", "reason"}]; they stay '
                          'with the old result')


class SurveyDeleted(BaseModel):
    id: int
    deleted: bool = Field(description="true: removed; false: archived because the survey has finished jobs")
    archived: bool


class SurveyFileOut(_Out):
    id: int
    kind: str
    name: str
    original_name: str
    sha256: str
    size: int
    warnings: list[str]
    meta: dict[str, Any] = {}
    created_at: UtcDateTime


class UploadOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 12, "survey_id": 3, "files": [{"id": 12, "kind": "mesh", "name": "mesh", "original_name": "mesh.ply",
                                              "sha256": "ab" * 32, "size": 123456, "warnings": [],
                                              "meta": {"n_faces": 2000, "has_labels": True},
                                              "created_at": "2024-05-01T12:00:00Z"}],
        "warnings": []}]})
    id: int | None = Field(description="id of the (first) stored file")
    survey_id: int
    files: list[SurveyFileOut]
    replaced: int = 0
    skipped: list[str] = []
    warnings: list[str]


class SurveySummary(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "survey_id": 3, "present": {"mesh": 1, "labels": 0, "cameras": 1, "images": 120, "annotations": 0},
        "mesh_has_labels": True, "n_faces": 2000, "detection_sets": ["yolo"],
        "missing": {"pipeline": [], "evaluate": ["annotations"]}, "ready": {"pipeline": True, "evaluate": False},
        "warnings": ["cameras.xml: 2 camera(s) not aligned: a, b"]}]})
    survey_id: int
    present: dict[str, int]
    mesh_has_labels: bool
    n_faces: int | None
    detection_sets: list[str]
    metres_per_unit: float | None = Field(None, description="metres per mesh unit; null = unknown")
    metres_per_unit_source: str | None = None
    units: Literal["m", "model"] = Field("model", description="unit of the survey's colony figures")
    missing: dict[str, list[str]] = Field(description="per job kind, what is missing or unusable (the reasons "
                                                      "`ready` is false)")
    ready: dict[str, bool]
    compare_from: int | None = Field(None, description="the survey just before this one at its site (not archived): "
                                     "the `from_survey` of a compare job on this survey; `missing.compare` says "
                                     "why one could not run yet (no earlier survey, no result, box-only colonies)")
    warnings: list[str]


# ------------------------------------------------------------------------------------------- jobs
class JobOut(_Out):
    model_config = ConfigDict(from_attributes=True, json_schema_extra={"examples": [{
        "id": 7, "survey_id": 3, "kind": "pipeline", "params": {"method": "consensus"}, "state": "queued",
        "stage": None, "progress": 0.0, "error": None, "attempts": 1, "cancel_requested": False,
        "created_at": "2024-05-01T12:00:00Z", "started_at": None, "finished_at": None}]})
    id: int
    survey_id: int
    kind: str
    params: dict[str, Any]
    state: str
    stage: str | None
    progress: float
    log: str = ""
    error: str | None
    traceback: str | None = None
    attempts: int
    recoveries: int = Field(0, description="times the job was re-queued after its worker was lost")
    cancel_requested: bool
    worker_id: str | None = None
    created_at: UtcDateTime
    started_at: UtcDateTime | None
    finished_at: UtcDateTime | None

    @computed_field(description="the job stores colonies: its result page and colony listing apply once it succeeds")
    @property
    def has_colonies(self) -> bool:
        spec = KINDS.get(self.kind)
        return bool(spec and spec.colonies)


class JobPage(Page[JobOut]):
    """Jobs newest first."""


# --------------------------------------------------------------------------------------- colonies
class ColonyOut(_Out):
    model_config = ConfigDict(from_attributes=True, json_schema_extra={"examples": [{
        "id": 1001, "survey_id": 3, "site_id": 1, "job_id": 7, "method": "consensus", "class_id": 2,
        "class_name": "Orbicella", "score": 0.91, "xmin": 1.0, "ymin": 2.0, "zmin": -0.2, "xmax": 1.6, "ymax": 2.5,
        "zmax": 0.3, "cx": 1.3, "cy": 2.25, "cz": 0.05, "surface_area": 0.41, "planar_area": 0.27, "height": 0.5,
        "max_diameter": 0.7, "perpendicular_width": 0.5, "hemi_ellipsoid_volume": 0.09, "convex_hull_volume": 0.07,
        "rugosity": 1.52, "n_views": 14, "n_faces": 812, "footprint": [[1.0, 2.0], [1.6, 2.0], [1.6, 2.5], [1.0, 2.5]],
        "units": "m", "metres_per_unit": 0.25}]})
    id: int
    survey_id: int
    site_id: int
    job_id: int | None
    method: str
    class_id: int
    class_name: str
    score: float
    xmin: float
    ymin: float
    zmin: float
    xmax: float
    ymax: float
    zmax: float
    cx: float
    cy: float
    cz: float
    surface_area: float
    planar_area: float
    height: float
    max_diameter: float | None
    perpendicular_width: float | None
    hemi_ellipsoid_volume: float | None
    convex_hull_volume: float | None
    rugosity: float | None
    n_views: int | None
    n_faces: int | None
    footprint: list[list[float]] | None = None
    outline: dict[str, Any] | None = Field(None, description="planar outline: a GeoJSON Polygon or MultiPolygon on "
                                                              "the survey's ground plane, holes kept (`units`)")
    outline_area: float | None = Field(None, description="area of the outline (`units` squared)")
    perimeter: float | None = Field(None, description="length of the outline's boundary, holes included (`units`)")
    track_id: int | None = Field(None, description="the colony's track over the site's surveys (compare jobs; "
                                                    "null: its survey was not compared with a neighbour)")
    units: Literal["m", "model"] = Field(
        "model", description='unit of the coordinates and lengths (areas: its square, volumes: its cube): "m" '
                             'when the survey\'s scale is known, "model" (mesh units) when not')
    metres_per_unit: float | None = Field(None, description="the survey's scale the figures were converted with")
    origin: Literal["lifted", "edited", "added"] = Field(
        "lifted", description="lifted by the pipeline; edited (a reviewer changed it, or merged/split it from "
                              "`parent_ids`); added (a reviewer added a missed colony)")
    version: int = Field(1, description="+1 on every change: send it back with an edit (optimistic concurrency)")
    review_status: Literal["unreviewed", "confirmed", "edited"] = "unreviewed"
    parent_ids: list[int] | None = Field(None, description="the colonies a merge or split made it from")
    confidence: float | None = Field(None, description="how sure the lifting is of it, in [0, 1] (docs/review.md)")
    doubts: list[dict[str, str]] | None = Field(None, description='why it may be wrong: [{"code", "text"}]')


class ColonyPage(Page[ColonyOut]):
    model_config = ConfigDict(json_schema_extra={"examples": [{"items": [], "next_cursor": None}]})


class SupportingDetection(BaseModel):
    detection_id: int
    set_name: str
    image_name: str
    class_id: int
    class_name: str | None
    score: float
    bbox: list[float] = Field(description="[x0, y0, x1, y1] pixels, top-left origin")
    crop: list[int] = Field(description="integer crop window [left, top, right, bottom] covering the box")
    lift_job_id: int


class ColonyDetail(ColonyOut):
    detections: list[SupportingDetection]


class ClassTotals(BaseModel):
    class_name: str
    count: int
    planar_area: float
    surface_area: float


class SurveyInventory(BaseModel):
    survey_id: int
    name: str
    date: dt.date
    archived: bool
    count: int
    planar_area: float
    surface_area: float
    units: Literal["m", "model"] = Field("model", description='areas are in units^2: "m" when the survey\'s '
                                                             'scale is known, "model" when not')
    classes: list[ClassTotals]


class InventoryStep(BaseModel):
    """Between two consecutive surveys of the inventory (oldest first)."""

    from_survey: int
    to_survey: int
    compared: bool = Field(description="a succeeded compare job of the pair compared both surveys' current results")
    compare_job_id: int | None = None
    births: int | None = Field(None, description="colonies born (recruits); null when the pair was not compared")
    deaths: int | None = Field(None, description="colonies dead; null when the pair was not compared")
    transitions: dict[str, int] | None = Field(None, description="transitions by type; null when not compared")
    count_change: int
    planar_area_change: float | None = Field(None, description="later minus earlier total planar area (units^2); "
                                                                "null when the two surveys' units differ")
    surface_area_change: float | None = Field(None, description="later minus earlier total surface area (units^2)")
    units: Literal["m", "model"] | None = Field(None, description="unit of the area changes (null when they differ)")
    notes: list[str] = []


class SiteInventory(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"site_id": 1, "surveys": [{
        "survey_id": 3, "name": "2024 spring", "date": "2024-05-01", "archived": False, "count": 2,
        "planar_area": 0.5, "surface_area": 0.8,
        "classes": [{"class_name": "Orbicella", "count": 2, "planar_area": 0.5, "surface_area": 0.8}]}]}]})
    site_id: int
    surveys: list[SurveyInventory]
    changes: list[InventoryStep] = Field([], description="between consecutive surveys: births and deaths from "
                                                         "the pair's compare job, net change from the totals")


class ClassChange(BaseModel):
    class_name: str
    count_a: int
    count_b: int
    count_change: int
    planar_area_a: float
    planar_area_b: float
    planar_area_change: float
    planar_area_change_pct: float | None
    surface_area_a: float
    surface_area_b: float
    surface_area_change: float
    planar_area_change_per_year: float | None


class SurveyComparison(BaseModel):
    site_id: int
    survey_a: int
    survey_b: int
    date_a: dt.date
    date_b: dt.date
    years: float
    units: Literal["m", "model"] = Field("model", description='areas in units^2: "m" only when both surveys\' '
                                                             'scales are known')
    warnings: list[str] = []
    classes: list[ClassChange]
    total: ClassChange


TransitionType = Literal["same", "grow", "shrink", "born", "dead", "fission", "fusion"]


class TransitionOut(BaseModel):
    id: int
    type: TransitionType
    class_name: str
    colonies_a: list[int] = Field(description="ids of the earlier survey's colonies")
    colonies_b: list[int] = Field(description="ids of the later survey's colonies")
    area_a: float = Field(description="their total 3D surface area (`units`^2)")
    area_b: float = Field(description="the later colonies' total 3D surface area, registered onto the earlier "
                                      "survey (`units`^2)")
    area_change: float = Field(description="area_b - area_a (`units`^2)")
    detail: dict[str, Any] = Field(description="areas_a / areas_b per colony (`units`^2), fragments_a / "
                                               "fragments_b, moved fractions, label ratio")


class ChangeRegistration(BaseModel):
    residual_rms: float | None = Field(description="RMS distance of the later survey's substrate to the earlier's "
                                                   "surface after registration (`units`)")
    residual_median: float | None = None
    residual_p90: float | None = None
    scale: float | None = Field(None, description="the registration's scale (later -> earlier)")
    transform: list[list[float]] | None = Field(None, description="4x4 similarity mapping the later survey's mesh "
                                                                  "coordinates onto the earlier's (mesh units)")
    method: str | None = Field(None, description='how it was registered: "icp" (the meshes), "markers" (the shared '
                                                 'markers\' similarity) or "markers+icp" (ICP from it)')
    note: str | None = Field(None, description="why that method (e.g. too few shared markers for markers)")
    marker_rms: float | None = Field(None, description="RMS residual of the shared markers used (`units`)")
    markers_dropped: list[str] | None = Field(None, description="labels of shared markers dropped as moved or "
                                                                "mislabelled (their residual too large)")


class SiteChanges(BaseModel):
    site_id: int
    from_survey: int
    to_survey: int
    job_id: int = Field(description="the compare job")
    from_job: int | None = Field(description="the result job whose colonies were the earlier side")
    to_job: int | None = Field(description="the result job whose colonies were the later side")
    current: bool = Field(description="both compared results are still the surveys' current results")
    method: str
    units: Literal["m", "model"] = Field(description='unit of the areas (its square) and residuals: the earlier '
                                                     'survey\'s scale ("model": unknown, mesh units)')
    registration: ChangeRegistration
    counts: dict[str, int]
    transitions: list[TransitionOut]
    warnings: list[str] = []


# ---------------------------------------------------------------------------------------- reports
class ReportOut(_Out):
    model_config = ConfigDict(from_attributes=True, json_schema_extra={"examples": [{
        "id": 1, "job_id": 9, "survey_id": 3, "method": "consensus", "tau_values": [0.25, 0.5], "map": 0.61,
        "counts": {"gt": 40, "pred": 38, "tp": 30}, "report": {"per_class": {}}, "has_markdown": True,
        "plots": ["pr_curve.png"], "created_at": "2024-05-01T12:00:00Z"}]})
    id: int
    job_id: int
    survey_id: int
    method: str
    tau_values: list[Any]
    map: float | None
    counts: dict[str, Any]
    report: dict[str, Any]
    has_markdown: bool = False
    plots: list[str] = []
    created_at: UtcDateTime


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    status: str
    checks: dict[str, dict[str, Any]]
