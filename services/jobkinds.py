"""The job kinds: one declaration per kind (`KINDS`), from which everything that lists kinds derives.

A declaration names the kind's typed params model (services/job_params.py), its queue rule, its time limits,
what it needs from the survey, whether its colonies become the survey's result, and whether the API accepts
it. From `KINDS` come the API's submission body `JobCreate` (one `<Kind>Job` model per public kind, OpenAPI
included) and its `kind` values (services/api/schemas.py), the typed params the worker hands a handler
(`parse_params`), the readiness checks (services/api/requirements.py interprets `needs`), the result kinds
(services/store/current.py), the worker's routing and time limits (services/worker/app.py) and the CLI's
`--kind` choices. The handler is the one part declared elsewhere: each module of services/worker/handlers
registers its function against its kind (services/worker/kind_handlers.py), because the store and the API
import this module and must not import the worker. Adding a kind: a declaration here, its params model,
and a handler module.

The jobs table's `kind` column is a plain string without a check constraint (migrations/): `PUBLIC_KINDS` are
the values the API writes; `probe` rows are written directly by tests and benchmarks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Callable, Literal, Union

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError, create_model

from services.job_params import (CompareParams, DetectParams, EvaluateParams, FpointnetParams, LiftParams,
                                 PipelineParams, ProbeParams, TrainDetectorParams, TrainFpointnetParams)

Queue = Literal["cpu", "gpu"]

# What a kind can need from a survey; services/api/requirements.py says what each one checks. A file kind's
# name: one such file; "labelled mesh": a mesh with facet labels; "labelled mesh for the method": a mesh, with
# labels when the lifting method reads them; "aligned images": an aligned camera names an uploaded image;
# "detections or detector": the named detection set, else any set or a detector checkpoint; "detections":
# the named set, else any; "usable set": the set the job would lift names an uploaded image with an aligned
# camera; "usable set unless detecting": the same, unless the survey has a detector checkpoint to detect with.
Need = Literal["mesh", "cameras", "images", "annotations", "detector_checkpoint", "fpointnet_checkpoint",
               "truth_face_colony", "truth_colonies", "labelled mesh", "labelled mesh for the method",
               "aligned images", "detections or detector", "detections", "usable set", "usable set unless detecting"]

HOUR = 3600


def gpu_when_detecting(params: LiftParams) -> Queue:
    """A pipeline (or evaluation) that runs a detector first needs the GPU; one that lifts a stored set does not."""
    return "gpu" if params.runs_detector else "cpu"


@dataclass(frozen=True)
class JobKindSpec:
    name: str
    params: type[BaseModel]
    # `cpu`/`gpu`, or a rule over the typed params
    queue: Queue | Callable[[Any], Queue]
    # soft, hard (seconds): the soft limit raises inside the task (the job ends `failed`, readable); the
    # hard limit kills the pool process. REEFLIFT_TIME_LIMITS overrides them (services/worker/app.py).
    time_limits: tuple[int, int]
    needs: tuple[Need, ...]
    # its colonies become the survey's current result, so a submission says what becomes of reviewers' edits
    result: bool = False
    # its job stores colonies (with `result`, or an evaluation's): the web page links its result and colony views
    colonies: bool = False
    # tests and benchmarks only: the API does not accept it
    internal: bool = False

    def queue_for(self, params: dict | None) -> Queue:
        """The queue of a job of this kind with stored `params`; params that do not parse go to `cpu`, whose
        worker fails the job naming the field (no GPU is needed to say so)."""
        if isinstance(self.queue, str):
            return self.queue
        try:
            return self.queue(parse_params(self.name, params))
        except ValidationError:
            return "cpu"


_DECLARED = (
    JobKindSpec("pipeline", PipelineParams, gpu_when_detecting, (6 * HOUR, 6 * HOUR + 300), result=True, colonies=True,
            needs=("labelled mesh for the method", "cameras", "images", "aligned images", "detections or detector",
                   "usable set unless detecting")),
    JobKindSpec("evaluate", EvaluateParams, gpu_when_detecting, (2 * HOUR, 2 * HOUR + 300), colonies=True,
            needs=("labelled mesh", "cameras", "images", "aligned images", "detections or detector",
                   "usable set unless detecting", "annotations")),
    JobKindSpec("detect", DetectParams, "gpu", (4 * HOUR, 4 * HOUR + 300),
            # the worker reads the survey (mesh, cameras, images) to know its images
            needs=("mesh", "images", "detector_checkpoint")),
    JobKindSpec("train_detector", TrainDetectorParams, "gpu", (24 * HOUR, 24 * HOUR + 600),
            needs=("images", "annotations")),
    JobKindSpec("train_fpointnet", TrainFpointnetParams, "gpu", (24 * HOUR, 24 * HOUR + 600),
            needs=("mesh", "cameras", "annotations", "truth_face_colony", "truth_colonies")),
    JobKindSpec("fpointnet", FpointnetParams, "gpu", (4 * HOUR, 4 * HOUR + 300), result=True, colonies=True,
            needs=("fpointnet_checkpoint", "detections", "mesh", "cameras", "aligned images", "usable set")),
    # this survey's side; the earlier survey and both results: services/api/changes.py
    JobKindSpec("compare", CompareParams, "cpu", (2 * HOUR, 2 * HOUR + 300), needs=("mesh", "cameras")),
    # a diagnostic: sleeps, reports progress
    JobKindSpec("probe", ProbeParams, "cpu", (600, 660), needs=(), internal=True),
)
KINDS: dict[str, JobKindSpec] = {k.name: k for k in _DECLARED}
PUBLIC_KINDS: tuple[str, ...] = tuple(k.name for k in _DECLARED if not k.internal)
"""The kinds the API accepts and writes to the jobs table."""


def job_kind(name: str) -> JobKindSpec:
    try:
        return KINDS[name]
    except KeyError:
        raise LookupError(f"no job kind {name!r} (services/jobkinds.py declares {', '.join(KINDS)})") from None


def parse_params(kind: str, params: dict | None) -> BaseModel:
    """The typed params of a stored job (pydantic.ValidationError, located at the field, when they do not fit)."""
    return job_kind(kind).params.model_validate(dict(params or {}))


def params_model(kind: str) -> type[BaseModel] | None:
    """The typed params model of a public job kind (None for an unknown or internal kind)."""
    spec = KINDS.get(kind)
    return None if spec is None or spec.internal else spec.params


class _Job(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


CARRY_EDITS = ("when the survey's current result has reviewers' edits: true re-applies them to this job's result, "
               "false leaves them with the old result; null (default) refuses the job with 409")


def _submission(spec: JobKindSpec) -> type[_Job]:
    """`<Kind>Job`: the body of a submission of `spec`'s kind (params default to the model's defaults unless
    the model has a required field)."""
    required = any(f.is_required() for f in spec.params.model_fields.values())
    fields: dict[str, Any] = {
        "kind": (Literal[spec.name], ...),
        "params": (spec.params, ...) if required else (spec.params, Field(default_factory=spec.params))}
    if spec.result:
        fields["carry_edits"] = (bool | None, Field(None, description=CARRY_EDITS))
    return create_model("".join(w.capitalize() for w in spec.name.split("_")) + "Job", __base__=_Job, **fields)


_SUBMISSIONS = {name: _submission(KINDS[name]) for name in PUBLIC_KINDS}
_UnknownKind = create_model(
    "_UnknownKind", __base__=_Job, __doc__="Matched when `kind` is missing or unknown, so that the error names the "
                                           "`kind` field.",
    kind=(Literal[PUBLIC_KINDS], ...), params=(dict[str, Any], Field(default_factory=dict)))


def _kind_tag(v: Any) -> str:
    kind = v.get("kind") if isinstance(v, dict) else getattr(v, "kind", None)
    return kind if isinstance(kind, str) and kind in _SUBMISSIONS else "unknown"


JobCreate = Annotated[Union[tuple(Annotated[m, Tag(k)] for k, m in _SUBMISSIONS.items())
                            + (Annotated[_UnknownKind, Tag("unknown")],)],
                      Discriminator(_kind_tag),
                      Field(json_schema_extra={"examples": [
                          {"kind": "pipeline", "params": {"method": "consensus", "tau_merge": 0.5, "detections": "yolo"}}]})]
"""The body of POST /surveys/{id}/jobs."""
