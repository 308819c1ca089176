"""Typed job parameters: one pydantic model per job kind (services/jobkinds.py declares which).

The API validates a submission with `services.jobkinds.JobCreate` (unknown keys, wrong types and values out of
range are 422 naming the field) and stores `params` as the model's JSON; the worker parses the stored params
again with `services.jobkinds.parse_params(kind, params)` and hands the handler the typed model, so the two
agree on every name and default. Heavy core modules (torch) are imported only to check training options, when
those are given; the consensus parameters are a model built from core's own declaration (core/params.py).
"""
from __future__ import annotations
# Deferred imports: the training configs live in core beside torch; the API checks a training
# job's params against them only when one is submitted, so it starts without torch.

import dataclasses
from typing import Annotated, Any, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, create_model, field_validator

from core.errors import InputError

from core.lifting.consensus_params import ConsensusParams, consensus_params_from_dict
from core.params import param_specs, parse_value

LiftMethod = Literal["base", "refine1", "refine2", "consensus"]
Split = Literal["all", "test", "train"]
DEFAULT_METHOD = "consensus"
DEFAULT_TAU = 0.6
DEFAULT_SCORE_THRESHOLD = 0.05
PUBLISHED_WEIGHTS = ("auto", "coco", "imagenet", "none")


def _no_nul(v: str) -> str:
    if "\x00" in v:
        raise ValueError("NUL characters are not allowed")
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("a lone surrogate (\\ud800-\\udfff) is not a character") from None
    return v


SetName = Annotated[str, Field(min_length=1, max_length=100), AfterValidator(_no_nul)]
FileId = Annotated[int, Field(ge=1, le=2**31 - 1, description="id of one of the survey's files")]


class _Params(BaseModel):
    # strict: `true` is not 1 (nor a file id), "3" is not 3; JSON numbers, strings and lists come through as such
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


# Ranges of the training options (core's TrainConfig checks what a run can use; these keep a submission from
# asking for a run that never ends or a batch no machine holds). Other numeric options: finite, |x| <= 1e6.
TRAIN_BOUNDS: dict[str, tuple[float, float]] = {
    "epochs": (1, 1000), "batch_size": (1, 1024), "max_iterations": (1, 10_000_000), "warmup_iters": (0, 1_000_000),
    "min_size": (16, 16384), "max_size": (16, 16384), "num_workers": (0, 64), "trainable_backbone_layers": (0, 5),
    "freeze_backbone_epochs": (0, 1000), "checkpoint_every": (1, 1000), "seed": (0, 2**31 - 1),
    "lr_step_epochs": (1, 1000), "n_points": (16, 1 << 16), "n_object_points": (16, 1 << 16),
    "n_heading_bins": (1, 360), "min_points": (1, 1 << 16), "threads": (1, 256), "max_seconds": (1, 7 * 24 * 3600),
    "lr": (0, 10), "width": (0.05, 16),
}
MAX_OPTION_MAGNITUDE = 1e6


def check_option_ranges(config_cls, v: dict[str, Any], prefix: str = "config") -> None:
    """ValueError naming the option when a value of `v` (TrainConfig fields) is a boolean where the field is not
    one, a non-finite number, or outside TRAIN_BOUNDS (else |x| <= MAX_OPTION_MAGNITUDE); nested dicts and
    lists are checked item by item."""
    import math

    defaults = {f.name: f.default for f in dataclasses.fields(config_cls)}

    def check(name: str, value, bounds) -> None:
        if isinstance(value, dict):
            for k, x in value.items():
                check(f"{name}.{k}", x, None)
        elif isinstance(value, (list, tuple)):
            for i, x in enumerate(value):
                check(f"{name}[{i}]", x, bounds)
        elif isinstance(value, bool):
            if bounds is not None or not isinstance(defaults.get(name.split(".")[-1].split("[")[0], False), bool):
                raise ValueError(f"{prefix}.{name}: a boolean where a number or name is expected")
        elif isinstance(value, (int, float)):
            lo, hi = bounds or (-MAX_OPTION_MAGNITUDE, MAX_OPTION_MAGNITUDE)
            if not math.isfinite(value) or not lo <= value <= hi:
                raise ValueError(f"{prefix}.{name}: {value!r} is outside [{lo:g}, {hi:g}]")

    for k, x in v.items():
        check(k, x, TRAIN_BOUNDS.get(k))


