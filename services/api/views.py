"""What the web page draws, behind the same keys and lab checks as the rest of the API: who the key is, a decimated
copy of the survey mesh (cached per mesh and labels), the camera positions, and image crops of a colony's
detections."""
from __future__ import annotations

import io
import math
import os
import tempfile
import threading
from collections import OrderedDict
from pathlib import Path

from fastapi import APIRouter, HTTPException, Query, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from core.io.archive import extract_colmap_archive
from services.api.deps import (ColonyId, ReadKey, SessionDep, SettingsDep, StoreDep, SurveyId, load_colony,
                               load_survey)
from services.store.files import LocalFileStore, _suffix
from services.store.models import Detection, DetectionLift, Lab, SurveyFile
from core.io.cameras import load_cameras
from core.io.mesh import load_mesh
from core.io.viewmesh import MAGIC, pack_view_mesh
from core.lifting.measure import estimate_up
from core.meshview import decimate_for_view
from core.vocabulary import Vocabulary, load_vocabulary
from core.vocabulary import load_vocabulary
from services.jobkinds import params_model

router = APIRouter(tags=["views"])
VIEW_FACES = 200_000
# A facet budget is snapped up to one of these, so that a caller cannot make a cache file per integer.
VIEW_LEVELS = (50_000, 200_000, 1_000_000, 2_000_000)

# GET /view/cameras bodies by camera file (sha256, name, format, chunk): a stored file never changes, so its parse
# is kept for the process's last few files (602 cameras: 0.16 s a parse, which the 3D view's first frame waits on).
CAMERAS_CACHED = 8
_cameras_bodies: OrderedDict[tuple, dict] = OrderedDict()
_cameras_guard = threading.Lock()
_locks_guard = threading.Lock()
_tag_locks: dict[str, threading.Lock] = {}
_lab_locks: dict[int, threading.Lock] = {}


def view_level(faces: int) -> int:
    """The cached budget that serves a request for `faces` facets: the smallest level at least that large."""
    return next((level for level in VIEW_LEVELS if level >= faces), VIEW_LEVELS[-1])


def _lock(table: dict, key) -> threading.Lock:
    with _locks_guard:
        return table.setdefault(key, threading.Lock())


def _evict(cache_dir: Path, limit: int, keep: Path) -> None:
    """Remove the least recently used view files until the folder holds at most `limit` bytes (`keep`, the
    file just written, stays). Reads touch their file, so its time is the last use."""
    files = []
    for f in cache_dir.glob("view-*.bin"):
        try:
            st = f.stat()
        except FileNotFoundError:  # removed by another request meanwhile
            continue
        files.append((st.st_mtime, st.st_size, f))
    total = sum(size for _, size, _ in files)
    for _, size, f in sorted(files):
        if total <= limit:
            break
        if f == keep:
            continue
        f.unlink(missing_ok=True)
        total -= size


def _read_touched(path: Path) -> bytes | None:
    try:
        data = path.read_bytes()
        os.utime(path)
        return data
    except FileNotFoundError:  # evicted since it was found
        return None


def latest_file(session: Session, survey_id: int, kind: str, name: str | None = None) -> SurveyFile | None:
    q = select(SurveyFile).where(SurveyFile.survey_id == survey_id, SurveyFile.kind == kind)
    if name is not None:
        q = q.where(SurveyFile.name == name)
    return session.scalars(q.order_by(SurveyFile.id.desc()).limit(1)).first()


@router.get("/me", summary="The calling key's lab and role")
def whoami(session: SessionDep, key: ReadKey) -> dict:
    lab = session.get(Lab, key.lab_id)
    return {"lab_id": key.lab_id, "lab": lab.name if lab else None, "role": key.role, "can_write": key.can_write}


def load_stored_mesh(store: LocalFileStore, mesh: SurveyFile, labels: SurveyFile | None,
                     vocabulary: SurveyFile | None):
    """The stored mesh as a core Mesh, with its labels sidecar (read with the survey's vocabulary) when given."""
    with store.materialize(mesh.sha256, _suffix(mesh.original_name) or ".ply") as mesh_path:
        if labels is None:
            return load_mesh(mesh_path)
        with store.materialize(labels.sha256, _suffix(labels.original_name) or ".txt") as labels_path:
            vocab = None
            if vocabulary is not None:
                with store.materialize(vocabulary.sha256, ".json") as vocab_path:
                    vocab = load_vocabulary(vocab_path)
            return load_mesh(mesh_path, labels=labels_path, vocabulary=vocab)


