"""`load_cameras(path)`: one entry point for every camera format, recognised by content.

- a folder: a COLMAP sparse model in it, in `sparse/0` or in `sparse`;
- a file named cameras.{txt,bin} or images.{txt,bin}: the COLMAP model in its folder;
- a file whose first non-blank character is `<`: Metashape / PhotoScan XML (root `<document>`);
- a file whose first non-blank character is `{`: reeflift camera JSON (`"format": "reeflift-cameras"`);
- a Metashape project, `.psx` (with its `.files/` folder) or `.psz` (core/io/metashape_project.py), by
  its suffix; `chunk` picks a chunk by label (default: the project's active chunk).

Every reader also sets two attributes on the returned CameraSet: `format` ("metashape", "colmap-text",
"colmap-binary", "reeflift-cameras") and `format_version` (the file's version, "" when it has none).
"""
from __future__ import annotations

from pathlib import Path

from core.cameras import CameraSet
from core.errors import InputError
from core.io.camjson import read_camera_json
from core.io.colmap import find_colmap_model, read_colmap_model
from core.io.metashape import read_metashape_xml
from core.io.metashape_project import PROJECT_SUFFIXES, read_metashape_project

_COLMAP_FILES = {"cameras.txt", "images.txt", "cameras.bin", "images.bin", "points3D.txt", "points3D.bin"}


def detect_format(path: str | Path) -> str:
    """"metashape", "metashape-project", "colmap" or "reeflift-cameras"; InputError for a missing path or
    an unknown format."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file", "file not found")
    if path.suffix.lower() in PROJECT_SUFFIXES and path.is_file():
        return "metashape-project"
    if path.is_dir():
        if find_colmap_model(path) is None:
            raise InputError(path, "folder", "no COLMAP model (cameras.txt + images.txt or cameras.bin + "
                             "images.bin) here or in sparse/0 or sparse")
        return "colmap"
    if path.name in _COLMAP_FILES:
        return "colmap"
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError as exc:
        raise InputError(path, "file", f"cannot read: {exc}") from None
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text.startswith(b"<"):
        if b"<document" in head or b"<chunk" in head:
            return "metashape"
        raise InputError(path, "xml", "XML file without a Metashape <document>: unknown camera format")
    if text.startswith(b"{"):
        return "reeflift-cameras"
    raise InputError(path, "file", "unknown camera format (expected Metashape XML, a COLMAP model, "
                     "or reeflift camera JSON)")


def load_cameras(path: str | Path, chunk: str | None = None, frame: int | None = None) -> CameraSet:
    """Read cameras from a Metashape XML or project, a COLMAP model (folder or one of its files) or
    reeflift JSON. `chunk`: the chunk label of a Metashape project, `frame`: the id of the chunk's frame
    (needed for a multi-frame chunk); InputError for other formats."""
    path = Path(path)
    fmt = detect_format(path)
    if fmt == "metashape-project":
        return read_metashape_project(path, chunk, frame=frame)
    if chunk is not None:
        raise InputError(path, "chunk", "a chunk can only be chosen in a Metashape project (.psx, .psz)")
    if frame is not None:
        raise InputError(path, "frame", "a frame can only be chosen in a Metashape project (.psx, .psz)")
    if fmt == "metashape":
        return read_metashape_xml(path)
    if fmt == "reeflift-cameras":
        return read_camera_json(path)
    return read_colmap_model(path if path.is_dir() else path.parent)
