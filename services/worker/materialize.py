"""Assemble a survey folder from the content-addressed store under a per-job scratch dir.

The folder is the layout `core.survey.load_survey` reads (docs/interfaces.md): hard links to the blobs
(symlinks, then copies, where hard links are impossible), so nothing is copied on one disk:

    mesh<suffix> (+ labels<suffix>)   latest mesh and its per-face labels sidecar
    cameras<suffix>                   the cameras file with its original suffix (.xml, .json, .txt, .psz: a
                                      Metashape archive, read at the chunk its upload chose, meta `chunk`)
    images/NAME                       every uploaded image under its image name
    annotations.json                  COCO instances, when uploaded
    split.json                        when uploaded (without one nothing is scored unless a job asks in_sample)
    truth/face_labels.npy, truth/face_colony.npy, truth/colonies.json   when uploaded
"""
from __future__ import annotations
# Deferred imports: the survey reader (Open3D, the camera readers) loads with the first
# job that needs a survey on disk.

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from core.errors import InputError
from core.io.archive import extract_colmap_archive
from services.store.files import LocalFileStore, _suffix
from services.settings import get_settings
from services.store.models import SurveyFile

_TRUTH = {"truth_face_labels": "face_labels.npy", "truth_face_colony": "face_colony.npy",
          "truth_colonies": "colonies.json"}


@dataclass
class Materialized:
    root: Path
    mesh: Path | None = None
    labels: Path | None = None
    cameras: Path | None = None
    images: dict[str, Path] = field(default_factory=dict)
    files: dict[str, SurveyFile] = field(default_factory=dict)  # kind -> latest row (non-image kinds)
    detection_sets: dict[str, SurveyFile] = field(default_factory=dict)


def scratch_root(storage_dir: Path) -> Path:
    chosen = get_settings().scratch_dir
    return Path(chosen) if chosen else Path(storage_dir) / "scratch"


def job_scratch(storage_dir: Path, job_id: int) -> Path:
    return scratch_root(storage_dir).resolve() / f"job-{job_id}"


def link_blob(store: LocalFileStore, sha256: str, dest: Path) -> None:
    src = store.local_path(sha256)
    if not src.is_file():
        raise InputError(dest.name, "store", f"blob {sha256[:12]} is missing from the file store")
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists() or dest.is_symlink():
        dest.unlink()
    try:
        os.link(src, dest)
    except OSError:
        try:
            os.symlink(src, dest)
        except OSError:
            shutil.copyfile(src, dest)


def _safe_name(name: str) -> str:
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    if base in ("", ".", "..") or "\x00" in base:
        raise InputError(name, "name", "unsafe image name")
    return base


def materialize_survey(session: Session, store: LocalFileStore, survey_id: int, root: Path) -> Materialized:
    """Write the survey's folder at `root` (emptied first). Returns what was placed where."""
    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    rows = session.scalars(select(SurveyFile).where(SurveyFile.survey_id == survey_id).order_by(SurveyFile.id)).all()
    m = Materialized(root=root)
    for r in rows:
        if r.kind == "images":
            m.images[r.name] = r  # later rows replace earlier (ordered by id)
        elif r.kind == "detections":
            m.detection_sets[r.name] = r
        else:
            m.files[r.kind] = r
    if "mesh" in m.files:
        f = m.files["mesh"]
        m.mesh = root / f"mesh{_suffix(f.original_name) or '.ply'}"
        link_blob(store, f.sha256, m.mesh)
    if "labels" in m.files:
        f = m.files["labels"]
        m.labels = root / f"labels{_suffix(f.original_name) or '.txt'}"
        link_blob(store, f.sha256, m.labels)
    if "cameras" in m.files:
        f = m.files["cameras"]
        if (f.meta or {}).get("format") == "colmap-archive":  # a zip/tar of a COLMAP model: its folder
            m.cameras = extract_colmap_archive(store.local_path(f.sha256), f.original_name, root / "cameras")
        else:
            suffix = _suffix(f.original_name) or ".xml"
            m.cameras = root / f"cameras{suffix}"
            link_blob(store, f.sha256, m.cameras)
    placed: dict[str, Path] = {}
    for name, r in m.images.items():
        dest = root / "images" / _safe_name(name)
        link_blob(store, r.sha256, dest)
        placed[name] = dest
    m.images = placed
    if "annotations" in m.files:
        link_blob(store, m.files["annotations"].sha256, root / "annotations.json")
    if "split" in m.files:
        link_blob(store, m.files["split"].sha256, root / "split.json")
    for kind, fname in _TRUTH.items():
        if kind in m.files:
            link_blob(store, m.files[kind].sha256, root / "truth" / fname)
    if "vocabulary" in m.files:
        link_blob(store, m.files["vocabulary"].sha256, root / "vocabulary.json")
    return m


def load_materialized(m: Materialized):
    """`core.survey.load_survey` on the folder (mesh, labels and cameras paths passed explicitly)."""
    from core.survey import load_survey

    if m.mesh is None:
        raise InputError("survey", "mesh", "the survey has no mesh")
    if m.cameras is None:
        raise InputError("survey", "cameras", "the survey has no cameras")
    meta = (m.files["cameras"].meta or {}) if m.cameras.suffix.lower() == ".psz" else {}
    return load_survey(m.root, mesh_path=m.mesh, cameras_path=m.cameras, labels_path=m.labels, chunk=meta.get("chunk"),
                       frame=meta.get("frame"))


def remove_scratch(root: Path) -> None:
    shutil.rmtree(root, ignore_errors=True)
