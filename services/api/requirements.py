"""What a survey has, and what each job kind still needs (survey summary and job submission)."""
from __future__ import annotations

from dataclasses import dataclass, field

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.store.models import JOB_KINDS, Detection, SurveyFile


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
    from services.store.validation import camera_for, camera_for_meta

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


def missing_for(kind: str, c: SurveyContents, detections: str | None = None, method: str | None = None) -> list[str]:
    """The survey's gaps for a job of `kind` ([] when it can run). `method`: the pipeline job's lifting
    method (None: the default, consensus); refine1/refine2 need facet labels, base and consensus do not."""
    gaps: list[str] = []

    def need(k: str, label: str | None = None) -> None:
        if not c.has(k):
            gaps.append(label or k)

    def mesh_with_labels() -> None:
        if not c.has("mesh"):
            gaps.append("mesh")
        elif not c.mesh_has_labels:
            gaps.append("mesh labels")

    def dets_named() -> bool:
        if detections is not None and detections not in c.detection_sets:
            gaps.append(f"detection set {detections!r}")
            return True
        return False

    def cameras_name_images() -> None:
        if c.aligned_images is not None and not c.aligned_images:
            gaps.append(f"an aligned camera naming an uploaded image (the cameras name none of the "
                        f"{c.counts.get('images', 0)} uploaded images)")

    def set_names_images(uses_detector: bool) -> None:
        """The set the job would lift (named, else the latest) must name an uploaded image with a camera."""
        name = detections if detections is not None else (
            c.detection_sets[-1] if c.detection_sets and not uses_detector else None)
        if name is not None and name in c.detection_sets and not c.set_usable_images.get(name, 0) \
                and c.has("images"):
            gaps.append(f"detection set {name!r} names no uploaded image with an aligned camera")

    if kind in ("pipeline", "evaluate"):
        if kind == "evaluate" or method in LABELLED_METHODS:
            mesh_with_labels()
        else:
            need("mesh")
        need("cameras")
        need("images")
        cameras_name_images()
        if not dets_named() and not c.detection_sets and not c.has("detector_checkpoint"):
            gaps.append("detections or detector_checkpoint")
        set_names_images(c.has("detector_checkpoint"))
        if kind == "evaluate":
            need("annotations")
    elif kind == "detect":
        need("mesh")  # the worker reads the survey (mesh, cameras, images) to know its images
        need("images")
        need("detector_checkpoint")
    elif kind == "train_detector":
        need("images")
        need("annotations")
    elif kind == "train_fpointnet":
        need("mesh")
        need("cameras")
        need("annotations")
        need("truth_face_colony", "truth face_colony")
        need("truth_colonies", "truth colonies")
    elif kind == "compare":  # this survey's side; the earlier survey and both results: services/api/changes.py
        need("mesh")
        need("cameras")
    elif kind == "fpointnet":
        need("fpointnet_checkpoint")
        if not dets_named() and not c.detection_sets:
            gaps.append("detections")
        need("mesh")
        need("cameras")
        cameras_name_images()
        set_names_images(False)
    return gaps


def all_missing(c: SurveyContents) -> dict[str, list[str]]:
    return {k: missing_for(k, c) for k in JOB_KINDS}
