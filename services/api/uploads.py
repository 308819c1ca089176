"""Uploads per survey. Each file is validated as it lands; refused files answer 4xx naming the file and the
problem; usable files with problems are stored with `warnings`.

Re-upload replaces: a survey keeps only its latest mesh (+labels), cameras, annotations, checkpoint of each
kind and truth file of each kind; images are replaced by name; detection sets by set name. Replaced rows are
deleted (no history); their blobs are removed unless another survey file has the same content.
"""
from __future__ import annotations

import shutil
from typing import Literal

from fastapi import APIRouter, HTTPException, Query
from sqlalchemy import delete, insert, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from core.io.archive import expansion_limit, extract_entry
from services.api.deps import SessionDep, SettingsDep, StoreDep, UploadForm, WritableSurvey
from services.api.schemas import UploadOut
from services.api.surveys import gc_blobs
from services.api.uploading import UploadedPart
from services.store import validation as v
from services.store.files import LocalFileStore, TempBlob
from services.store.projects import (extract_project_mesh, project_frame, project_kind, refuse_psx,
                                     validate_project_cameras)
from services.store.models import Detection, DetectionLift, Survey, SurveyFile
from core.units import unknown_scale_warning
from services.api.schemas import SurveyFileOut

router = APIRouter(tags=["uploads"])

_ERRORS = {
    400: {"description": "malformed multipart body"},
    409: {"description": "the survey is archived (or the detection set is used by a job)"},
    413: {"description": "larger than REEFLIFT_MAX_UPLOAD_BYTES"},
    415: {"description": "not multipart/form-data"},
    422: {"description": "the file does not validate: `{\"detail\": {\"file\", \"element\", \"problem\"}}`"},
}


def multipart_body(fields: dict[str, str], required: list[str], arrays: tuple[str, ...] = (),
                   texts: dict[str, str] | None = None) -> dict:
    props = {}
    for name, desc in fields.items():
        if name in arrays:
            props[name] = {"type": "array", "items": {"type": "string", "format": "binary"}, "description": desc}
        else:
            props[name] = {"type": "string", "format": "binary", "description": desc}
    for name, desc in (texts or {}).items():
        props[name] = {"type": "string", "maxLength": 200, "description": desc}
    schema = {"type": "object", "properties": props}
    if required:
        schema["required"] = required
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": schema}}}}


def _row(survey: Survey, kind: str, name: str, temp: TempBlob, original: str, meta: dict, warnings: list[str]) -> dict:
    return {"survey_id": survey.id, "kind": kind, "name": name, "original_name": original[:500],
            "sha256": temp.sha256, "size": temp.size, "meta": meta, "warnings": warnings}


def _save(session: Session, store: LocalFileStore, survey: Survey, rows: list[tuple[dict, TempBlob]],
          replace: list, old: list | None = None) -> tuple[list[SurveyFile], int]:
    """Move the temporary files into the store, insert their rows, delete the rows they replace (those
    matching `replace`, or the (id, sha256) rows in `old` when the caller selected them itself).

    Concurrent uploads of the same file serialize on the unique (survey_id, kind, name) index: one commits, the
    others answer 409 (also when the row they would replace was stored after they began: `files_seen`)."""
    if old is None:
        old = session.execute(select(SurveyFile.id, SurveyFile.sha256).where(
            SurveyFile.survey_id == survey.id, *replace)).all() if replace else []
    if any(r.id > getattr(survey, "files_seen", r.id) for r in old):
        raise _concurrent(rows)
    objs = [SurveyFile(**r) for r, _ in rows]
    with store.guard():  # no collector removes these blobs before the rows naming them are committed
        for _, temp in rows:
            store.commit(temp)
        ids = [r.id for r in old]
        for i in range(0, len(ids), 500):
            session.execute(delete(SurveyFile).where(SurveyFile.id.in_(ids[i:i + 500])))
        session.add_all(objs)
        try:
            session.commit()
        except IntegrityError:
            session.rollback()
            conflict = True
        else:
            conflict = False
    if conflict:
        gc_blobs(session, store, {r["sha256"] for r, _ in rows})  # committed above, named by no row now
        raise _concurrent(rows)
    gc_blobs(session, store, {r.sha256 for r in old} - {o.sha256 for o in objs})
    return objs, len(old)


