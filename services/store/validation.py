"""Validation of uploaded survey files as they land, calling the core loaders.

Every check either passes (returning `meta` to keep with the file and `warnings` for usable problems)
or raises `UploadError` / `core.errors.InputError`, which the API answers with 4xx JSON naming the
file, the element and the problem. Archives are read by core/io/archive.py (its InputError and ExpansionLimit
pass through: the API answers them 422 and 413).
"""
from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from PIL import Image, ImageFile, UnidentifiedImageError

from core.errors import ExpansionLimit, InputError
from core.io.archive import Archive, ArchiveEntry, extract_colmap_model, is_archive, is_junk, open_archive
from core.io.cameras import load_cameras
from core.io.coco import read_coco
from core.io.detections import ImageTable, read_detections
from core.io.mesh import load_mesh
from core.names import image_name_keys
from core.units import check_metres_per_unit
from core.vocabulary import Vocabulary

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
_MAGIC = (b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*")


class UploadError(Exception):
    """A refused upload: `file`, `element`, `problem`; `status` is the HTTP status (422 by default)."""

    def __init__(self, file: str, element: str, problem: str, status: int = 422):
        self.file, self.element, self.problem, self.status = file, element, problem, status
        super().__init__(f"{file}: {element}: {problem}")

    def to_dict(self) -> dict:
        return {"file": self.file, "element": self.element, "problem": self.problem}


def _as_upload_error(exc: Exception, name: str, element: str) -> UploadError:
    """Any loader failure as an UploadError naming the uploaded file (InputError keeps its element/problem;
    an ExpansionLimit is a 413)."""
    if isinstance(exc, InputError):
        return UploadError(name, exc.element, exc.problem, 413 if isinstance(exc, ExpansionLimit) else 422)
    return UploadError(name, element, f"could not be read: {type(exc).__name__}: {exc}"[:500])


def _limited(names, n: int = 10) -> str:
    names = list(names)
    more = f" (+{len(names) - n} more)" if len(names) > n else ""
    return ", ".join(names[:n]) + more


# --------------------------------------------------------------------------------------------- mesh
def validate_mesh(path: Path, name: str, labels_path: Path | None = None, labels_name: str | None = None) -> tuple[dict, list[str]]:
    """Parse the mesh (and its label sidecar). Returns meta {n_vertices, n_faces, has_labels, classes}."""
    try:
        mesh = load_mesh(path, labels=labels_path)
    except InputError as exc:
        src = labels_name if labels_path is not None and Path(exc.source).name == Path(labels_path).name else name
        problem = exc.problem.replace(Path(path).name, name)  # temporary file names mean nothing to the user
        raise UploadError(src or name, exc.element, problem) from exc
    except Exception as exc:  # a parser's own exception on malformed input is still the user's mistake
        raise _as_upload_error(exc, name, "mesh") from exc
    faces = np.asarray(mesh.faces)
    n_faces = int(faces.shape[0]) if faces.ndim == 2 else 0
    if n_faces == 0:
        raise UploadError(name, "faces", "the mesh has no faces")
    labels = getattr(mesh, "face_labels", None)
    warnings: list[str] = []
    meta: dict[str, Any] = {"n_vertices": int(len(mesh.vertices)), "n_faces": n_faces, "has_labels": labels is not None}
    if labels is not None:
        labels = np.asarray(labels)
        if labels.shape[0] != n_faces:
            raise UploadError(labels_name or name, "labels", f"{labels.shape[0]} labels for {n_faces} faces")
        classes = sorted(int(c) for c in np.unique(labels))
        meta["classes"] = classes
        if classes == [0]:
            warnings.append(f"{labels_name or name}: every face is labelled 0 (substrate): no coral to find")
    else:
        warnings.append(f"{name}: the mesh carries no per-face labels (upload `labels`): methods base and consensus "
                        "take colony extents from the mesh geometry; refine1 and refine2 need the labels")
    return meta, warnings


# ------------------------------------------------------------------------------------------ cameras
def camera_for(image_name: str, labels: set[str]) -> str | None:
    """The camera label naming an image: exact, basename, or basename without its extension."""
    return next((k for k in image_name_keys(image_name) if k in labels), None)


def camera_for_meta(image_name: str, meta: dict | None, labels: set[str] | None = None) -> str | None:
    """The aligned camera (label) of an image per a cameras upload's meta: by the project photo's file name
    (meta `photos`, Metashape projects), else by label (camera_for). `labels`: the labels to accept
    (default: meta `labels`)."""
    meta = meta or {}
    labels = set(meta.get("labels", [])) if labels is None else labels
    photos = meta.get("photos") or {}
    if photos:
        by_photo: dict[str, str] = {}
        for label, photo in photos.items():
            by_photo.setdefault(image_name_keys(photo)[2], label)
        by_photo.update({photo: label for label, photo in photos.items()})
        for key in image_name_keys(image_name)[1:]:
            if by_photo.get(key) in labels:
                return by_photo[key]
    return camera_for(image_name, labels)


def validate_cameras(path: Path, name: str, image_names: list[str]) -> tuple[dict, list[str]]:
    """Load with `load_cameras`: a Metashape XML, reeflift camera JSON, or a zip/tar of a COLMAP model
    (extract_colmap_archive). Meta {labels, unaligned, disabled, n_aligned, sizes, format, metres_per_unit,
    metres_per_unit_source}; warnings for unusable cameras and for already-uploaded images no camera names."""
    if is_archive(path):
        with tempfile.TemporaryDirectory(prefix="reeflift-colmap-") as tmp:
            model, members = extract_colmap_model(path, name, Path(tmp) / "model")
            cams = _load_extracted(model, members, name)
            meta, warnings = _camera_meta(cams, name, image_names)
        meta["format"] = "colmap-archive"
        return meta, warnings
    try:
        cams = load_cameras(path)
    except Exception as exc:
        raise _as_upload_error(exc, name, "cameras") from exc
    return _camera_meta(cams, name, image_names)


def _load_extracted(model: Path, members: dict[str, str], name: str):
    """load_cameras on an extracted model; errors name the archive and its member, not the temporary folder."""
    try:
        return load_cameras(model)
    except InputError as exc:
        member = members.get(Path(str(exc.source)).name)
        problem = exc.problem
        for extracted, original in members.items():
            problem = problem.replace(str(model / extracted), original)
        problem = problem.replace(str(model), "the model")
        raise UploadError(f"{name}:{member}" if member else name, exc.element, problem) from exc
    except Exception as exc:
        raise _as_upload_error(exc, name, "cameras") from exc


def _camera_meta(cams, name: str, image_names: list[str], photos: dict[str, str] | None = None
                 ) -> tuple[dict, list[str]]:
    """meta and warnings of a loaded CameraSet; `photos` (label -> photo file name, Metashape projects)
    name images too."""
    labels = sorted(str(k) for k in cams.keys())
    unaligned = [str(x) for x in getattr(cams, "unaligned", [])]
    disabled = [str(x) for x in getattr(cams, "disabled", [])]
    if not labels:
        raise UploadError(name, "cameras", "no aligned, enabled camera in the file"
                          + (f" ({len(unaligned)} unaligned, {len(disabled)} disabled)" if unaligned or disabled else ""))
    warnings = []
    if unaligned:
        warnings.append(f"{name}: {len(unaligned)} camera(s) not aligned: {_limited(unaligned)}")
    if disabled:
        warnings.append(f"{name}: {len(disabled)} camera(s) disabled: {_limited(disabled)}")
    known = set(labels) | set(unaligned) | set(disabled) | set((photos or {}).values())
    orphans = [n for n in image_names if camera_for(n, known) is None]
    if orphans:
        warnings.append(f"{name}: {len(orphans)} uploaded image(s) that no camera names: {_limited(orphans)}")
    for lab in labels:
        _check_intrinsics(cams[lab], name, lab)
    meta = {"labels": labels, "unaligned": unaligned, "disabled": disabled, "n_aligned": len(labels),
            "sizes": {lab: [int(cams[lab].width), int(cams[lab].height)] for lab in labels},
            "format": str(getattr(cams, "format", "")), **camera_scale(cams, name)}
    geo = getattr(cams, "georeference", None)
    if geo is not None:  # world -> the chunk's CRS from the markers (core/georef.py): the GeoJSON export's
        meta["georeference"] = geo.to_dict()
    return meta, warnings


MAX_IMAGE_SIDE = 100_000  # pixels: larger than any camera sensor


def _check_intrinsics(cam, name: str, label: str) -> None:
    """An aligned camera's image size is 1..MAX_IMAGE_SIDE pixels and its focal lengths finite and > 0."""
    k = cam.intrinsics
    for key in ("width", "height"):
        v = getattr(k, key)
        if not 1 <= v <= MAX_IMAGE_SIDE:
            raise UploadError(name, f"camera {label!r} {key}", f"{v} pixels: outside 1..{MAX_IMAGE_SIDE}")
    for key in ("fx", "fy"):
        v = float(getattr(k, key))
        if not math.isfinite(v) or v <= 0 or v > 1e3 * MAX_IMAGE_SIDE:
            raise UploadError(name, f"camera {label!r} focal length", f"{v:g} pixels: must be finite and > 0")


def camera_scale(cams, name: str) -> dict:
    """{"metres_per_unit": s or None, "metres_per_unit_source": where the camera file got it, or None}.

    Read with getattr: CameraSet.metres_per_unit (and _source) are set by the camera readers that can find a
    scale (Metashape chunk transform / scale bars, camera JSON); older readers have neither."""
    try:
        s = check_metres_per_unit(getattr(cams, "metres_per_unit", None), "the camera file's metres_per_unit")
    except ValueError as exc:
        raise UploadError(name, "scale", str(exc)) from exc
    src = getattr(cams, "metres_per_unit_source", None) if s is not None else None
    return {"metres_per_unit": s, "metres_per_unit_source": (f"cameras:{src}" if src else "cameras") if s else None}


# ------------------------------------------------------------------------------------------- images
def check_image_name(name: str) -> str:
    """The image name kept for an uploaded image (its base name); refuses unusable names."""
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    if not base or base in (".", "..") or len(base) > 255 or any(ord(c) < 32 for c in base):
        raise UploadError(name or "(unnamed)", "filename", "not a usable image file name")
    if Path(base).suffix.lower() not in IMAGE_SUFFIXES:
        raise UploadError(base, "filename", f"not an image file name (expected one of {sorted(IMAGE_SUFFIXES)})")
    return base


def check_image_head(name: str, head: bytes) -> None:
    if not any(head.startswith(m) for m in _MAGIC):
        raise UploadError(name, "content", "not a JPEG, PNG or TIFF image")


def check_image(path: Path, name: str) -> dict:
    """Decode the image cheaply before it is stored: the header (format, size) and, for JPEG, the whole entropy-
    coded stream at 1/8 scale (DCT scaling: about 1/64 of a full decode, yet every byte is read, so a truncated or
    corrupt file fails here, not in a job); PNG and TIFF are verified (chunk CRCs) and decoded. Returns meta
    {format, width, height}; raises UploadError naming `name` (never the server's temporary path)."""
    with open(path, "rb") as fh:
        check_image_head(name, fh.read(16))
    ImageFile.LOAD_TRUNCATED_IMAGES = False
    try:
        with Image.open(path) as im:
            fmt, (width, height) = im.format, im.size
            if width < 1 or height < 1:
                raise UploadError(name, "size", f"image of {width} x {height} pixels")
            if fmt == "JPEG":
                im.draft(im.mode, (max(1, width // 8), max(1, height // 8)))
                im.load()
            else:
                im.verify()
        if fmt != "JPEG":
            with Image.open(path) as im:  # verify() leaves the image unusable: decode from a fresh handle
                im.load()
    except UploadError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        problem = str(exc).replace(str(path), name).replace(Path(path).name, name)
        raise UploadError(name, "content", f"not a readable image: {problem}"[:300]) from exc
    return {"format": fmt, "width": int(width), "height": int(height)}


def check_image_camera(name: str, camera_labels: set[str] | None) -> str | None:
    if camera_labels is None:
        return None
    cam = camera_for(name, camera_labels)
    if cam is None:
        raise UploadError(name, "camera", "no camera in the uploaded cameras file names this image")
    return cam


def open_image_archive(path: Path, archive_name: str) -> Archive:
    """Open a zip or tar (any compression) of images (core/io/archive.py: absolute paths, '..', links and
    special files refused before anything is stored); its entries are the images by base name, refused when
    two share one. Non-image entries (and OS junk) are skipped."""
    seen: dict[str, str] = {}
    arc = open_archive(path, archive_name)
    members, arc.entries = arc.entries, []
    try:
        for e in members:
            if is_junk(e.name) or Path(e.name).suffix.lower() not in IMAGE_SUFFIXES:
                arc.skipped.append(e.name)
                continue
            base = e.name.rsplit("/", 1)[-1]
            if base in seen:
                raise UploadError(archive_name, e.name, f"duplicate image name {base!r} (also {seen[base]!r})")
            seen[base] = e.name
            arc.entries.append(ArchiveEntry(check_image_name(base), e.member, e.size))
    except BaseException:
        arc.close()
        raise
    return arc


# -------------------------------------------------------------------------------------- annotations
def _coco_images(ds) -> dict[int, str]:
    """COCO image id -> file name, whatever shape the dataset keeps its images in."""
    images = getattr(ds, "images", None)
    if images is None and isinstance(ds, dict):
        images = ds.get("images")
    if isinstance(images, dict):
        images = list(images.values())
    out: dict[int, str] = {}
    for im in images or []:
        iid = im.get("id") if isinstance(im, dict) else getattr(im, "id", None)
        fn = im.get("file_name") if isinstance(im, dict) else getattr(im, "file_name", None)
        if iid is not None and fn is not None:
            out[int(iid)] = str(fn)
    return out


def _coco_categories(ds) -> dict[int, str]:
    cats = getattr(ds, "categories", None)
    if cats is None and isinstance(ds, dict):
        cats = ds.get("categories")
    if isinstance(cats, dict):
        cats = list(cats.values())
    out: dict[int, str] = {}
    for c in cats or []:
        cid = c.get("id") if isinstance(c, dict) else getattr(c, "id", None)
        nm = c.get("name") if isinstance(c, dict) else getattr(c, "name", None)
        if cid is not None:
            out[int(cid)] = str(nm)
    return out


def validate_annotations(path: Path, name: str, image_names: list[str]) -> tuple[dict, list[str]]:
    try:
        ds = read_coco(path)
    except Exception as exc:
        raise _as_upload_error(exc, name, "annotations") from exc
    images = _coco_images(ds)
    anns = getattr(ds, "annotations", None) or []
    cats = _coco_categories(ds)
    warnings = []
    have = {n.rsplit("/", 1)[-1] for n in image_names}
    missing = sorted({fn for fn in images.values() if fn.replace("\\", "/").rsplit("/", 1)[-1] not in have})
    if missing:
        warnings.append(f"{name}: {len(missing)} annotated image(s) not uploaded (yet): {_limited(missing)}")
    if not anns:
        warnings.append(f"{name}: no annotations in the file")
    return {"n_images": len(images), "n_annotations": len(anns), "categories": {str(k): v for k, v in cats.items()}}, warnings


def validate_split(path: Path, name: str, image_names: list[str]) -> tuple[dict, list[str]]:
    """`{"train": [image name, ...], "test": [...]}`: the thesis's two portions of a survey."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UploadError(name, "split", f"not a JSON file: {exc}") from exc
    if not isinstance(data, dict) or not set(data) & {"train", "test"}:
        raise UploadError(name, "split", 'expected an object {"train": [image names], "test": [image names]}')
    for key, vals in data.items():
        if key not in ("train", "test"):
            raise UploadError(name, key, "unknown key (only 'train' and 'test')")
        if not isinstance(vals, list) or not all(isinstance(x, str) and x for x in vals):
            raise UploadError(name, key, "must be a list of image file names")
    both = set(data.get("train", [])) & set(data.get("test", []))
    if both:
        raise UploadError(name, "test", f"{len(both)} image(s) in both train and test: {_limited(sorted(both))}")
    have = {n.rsplit("/", 1)[-1] for n in image_names}
    have |= {n.rsplit(".", 1)[0] for n in have}
    listed = [*data.get("train", []), *data.get("test", [])]
    unknown = sorted({n for n in listed if n.rsplit("/", 1)[-1] not in have})
    warnings = [f"{name}: {len(unknown)} listed image(s) not uploaded (yet): {_limited(unknown)}"] if unknown else []
    return {"n_train": len(data.get("train", [])), "n_test": len(data.get("test", []))}, warnings


# --------------------------------------------------------------------------------------- detections
@dataclass
class DetectionRow:
    image_name: str
    class_id: int
    class_name: str | None
    box: tuple[float, float, float, float]
    score: float


def detection_image_table(annotations_path: Path | None, image_names: list[str], camera_meta: dict | None):
    """The images a detection set may name (core.io.detections.ImageTable): the annotations' images and ids
    when annotations are uploaded, else the uploaded images with the documented ids (sorted by file name,
    1..N). Sizes from the annotations, else from the cameras naming the images."""
    cam_sizes = (camera_meta or {}).get("sizes") or {}
    sizes = {}
    for n in image_names:
        cam = camera_for_meta(n, camera_meta, set(cam_sizes))
        if cam is not None:
            sizes[n] = tuple(cam_sizes[cam])
    if annotations_path is not None:
        ds = read_coco(annotations_path)  # validated on upload
        return ImageTable.from_coco_images(ds.images, sizes), ds
    return ImageTable.by_name_rule(image_names, sizes), None


def validate_detections(path: Path, name: str, annotations_path: Path | None, image_names: list[str] = (),
                        camera_meta: dict | None = None) -> tuple[dict, list[str], list[DetectionRow]]:
    """A detection set (COCO results) read by core.io.detections.read_detections against the survey's images
    (see detection_image_table) and classes (the vocabulary the worker uses). Refused (422 naming the file,
    `detections[i].field` and the problem): unknown images or class ids, boxes outside their image, scores
    NaN or outside [0, 1]; also a file that names images when none are uploaded yet."""
    image_names = list(image_names)
    if annotations_path is None and not image_names:
        raise UploadError(name, "detections", "upload the images (or annotations.json) first: detections are "
                          "checked against the survey's images, and image ids resolve through them")
    table, ds = detection_image_table(annotations_path, image_names, camera_meta)
    voc = Vocabulary.default()
    try:
        dets = read_detections(path, table, voc.ids)
    except Exception as exc:
        raise _as_upload_error(exc, name, "detections") from exc
    cats = {int(i): n for i, n in zip(voc.ids, voc.names)}
    warnings: list[str] = []
    have = {n.rsplit("/", 1)[-1] for n in image_names}
    rows = []
    for i, c, b, sc in zip(dets.image_ids, dets.class_ids, dets.boxes, dets.scores):
        rows.append(DetectionRow(table.by_id[int(i)].file_name, int(c), cats.get(int(c)), tuple(map(float, b)),
                                 float(sc)))
    named = {r.image_name for r in rows}
    absent = sorted(n for n in named if camera_for(n, have) is None)
    if absent:
        warnings.append(f"{name}: {len(absent)} image(s) with detections not uploaded (yet): {_limited(absent)}")
    if not rows:
        warnings.append(f"{name}: the detection set is empty")
    meta = {"n_detections": len(rows), "n_images": len(named), "image_ids": table.id_rule}
    return meta, warnings, rows


# -------------------------------------------------------------------------------------- checkpoints
def validate_checkpoint(path: Path, name: str) -> tuple[dict, list[str]]:
    """Checkpoints are loaded by the workers; here only the container is recognised (torch zip or pickle)."""
    with open(path, "rb") as fh:
        head = fh.read(4)
    if not head:
        raise UploadError(name, "content", "empty checkpoint file")
    warnings = []
    if not (head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"):
        warnings.append(f"{name}: not a torch zip or pickle file; the worker may refuse it")
    return {}, warnings


# -------------------------------------------------------------------------------------------- truth
def validate_truth_array(path: Path, name: str, n_faces: int | None) -> tuple[dict, list[str]]:
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as exc:
        raise UploadError(name, "npy", f"not a NumPy .npy array: {type(exc).__name__}: {exc}"[:300]) from exc
    if not isinstance(arr, np.ndarray) or arr.ndim != 1 or arr.dtype.kind not in "iu":
        raise UploadError(name, "array", f"expected a 1-D integer array, got shape {getattr(arr, 'shape', '?')} "
                          f"dtype {getattr(arr, 'dtype', '?')}")
    if n_faces is not None and arr.shape[0] != n_faces:
        raise UploadError(name, "length", f"{arr.shape[0]} values for a mesh of {n_faces} faces")
    warnings = [] if n_faces is not None else [f"{name}: no mesh uploaded yet: length not checked"]
    return {"length": int(arr.shape[0])}, warnings


def validate_truth_colonies(path: Path, name: str) -> tuple[dict, list[str]]:
    try:
        with open(path, "rb") as fh:
            data = json.load(fh)
    except Exception as exc:
        raise UploadError(name, "json", f"not JSON: {exc}"[:300]) from exc
    if not isinstance(data, list):
        raise UploadError(name, "colonies", "expected a JSON list of colonies")
    seen: set[int] = set()
    for i, c in enumerate(data):
        if not isinstance(c, dict) or "id" not in c or "class_id" not in c:
            raise UploadError(name, f"colonies[{i}]", "each colony needs `id` and `class_id`")
        for key in ("id", "class_id"):
            if not _is_int(c[key]) or not -1 <= c[key] <= 2**31 - 1:
                raise UploadError(name, f"colonies[{i}].{key}", f"expected an integer from -1 to 2^31-1, got "
                                  f"{type(c[key]).__name__} {str(c[key])[:50]}")
        if c["id"] in seen:
            raise UploadError(name, f"colonies[{i}].id", f"colony id {c['id']} appears twice")
        seen.add(c["id"])
        aabb = c.get("aabb")
        if aabb is not None and (not isinstance(aabb, list) or len(aabb) != 6 or not all(map(_is_finite, aabb))):
            raise UploadError(name, f"colonies[{i}].aabb", "expected [xmin,ymin,zmin,xmax,ymax,zmax], finite numbers")
        for key, value in c.items():
            if isinstance(value, float) and not math.isfinite(value):
                raise UploadError(name, f"colonies[{i}].{key}", f"non-finite number {value}")
    return {"n_colonies": len(data)}, []


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def iter_chunks(fh, size: int = 1 << 20) -> Iterator[bytes]:
    while chunk := fh.read(size):
        yield chunk