def model_of_params(cls: type, name: str) -> type[BaseModel]:
    """A pydantic model of core parameter dataclass `cls` (core/params.py) with every field optional: the
    annotations' types, ranges and descriptions become the model's, so OpenAPI and the web page's forms show
    them, and each value is judged by core's own `parse_value` (booleans are not numbers), so the API and the
    CLI accept exactly the same values."""
    fields = {}
    for spec in param_specs(cls):
        default = str(spec.default).lower() if isinstance(spec.default, bool) else spec.default
        described = f"{spec.description} (default {default})" if spec.description else f"default {default}"
        fields[spec.name] = (Annotated[spec.kind, *spec.constraints, BeforeValidator(_core_judged(spec))] | None,
                             Field(None, description=described))
    return create_model(name, __config__=ConfigDict(extra="forbid", allow_inf_nan=False), __doc__=cls.__doc__,
                        **fields)


def _core_judged(spec):
    def check(value):
        if value is None:
            return None
        try:
            return parse_value(spec, value, "params")
        except InputError as exc:
            raise ValueError(exc.problem) from None
    return check


ConsensusOptions = model_of_params(ConsensusParams, "ConsensusOptions")


def consensus_params(options: BaseModel | dict[str, Any] | None) -> ConsensusParams | None:
    """core.lifting.consensus.ConsensusParams of validated options (None: the defaults)."""
    if isinstance(options, BaseModel):
        options = options.model_dump(exclude_none=True)
    return consensus_params_from_dict(options) if options else None


class LiftParams(_Params):
    """How detections become colonies (pipeline and evaluate jobs)."""

    detections: SetName | None = Field(None, description="name of the survey's detection set to lift")
    detector: FileId | None = Field(None, description="detector_checkpoint file id: detect first, then lift")
    name: SetName | None = Field(None, description="name of the set the detector writes (default job<ID>-detector)")
    split: Split = Field("all", description="images the detector runs on")
    score_threshold: float = Field(DEFAULT_SCORE_THRESHOLD, ge=0, le=1, description="detector score threshold")
    method: LiftMethod = DEFAULT_METHOD
    tau_merge: float = Field(DEFAULT_TAU, gt=0, le=1, description="merge threshold of the thesis methods")
    overlap: Literal["iou", "ios"] | None = Field(None, description="merge overlap measure (default iou)")
    in_sample: bool = Field(False, description="score every image when the survey has no test split (the report "
                                                "says in_sample: true); without it such a survey is not scored")
    consensus: ConsensusOptions | None = Field(  # type: ignore[valid-type]
        None, description="consensus method parameters (method consensus only), e.g. {\"grid\": 16}")

    @field_validator("method", mode="before")
    @classmethod
    def _not_fpointnet(cls, v):
        if v == "fpointnet":
            raise ValueError("Frustum PointNet is its own job kind: submit kind `fpointnet`")
        return v

    @property
    def runs_detector(self) -> bool:
        """The job detects first (a detector named, no set to lift): it writes a new set and wants the GPU."""
        return self.detector is not None and self.detections is None


class PipelineParams(LiftParams):
    """Colonies from every image (the inventory); the thesis protocol scored on the test images."""


class EvaluateParams(LiftParams):
    """A report only (no colonies stored). lift_scope "test": lift the test images' detections, as the
    thesis did (and `reeflift evaluate`); "all": lift every detection."""

    lift_scope: Literal["test", "all"] = "test"
    plots: bool = True