def _concurrent(rows: list[tuple[dict, TempBlob]]) -> HTTPException:
    names = ", ".join(sorted({r["name"] for r, _ in rows})[:5])
    return HTTPException(409, detail=f"another upload of {names} to this survey finished while this one was "
                                     "sent; nothing of this upload was stored (send it again to replace that one)")


def _out(survey: Survey, objs: list[SurveyFile], replaced: int, warnings: list[str], skipped=()) -> UploadOut:
    return UploadOut(id=objs[0].id if objs else None, survey_id=survey.id,
                     files=[SurveyFileOut.model_validate(o) for o in objs], replaced=replaced,
                     skipped=list(skipped), warnings=warnings)


def _latest(session: Session, survey_id: int, kind: str) -> SurveyFile | None:
    return session.scalars(select(SurveyFile).where(SurveyFile.survey_id == survey_id, SurveyFile.kind == kind)
                           .order_by(SurveyFile.id.desc()).limit(1)).first()


def _image_names(session: Session, survey_id: int) -> list[str]:
    return list(session.scalars(select(SurveyFile.name).where(SurveyFile.survey_id == survey_id, SurveyFile.kind == "images")))


# ------------------------------------------------------------------------------------------- mesh
@router.put("/surveys/{survey_id}/mesh", response_model=UploadOut, summary="Upload the mesh (+ per-face labels)",
            responses=_ERRORS, openapi_extra=multipart_body(
                {"file": "mesh: PLY (face property `label`), OBJ, OFF, or a Metashape project archive (.psz: "
                         "its chunk's mesh, extracted in the cameras' frame)",
                 "labels": "optional per-face labels sidecar (.txt, .csv or .npy), one per face"}, ["file"],
                texts={"chunk": "a .psz's chunk label (default: its active chunk)",
                       "frame": "a .psz's frame id (needed for a multi-frame chunk)"}))
def put_mesh(survey: WritableSurvey, form: UploadForm, session: SessionDep, store: StoreDep,
             settings: SettingsDep) -> UploadOut:
    mesh = form.one("file")
    labels = form.one("labels", required=False)
    chunk = None
    if project_kind(mesh.filename):  # a Metashape archive: its chunk's mesh is what is stored
        frame = project_frame(form.fields, mesh.filename)
        mesh, chunk = _project_mesh(mesh, form.fields.get("chunk") or None, store, settings, frame)
        form.files["file"] = [mesh]  # removed with the form's other temporary files unless it is stored
    meta, warnings = v.validate_mesh(mesh.temp.path, mesh.filename, labels.temp.path if labels else None,
                                     labels.filename if labels else None)
    if chunk is not None:
        meta["chunk"] = chunk
        if frame is not None:
            meta["frame"] = frame
    for kind in ("truth_face_colony", "truth_face_labels"):
        t = _latest(session, survey.id, kind)
        if t is not None and t.meta.get("length") != meta["n_faces"]:
            warnings.append(f"{t.original_name}: {t.meta.get('length')} values but the new mesh has {meta['n_faces']} faces")
    rows = [(_row(survey, "mesh", "mesh", mesh.temp, mesh.filename, meta, warnings), mesh.temp)]
    if labels is not None:
        rows.append((_row(survey, "labels", "labels", labels.temp, labels.filename, {"n_faces": meta["n_faces"]}, []),
                     labels.temp))
    objs, replaced = _save(session, store, survey, rows, [SurveyFile.kind.in_(["mesh", "labels"])])
    return _out(survey, objs, replaced, warnings)


def _project_mesh(part: UploadedPart, chunk: str | None, store: LocalFileStore, settings,
                  frame: int | None = None) -> tuple[UploadedPart, str]:
    """(the mesh of a .psz's chunk, extracted in the world frame into a new temporary file that replaces the
    upload; the chunk's label)."""
    refuse_psx(part.filename)
    scratch = store.new_temp_dir()
    try:
        label = extract_project_mesh(part.temp.path, part.filename, chunk, scratch / "mesh.ply",
                                     settings.max_upload_bytes, frame)
        temp = store.new_temp("mesh.ply")
        with open(scratch / "mesh.ply", "rb") as fh:
            for block in v.iter_chunks(fh):
                temp.write(block)
        temp.close()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    part.temp.discard()
    return UploadedPart("file", f"{part.filename}:mesh.ply", "application/octet-stream", temp), label


