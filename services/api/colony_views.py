"""A colony in the survey images and on the mesh, for the colony page and the review view: the images that see it
with its outline projected into each crop (`core.imageview`), the crop itself, its facet ids, and the survey facets
near a point picked in the 3D view (the view mesh may be decimated; picks name the survey mesh's facets).

The survey (mesh, cameras, a ray caster) is the one the edits load (services/api/survey_geometry.py: once per set
of stored files, kept for the next request): a 914K-facet mesh takes seconds to read, a crop must not."""
from __future__ import annotations
# Deferred imports: the image views (Open3D raycasts, shapely) load on the first colony
# view asked for, so the API starts without them.

import io
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from core.errors import InputError
from services.api.deps import ColonyId, ReadKey, SessionDep, StoreDep, SurveyId, load_colony, load_survey
from services.api.survey_geometry import survey_geometry
from services.store.edits import Geometry
from services.store.faces import decode_face_ids
from services.store.files import LocalFileStore
from services.store.models import Colony, Detection, DetectionLift

router = APIRouter(tags=["views"])
_KEEP = 2  # surveys' view helpers kept per API process, as many as services.api.survey_geometry keeps surveys
_views: OrderedDict[int, "SurveyViews"] = OrderedDict()
_views_lock = threading.Lock()


@dataclass
class SurveyViews:
    """What the views need beyond the loaded survey (services.api.survey_geometry, shared with the edits): its
    cameras by image file name, and a tree of facet centroids for picking."""

    geometry: Geometry
    by_image: dict[str, object]
    _tree: object = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def mesh(self):
        return self.geometry.mesh

    @property
    def caster(self):
        return self.geometry.survey.caster

    @property
    def tree(self):
        from scipy.spatial import cKDTree

        with self._lock:
            if self._tree is None:
                self._tree = cKDTree(self.mesh.vertices[self.mesh.faces].mean(axis=1))
            return self._tree


def survey_views(session: Session, store: LocalFileStore, survey_id: int) -> SurveyViews:
    """The survey as the edits load it (the worker's image-to-camera matching, cached per set of stored files),
    with the views' helpers. 404 without a mesh or cameras."""
    try:
        geo = survey_geometry(session, store, survey_id)
    except InputError as e:
        raise HTTPException(404, detail=f"survey {survey_id}: {e}") from e
    with _views_lock:
        v = _views.get(id(geo))
        if v is None or v.geometry is not geo:
            survey = geo.survey
            v = SurveyViews(geometry=geo, by_image={Path(i.file_name).name: survey.cameras[i.camera_label]
                                                    for i in survey.images.values()})
            _views[id(geo)] = v
            while len(_views) > _KEEP:
                _views.popitem(last=False)
        return v


def _face_ids(row: Colony, n_faces: int) -> np.ndarray:
    ids = decode_face_ids(row.face_ids)
    if ids is None:
        return np.zeros(0, dtype=np.int64)
    ids = np.asarray(ids, dtype=np.int64)
    if len(ids) and ids.max() >= n_faces:
        raise HTTPException(409, detail=f"colony {row.id}'s facets do not fit the survey's mesh ({n_faces} facets): "
                                        "the mesh changed after its job")
    return ids


def _detections(session: Session, colony_id: int) -> list[Detection]:
    return list(session.execute(
        select(Detection).join(DetectionLift, DetectionLift.detection_id == Detection.id)
        .where(DetectionLift.colony_id == colony_id).order_by(Detection.score.desc(), Detection.id)).scalars())


def _view(geo: SurveyViews, image: str, face_ids: np.ndarray, det: Detection | None, margin: float) -> dict | None:
    """One image's view of the colony: crop box, outline and detection box in crop pixels (None: not seen)."""
    from core.imageview import outline_pixels

    cam = geo.by_image.get(image)
    if cam is None:
        return None
    rings = outline_pixels(geo.mesh, cam, face_ids, geo.caster) if len(face_ids) else []
    boxes = [np.r_[r.min(axis=0), r.max(axis=0)] for r in rings]
    if det is not None:
        boxes.append(np.array([det.x0, det.y0, det.x1, det.y1], dtype=float))
    if not boxes:
        return None
    b = np.array(boxes)
    x0, y0, x1, y1 = b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max()
    w, h = max(x1 - x0, 8.0), max(y1 - y0, 8.0)
    crop = [max(0, math.floor(x0 - margin * w)), max(0, math.floor(y0 - margin * h)),
            min(cam.width, math.ceil(x1 + margin * w)), min(cam.height, math.ceil(y1 + margin * h))]
    if crop[2] <= crop[0] or crop[3] <= crop[1]:
        return None
    off = np.array(crop[:2], dtype=float)
    return {"image": image, "detection_id": det.id if det is not None else None,
            "detection_box": None if det is None else [round(v - o, 2) for v, o in
                                                        zip((det.x0, det.y0, det.x1, det.y1), (*off, *off))],
            "crop": crop, "image_size": [cam.width, cam.height],
            "outline": [np.round(r - off, 2).tolist() for r in rings]}


