"""A survey on disk: labelled mesh, cameras, images, optional COCO annotations, split and truth.

Folder layout (what `reeflift synth` writes and what users upload): see docs/interfaces.md.
"""
from __future__ import annotations
# Deferred imports: the camera readers load only when a survey is read with its geometry.

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from core.cameras import Camera, CameraSet
from core.errors import InputError
from core.io.coco import CocoDataset, read_coco
from core.mesh import Mesh
from core.vocabulary import Vocabulary, load_vocabulary
from core.io.mesh import load_mesh
from core.io.metashape_project import PROJECT_SUFFIXES
from core.io.metashape_project import extract_project_mesh
from core.names import image_name_keys
from core.raycast import RayCaster
from core.units import check_metres_per_unit

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


@dataclass
class ImageInfo:
    id: int
    file_name: str
    path: Path | None
    camera_label: str
    width: int
    height: int


@dataclass
class Truth:
    """face_labels : (F,) int64 true class; face_colony : (F,) int64 colony id (-1 substrate); colonies: dicts."""

    face_labels: np.ndarray
    face_colony: np.ndarray
    colonies: list[dict]

    def colony_by_id(self) -> dict[int, dict]:
        return {int(c["id"]): c for c in self.colonies}


@dataclass
class Survey:
    root: Path
    mesh: Mesh | None  # None when loaded with geometry=False
    cameras: CameraSet
    vocabulary: Vocabulary
    images: dict[int, ImageInfo]
    annotations: CocoDataset | None = None
    split: dict[str, list[str]] = field(default_factory=dict)
    truth: Truth | None = None
    warnings: list[str] = field(default_factory=list)
    # Metres per mesh unit (core/units.py): the caller's, else the camera file's; None = unknown.
    metres_per_unit: float | None = None
    # Every image id -> file name, also of images without an aligned camera (not in `images`): what
    # detection files may name (core/io/detections.py).
    image_names: dict[int, str] = field(default_factory=dict)

    def camera(self, image_id: int) -> Camera:
        return self.cameras[self.images[int(image_id)].camera_label]

    def image_ids(self, split: str | None = None) -> list[int]:
        """Ids of the images with a camera, in id order; `split` is "train", "test" or None (all)."""
        if split is None or split == "all":
            return sorted(self.images)
        if split not in self.split:
            raise InputError(self.root / "split.json", split, f"no '{split}' split in this survey")

        names = set(self.split[split])
        stems = {image_name_keys(n)[2] for n in names}
        return sorted(i for i, im in self.images.items()
                      if im.file_name in names or image_name_keys(im.file_name)[2] in stems)

    @cached_property
    def caster(self):
        return RayCaster(self.mesh)


def load_truth(root: Path) -> Truth | None:
    tdir = root / "truth"
    if not (tdir / "colonies.json").exists():
        return None
    try:
        return Truth(
            face_labels=np.load(tdir / "face_labels.npy").astype(np.int64),
            face_colony=np.load(tdir / "face_colony.npy").astype(np.int64),
            colonies=json.loads((tdir / "colonies.json").read_text()),
        )
    except (OSError, ValueError) as exc:
        raise InputError(tdir, "truth", f"unreadable truth files: {exc}") from exc