def _view_mesh_bytes(store: LocalFileStore, mesh: SurveyFile, labels: SurveyFile | None,
                     vocabulary: SurveyFile | None, target: int, lab_id: int, cache_bytes: int) -> bytes:
    """The packed view mesh at budget `target` (a VIEW_LEVELS value), from the cache or built. A build holds
    its survey's lock (a second request for the same mesh waits for the file) and its lab's (one build at a
    time per lab), so one lab's builds never queue another lab's."""
    tag = f"{MAGIC.decode()}-{mesh.sha256}-{labels.sha256 if labels else 'none'}-{target}"
    cache = store.root / "cache" / f"view-{tag}.bin"
    if cache.is_file() and (data := _read_touched(cache)) is not None:
        return data
    with _lock(_tag_locks, tag), _lock(_lab_locks, lab_id):
        if cache.is_file() and (data := _read_touched(cache)) is not None:
            return data
        data = pack_view_mesh(decimate_for_view(load_stored_mesh(store, mesh, labels, vocabulary), target))
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, cache)
        _evict(cache.parent, cache_bytes, keep=cache)
        return data


@router.get("/surveys/{survey_id}/view/mesh", summary="A decimated copy of the survey mesh for the 3D view",
            response_class=Response, responses={200: {"content": {"application/octet-stream": {}}}},
            description="Binary, little-endian: `RLVM0002`, uint32 V, uint32 F, float64 origin[3] (mesh units), "
                        "float32 vertices[V*3] relative to the origin, uint32 faces[F*3], uint8 class[F], "
                        "uint32 source_face[F] (the survey mesh facet each view facet stands for: picks and "
                        "colony facets map through it). "
                        "Built once per mesh, labels and budget level (Open3D vertex clustering, then quadric "
                        "decimation) and cached; the cache is bounded (REEFLIFT_VIEW_CACHE_BYTES, least recently "
                        "used first out). `faces` is snapped up to one of "
                        f"{', '.join(f'{v:,}' for v in VIEW_LEVELS)} (`X-Reeflift-View-Faces` says which).")
def view_mesh(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey, settings: SettingsDep,
              faces: int = Query(VIEW_FACES, ge=1000, le=2_000_000, description="facet budget")) -> Response:
    survey = load_survey(session, key, survey_id)
    mesh = latest_file(session, survey.id, "mesh")
    if mesh is None:
        raise HTTPException(404, detail=f"survey {survey.id} has no mesh uploaded")
    level = view_level(faces)
    data = _view_mesh_bytes(store, mesh, latest_file(session, survey.id, "labels"),
                            latest_file(session, survey.id, "vocabulary"), level, key.lab_id,
                            settings.view_cache_bytes)
    return Response(data, media_type="application/octet-stream",
                    headers={"Cache-Control": "private, max-age=3600", "X-Reeflift-View-Faces": str(level)})


@router.get("/surveys/{survey_id}/view/cameras", summary="Camera positions and orientations for the 3D view",
            description="`up`: the survey's up in mesh coordinates, the one its measurements use "
                        "(`core.lifting.measure.estimate_up`: the camera file's reference system when it has one, "
                        "else the mean of the cameras' backward directions, else +z). The 3D view looks down it.")
def view_cameras(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey) -> dict:
    survey = load_survey(session, key, survey_id)
    f = latest_file(session, survey.id, "cameras")
    if f is None:
        return {"cameras": [], "up": [0.0, 0.0, 1.0]}
    return _cameras_body(store, f)


def _cameras_body(store: LocalFileStore, f: SurveyFile) -> dict:
    """GET /view/cameras's body for camera file `f`, parsed once per file (see CAMERAS_CACHED)."""
    meta = f.meta or {}
    key = (f.sha256, f.original_name, repr(meta.get("format")), repr(meta.get("chunk")))
    with _cameras_guard:
        if key in _cameras_bodies:
            _cameras_bodies.move_to_end(key)
            return _cameras_bodies[key]
    body = _parse_cameras_body(store, f)
    with _cameras_guard:
        _cameras_bodies[key] = body
        while len(_cameras_bodies) > CAMERAS_CACHED:
            _cameras_bodies.popitem(last=False)
    return body


