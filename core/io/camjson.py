"""reeflift's own camera JSON (docs/camera-json.md): reader, writer and the shared sensor helpers.

The helpers (`intrinsics_to_dict`, `intrinsics_from_dict`, `sensor_description`, `assign_sensors`) live
here because every importer describes its sensors in the JSON's shape; the Metashape and COLMAP modules
import them from here, so nothing imports `core.io.cameras` (the dispatcher) and there are no cycles.
"""
from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from core.cameras import PROJECTIONS, Camera, CameraSet, Distortion, FileReference, Intrinsics, RollingShutter
from core.errors import InputError

FORMAT = "reeflift-cameras"
VERSION = 1
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "d1", "d2", "d3", "p1", "p2", "p3", "p4")
# Written only when non-zero, so files of lenses without them stay as they were.
OPTIONAL_DISTORTION_KEYS = ("sx1", "sy1")
# A pose's rotation part may differ from a rotation by text rounding, not by more.
_ROTATION_TOL = 1e-6


# -- shared helpers --------------------------------------------------------------------------------------
def intrinsics_to_dict(intr: Intrinsics) -> dict:
    """Intrinsics -> the JSON sensor object (all eleven distortion terms written, zeros included; the
    thin-prism sx1, sy1 and `projection` only when they are not zero / perspective)."""
    d = intr.distortion
    out = {
        "width": int(intr.width),
        "height": int(intr.height),
        "fx": float(intr.fx),
        "fy": float(intr.fy),
        "cx": float(intr.cx),
        "cy": float(intr.cy),
        "skew": float(intr.skew),
        "distortion": {k: float(getattr(d, k)) for k in DISTORTION_KEYS},
    }
    out["distortion"].update({k: float(getattr(d, k)) for k in OPTIONAL_DISTORTION_KEYS if getattr(d, k)})
    if intr.is_fisheye:
        out["projection"] = intr.projection
    return out