def load_survey(root: str | Path, mesh_path: str | Path | None = None, cameras_path: str | Path | None = None,
                labels_path: str | Path | None = None, geometry: bool = True,
                metres_per_unit: float | None = None, chunk: str | None = None, frame: int | None = None) -> Survey:
    """Load a survey folder. Images are matched to cameras by file stem == camera label, or for a
    Metashape project by the file name of the camera's photo (core/names.py).

    Image ids: those of annotations.json, or without it the files of images/ sorted by name, ids 1..N
    (the rule detection files that name images by `image_id` rely on; docs/interfaces.md).
    metres_per_unit: the survey's scale (overrides the camera file's `CameraSet.metres_per_unit`).
    cameras_path may be a Metashape project (.psx with its .files/ folder, or .psz; without cameras_path
    the folder's one project is used when it has no other camera file); `chunk` picks its chunk by label
    (default: the active one) and `frame` its frame (the id; a multi-frame chunk needs it). Without a mesh file (mesh_path, or mesh.ply|obj|off in the folder) the
    project's own mesh is read, in the cameras' world frame.

    geometry=False reads only the image half (vocabulary, annotations, split, images/): no mesh, cameras
    or per-facet truth (Survey.mesh and .truth None, .cameras an empty CameraSet), so a 2D detector can
    train on a folder of annotated photos without paying for the mesh. `images` are then the COCO
    images (each needs width and height), camera_label = file stem, or without annotations.json the
    files of images/ with ids 1.. in name order and sizes from their headers.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "folder", "survey folder not found")
    vocab = load_vocabulary(root / "vocabulary.json" if (root / "vocabulary.json").exists() else None)
    mesh, cameras = None, CameraSet()
    if geometry:
        from core.io.cameras import load_cameras

        cameras_path = Path(cameras_path) if cameras_path else _find_cameras(root)
        if cameras_path.name == "cameras.txt":
            cameras_path = cameras_path.parent
        cameras = load_cameras(cameras_path, chunk=chunk, frame=frame)
        if labels_path is None:
            for cand in ("labels.npy", "labels.txt", "labels.csv"):
                if (root / cand).exists():
                    labels_path = root / cand
        mesh = _load_survey_mesh(root, mesh_path, cameras_path, cameras, labels_path, vocab)
    elif chunk is not None or frame is not None:
        raise InputError(root, "chunk", "a chunk or frame is only chosen with the survey's geometry (cameras and mesh)")
    annotations = read_coco(root / "annotations.json") if (root / "annotations.json").exists() else None
    split = {}
    if (root / "split.json").exists():
        try:
            split = json.loads((root / "split.json").read_text())
        except json.JSONDecodeError as exc:
            raise InputError(root / "split.json", f"line {exc.lineno}", exc.msg) from exc
    image_dir = root / "images"
    files = {p.name: p for p in sorted(image_dir.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES} \
        if image_dir.is_dir() else {}
    warnings: list[str] = []
    photo_index = _photo_index(cameras)
    images: dict[int, ImageInfo] = {}
    image_names: dict[int, str] = {}
    if annotations is not None:
        entries = [(int(im["id"]), str(im["file_name"]), im.get("width"), im.get("height")) for im in annotations.images]
    else:
        entries = [(i + 1, name, None, None) for i, name in enumerate(files)]
    for k, (image_id, name, w, h) in enumerate(entries):
        image_names[image_id] = name
        path = files.get(name.rsplit("/", 1)[-1])
        if not geometry:
            w, h = _image_size(root, k, path, w, h, annotations is not None)
            images[image_id] = ImageInfo(image_id, name, path, Path(name).stem, w, h)
            continue
        cam = _camera_of(cameras, name, photo_index)
        if cam is None:
            warnings.append(f"image {name}: no aligned camera")
            continue
        images[image_id] = ImageInfo(image_id, name, path, cam.label, int(w or cam.width), int(h or cam.height))

    try:
        scale = check_metres_per_unit(metres_per_unit if metres_per_unit is not None
                                      else getattr(cameras, "metres_per_unit", None))
    except ValueError as exc:
        raise InputError(root, "metres_per_unit", str(exc)) from None
    return Survey(root=root, mesh=mesh, cameras=cameras, vocabulary=vocab, images=images, annotations=annotations,
                  split=split, truth=load_truth(root) if geometry else None, warnings=warnings,
                  metres_per_unit=scale, image_names=image_names)


_MESH_NAMES = ("mesh.ply", "mesh.obj", "mesh.off")
_CAMERA_NAMES = ("cameras.xml", "cameras.json", "sparse/0", "sparse", "cameras.txt")


def _find_cameras(root: Path) -> Path:
    """The folder's camera file: a usual name (_CAMERA_NAMES), else its one Metashape project."""
    for n in _CAMERA_NAMES:
        if (root / n).exists():
            return root / n

    projects = sorted(p for p in root.iterdir() if p.suffix.lower() in PROJECT_SUFFIXES and p.is_file())
    if len(projects) == 1:
        return projects[0]
    if projects:
        raise InputError(root, "cameras", f"{len(projects)} Metashape projects ({', '.join(p.name for p in projects)}): "
                         "name one as the cameras path")
    raise InputError(root, "cameras", f"not found (looked for {', '.join(_CAMERA_NAMES)}, *.psx, *.psz)")


def _load_survey_mesh(root: Path, mesh_path, cameras_path: Path, cameras: CameraSet, labels_path, vocab) -> Mesh:
    """The mesh file given or found in the folder, else a Metashape project's own mesh (world frame)."""
    if mesh_path is None:
        found = [root / n for n in _MESH_NAMES if (root / n).exists()]
        mesh_path = found[0] if found else None
    if mesh_path is not None:
        return load_mesh(mesh_path, labels=labels_path, vocabulary=vocab)
    if getattr(cameras, "format", "") != "metashape-project":
        raise InputError(root, "mesh", f"not found (looked for {', '.join(_MESH_NAMES)})")
    import tempfile

    with tempfile.TemporaryDirectory(prefix="reeflift-project-mesh-") as tmp:
        extracted = Path(tmp) / "mesh.ply"
        extract_project_mesh(cameras_path, extracted, cameras.chunk_label, frame=getattr(cameras, "frame_id", None))
        return load_mesh(extracted, labels=labels_path, vocabulary=vocab)


def _photo_index(cameras: CameraSet) -> dict[str, str]:
    """A project's photo base names and stems -> camera label (base names win over stems)."""
    index: dict[str, str] = {}
    for label, photo in getattr(cameras, "photos", {}).items():
        _, base, stem = image_name_keys(photo)
        index.setdefault(stem, label)
    for label, photo in getattr(cameras, "photos", {}).items():
        index[image_name_keys(photo)[1]] = label
    return index


def _camera_of(cameras: CameraSet, image_name: str, photo_index: dict[str, str]) -> Camera | None:
    """The camera of an image: by its project photo's file name first, else by label (CameraSet.find)."""
    for key in image_name_keys(image_name)[1:]:
        label = photo_index.get(key)
        if label is not None and label in cameras:
            return cameras[label]
    return cameras.find(image_name)


def _image_size(root: Path, k: int, path: Path | None, w, h, annotated: bool) -> tuple[int, int]:
    """(width, height) of an image without a camera: from annotations.json, or from an unannotated file's header."""
    if annotated:
        try:
            return int(w), int(h)
        except (TypeError, ValueError):
            raise InputError(root / "annotations.json", f"images[{k}]", "needs width and height") from None
    from PIL import Image

    try:
        with Image.open(path) as im:  # reads the header only
            return im.size
    except OSError as exc:
        raise InputError(path, "file", f"not a readable image: {exc}") from exc
