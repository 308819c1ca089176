"""Metashape projects opened directly: `.psx` (with its `NAME.files/` folder) or `.psz` (one zip).

Layout read (the tree, the documents' versions and the `<meta>` as a real Metashape 1.7.0 project has them,
per issue 25; the model entry is from Metashape's documented structure [unconfirmed]); every missing piece is
refused by name:

    NAME.psx                 <document version=... path="{projectname}.files/project.zip"/>
    NAME.files/project.zip   doc.xml: <document><chunks active_id=..><chunk id=.. path="0/chunk.zip"/>
    NAME.files/0/chunk.zip   doc.xml: <chunk label=..> sensors, components, cameras, markers, scalebars,
                             reference, transform, <frames><frame id=.. path="0/frame.zip"/></frames>
    NAME.files/0/0/frame.zip doc.xml: <frame> cameras/camera[camera_id]/photo[path], markers/marker
                             [marker_id]/location, model[path] (model.zip with the mesh as PLY)

The documents' `version` attributes (`<document version="1.2.0">` in the .psx and project.zip, `<chunk
version="1.2.0">`) are the project *schema's* version (1.2.0 in that 1.7.0 project), not the software's; the saving
software's version is in project.zip's `<meta>` (`Info/LastSavedSoftwareVersion`, e.g. 1.7.0.11736, and
`Info/OriginalSoftwareVersion`). The calibration layout follows
the software (`read_metashape_project`).

A `.psz` holds the same tree in one zip (doc.xml at its root). Paths inside are relative to the file
that names them. The mesh in model.zip is in the chunk's internal frame (as Metashape stores models;
[unconfirmed on a real project]): `extract_project_mesh` maps it through the chunk transform the cameras
went through, so mesh and cameras share the world frame. The chunk document is read by the camera-XML reader (core/io/metashape.py) with the
frame's marker projections put where an exported file has them.
"""
from __future__ import annotations

import io
import posixpath
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import replace
from pathlib import Path

from core.cameras import CameraSet
from core.errors import InputError
from core.io.archive import read_zip_member
from core.io.mesh import load_mesh, save_mesh
from core.io.metashape import parse_metashape_xml
from core.io.xmlsafe import parse_user_xml

PROJECT_SUFFIXES = (".psx", ".psz")
# Document versions this reader accepts (the chunk layout of 1.x and 2.x camera exports).
_MAX_MAJOR = 2


class _Tree:
    """Files of a project by posix path: a folder (`.psx`'s `.files`) or a zip (`.psz`)."""

    def __init__(self, source: Path, folder: Path | None = None, archive: zipfile.ZipFile | None = None,
                 max_bytes: int | None = None):
        self.source, self.folder, self.archive = source, folder, archive
        self.max_bytes = max_bytes  # what any one member of a .psz may expand to (None: no limit)

    def read(self, name: str, what: str, max_bytes: int | None = None) -> bytes:
        name = posixpath.normpath(name)
        try:
            if self.archive is not None:
                return read_zip_member(self.archive, self.archive.getinfo(name), self.source,
                                max_bytes if max_bytes is not None else self.max_bytes, what)
            return (self.folder / name).read_bytes()
        except (KeyError, FileNotFoundError, IsADirectoryError):
            raise InputError(self.source, name, f"missing ({what})") from None
        except (OSError, zipfile.BadZipFile) as exc:
            raise InputError(self.source, name, f"cannot read ({what}): {exc}") from None


def _doc_in_zip(tree: _Tree, name: str, what: str) -> ET.Element:
    """The doc.xml inside the zip `name` of the tree."""
    data = tree.read(name, what)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            text = read_zip_member(z, z.getinfo("doc.xml"), tree.source, tree.max_bytes, what)
    except KeyError:
        raise InputError(tree.source, f"{name}/doc.xml", f"missing ({what})") from None
    except zipfile.BadZipFile:
        raise InputError(tree.source, name, f"not a zip archive ({what})") from None
    return _parse(text, tree.source, f"{name}/doc.xml")


def _parse(text: bytes, source, element: str) -> ET.Element:
    return parse_user_xml(text, source, element)


def _check_version(el: ET.Element, source, element: str) -> str:
    version = el.get("version") or ""
    try:
        major = int(version.split(".")[0])
    except ValueError:
        raise InputError(source, f"{element}/@version", f"missing or not a version: {version!r}") from None
    if major < 1 or major > _MAX_MAJOR:
        raise InputError(source, f"{element}/@version", f"Metashape project version {version} is not supported "
                         f"(1.x and 2.x are read)")
    return version


