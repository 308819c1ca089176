"""What the geometric edits need of a survey, loaded once per upload set: the survey as the worker loads it
(mesh, cameras, ray caster) with the up direction the pipeline measures with, and its vocabulary."""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from pathlib import Path

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.api.views import latest_file
from services.store.edits import Geometry, class_lookup  # noqa: F401 (re-exported)
from services.store.files import LocalFileStore
from services.store.models import SurveyFile
from core.lifting.measure import estimate_up
from core.vocabulary import Vocabulary, load_vocabulary
from services.worker.materialize import load_materialized, materialize_survey, remove_scratch

_geometry_lock = threading.Lock()
_geometry_cache: OrderedDict[str, Geometry] = OrderedDict()
GEOMETRY_CACHE_SIZE = 2  # loaded surveys (mesh, cameras, ray caster) kept per API process


def survey_vocabulary(session: Session, store: LocalFileStore, survey_id: int):
    """The survey's uploaded vocabulary, else the default one (as the pipeline reads it)."""
    f = latest_file(session, survey_id, "vocabulary")
    if f is None:
        return Vocabulary.default()
    with store.materialize(f.sha256, ".json") as path:
        return load_vocabulary(path)


def survey_geometry(session: Session, store: LocalFileStore, survey_id: int) -> Geometry:
    """The survey loaded as the worker loads it (services/worker/materialize.py: its folder of hard links, then
    core.survey.load_survey) with the up direction the pipeline measures with; kept for the next edit while the
    mesh, labels, cameras and vocabulary uploads stay the same."""
    files = [latest_file(session, survey_id, k) for k in ("mesh", "labels", "cameras", "vocabulary")]
    images = session.execute(select(func.count(), func.max(SurveyFile.id)).where(
        SurveyFile.survey_id == survey_id, SurveyFile.kind == "images")).one()  # an image uploaded: load again
    tag = hashlib.sha256(("|".join(f.sha256 if f else "-" for f in files) + f"|{tuple(images)}").encode()
                         ).hexdigest()[:16]
    key = f"{survey_id}-{tag}"
    with _geometry_lock:
        if key in _geometry_cache:
            _geometry_cache.move_to_end(key)
            return _geometry_cache[key]
        root = Path(store.root) / "scratch" / f"review-{key}"
        try:
            survey = load_materialized(materialize_survey(session, store, survey_id, root))
        finally:  # everything an edit needs is in memory now (an add-by-box reads no pixels)
            remove_scratch(root)
        up = estimate_up(survey.cameras.values(), camera_set_up=getattr(survey.cameras, "up", None))
        geo = Geometry(mesh=survey.mesh, up=up, survey=survey)
        _geometry_cache[key] = geo
        while len(_geometry_cache) > GEOMETRY_CACHE_SIZE:
            _geometry_cache.popitem(last=False)
        return geo