@router.get("/colonies/{colony_id}/views", summary="The images that see a colony, with its outline in each crop",
            description="Up to `limit` views: the images of the colony's detections first, then (for edited or added "
                        "colonies, or to fill up) the images whose cameras see most of its facets unoccluded. Each: "
                        "`image`, `detection_id` (null: no detection there), `crop` [x0, y0, x1, y1] in image pixels, "
                        "`outline` (rings of its visible facets projected through the camera, pixels relative to "
                        "the crop's top-left; draw with the even-odd rule) and `detection_box` (crop pixels). "
                        "`/colonies/{id}/views/crop?image=` returns the crop itself.")
def colony_views(colony_id: ColonyId, session: SessionDep, store: StoreDep, key: ReadKey,
                 limit: int = Query(6, ge=1, le=24, description="most views returned"),
                 margin: float = Query(0.2, ge=0, le=2, description="extra border, a fraction of the colony's size")) -> dict:
    from core.imageview import best_views

    row = load_colony(session, key, colony_id)
    geo = survey_views(session, store, row.survey_id)
    face_ids = _face_ids(row, geo.mesh.n_faces)
    dets = {}
    for d in _detections(session, row.id):
        dets.setdefault(Path(d.image_name).name, d)  # the best-scored detection of each image
    order = [n for n in dets if n in geo.by_image]
    if len(face_ids):
        ranked = [n for n, _ in best_views(geo.mesh, geo.by_image, face_ids, geo.caster, limit=limit + len(order),
                                           prefer=set(order))]
        order = order + [n for n in ranked if n not in order]
    views = []
    for name in order:
        v = _view(geo, name, face_ids, dets.get(name), margin)
        if v is not None:
            views.append(v)
        if len(views) >= limit:
            break
    return {"colony_id": row.id, "n_faces": int(len(face_ids)), "views": views}


@router.get("/colonies/{colony_id}/views/crop", summary="The crop of one image that `/views` describes (JPEG)",
            response_class=Response, responses={200: {"content": {"image/jpeg": {}}}})
def colony_view_crop(colony_id: ColonyId, session: SessionDep, store: StoreDep, key: ReadKey,
                     image: str = Query(..., min_length=1, max_length=500, description="image file name"),
                     margin: float = Query(0.2, ge=0, le=2, description="as in /views"),
                     size: int = Query(384, ge=32, le=2048, description="longest side of the returned image, pixels")):
    from core.io.photo import read_region
    from services.api.views import latest_file

    row = load_colony(session, key, colony_id)
    geo = survey_views(session, store, row.survey_id)
    det = next((d for d in _detections(session, row.id) if Path(d.image_name).name == image), None)
    if image not in geo.by_image:
        raise HTTPException(404, detail=f"image {image!r} has no camera in survey {row.survey_id}")
    v = _view(geo, image, _face_ids(row, geo.mesh.n_faces), det, margin)
    if v is None:
        raise HTTPException(404, detail=f"colony {colony_id} is not seen in {image!r}")
    f = latest_file(session, row.survey_id, "images", image)
    if f is None or not store.exists(f.sha256):
        raise HTTPException(404, detail=f"image {image!r} is not uploaded")
    crop = read_region(store.local_path(f.sha256), tuple(v["crop"]), size)
    buf = io.BytesIO()
    crop.save(buf, "JPEG", quality=85)
    return Response(buf.getvalue(), media_type="image/jpeg",
                    headers={"X-Crop-Box": ",".join(str(c) for c in v["crop"]), "Cache-Control": "private, max-age=60"})


@router.get("/colonies/{colony_id}/faces", summary="A colony's facet ids in the survey mesh")
def colony_faces(colony_id: ColonyId, session: SessionDep, key: ReadKey) -> dict:
    row = load_colony(session, key, colony_id)
    ids = decode_face_ids(row.face_ids)
    return {"colony_id": row.id, "face_ids": [] if ids is None else [int(i) for i in ids]}


@router.get("/surveys/{survey_id}/view/pick", summary="Survey mesh facets at a point picked in the 3D view",
            description="`x, y, z`: a point in mesh units (the 3D view's hit point). `face_id`: the survey mesh's facet "
                        "nearest to it (by centroid); `face_ids`: every facet whose centroid lies within `radius` "
                        "(mesh units; 0: just the nearest), for brushing facets onto or off a colony.")
def view_pick(survey_id: SurveyId, session: SessionDep, store: StoreDep, key: ReadKey,
              x: float = Query(..., allow_inf_nan=False), y: float = Query(..., allow_inf_nan=False),
              z: float = Query(..., allow_inf_nan=False),
              radius: float = Query(0.0, ge=0, allow_inf_nan=False, description="mesh units")) -> dict:
    survey = load_survey(session, key, survey_id)
    geo = survey_views(session, store, survey.id)
    p = np.array([x, y, z])
    _, nearest = geo.tree.query(p)
    ids = sorted(int(i) for i in geo.tree.query_ball_point(p, radius)) if radius > 0 else []
    if int(nearest) not in ids:
        ids = sorted([*ids, int(nearest)])
    return {"face_id": int(nearest), "face_ids": ids, "n_faces": int(geo.mesh.n_faces)}
