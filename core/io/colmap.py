"""COLMAP sparse models, text (`cameras.txt`, `images.txt`) and binary (`cameras.bin`, `images.bin`).

Reader and writers. COLMAP stores world-to-camera poses (Hamilton quaternion w, x, y, z and t); the
camera centre is -R^T t. Its pixel convention (first pixel centre at 0.5) is the project's, so cx, cy are
used as written. Camera label = image NAME with its extension stripped (subfolders kept:
"left/IMG_1.jpg" -> "left/IMG_1"). Camera.sensor = the COLMAP camera id as a string.

Supported models and their parameters (FULL_OPENCV's k4..k6 are the rational denominators d1..d3 of the
internal model, its k3 the r^6 numerator term). The *_FISHEYE models are the internal model with the
equidistant projection (core/cameras/intrinsics.py): COLMAP's radius theta is the internal radius, its k1..k4 the
radial terms in theta^2, THIN_PRISM_FISHEYE's p1, p2 the internal p1, p2 (same order) and sx1, sy1 the
thin-prism terms. COLMAP itself rejects points at or behind the camera plane; reeflift keeps the lens's
rays beyond 90 degrees off-axis (the same formula in theta).
"""
from __future__ import annotations

import posixpath
import struct
from pathlib import Path

import numpy as np

from core.cameras import Camera, CameraSet, Distortion, FileReference, Intrinsics
from core.errors import InputError
from core.io.camjson import sensor_description