# ---------------------------------------------------------------------------------------- cameras
@router.put("/surveys/{survey_id}/cameras", response_model=UploadOut, summary="Upload the cameras",
            responses=_ERRORS, openapi_extra=multipart_body(
                {"file": "Metashape XML or project archive (.psz), a zip/tar of a COLMAP model, or reeflift "
                         "camera JSON"}, ["file"], texts={"chunk": "a .psz's chunk label (default: its active chunk)",
                                         "frame": "a .psz's frame id (needed for a multi-frame chunk)"}))
def put_cameras(survey: WritableSurvey, form: UploadForm, session: SessionDep, store: StoreDep,
                settings: SettingsDep) -> UploadOut:
    part = form.one("file")
    chunk = form.fields.get("chunk") or None
    if project_kind(part.filename):
        refuse_psx(part.filename)
        meta, warnings = validate_project_cameras(part.temp.path, part.filename, _image_names(session, survey.id),
                                                  chunk, settings.max_upload_bytes,
                                                  project_frame(form.fields, part.filename))
    elif chunk is not None or form.fields.get("frame"):
        raise v.UploadError(part.filename, "chunk" if chunk is not None else "frame",
                            "a chunk or frame can only be chosen in a Metashape project (.psz)")
    else:
        meta, warnings = v.validate_cameras(part.temp.path, part.filename, _image_names(session, survey.id))
    scale_note = _take_camera_scale(survey, meta, part.filename)  # not stored: the scale may change later
    rows = [(_row(survey, "cameras", "cameras", part.temp, part.filename, meta, warnings), part.temp)]
    objs, replaced = _save(session, store, survey, rows, [SurveyFile.kind == "cameras"])
    return _out(survey, objs, replaced, warnings + scale_note)


def _take_camera_scale(survey: Survey, meta: dict, filename: str) -> list[str]:
    """The survey's scale follows its camera file, unless the user set one (PATCH / POST metres_per_unit).
    New cameras without a scale drop a scale that came from the old camera file (a new alignment has its
    own frame)."""
    scale = meta.get("metres_per_unit")
    if survey.metres_per_unit_source == "user":
        if scale is not None and scale != survey.metres_per_unit:
            return [f"{filename}: carries {scale:g} m per unit; the survey keeps the {survey.metres_per_unit:g} "
                    "set by the user (PATCH metres_per_unit to change it)"]
        return []
    survey.metres_per_unit = scale
    source = meta.get("metres_per_unit_source") if scale is not None else None
    survey.metres_per_unit_source = source[:200] if source else None
    return [] if scale is not None else [unknown_scale_warning(filename)]


# ----------------------------------------------------------------------------------------- images
def _camera_labels(session: Session, survey_id: int) -> set[str] | None:
    cams = _latest(session, survey_id, "cameras")
    if cams is None:
        return None
    m = cams.meta or {}
    # a project's photo file names name images too (its cameras may be labelled otherwise)
    return set(m.get("labels", [])) | set(m.get("unaligned", [])) | set(m.get("disabled", [])) | \
        set((m.get("photos") or {}).values())


@router.post("/surveys/{survey_id}/images", response_model=UploadOut, status_code=201,
             summary="Upload images: repeated `files`, or one zip/tar `archive`",
             description="Image names are file base names; a camera must name each image (label == name or stem) "
                         "once cameras are uploaded. Archives with absolute paths, `..`, links, special files or "
                         "duplicate names are refused. Same-named images replace earlier ones.",
             responses=_ERRORS, openapi_extra=multipart_body(
                 {"files": "image files (JPEG, PNG, TIFF)", "archive": "one zip or tar(.gz/.bz2/.xz) of images"},
                 [], arrays=("files",)))