def _open(path: Path, max_bytes: int | None = None) -> tuple[_Tree, ET.Element]:
    """-> (the project's file tree, its project doc.xml)."""
    if not path.exists():
        raise InputError(path, "file", "file not found")
    suffix = path.suffix.lower()
    if suffix == ".psz":
        try:
            archive = zipfile.ZipFile(path)
        except zipfile.BadZipFile:
            raise InputError(path, "file", "not a zip archive (a .psz is one)") from None
        tree = _Tree(path, archive=archive, max_bytes=max_bytes)
        return tree, _parse(tree.read("doc.xml", "the project document"), path, "doc.xml")
    if suffix != ".psx":
        raise InputError(path, "file", "not a Metashape project (.psx or .psz)")
    root = _parse(path.read_bytes(), path, "document")
    if root.tag != "document" or not root.get("path"):
        raise InputError(path, "document/@path", "missing: a .psx names its project.zip")
    _check_version(root, path, "document")
    target = root.get("path").replace("{projectname}", path.stem)
    files = (path.parent / target).parent
    if not files.is_dir():
        raise InputError(path, "document/@path", f"folder {files.name}/ missing next to the .psx (copy it too)")
    tree = _Tree(path, folder=files)
    return tree, _doc_in_zip(tree, Path(target).name, "the project document")


def _chunk(tree: _Tree, project: ET.Element, chunk_label: str | None) -> tuple[str, ET.Element]:
    """-> (the chunk zip's folder inside the tree, its chunk element)."""
    _check_version(project, tree.source, "project doc.xml/document")
    chunks_el = project.find("chunks")
    entries = chunks_el.findall("chunk") if chunks_el is not None else []
    if not entries:
        raise InputError(tree.source, "doc.xml/chunks", "the project has no chunk")
    docs = []
    for e in entries:
        if not e.get("path"):
            raise InputError(tree.source, f"doc.xml/chunks/chunk[id={e.get('id')}]/@path", "missing")
        docs.append((e, _doc_in_zip(tree, e.get("path"), f"chunk {e.get('id')}")))
    if chunk_label is not None:
        found = [(e, d) for e, d in docs if d.get("label") == chunk_label]
        if not found:
            labels = ", ".join(repr(d.get("label")) for _, d in docs)
            raise InputError(tree.source, "chunk", f"no chunk labelled {chunk_label!r} (chunks: {labels})")
        entry, doc = found[0]
    else:
        active = chunks_el.get("active_id")
        match = [(e, d) for e, d in docs if e.get("id") == active]
        entry, doc = match[0] if match else docs[0]
    return posixpath.dirname(entry.get("path")), doc


def software_version(project: ET.Element) -> tuple[str | None, str]:
    """The version of the Metashape that last saved the project (its calibration layout follows it), from
    the project document's `<meta>`: `Info/LastSavedSoftwareVersion`, else `Info/OriginalSoftwareVersion`.
    -> (version text or None, which property gave it)."""
    props = {}
    for meta in project.iter("meta"):
        for p in meta.iter("property"):
            if p.get("name") and p.get("value"):
                props[p.get("name")] = p.get("value").strip()
    for name in ("Info/LastSavedSoftwareVersion", "Info/OriginalSoftwareVersion"):
        if props.get(name):
            return props[name], name
    return None, ""


def _pick_frame(tree: _Tree, chunk: ET.Element, frame_id: int | None) -> ET.Element | None:
    """The chunk's frame to read (`frame_id`: its `id`); the others are removed from `chunk`. A chunk of
    several frames (a time series / 4D project) needs `frame_id`; None when the chunk has no frame."""
    frames_el = chunk.find("frames")
    frames = frames_el.findall("frame") if frames_el is not None else []
    ids = [f.get("id") for f in frames]
    if frame_id is None:
        if len(frames) > 1:
            raise InputError(tree.source, "chunk/frames", f"the chunk has {len(frames)} frames (ids {', '.join(ids)}): "
                             "reeflift reads one; choose it with --frame ID (API: the `frame` field)")
        chosen = frames[0] if frames else None
    else:
        match = [f for f in frames if f.get("id") == str(frame_id)]
        if not match:
            raise InputError(tree.source, "chunk/frames", f"no frame with id {frame_id} (the chunk has "
                             f"{len(frames)} frame(s): ids {', '.join(ids) or 'none'})")
        chosen = match[0]
    for f in frames:
        if f is not chosen:
            frames_el.remove(f)
    return chosen