def _parse_cameras_body(store: LocalFileStore, f: SurveyFile) -> dict:
    suffix = _suffix(f.original_name) or ".xml"
    if (f.meta or {}).get("format") == "colmap-archive":  # a zip/tar of a COLMAP model: read its folder
        with tempfile.TemporaryDirectory(dir=store.root) as tmp:
            cams = load_cameras(extract_colmap_archive(store.local_path(f.sha256), f.original_name, Path(tmp) / "model"))
    else:
        chunk = (f.meta or {}).get("chunk") if suffix.lower() == ".psz" else None
        with store.materialize(f.sha256, suffix) as path:
            cams = load_cameras(path, chunk=chunk)
    out = []
    for label, cam in sorted(cams.items()):
        k = cam.intrinsics
        out.append({"label": label, "pose": cam.pose.tolist(), "width": k.width, "height": k.height,
                    "fov_y_deg": math.degrees(2 * math.atan2(k.height / 2, k.fy))})
    up = estimate_up(cams.values(), camera_set_up=getattr(cams, "up", None))
    return {"units": "mesh", "cameras": out, "up": [float(v) for v in up]}


@router.get("/colonies/{colony_id}/crops/{detection_id}", summary="A JPEG crop of one of a colony's detections",
            response_class=Response, responses={200: {"content": {"image/jpeg": {}}}})
def colony_crop(colony_id: ColonyId, detection_id: ColonyId, session: SessionDep, store: StoreDep, key: ReadKey,
                margin: float = Query(0.15, ge=0, le=2, description="extra border, as a fraction of the box size"),
                size: int = Query(384, ge=32, le=2048, description="longest side of the returned image, pixels")):
    from PIL import Image

    from core.io.photo import read_region  # PIL is imported with the first crop, not at the API's start

    colony = load_colony(session, key, colony_id)
    det = session.execute(
        select(Detection).join(DetectionLift, DetectionLift.detection_id == Detection.id)
        .where(DetectionLift.colony_id == colony.id, Detection.id == detection_id)).scalars().first()
    if det is None:
        raise HTTPException(404, detail=f"detection {detection_id} does not support colony {colony_id}")
    img = latest_file(session, colony.survey_id, "images", det.image_name)
    if img is None or not store.exists(img.sha256):
        raise HTTPException(404, detail=f"image {det.image_name!r} is not uploaded")
    path = store.local_path(img.sha256)
    with Image.open(path) as im:  # the header: the image's size
        width, height = im.size
    w, h = det.x1 - det.x0, det.y1 - det.y0
    box = (max(0, math.floor(det.x0 - margin * w)), max(0, math.floor(det.y0 - margin * h)),
           min(width, math.ceil(det.x1 + margin * w)), min(height, math.ceil(det.y1 + margin * h)))
    if box[2] <= box[0] or box[3] <= box[1]:
        raise HTTPException(422, detail=f"detection {detection_id}'s box lies outside {det.image_name!r}")
    crop = read_region(path, box, size)
    buf = io.BytesIO()
    crop.save(buf, "JPEG", quality=85)
    return Response(buf.getvalue(), media_type="image/jpeg",
                    headers={"X-Crop-Box": ",".join(str(v) for v in box), "Cache-Control": "private, max-age=3600"})


@router.get("/surveys/{survey_id}/view/legend", summary="Class names and display colours of the survey's vocabulary")
def view_legend(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey) -> dict:
    survey = load_survey(session, key, survey_id)
    f = latest_file(session, survey.id, "vocabulary")
    if f is not None:
        with store.materialize(f.sha256, ".json") as path:
            vocab = load_vocabulary(path)
    else:
        vocab = Vocabulary.default()
    mesh = latest_file(session, survey.id, "mesh")
    return {"classes": [{"id": 0, "name": "substrate", "colour": [140, 128, 107]}]
            + [{"id": i, "name": vocab.name(i), "colour": list(vocab.colour(i))} for i in vocab.ids if i != 0],
            "source_faces": (mesh.meta or {}).get("n_faces") if mesh is not None else None}


@router.get("/job-kinds/{kind}/params", summary="JSON schema of a job kind's typed parameters",
            description="The page builds its job form from it; the same model validates a submission.")
def job_params_schema(kind: str, key: ReadKey) -> dict:
    model = params_model(kind)
    if model is None:
        raise HTTPException(404, detail=f"no job kind {kind!r}")
    return model.model_json_schema()