def post_images(survey: WritableSurvey, form: UploadForm, session: SessionDep, store: StoreDep,
                settings: SettingsDep) -> UploadOut:
    parts: list[UploadedPart] = form.files.get("files", [])
    archive = form.one("archive", required=False)
    if not parts and archive is None:
        raise v.UploadError("files", "form", "send images as repeated `files` fields or one `archive`")
    if parts and archive is not None:
        raise v.UploadError("archive", "form", "send either `files` or one `archive`, not both")
    labels = _camera_labels(session, survey.id)
    warnings = [] if labels is not None else ["no cameras uploaded yet: image names were not checked against cameras"]
    staged: list[tuple[str, TempBlob, str, str | None]] = []  # (name, temp, original, camera)
    skipped: list[str] = []
    extracted: list[TempBlob] = []
    images: dict[str, dict] = {}  # name -> {format, width, height}, decoded before anything is stored
    try:
        if parts:
            seen: set[str] = set()
            for p in parts:
                name = v.check_image_name(p.filename)
                if name in seen:
                    raise v.UploadError(name, "filename", "the same image name twice in one upload")
                seen.add(name)
                images[name] = v.check_image(p.temp.path, name)
                staged.append((name, p.temp, p.filename, v.check_image_camera(name, labels)))
        else:
            arc = v.open_image_archive(archive.temp.path, archive.filename)
            try:
                skipped = arc.skipped
                if not arc.entries:
                    raise v.UploadError(archive.filename, "archive", "no image entries in the archive")
                cams = {e.name: v.check_image_camera(e.name, labels) for e in arc.entries}
                limit = expansion_limit(arc, archive.filename, archive.temp.size, settings.max_upload_bytes)
                budget = limit
                for e in arc.entries:
                    temp = store.new_temp(e.name)
                    extracted.append(temp)
                    budget -= extract_entry(arc, e, archive.filename, temp, budget, limit)
                    temp.close()
                    images[e.name] = v.check_image(temp.path, e.name)
                    staged.append((e.name, temp, f"{archive.filename}:{e.name}", cams[e.name]))
            finally:
                arc.close()
        names = [s[0] for s in staged]
        rows = [(_row(survey, "images", n, t, o, {**images[n], **({"camera": c} if c else {})}, []), t)
                for n, t, o, c in staged]
        objs, replaced = _save_images(session, store, survey, rows, names)
    except BaseException:
        for t in extracted:
            t.discard()
        raise
    return _out(survey, objs, replaced, warnings, skipped)


def _save_images(session, store, survey, rows, names):
    """Images replace earlier uploads of the same names (selected in batches: SQL IN lists stay short)."""
    old = []
    for i in range(0, len(names), 500):
        old += session.execute(select(SurveyFile.id, SurveyFile.sha256).where(
            SurveyFile.survey_id == survey.id, SurveyFile.kind == "images", SurveyFile.name.in_(names[i:i + 500]))).all()
    return _save(session, store, survey, rows, [], old=old)


# ------------------------------------------------------------------------------------ annotations
@router.put("/surveys/{survey_id}/annotations", response_model=UploadOut, summary="Upload COCO instance annotations",
            responses=_ERRORS, openapi_extra=multipart_body({"file": "COCO instances JSON"}, ["file"]))
def put_annotations(survey: WritableSurvey, form: UploadForm, session: SessionDep, store: StoreDep) -> UploadOut:
    part = form.one("file")
    meta, warnings = v.validate_annotations(part.temp.path, part.filename, _image_names(session, survey.id))
    rows = [(_row(survey, "annotations", "annotations", part.temp, part.filename, meta, warnings), part.temp)]
    objs, replaced = _save(session, store, survey, rows, [SurveyFile.kind == "annotations"])
    return _out(survey, objs, replaced, warnings)


# ------------------------------------------------------------------------------------------ split
@router.put("/surveys/{survey_id}/split", response_model=UploadOut, summary="Upload the train/test split",
            responses=_ERRORS, openapi_extra=multipart_body({"file": 'JSON {"train": [image names], "test": [...]}'},
                                                            ["file"]))
def put_split(survey: WritableSurvey, form: UploadForm, session: SessionDep, store: StoreDep) -> UploadOut:
    part = form.one("file")
    meta, warnings = v.validate_split(part.temp.path, part.filename, _image_names(session, survey.id))
    rows = [(_row(survey, "split", "split", part.temp, part.filename, meta, warnings), part.temp)]
    objs, replaced = _save(session, store, survey, rows, [SurveyFile.kind == "split"])
    return _out(survey, objs, replaced, warnings)


# ------------------------------------------------------------------------------------- detections
@router.post("/surveys/{survey_id}/detections", response_model=UploadOut, status_code=201,
             summary="Upload a named detection set (COCO results)", responses=_ERRORS,
             openapi_extra=multipart_body({"file": "COCO results JSON: [{image_id, category_id, bbox, score}]"}, ["file"]))