def read_metashape_project(path: str | Path, chunk_label: str | None = None, max_bytes: int | None = None,
                           frame: int | None = None) -> CameraSet:
    """A `.psx` or `.psz` -> CameraSet of one chunk (`chunk_label`, default the active chunk) at one frame
    (`frame`: the frame's id; needed when the chunk has several, InputError naming their count otherwise).

    The calibration layout (`<f>` and cx/cy offsets with Metashape's tangential order from 1.4 on, `<fx>`
    before) follows the software that saved the project (`software_version`), not the `version` of the
    project's documents (the project schema, 1.2.0 in 1.x and 2.x projects alike). Without that `<meta>`
    the layout is decided from the calibration's own elements and a warning says so.

    Adds `photos` (camera label -> photo path as the project stores it), `mesh_member` (the path of the
    frame's model.zip inside the project tree, or None), `chunk_label`, `frame_id`, `schema_version` and
    `software_version` to the returned set. `max_bytes`: what any one member of a .psz may expand to
    (ExpansionLimit past it; None: no limit).
    """
    path = Path(path)
    tree, project = _open(path, max_bytes)
    try:
        software, from_prop = software_version(project)
        folder, chunk = _chunk(tree, project, chunk_label)
        schema = _check_version(chunk, path, "chunk")
        photos: dict[int, str] = {}
        mesh_member = None
        picked = _pick_frame(tree, chunk, frame)
        if picked is not None and picked.get("path"):  # an exported chunk document carries the frame inline
            frame_path = posixpath.join(folder, picked.get("path"))
            doc = _doc_in_zip(tree, frame_path, f"frame {picked.get('id')}")
            for cam in doc.findall("cameras/camera"):
                photo = cam.find("photo")
                if photo is not None and photo.get("path") and cam.get("camera_id") is not None:
                    photos[int(cam.get("camera_id"))] = photo.get("path")
            # The exported layout: marker projections under chunk/frames/frame/markers.
            del picked.attrib["path"]
            markers = doc.find("markers")
            if markers is not None:
                picked.append(markers)
            model = doc.find("model")
            if model is None:
                model = doc.find("models/model")
            if model is not None and model.get("path"):
                mesh_member = posixpath.join(posixpath.dirname(frame_path), model.get("path"))
        notes = []
        if software is not None:
            document = ET.Element("document", version=software)
        else:
            # No version to go by: parse_metashape_xml decides from the calibration's elements.
            document = ET.Element("document")
            layout = "1.4+ (<f>)" if chunk.find("sensors/sensor/calibration/f") is not None else "pre-1.4 (<fx>/<fy>)"
            notes.append(f"the project names no saving software (no Info/LastSavedSoftwareVersion or "
                         f"Info/OriginalSoftwareVersion in its <meta>): calibration layout {layout} decided from "
                         "the calibration's elements")
        document.append(chunk)
        cs = parse_metashape_xml(ET.tostring(document), str(path))
    finally:
        if tree.archive is not None:
            tree.archive.close()
    labels = {int(c.get("id")): c.get("label") for c in chunk.iter("camera") if c.get("id") and c.get("label")}
    return cs.with_reference(replace(
        cs.reference, photos={labels[i]: p for i, p in photos.items() if i in labels}, mesh_member=mesh_member,
        chunk_label=chunk.get("label"),
        frame_id=int(picked.get("id")) if picked is not None and (picked.get("id") or "").isdigit() else None,
        schema_version=schema, software_version=software, warnings=notes + list(cs.warnings),
        format="metashape-project",
        # The software's version where the project names it (what the layout followed), else the schema's.
        format_version=software or schema,
        version_source=(f"from {from_prop}; project schema {schema}" if software
                        else f"project schema {schema}; saving software not named")))


def read_project_mesh(path: str | Path, chunk_label: str | None = None, max_bytes: int | None = None,
                      frame: int | None = None) -> tuple[bytes, CameraSet]:
    """(the chunk's mesh as PLY bytes, as stored: the .ply inside the frame's model.zip, in the chunk's
    internal frame; the chunk's CameraSet). InputError when the chunk has none; ExpansionLimit when
    model.zip or its PLY would expand past `max_bytes` (None: no limit)."""
    cs = read_metashape_project(path, chunk_label, max_bytes, frame)
    path = Path(path)
    if cs.mesh_member is None:
        raise InputError(path, "model", "the chunk has no mesh (build or import one, or upload a mesh file)")
    tree, _ = _open(path, max_bytes)
    try:
        data = tree.read(cs.mesh_member, "the chunk's model", max_bytes)
    finally:
        if tree.archive is not None:
            tree.archive.close()
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            plys = [i for i in z.infolist() if i.filename.lower().endswith(".ply")]
            if not plys:
                raise InputError(path, cs.mesh_member, f"no .ply inside (found {z.namelist()})")
            return read_zip_member(z, plys[0], path, max_bytes, "the model's PLY"), cs
    except zipfile.BadZipFile:
        raise InputError(path, cs.mesh_member, "not a zip archive") from None


def extract_project_mesh(path: str | Path, dest: str | Path, chunk_label: str | None = None,
                         max_bytes: int | None = None, frame: int | None = None) -> CameraSet:
    """Write the chunk's mesh to `dest` (.ply) in the cameras' world frame (chunk transform applied;
    integer face properties such as `label` kept) and return the chunk's CameraSet."""
    data, cs = read_project_mesh(path, chunk_label, max_bytes, frame)
    if cs.chunk_to_world is None:
        raise InputError(path, "components", "the chunk's cameras use different component transforms: the "
                         "project's mesh cannot be placed; export the mesh from Metashape instead")
    dest = Path(dest)
    dest.write_bytes(data)
    try:
        mesh = load_mesh(dest)
    except InputError as exc:  # the member, not the scratch file, is what the user can look at
        raise InputError(path, f"{cs.mesh_member}: {exc.element}", exc.problem) from None
    mesh.vertices = mesh.vertices @ cs.chunk_to_world[:3, :3].T + cs.chunk_to_world[:3, 3]
    save_mesh(dest, mesh)
    return cs