# name -> (COLMAP model id, parameter names); ids from COLMAP's src/colmap/sensor/models.h.
MODELS: dict[str, tuple[int, tuple[str, ...]]] = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "FULL_OPENCV": (6, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    "OPENCV_FISHEYE": (5, ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    "SIMPLE_RADIAL_FISHEYE": (8, ("f", "cx", "cy", "k")),
    "RADIAL_FISHEYE": (9, ("f", "cx", "cy", "k1", "k2")),
    "THIN_PRISM_FISHEYE": (10, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
}
FISHEYE_MODELS = ("SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "OPENCV_FISHEYE", "THIN_PRISM_FISHEYE")
# Models COLMAP defines that reeflift refuses (name, number of parameters) so the binary reader can
# name them.
_OTHER_MODELS = {7: ("FOV", 5), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16)}
_MODEL_BY_ID = {mid: name for name, (mid, _) in MODELS.items()}
__doc__ += "".join(f"\n- {name}: {', '.join(p)}" for name, (_, p) in MODELS.items()) + "\n"


# -- maths -----------------------------------------------------------------------------------------------
def intrinsics_from_params(model: str, width: int, height: int, params, source="", element="") -> Intrinsics:
    """COLMAP model name, size and parameter list -> Intrinsics."""
    if model not in MODELS:
        raise InputError(source, element, f"camera model {model} is not supported "
                         f"(supported: {', '.join(MODELS)})")
    names = MODELS[model][1]
    if len(params) != len(names):
        raise InputError(source, element, f"{model} takes {len(names)} parameters, found {len(params)}")
    p = dict(zip(names, (float(v) for v in params)))
    if not all(np.isfinite(list(p.values()))):
        raise InputError(source, element, "parameters contain NaN or infinity")
    if width <= 0 or height <= 0:
        raise InputError(source, element, f"image size must be positive, found {width}x{height}")
    fx = p.get("fx", p.get("f"))
    fy = p.get("fy", p.get("f"))
    if fx == 0 or fy == 0:
        raise InputError(source, element, "focal length is zero")
    if model in ("SIMPLE_RADIAL", "SIMPLE_RADIAL_FISHEYE"):
        dist = Distortion(k1=p["k"])
    elif model == "FULL_OPENCV":
        dist = Distortion(k1=p["k1"], k2=p["k2"], k3=p["k3"], d1=p["k4"], d2=p["k5"], d3=p["k6"],
                          p1=p["p1"], p2=p["p2"])
    else:
        dist = Distortion(**{k: p.get(k, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2", "sx1", "sy1")})
    projection = "equidistant" if model in FISHEYE_MODELS else "perspective"
    return Intrinsics(int(width), int(height), fx, fy, p["cx"], p["cy"], 0.0, dist, projection)


def params_from_intrinsics(intr: Intrinsics, model: str | None = None, source="", element="") -> tuple[str, list[float]]:
    """Intrinsics -> (model name, parameters); the simplest model that holds them unless `model` is given."""
    d = intr.distortion
    if intr.projection == "equisolid":
        raise InputError(source, element, "COLMAP has no equisolid fisheye model")
    if intr.skew or d.p3 or d.p4 or (d.k4 and not intr.is_fisheye):
        raise InputError(source, element, "COLMAP cannot hold skew, p3, p4, or k4 of a perspective lens")
    square = intr.fx == intr.fy
    if model is None and intr.is_fisheye:
        if d.p1 or d.p2 or d.sx1 or d.sy1:
            model = "THIN_PRISM_FISHEYE"
        elif d.k3 or d.k4 or not square:
            model = "OPENCV_FISHEYE"
        else:
            model = "RADIAL_FISHEYE" if d.k2 else "SIMPLE_RADIAL_FISHEYE"
    elif model is None:
        if d.k3 or d.d1 or d.d2 or d.d3:
            model = "FULL_OPENCV"
        elif d.p1 or d.p2 or (not square and (d.k1 or d.k2)):
            model = "OPENCV"
        elif d.k2:
            model = "RADIAL"
        elif d.k1:
            model = "SIMPLE_RADIAL"
        else:
            model = "SIMPLE_PINHOLE" if square else "PINHOLE"
    if model not in MODELS:
        raise InputError(source, element, f"camera model {model} is not supported")
    values = {"f": intr.fx, "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "k": d.k1,
              "k1": d.k1, "k2": d.k2, "k3": d.k3, "k4": d.k4 if model in FISHEYE_MODELS else d.d1,
              "k5": d.d2, "k6": d.d3, "p1": d.p1, "p2": d.p2, "sx1": d.sx1, "sy1": d.sy1}
    names = MODELS[model][1]
    back = intrinsics_from_params(model, intr.width, intr.height, [values[n] for n in names])
    if back != intr:
        raise InputError(source, element, f"model {model} cannot hold these intrinsics")
    return model, [float(values[n]) for n in names]


def qvec_to_rotation(q: np.ndarray) -> np.ndarray:
    """(4,) Hamilton quaternion (w, x, y, z), any norm > 0 -> (3, 3) rotation matrix."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.abs(q).max()  # first scale to <= 1 so the norm cannot overflow
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_qvec(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) unit quaternion (w, x, y, z) with w >= 0 (largest-component method)."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    cands = [tr, m[0, 0], m[1, 1], m[2, 2]]
    i = int(np.argmax(cands))
    if i == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif i == 1:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif i == 2:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def pose_from_qt(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World-to-camera (q (4,), t (3,)) -> camera-to-world (4, 4): R^T and centre -R^T t."""
    r = qvec_to_rotation(q)
    pose = np.eye(4)
    pose[:3, :3] = r.T
    pose[:3, 3] = -r.T @ np.asarray(t, dtype=np.float64)
    return pose


def qt_from_pose(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world (4, 4) -> world-to-camera (q (4,), t (3,))."""
    r = pose[:3, :3].T
    return rotation_to_qvec(r), -r @ pose[:3, 3]


def label_from_name(name: str) -> str:
    """COLMAP image name -> camera label: the extension of the last path component stripped."""
    return posixpath.splitext(name.replace("\\", "/"))[0]


# -- building the CameraSet ------------------------------------------------------------------------------
def _assemble(cams: dict[int, tuple[str, Intrinsics]], images: list[tuple[int, str, np.ndarray, np.ndarray, int]],
              source, images_source, fmt: str) -> CameraSet:
    """cams: id -> (model, intrinsics); images: (image id, name, q, t, camera id) -> CameraSet."""
    out: list[Camera] = []
    seen: set[str] = set()
    usage = {cid: 0 for cid in cams}
    for iid, name, q, t, cid in images:
        where = f"image[id={iid},name={name}]"
        if cid not in cams:
            raise InputError(images_source, f"{where}/camera_id", f"refers to missing camera {cid}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
            raise InputError(images_source, f"{where}/pose", "contains NaN or infinity")
        if not np.abs(q).max() > 0:
            raise InputError(images_source, f"{where}/qvec", "zero quaternion")
        label = label_from_name(name)
        if label in seen:
            raise InputError(images_source, where, f"duplicate camera label {label!r}")
        seen.add(label)
        usage[cid] += 1
        out.append(Camera(label, cams[cid][1], pose_from_qt(q, t), str(cid)))
    descs = {str(cid): sensor_description(str(cid), intr, label=f"camera {cid}", cameras=usage[cid], model=model)
             for cid, (model, intr) in cams.items()}
    return CameraSet(out, sensors=descs, reference=FileReference(
        source=str(source), format=fmt, metres_per_unit_source="unknown: COLMAP models carry no scale"))


# -- text ------------------------------------------------------------------------------------------------
def _data_lines(path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "file", "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, "file", f"cannot read: {exc}") from None
    return text.splitlines()


def _numbers(tokens, kind, source, element) -> list:
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise InputError(source, element, f"expected numbers, found {' '.join(tokens)!r}") from None


def read_cameras_txt(path: Path) -> dict[int, tuple[str, Intrinsics]]:
    """cameras.txt -> camera id -> (model, Intrinsics)."""
    cams = {}
    for n, line in enumerate(_data_lines(path), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        where = f"line {n}: camera"
        if len(tok) < 4:
            raise InputError(path, where, "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
        cid, = _numbers(tok[:1], int, path, where)
        where = f"line {n}: camera[id={cid}]"
        if cid in cams:
            raise InputError(path, where, "duplicate camera id")
        w, h = _numbers(tok[2:4], int, path, where)
        params = _numbers(tok[4:], float, path, where)
        cams[cid] = (tok[1], intrinsics_from_params(tok[1], w, h, params, path, where))
    return cams


def read_images_txt(path: Path) -> list[tuple[int, str, np.ndarray, np.ndarray, int]]:
    """images.txt -> (image id, name, q (4,), t (3,), camera id) per image (two lines per image)."""
    images = []
    expect_points = False
    for n, line in enumerate(_data_lines(path), start=1):
        if expect_points:
            expect_points = False  # the 2D-point line (possibly empty) after each image line
            continue
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        where = f"line {n}: image"
        if len(tok) < 10:
            raise InputError(path, where, f"expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                             f"found {len(tok)} fields")
        iid, = _numbers(tok[:1], int, path, where)
        where = f"line {n}: image[id={iid}]"
        vals = np.array(_numbers(tok[1:8], float, path, where))
        cid, = _numbers(tok[8:9], int, path, where)
        images.append((iid, " ".join(tok[9:]), vals[:4], vals[4:], cid))
        expect_points = True
    return images


# -- binary ----------------------------------------------------------------------------------------------
class _Reader:
    """Bounds-checked little-endian reads; a short file raises InputError naming the element."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except FileNotFoundError:
            raise InputError(path, "file", "file not found") from None
        self.pos = 0

    def read(self, fmt: str, element: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise InputError(self.path, element, "file ends early (truncated)")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def skip(self, nbytes: int, element: str) -> None:
        if self.pos + nbytes > len(self.data):
            raise InputError(self.path, element, "file ends early (truncated)")
        self.pos += nbytes

    def cstring(self, element: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise InputError(self.path, element, "file ends early (truncated name)")
        raw = self.data[self.pos:end]
        self.pos = end + 1
        return raw.decode("utf-8", errors="replace")


def read_cameras_bin(path: Path) -> dict[int, tuple[str, Intrinsics]]:
    r = _Reader(path)
    (count,) = r.read("Q", "header")
    cams = {}
    for i in range(count):
        cid, mid, w, h = r.read("iiQQ", f"camera[{i}]")
        where = f"camera[id={cid}]"
        if cid in cams:
            raise InputError(path, where, "duplicate camera id")
        if mid in _MODEL_BY_ID:
            name = _MODEL_BY_ID[mid]
        elif mid in _OTHER_MODELS:
            raise InputError(path, where, f"camera model {_OTHER_MODELS[mid][0]} is not supported "
                             f"(supported: {', '.join(MODELS)})")
        else:
            raise InputError(path, where, f"unknown camera model id {mid}")
        params = r.read("d" * len(MODELS[name][1]), where)
        cams[cid] = (name, intrinsics_from_params(name, w, h, params, path, where))
    if r.pos != len(r.data):
        raise InputError(path, "end", f"{len(r.data) - r.pos} bytes after the last camera")
    return cams


def read_images_bin(path: Path) -> list[tuple[int, str, np.ndarray, np.ndarray, int]]:
    r = _Reader(path)
    (count,) = r.read("Q", "header")
    images = []
    for i in range(count):
        vals = r.read("i7di", f"image[{i}]")
        iid = vals[0]
        where = f"image[id={iid}]"
        name = r.cstring(where)
        where = f"image[id={iid},name={name}]"
        (npts,) = r.read("Q", f"{where}/num_points2D")
        r.skip(24 * npts, f"{where}/points2D")  # (double x, double y, int64 point3D_id) each
        images.append((iid, name, np.array(vals[1:5]), np.array(vals[5:8]), vals[8]))
    if r.pos != len(r.data):
        raise InputError(path, "end", f"{len(r.data) - r.pos} bytes after the last image")
    return images


# -- model folder ----------------------------------------------------------------------------------------
def find_colmap_model(folder: str | Path) -> Path | None:
    """The folder holding cameras.{txt,bin} + images.{txt,bin}: `folder`, `folder/sparse/0` or `folder/sparse`."""
    folder = Path(folder)
    for cand in (folder, folder / "sparse" / "0", folder / "sparse"):
        for ext in ("bin", "txt"):
            if (cand / f"cameras.{ext}").is_file() and (cand / f"images.{ext}").is_file():
                return cand
    return None


def read_colmap_model(folder: str | Path) -> CameraSet:
    """Read a COLMAP sparse model (binary preferred when both are present) -> CameraSet."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(folder, "folder", "not found")
    model = find_colmap_model(folder)
    if model is None:
        raise InputError(folder, "folder", "no COLMAP model (cameras.txt + images.txt or cameras.bin + "
                         "images.bin) here or in sparse/0 or sparse")
    if (model / "cameras.bin").is_file() and (model / "images.bin").is_file():
        cams = read_cameras_bin(model / "cameras.bin")
        return _assemble(cams, read_images_bin(model / "images.bin"), model, model / "images.bin", "colmap-binary")
    cams = read_cameras_txt(model / "cameras.txt")
    return _assemble(cams, read_images_txt(model / "images.txt"), model, model / "images.txt", "colmap-text")


def _prepare(cameras: CameraSet | list[Camera], model: str | None, image_ext: str, source):
    """-> ({camera id: (model, params, w, h)}, [(image id, name, q, t, camera id)])."""
    cams = list(cameras.values()) if isinstance(cameras, CameraSet) else list(cameras)
    by_intr: dict[Intrinsics, int] = {}
    cam_rows, img_rows = {}, []
    for i, cam in enumerate(cams, start=1):
        if cam.rolling_shutter is not None and not cam.rolling_shutter.is_zero():
            raise InputError(source, f"camera[label={cam.label}]/rolling_shutter",
                             "COLMAP models cannot hold rolling-shutter motion")
        if cam.intrinsics not in by_intr:
            cid = len(by_intr) + 1
            by_intr[cam.intrinsics] = cid
            name, params = params_from_intrinsics(cam.intrinsics, model, source, f"camera[label={cam.label}]")
            cam_rows[cid] = (name, params, cam.width, cam.height)
        q, t = qt_from_pose(cam.pose)
        img_rows.append((i, cam.label + image_ext, q, t, by_intr[cam.intrinsics]))
    return cam_rows, img_rows


def write_colmap_model(folder: str | Path, cameras: CameraSet | list[Camera], binary: bool = False,
                       model: str | None = None, image_ext: str = ".jpg") -> Path:
    """Write cameras.{txt,bin}, images.{txt,bin} and an empty points3D into `folder` (created).

    Image names are label + `image_ext`; cameras with identical intrinsics share one COLMAP camera.
    `model` forces a camera model (InputError when it cannot hold the intrinsics). Returns the folder.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cam_rows, img_rows = _prepare(cameras, model, image_ext, folder)
    if binary:
        with open(folder / "cameras.bin", "wb") as f:
            f.write(struct.pack("<Q", len(cam_rows)))
            for cid, (name, params, w, h) in cam_rows.items():
                f.write(struct.pack("<iiQQ", cid, MODELS[name][0], w, h))
                f.write(struct.pack("<" + "d" * len(params), *params))
        with open(folder / "images.bin", "wb") as f:
            f.write(struct.pack("<Q", len(img_rows)))
            for iid, name, q, t, cid in img_rows:
                f.write(struct.pack("<i7di", iid, *q, *t, cid))
                f.write(name.encode("utf-8") + b"\0")
                f.write(struct.pack("<Q", 0))
        (folder / "points3D.bin").write_bytes(struct.pack("<Q", 0))
    else:
        lines = ["# Camera list with one line of data per camera:",
                 "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                 f"# Number of cameras: {len(cam_rows)}"]
        lines += [" ".join([str(cid), name, str(w), str(h), *map(repr, params)])
                  for cid, (name, params, w, h) in cam_rows.items()]
        (folder / "cameras.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                 "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                 f"# Number of images: {len(img_rows)}"]
        for iid, name, q, t, cid in img_rows:
            lines.append(" ".join([str(iid), *(repr(float(v)) for v in (*q, *t)), str(cid), name]))
            lines.append("")
        (folder / "images.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        (folder / "points3D.txt").write_text("# 3D point list (empty)\n", encoding="utf-8")
    return folder
