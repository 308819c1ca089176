"""Metashape projects uploaded as one `.psz`: the cameras of a chunk, or its mesh, checked as they land.

Reading goes through core/io/metashape_project.py with the expansion limits image archives get
(core/io/archive.py: MAX_EXPANSION_RATIO times the upload, and the upload limit): a member that would expand
past them is refused with 413 before it is read whole. A `.psx` alone is refused: its data lie in the
`.files/` folder beside it, which an upload does not carry.
"""
from __future__ import annotations

from pathlib import Path

from core.io.archive import expansion_cap
from core.io import metashape_project
from core.names import image_name_keys
from services.store.validation import UploadError, _as_upload_error, _camera_meta


def project_kind(name: str) -> str | None:
    """"psz" for a Metashape archive, "psx" for a bare project file, None for anything else (by suffix)."""
    suffix = Path(name.replace("\\", "/")).suffix.lower()
    return suffix[1:] if suffix in (".psz", ".psx") else None


def refuse_psx(name: str) -> None:
    if project_kind(name) == "psx":
        raise UploadError(name, "file", "a .psx keeps its data in the NAME.files/ folder beside it, which an "
                          "upload does not carry: upload the project as one .psz (File > Save As, Metashape "
                          "archive)")


def project_frame(fields: dict, name: str) -> int | None:
    """The optional `frame` form field (a multi-frame chunk's frame id) of an upload of `name`."""
    text = (fields.get("frame") or "").strip()
    if not text:
        return None
    if project_kind(name) != "psz":
        raise UploadError(name, "frame", "a frame can only be chosen in a Metashape project (.psz)")
    try:
        return int(text)
    except ValueError:
        raise UploadError(name, "frame", f"expected a frame id (an integer), found {text!r}") from None


def validate_project_cameras(path: Path, name: str, image_names: list[str], chunk: str | None,
                             max_upload_bytes: int, frame: int | None = None) -> tuple[dict, list[str]]:
    """The chunk's cameras (`chunk` label, default the active one; `frame`: its frame id, needed for a
    multi-frame chunk) -> (meta, warnings) as for a camera file, plus `chunk` (its label), `frame` and
    `photos` (camera label -> photo base name, for matching images)."""
    try:
        cams = metashape_project.read_metashape_project(path, chunk, expansion_cap(path.stat().st_size, max_upload_bytes), frame)
    except Exception as exc:
        raise _as_upload_error(exc, name, "cameras") from exc
    photos = {label: image_name_keys(p)[1] for label, p in cams.photos.items()}
    meta, warnings = _camera_meta(cams, name, image_names, photos)
    meta["chunk"], meta["photos"] = cams.chunk_label, photos
    if frame is not None:
        meta["frame"] = frame
    return meta, warnings


def extract_project_mesh(path: Path, name: str, chunk: str | None, dest: Path, max_upload_bytes: int,
                         frame: int | None = None) -> str:
    """Write the chunk's mesh (world frame, core/io/metashape_project.py) to `dest` (.ply); -> the chunk label."""
    try:
        return metashape_project.extract_project_mesh(path, dest, chunk, expansion_cap(path.stat().st_size, max_upload_bytes), frame).chunk_label
    except Exception as exc:
        raise _as_upload_error(exc, name, "mesh") from exc