class DetectParams(_Params):
    runs_detector: ClassVar[bool] = True

    detector: FileId | None = Field(None, description="detector_checkpoint file id (default: the latest)")
    name: SetName | None = Field(None, description="name of the new detection set (default job<ID>-detector)")
    split: Split = "all"
    score_threshold: float = Field(DEFAULT_SCORE_THRESHOLD, ge=0, le=1)


def _detector_config(v: dict[str, Any]) -> dict[str, Any]:
    from core.detection.train import TrainConfig

    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(v) - known)
    if unknown:
        raise ValueError(f"unknown training option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    check_option_ranges(TrainConfig, v)
    if "weights" in v and v["weights"] not in PUBLISHED_WEIGHTS:
        # a path would name a file on the worker's disk: not something a lab member may point a job at
        raise ValueError(f"config.weights must be one of {', '.join(PUBLISHED_WEIGHTS)} (a path on the server is "
                         "not accepted)")
    try:
        TrainConfig.from_dict(v).validate()
    except InputError as exc:
        raise ValueError(f"{exc.element}: {exc.problem}") from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"invalid training options: {exc}") from None
    return v


def _fpointnet_config(v: dict[str, Any]) -> dict[str, Any]:
    from core.fpointnet.train import TrainConfig

    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(v) - known)
    if unknown:
        raise ValueError(f"unknown Frustum PointNet training option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    check_option_ranges(TrainConfig, v)
    try:
        TrainConfig.from_dict(v)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"invalid training options: {exc}") from None
    return v


class TrainDetectorParams(_Params):
    config: Annotated[dict[str, Any], AfterValidator(_detector_config)] = Field(
        default_factory=dict, description="core.detection.train.TrainConfig fields")


class TrainFpointnetParams(_Params):
    config: Annotated[dict[str, Any], AfterValidator(_fpointnet_config)] = Field(
        default_factory=dict, description="core.fpointnet.train.TrainConfig fields")


class FpointnetParams(_Params):
    detections: SetName | None = Field(None, description="detection set whose boxes are the proposals")
    checkpoint: FileId | None = Field(None, description="fpointnet_checkpoint file id (default: the latest)")
    method: Literal["fpointnet"] = "fpointnet"


SurveyRef = Annotated[int, Field(ge=1, le=2**31 - 1)]
JobRef = Annotated[int, Field(ge=1, le=2**31 - 1)]


class CompareParams(_Params):
    """Change between two surveys of a site. The job is submitted on the LATER survey; `from_survey` names
    the earlier one. Each side's colonies are its current result at submission (`from_job` / `to_job`,
    filled in by the API when not given)."""

    from_survey: SurveyRef = Field(..., description="id of the earlier survey of the same site")
    from_job: JobRef | None = Field(None, description="the earlier survey's result job (default: its current result)")
    to_job: JobRef | None = Field(None, description="this survey's result job (default: its current result)")
    method: Literal["surface", "area"] = Field(
        "surface", description="same/grow/shrink from the registered surfaces and labels, or from the facet "
                               "sets' area ratio against `threshold` (docs/change.md)")
    threshold: float = Field(1.05, gt=1, le=10, description="with method area: ratio above which a colony grew")
    tol: float = Field(0.03, gt=0, le=10, description="distance (the earlier survey's mesh units) within which "
                                                      "two colonies' surfaces overlap")
    registration: Literal["auto", "icp", "markers"] = Field(
        "auto", description="register the later survey onto the earlier by ICP on the meshes, or by the markers "
                            "both camera files carry (>= 3 shared labels, refined by ICP); auto: markers when shared")


class ProbeParams(_Params):
    """Internal diagnostic kind (tests, bench); the API does not accept it."""

    steps: int = Field(10, ge=1, le=100_000)
    seconds: float = Field(0.0, ge=0, le=3600)
    fail: str | None = None


def stored(params: BaseModel) -> dict:
    """What the job row keeps: the JSON of the model, without unset optional values."""
    return params.model_dump(mode="json", exclude_none=True)
