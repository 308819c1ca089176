"""What a survey has, and what each job kind still needs (survey summary and job submission)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.jobkinds import PUBLIC_KINDS, Need, job_kind
from services.store.models import Detection, SurveyFile
from services.store.validation import camera_for, camera_for_meta


@dataclass
class SurveyContents:
    counts: dict[str, int] = field(default_factory=dict)
    mesh_has_labels: bool = False
    n_faces: int | None = None
    detection_sets: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    # Uploaded images an aligned camera names (None: no cameras or no images to compare yet).
    aligned_images: set[str] | None = None
    # Detection set -> how many of the images it names are uploaded and named by an aligned camera.
    set_usable_images: dict[str, int] = field(default_factory=dict)

    def has(self, kind: str) -> bool:
        return self.counts.get(kind, 0) > 0


def survey_contents(session: Session, survey_id: int) -> SurveyContents:
    c = SurveyContents()
    for kind, n in session.execute(
        select(SurveyFile.kind, func.count()).where(SurveyFile.survey_id == survey_id).group_by(SurveyFile.kind)
    ):
        c.counts[kind] = int(n)
    non_image = session.scalars(
        select(SurveyFile).where(SurveyFile.survey_id == survey_id, SurveyFile.kind != "images").order_by(SurveyFile.id)
    ).all()
    for f in non_image:
        c.warnings.extend(f.warnings or [])
        if f.kind == "mesh":
            c.mesh_has_labels = bool((f.meta or {}).get("has_labels"))
            c.n_faces = (f.meta or {}).get("n_faces")
        elif f.kind == "detections":
            c.detection_sets.append(f.name)
    cams = next((f for f in non_image if f.kind == "cameras"), None)

    names = session.scalars(
        select(SurveyFile.name).where(SurveyFile.survey_id == survey_id, SurveyFile.kind == "images")
    ).all() if c.has("images") else []
    if cams is not None and names:
        labels = set((cams.meta or {}).get("labels", []))
        by_image = {n: camera_for_meta(n, cams.meta) for n in names}  # project photos name images too
        covered = set(by_image.values())
        c.aligned_images = {n for n, cam in by_image.items() if cam is not None}
        lonely = sorted(labels - covered)
        if lonely:
            shown = ", ".join(lonely[:10]) + (f" (+{len(lonely) - 10} more)" if len(lonely) > 10 else "")
            c.warnings.append(f"cameras: {len(lonely)} aligned camera(s) with no uploaded image: {shown}")
    if c.detection_sets:
        usable = c.aligned_images if c.aligned_images is not None else set(names)
        for set_name, image_name in session.execute(
            select(Detection.set_name, Detection.image_name).where(Detection.survey_id == survey_id).distinct()
        ):
            hit = camera_for(str(image_name), usable) is not None
            c.set_usable_images[set_name] = c.set_usable_images.get(set_name, 0) + int(hit)
    return c


LABELLED_METHODS = ("refine1", "refine2")  # the methods that read facet labels (base/consensus: mesh geometry)
_FILE_LABELS = {"truth_face_colony": "truth face_colony", "truth_colonies": "truth colonies"}


@dataclass
class _Ask:
    """One readiness question: survey contents `c`, the detection set a job names and its lifting method."""

    c: SurveyContents
    detections: str | None
    method: str | None

    def file(self, kind: str) -> list[str]:
        return [] if self.c.has(kind) else [_FILE_LABELS.get(kind, kind)]

    def labelled_mesh(self) -> list[str]:
        if not self.c.has("mesh"):
            return ["mesh"]
        return [] if self.c.mesh_has_labels else ["mesh labels"]

    def labelled_mesh_for_method(self) -> list[str]:
        return self.labelled_mesh() if self.method in LABELLED_METHODS else self.file("mesh")

    def named_set(self) -> list[str]:
        """The named detection set, when it is not the survey's."""
        missing = self.detections is not None and self.detections not in self.c.detection_sets
        return [f"detection set {self.detections!r}"] if missing else []

    def detections_or_detector(self) -> list[str]:
        if self.detections is not None or self.c.detection_sets or self.c.has("detector_checkpoint"):
            return self.named_set()
        return ["detections or detector_checkpoint"]

    def any_detections(self) -> list[str]:
        if self.detections is not None or self.c.detection_sets:
            return self.named_set()
        return ["detections"]

    def aligned_images(self) -> list[str]:
        c = self.c
        if c.aligned_images is not None and not c.aligned_images:
            return [f"an aligned camera naming an uploaded image (the cameras name none of the "
                    f"{c.counts.get('images', 0)} uploaded images)"]
        return []

    def usable_set(self, uses_detector: bool = False) -> list[str]:
        """The set the job would lift (named, else the latest) must name an uploaded image with a camera."""
        c = self.c
        name = self.detections if self.detections is not None else (
            c.detection_sets[-1] if c.detection_sets and not uses_detector else None)
        if name is not None and name in c.detection_sets and not c.set_usable_images.get(name, 0) \
                and c.has("images"):
            return [f"detection set {name!r} names no uploaded image with an aligned camera"]
        return []


_FILES = ("mesh", "cameras", "images", "annotations", "detector_checkpoint", "fpointnet_checkpoint",
          "truth_face_colony", "truth_colonies")
CHECKS: dict[Need, Callable[[_Ask], list[str]]] = {
    **{k: (lambda ask, k=k: ask.file(k)) for k in _FILES},
    "labelled mesh": _Ask.labelled_mesh,
    "labelled mesh for the method": _Ask.labelled_mesh_for_method,
    "aligned images": _Ask.aligned_images,
    "detections or detector": _Ask.detections_or_detector,
    "detections": _Ask.any_detections,
    "usable set": _Ask.usable_set,
    "usable set unless detecting": lambda ask: ask.usable_set(uses_detector=ask.c.has("detector_checkpoint")),
}
"""What each of services.jobkinds.Need checks: the gaps it finds ([] when it is met)."""


def missing_for(kind: str, c: SurveyContents, detections: str | None = None, method: str | None = None) -> list[str]:
    """The survey's gaps for a job of `kind` ([] when it can run), in the order of the kind's `needs`
    (services/jobkinds.py). `method`: the pipeline job's lifting method (None: the default, consensus);
    refine1/refine2 need facet labels, base and consensus do not."""
    ask = _Ask(c, detections, method)
    return [gap for need in job_kind(kind).needs for gap in CHECKS[need](ask)]


def all_missing(c: SurveyContents) -> dict[str, list[str]]:
    return {k: missing_for(k, c) for k in PUBLIC_KINDS}