def post_detections(survey: WritableSurvey, form: UploadForm, session: SessionDep, store: StoreDep,
                    name: str = Query(..., min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
                                      description="detection set name", examples=["yolo"])) -> UploadOut:
    part = form.one("file")
    used = session.scalar(select(DetectionLift.id).join(Detection, Detection.id == DetectionLift.detection_id)
                          .where(Detection.survey_id == survey.id, Detection.set_name == name).limit(1))
    if used is not None:
        raise HTTPException(409, detail=f"detection set {name!r} was used by a job; upload under a new name")
    ann = _latest(session, survey.id, "annotations")
    cams = _latest(session, survey.id, "cameras")
    images = _image_names(session, survey.id)
    cam_meta = cams.meta if cams is not None else None
    if ann is not None and store.exists(ann.sha256):
        with store.materialize(ann.sha256, ".json") as ann_path:
            meta, warnings, dets = v.validate_detections(part.temp.path, part.filename, ann_path, images, cam_meta)
    else:
        meta, warnings, dets = v.validate_detections(part.temp.path, part.filename, None, images, cam_meta)
    rows = [(_row(survey, "detections", name, part.temp, part.filename, meta, warnings), part.temp)]
    session.execute(delete(Detection).where(Detection.survey_id == survey.id, Detection.set_name == name))
    if dets:
        batch = [{"survey_id": survey.id, "set_name": name, "image_name": d.image_name[:500], "class_id": d.class_id,
                  "class_name": (d.class_name or None) and d.class_name[:200], "x0": d.box[0], "y0": d.box[1],
                  "x1": d.box[2], "y1": d.box[3], "score": d.score} for d in dets]
        for i in range(0, len(batch), 5000):
            session.execute(insert(Detection), batch[i:i + 5000])
    objs, replaced = _save(session, store, survey, rows,
                           [SurveyFile.kind == "detections", SurveyFile.name == name])
    return _out(survey, objs, replaced, warnings)


# ------------------------------------------------------------------------------------ checkpoints
@router.put("/surveys/{survey_id}/checkpoints", response_model=UploadOut, summary="Upload a model checkpoint",
            responses=_ERRORS, openapi_extra=multipart_body({"file": "torch checkpoint"}, ["file"]))
def put_checkpoint(survey: WritableSurvey, form: UploadForm, session: SessionDep, store: StoreDep,
                   kind: Literal["detector", "fpointnet"] = Query(..., description="which model")) -> UploadOut:
    part = form.one("file")
    meta, warnings = v.validate_checkpoint(part.temp.path, part.filename)
    fkind = f"{kind}_checkpoint"
    rows = [(_row(survey, fkind, fkind, part.temp, part.filename, meta, warnings), part.temp)]
    objs, replaced = _save(session, store, survey, rows, [SurveyFile.kind == fkind])
    return _out(survey, objs, replaced, warnings)


# ------------------------------------------------------------------------------------------ truth
_TRUTH = {"face_colony": "truth_face_colony", "face_labels": "truth_face_labels", "colonies": "truth_colonies"}


@router.put("/surveys/{survey_id}/truth", response_model=UploadOut, summary="Upload synthetic ground truth",
            responses=_ERRORS, openapi_extra=multipart_body(
                {"face_colony": "(F,) int64 .npy: true colony id per face (-1 substrate)",
                 "face_labels": "(F,) int64 .npy: true class per face",
                 "colonies": "colonies.json: [{id, class_id, class_name, aabb, ...}]"}, []))
def put_truth(survey: WritableSurvey, form: UploadForm, session: SessionDep, store: StoreDep) -> UploadOut:
    mesh = _latest(session, survey.id, "mesh")
    n_faces = mesh.meta.get("n_faces") if mesh is not None else None
    rows, warnings = [], []
    for field, kind in _TRUTH.items():
        part = form.one(field, required=False)
        if part is None:
            continue
        if field == "colonies":
            meta, w = v.validate_truth_colonies(part.temp.path, part.filename)
        else:
            meta, w = v.validate_truth_array(part.temp.path, part.filename, n_faces)
        warnings += w
        rows.append((_row(survey, kind, kind, part.temp, part.filename, meta, w), part.temp))
    if not rows:
        raise v.UploadError("face_colony", "form", "send at least one of `face_colony`, `face_labels`, `colonies`")
    kinds = [r["kind"] for r, _ in rows]
    objs, replaced = _save(session, store, survey, rows, [SurveyFile.kind.in_(kinds)])
    return _out(survey, objs, replaced, warnings)