def _number(value, source, element: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(source, element, f"expected a number, found {value!r}")
    if not math.isfinite(value):
        raise InputError(source, element, f"not a finite number: {value!r}")
    return float(value)


def intrinsics_from_dict(data, source, element: str) -> Intrinsics:
    """The JSON sensor object -> Intrinsics; InputError naming `element` on a missing or bad field."""
    if not isinstance(data, dict):
        raise InputError(source, element, "expected an object")
    values = {}
    for key in ("width", "height", "fx", "fy", "cx", "cy"):
        if key not in data:
            raise InputError(source, f"{element}/{key}", "missing")
        values[key] = _number(data[key], source, f"{element}/{key}")
    for key in ("width", "height"):
        if values[key] <= 0 or values[key] != int(values[key]):
            raise InputError(source, f"{element}/{key}", f"expected a positive integer, found {data[key]!r}")
    for key in ("fx", "fy"):
        if values[key] == 0:
            raise InputError(source, f"{element}/{key}", "focal length is zero")
    skew = _number(data.get("skew", 0.0), source, f"{element}/skew")
    dist_data = data.get("distortion", {}) or {}
    if not isinstance(dist_data, dict):
        raise InputError(source, f"{element}/distortion", "expected an object")
    known = DISTORTION_KEYS + OPTIONAL_DISTORTION_KEYS
    unknown = sorted(set(dist_data) - set(known))
    if unknown:
        raise InputError(source, f"{element}/distortion", f"unknown terms {unknown}; known: {list(known)}")
    projection = data.get("projection", "perspective")
    if projection not in PROJECTIONS:
        raise InputError(source, f"{element}/projection",
                         f"expected one of {', '.join(PROJECTIONS)}, found {projection!r}")
    dist = Distortion(**{k: _number(v, source, f"{element}/distortion/{k}") for k, v in dist_data.items()})
    return Intrinsics(
        int(values["width"]), int(values["height"]), values["fx"], values["fy"], values["cx"], values["cy"],
        skew, dist, projection,
    )


def sensor_description(sensor_id: str, intr: Intrinsics | None, *, label: str = "", type: str = "frame",
                       cameras: int = 0, **extra) -> dict:
    """The `CameraSet.sensors` entry every importer writes (what `reeflift cameras info` prints).

    Keys: id, label, type, cameras (how many cameras use it), width, height, fx, fy, cx, cy, skew,
    distortion (only the terms in use), plus format-specific extras (e.g. COLMAP `model`).
    """
    desc = {"id": str(sensor_id), "label": label or str(sensor_id), "type": type, "cameras": int(cameras)}
    if intr is not None:
        full = intrinsics_to_dict(intr)
        full["distortion"] = {k: float(v) for k, v in intr.distortion.terms_in_use().items()}
        desc.update(full)
    desc.update(extra)
    return desc


def assign_sensors(cameras: Iterable[Camera]) -> tuple[dict[str, Intrinsics], list[str]]:
    """Group cameras into sensors: same `sensor` id and identical intrinsics share one.

    Returns (sensor id -> Intrinsics, the sensor id of each camera in order). Cameras with an empty
    sensor id share "0"; a sensor id used with different intrinsics is split as "id", "id_2", ...
    """
    sensors: dict[str, Intrinsics] = {}
    ids: list[str] = []
    for cam in cameras:
        base = cam.sensor or "0"
        sid, n = base, 1
        while sid in sensors and sensors[sid] != cam.intrinsics:
            n += 1
            sid = f"{base}_{n}"
        sensors.setdefault(sid, cam.intrinsics)
        ids.append(sid)
    return sensors, ids


def check_pose(pose: np.ndarray, source, element: str) -> np.ndarray:
    """A camera-to-world (4, 4) pose: finite, last row 0 0 0 1, rotation part a rotation (det +1)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise InputError(source, element, f"expected a 4x4 matrix, found shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise InputError(source, element, "contains NaN or infinity")
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-12):
        raise InputError(source, element, f"last row must be 0 0 0 1, found {pose[3].tolist()}")
    r = pose[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > _ROTATION_TOL or np.linalg.det(r) < 0:
        raise InputError(source, element, "rotation part is not a rotation (orthonormal, det +1)")
    return pose


# -- pure conversion -------------------------------------------------------------------------------------
def _camera_to_dict(cam: Camera, sensor_id: str) -> dict:
    out = {"label": cam.label, "sensor": sensor_id, "pose": cam.pose.tolist(), "enabled": True}
    if cam.rolling_shutter is not None:
        out["rolling_shutter"] = {"rotation": cam.rolling_shutter.rotation.tolist(),
                                  "translation": cam.rolling_shutter.translation.tolist()}
    return out


def _rolling_shutter_from_dict(data, source, element: str) -> RollingShutter:
    if not isinstance(data, dict) or set(data) - {"rotation", "translation"}:
        raise InputError(source, element, 'expected {"rotation": 3x3, "translation": [3]}')
    try:
        rot = np.array(data.get("rotation", np.eye(3).tolist()), dtype=np.float64)
        t = np.array(data.get("translation", [0.0, 0.0, 0.0]), dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(source, element, f"not numbers ({exc})") from None
    if rot.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(rot)) and np.all(np.isfinite(t))):
        raise InputError(source, element, "rotation must be 3x3 and translation 3 finite numbers")
    check_pose(np.block([[rot, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]), source, f"{element}/rotation")
    return RollingShutter(rot, t)


def cameras_to_json(cameras: CameraSet | list[Camera]) -> dict:
    """CameraSet or cameras -> the JSON document (a dict ready for `json.dump`)."""
    cams = list(cameras.values()) if isinstance(cameras, CameraSet) else list(cameras)
    sensors, sensor_ids = assign_sensors(cams)
    out = {
        "format": FORMAT,
        "version": VERSION,
        "sensors": {sid: intrinsics_to_dict(intr) for sid, intr in sensors.items()},
        "cameras": [_camera_to_dict(cam, sid) for cam, sid in zip(cams, sensor_ids)],
        "unaligned": [],
        "metres_per_unit": None,
    }
    if isinstance(cameras, CameraSet):
        labels = {sid: cameras.sensors.get(sid, {}).get("label") for sid in sensors}
        for sid, label in labels.items():
            if label and label != sid:
                out["sensors"][sid]["label"] = label
        # Disabled cameras keep their label only (CameraSet does not hold their pose).
        out["cameras"] += [{"label": label, "enabled": False} for label in cameras.disabled]
        out["unaligned"] = list(cameras.unaligned)
        if cameras.up is not None:
            out["up"] = [float(v) for v in cameras.up]
        out["metres_per_unit"] = cameras.metres_per_unit
        if cameras.metres_per_unit_source:
            out["metres_per_unit_source"] = cameras.metres_per_unit_source
    return out


def cameras_from_json(data, source="") -> CameraSet:
    """The parsed JSON document -> CameraSet. Disabled cameras go to `.disabled`, not the mapping."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(source, "format", f'not a reeflift camera file (expected "format": "{FORMAT}")')
    if data.get("version") != VERSION:
        raise InputError(source, "version", f"unsupported version {data.get('version')!r} (this reader: {VERSION})")
    sensors_data = data.get("sensors", {})
    if not isinstance(sensors_data, dict):
        raise InputError(source, "sensors", "expected an object mapping sensor id to sensor")
    sensors = {str(sid): intrinsics_from_dict(s, source, f"sensors[{sid}]") for sid, s in sensors_data.items()}
    cams_data = data.get("cameras", [])
    if not isinstance(cams_data, list):
        raise InputError(source, "cameras", "expected a list")
    cameras: list[Camera] = []
    disabled: list[str] = []
    seen: set[str] = set()
    for i, c in enumerate(cams_data):
        if not isinstance(c, dict) or not isinstance(c.get("label"), str) or not c["label"]:
            raise InputError(source, f"cameras[{i}]/label", "missing or not a string")
        label = c["label"]
        el = f"cameras[{i},label={label}]"
        if label in seen:
            raise InputError(source, el, "duplicate camera label")
        seen.add(label)
        enabled = c.get("enabled", True)
        if not isinstance(enabled, bool):
            raise InputError(source, f"{el}/enabled", f"expected true or false, found {enabled!r}")
        if not enabled:
            disabled.append(label)
            continue
        sid = c.get("sensor")
        if sid is None or str(sid) not in sensors:
            raise InputError(source, f"{el}/sensor", f"refers to missing sensor {sid!r}")
        if "pose" not in c:
            raise InputError(source, f"{el}/pose", "missing (list cameras without a pose under \"unaligned\")")
        try:
            pose = np.array(c["pose"], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(source, f"{el}/pose", f"not a 4x4 array of numbers ({exc})") from None
        if pose.shape == (16,):
            pose = pose.reshape(4, 4)
        shutter = None
        if c.get("rolling_shutter") is not None:
            shutter = _rolling_shutter_from_dict(c["rolling_shutter"], source, f"{el}/rolling_shutter")
        cameras.append(Camera(label, sensors[str(sid)], check_pose(pose, source, f"{el}/pose"), str(sid), shutter))
    unaligned = data.get("unaligned", [])
    if not isinstance(unaligned, list) or not all(isinstance(u, str) for u in unaligned):
        raise InputError(source, "unaligned", "expected a list of labels")
    up = data.get("up")
    if up is not None:
        try:
            up = np.array(up, dtype=np.float64)
        except (TypeError, ValueError):
            up = np.zeros(0)
        if up.shape != (3,) or not np.all(np.isfinite(up)) or not np.linalg.norm(up) > 0:
            raise InputError(source, "up", "expected three finite numbers, not all zero")
        up = up / np.linalg.norm(up)
    mpu = data.get("metres_per_unit")
    if mpu is not None:
        mpu = _number(mpu, source, "metres_per_unit")
        if mpu <= 0:
            raise InputError(source, "metres_per_unit", f"expected a number > 0 or null, found {mpu!r}")
    mpu_source = data.get("metres_per_unit_source")
    if mpu_source is not None and not isinstance(mpu_source, str):
        raise InputError(source, "metres_per_unit_source", f"expected a string, found {mpu_source!r}")
    if mpu_source is None:
        mpu_source = "camera JSON" if mpu is not None else "unknown: the camera JSON gives no metres_per_unit"
    counts = {sid: 0 for sid in sensors}
    for cam in cameras:
        counts[cam.sensor] += 1
    descs = {
        sid: sensor_description(sid, intr, label=str(sensors_data[sid].get("label", "")), cameras=counts[sid])
        for sid, intr in sensors.items()
    }
    return CameraSet(cameras, unaligned=unaligned, disabled=disabled, sensors=descs, reference=FileReference(
        source=str(source), format=FORMAT, format_version=str(VERSION), up=up, metres_per_unit=mpu,
        metres_per_unit_source=mpu_source))


# -- file IO ---------------------------------------------------------------------------------------------
def read_camera_json(path: str | Path) -> CameraSet:
    """Read a reeflift camera JSON file (docs/camera-json.md)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "file", "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, "file", f"cannot read: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"line {exc.lineno} column {exc.colno}", f"invalid JSON: {exc.msg}") from None
    return cameras_from_json(data, str(path))


def write_camera_json(path: str | Path, cameras: CameraSet | list[Camera]) -> None:
    """Write cameras as reeflift camera JSON. Floats are written with full precision (exact round trip)."""
    Path(path).write_text(json.dumps(cameras_to_json(cameras), indent=1) + "\n", encoding="utf-8")
