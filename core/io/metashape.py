"""Agisoft Metashape / PhotoScan camera XML ("Export Cameras"), versions 1.2 to 2.x: reader and writer.

Reading rules (docs/interfaces.md, "Camera files"):
- sensor types: `frame`, `fisheye` = `equidistant_fisheye`, `equisolid_fisheye` (the projection before the
  frame distortion, core/cameras/intrinsics.py); others (`spherical`, `cylindrical`, `rpc`) are refused by name.
- calibration: `class="adjusted"` preferred over `initial`. Before 1.4: fx, fy, absolute cx, cy, skew,
  k1..k4, p1, p2 in OpenCV's order. 1.4 and later: f, cx/cy offsets from the image centre, b1, b2,
  k1..k4, p1..p4, where Metashape's P1 is the internal model's p2 and P2 is p1; fx = f + b1, fy = f,
  skew = b2.
- world = T * camera_transform, T = [s R | t]: the transform of the camera's component when that component
  carries one, otherwise the chunk's. The component transform *replaces* the chunk transform (files that
  carry both repeat the same similarity), so the scale is applied once. A rotation block that already
  carries the scale (singular values s) is not scaled again. Rotations are re-orthonormalised, so a
  camera's rotation part is a pure rotation and only its centre is scaled.
- rig slaves (`master_id`, no transform): camera_to_chunk(slave) = camera_to_chunk(master) @ [R | loc],
  R = slave sensor `<rotation>` (slave-to-master rotation), loc = `<location>` (slave centre in the
  master's frame, chunk units). Missing offset elements mean identity / zero.
- `enabled="false"` or `"0"`: disabled; disabled cameras go to `.disabled` and not into the mapping.
  Enabled cameras without a pose go to `.unaligned`.
- rolling shutter: a camera's `<rolling_shutter>` (`<rotation>` 3x3, `<translation>` in the camera frame,
  chunk units, scaled to world units here) becomes `Camera.rolling_shutter` (core/cameras/rolling_shutter.py
  for the per-row pose); a sensor whose `rolling_shutter` property is false ignores its cameras' blocks.
- `.metres_per_unit`: metres per unit of the world frame of the poses (= a mesh exported in the chunk's
  CRS). With a chunk/component transform the chunk is referenced or scaled and the world frame is metric
  (geocentric metres, or a local CRS's UNIT factor; metres when the file has no CRS); the transform's own
  scale s (metres per internal unit) is already applied to the poses, so it is reported, not used again.
  Without one the poses are in Metashape's arbitrary internal units: None.
- markers (`chunk/markers`, projections under `chunk/frames/frame/markers/marker/location`) are
  triangulated through `Camera.pixel_rays` from their pinned projections (core/markers.py); scale bars
  (`chunk/scalebars/scalebar`, endpoints `marker_ids` / `point0_id`+`point1_id` / `camera_ids`, `reference
  distance accuracy enabled`; layout unconfirmed) give `metres_per_unit` when the chunk has no transform
  (median of the bars, warning when two disagree by over 1 %), and are checked against it when it has one;
  without either, three or more markers with enabled references give it through a similarity
  (Umeyama) from their triangulated positions to the references (WGS84 geodetic references via ECEF).
- `.up`: None without a chunk `<reference>` CRS. A local CRS: +z. A geographic, projected or geocentric
  CRS whose chunk transform maps to geocentric coordinates (camera centroid over 1000 km from the origin):
  the WGS84 ellipsoid normal at the camera centroid; otherwise +z.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from core.cameras import Camera, CameraSet, Distortion, FileReference, Intrinsics, RollingShutter
from core.errors import InputError
from core.georef import (Georeference, crs_kind, crs_linear_unit, ellipsoid_up, geocentric_frame_georeference,
                         georeference)
from core.markers import Marker, MarkerProjection, ScaleBar, scale_from_bars, triangulate_markers
from core.io.camjson import assign_sensors, sensor_description
from core.io.xmlsafe import parse_user_xml

# Sensor / calibration type -> Intrinsics.projection (core/cameras/intrinsics.py). `fisheye` is the name before 2.3
# of what 2.3 calls `equidistant_fisheye`. Spherical, cylindrical and RPC sensors are refused by name.
SENSOR_PROJECTIONS = {"frame": "perspective", "fisheye": "equidistant", "equidistant_fisheye": "equidistant",
                      "equisolid_fisheye": "equisolid"}
SUPPORTED_SENSOR_TYPES = tuple(SENSOR_PROJECTIONS)
# What the writer writes for each projection (`fisheye` is read by every version).
_TYPE_OF_PROJECTION = {"perspective": "frame", "equidistant": "fisheye", "equisolid": "equisolid_fisheye"}
# CRS kinds whose frame is the earth's (core.georef.crs_kind): the chunk transform maps to geocentric metres
_EARTH_CRS_KINDS = ("projected", "geographic", "geocentric")
# Relative spread of singular values tolerated in a rotation / similarity block (text rounding).
_SIMILARITY_TOL = 1e-4


# -- small parsing helpers -------------------------------------------------------------------------------
def _floats(text: str | None, n: int, source, element: str) -> np.ndarray:
    """Whitespace-separated numbers -> (n,) float64; InputError on count, syntax or NaN/inf."""
    parts = (text or "").split()
    if len(parts) != n:
        raise InputError(source, element, f"expected {n} numbers, found {len(parts)}")
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError as exc:
        raise InputError(source, element, f"not a number ({exc})") from None
    if not np.all(np.isfinite(values)):
        raise InputError(source, element, "contains NaN or infinity")
    return values


def _child_float(parent: ET.Element, name: str, source, element: str, default: float | None = 0.0) -> float:
    child = parent.find(name)
    if child is None:
        if default is None:
            raise InputError(source, f"{element}/{name}", "missing")
        return default
    return float(_floats(child.text, 1, source, f"{element}/{name}")[0])


def _int_attr(el: ET.Element, name: str, source, element: str, required: bool = True) -> int | None:
    value = el.get(name)
    if value is None:
        if required:
            raise InputError(source, f"{element}/@{name}", "missing")
        return None
    try:
        return int(value)
    except ValueError:
        raise InputError(source, f"{element}/@{name}", f"expected an integer, found {value!r}") from None


def _version(text: str | None, source) -> tuple[int, ...] | None:
    if not text:
        return None
    try:
        return tuple(int(p) for p in text.strip().split("."))
    except ValueError:
        raise InputError(source, "document/@version", f"not a version number: {text!r}") from None


def _is_enabled(value: str | None) -> bool:
    return (value or "true").strip().lower() not in ("false", "0")


def _polar(m: np.ndarray, source, element: str) -> tuple[np.ndarray, float]:
    """(3, 3) similarity block -> (rotation, scale); InputError unless it is s * rotation with s > 0."""
    u, sv, vt = np.linalg.svd(m)
    if sv[0] <= 0 or (sv[0] - sv[2]) > _SIMILARITY_TOL * sv[0]:
        raise InputError(source, element, f"not a rotation times a scale (singular values {sv.tolist()})")
    r = u @ vt
    if np.linalg.det(r) < 0:
        raise InputError(source, element, "is a reflection, not a rotation")
    return r, float(sv.mean())


def _similarity(el: ET.Element | None, source, element: str) -> tuple[np.ndarray, float, np.ndarray] | None:
    """A chunk/component `<transform>` -> (R (3, 3), s, t (3,)), or None when absent or empty.

    Accepts the rotation/translation/scale children or a bare 16-number matrix [s R | t].
    """
    if el is None:
        return None
    children = {c.tag for c in el}
    if not children:
        if not (el.text or "").strip():
            return None
        m = _floats(el.text, 16, source, element).reshape(4, 4)
        r, s = _polar(m[:3, :3], source, element)
        return r, s, m[:3, 3].copy()
    rot_el, tr_el, sc_el = el.find("rotation"), el.find("translation"), el.find("scale")
    r, s_rot = np.eye(3), 1.0
    if rot_el is not None:
        r, s_rot = _polar(_floats(rot_el.text, 9, source, f"{element}/rotation").reshape(3, 3), source,
                          f"{element}/rotation")
    t = np.zeros(3) if tr_el is None else _floats(tr_el.text, 3, source, f"{element}/translation")
    if sc_el is None:
        s = s_rot
    else:
        s = float(_floats(sc_el.text, 1, source, f"{element}/scale")[0])
        if s <= 0:
            raise InputError(source, f"{element}/scale", f"scale must be positive, found {s}")
        # Some exporters bake the scale into the rotation block as well: apply it once.
        if abs(s_rot - 1.0) > _SIMILARITY_TOL and abs(s_rot - s) > _SIMILARITY_TOL * s:
            raise InputError(source, f"{element}/rotation",
                             f"rotation block carries scale {s_rot:.9g} that differs from <scale> {s:.9g}")
    return r, s, t


# -- calibration -----------------------------------------------------------------------------------------
def _resolution(el: ET.Element | None, source, element: str) -> tuple[int, int] | None:
    if el is None:
        return None
    w = _int_attr(el, "width", source, element)
    h = _int_attr(el, "height", source, element)
    if w <= 0 or h <= 0:
        raise InputError(source, element, f"resolution must be positive, found {w}x{h}")
    return w, h


def _pick_calibration(sensor: ET.Element) -> ET.Element | None:
    calibs = sensor.findall("calibration")
    for cls in ("adjusted", "initial"):
        for c in calibs:
            if c.get("class") == cls:
                return c
    return calibs[0] if calibs else None


def _calibration(calib: ET.Element, size: tuple[int, int], new_style: bool, source, element: str,
                 projection: str = "perspective") -> Intrinsics:
    """A `<calibration>` element -> Intrinsics in the project's convention (module docstring)."""
    w, h = size
    get = lambda name, default=0.0: _child_float(calib, name, source, element, default)  # noqa: E731
    if new_style:
        if calib.find("f") is None and calib.find("fx") is not None:
            raise InputError(source, f"{element}/fx", "version 1.4+ calibration uses <f>, found <fx>")
        f = get("f", None)
        fx, fy, skew = f + get("b1"), f, get("b2")
        cx, cy = w / 2.0 + get("cx"), h / 2.0 + get("cy")
        dist = Distortion(k1=get("k1"), k2=get("k2"), k3=get("k3"), k4=get("k4"),
                          p1=get("p2"), p2=get("p1"), p3=get("p3"), p4=get("p4"))
    else:
        if calib.find("fx") is None and calib.find("f") is not None:
            raise InputError(source, f"{element}/f", "pre-1.4 calibration uses <fx>/<fy>, found <f>")
        fx, fy, skew = get("fx", None), get("fy", None), get("skew")
        cx, cy = get("cx", None), get("cy", None)
        dist = Distortion(k1=get("k1"), k2=get("k2"), k3=get("k3"), k4=get("k4"), p1=get("p1"), p2=get("p2"))
    if fx == 0 or fy == 0:
        raise InputError(source, element, "focal length is zero")
    return Intrinsics(w, h, fx, fy, cx, cy, skew, dist, projection)


def _sensor_without_calibration(sensor: ET.Element, size, source, element: str,
                                projection: str = "perspective") -> Intrinsics | None:
    """Nominal intrinsics from `focal_length` / `pixel_width` properties, or None."""
    props = {p.get("name"): p.get("value") for p in sensor.findall("property")}
    try:
        f_mm = float(props["focal_length"])
        px_w = float(props["pixel_width"])
        px_h = float(props.get("pixel_height") or px_w)
    except (KeyError, TypeError, ValueError):
        return None
    if not (f_mm > 0 and px_w > 0 and px_h > 0) or size is None:
        return None
    w, h = size
    return Intrinsics(w, h, f_mm / px_w, f_mm / px_h, w / 2.0, h / 2.0, projection=projection)


# -- geometry --------------------------------------------------------------------------------------------
def _camera_matrix(text: str | None, source, element: str) -> np.ndarray:
    """16 numbers, row-major camera-to-chunk -> (4, 4) with a re-orthonormalised rotation."""
    m = _floats(text, 16, source, element).reshape(4, 4)
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(source, element, f"last row must be 0 0 0 1, found {m[3].tolist()}")
    r, s = _polar(m[:3, :3], source, element)
    if abs(s - 1.0) > _SIMILARITY_TOL:
        raise InputError(source, element, f"rotation part is scaled by {s:.9g}, expected a pure rotation")
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, m[:3, 3]
    return out


def _rolling_shutter(el: ET.Element | None, source, element: str) -> tuple[np.ndarray, np.ndarray] | None:
    """A camera's `<rolling_shutter>` -> (R_rs (3, 3), t_rs (3,) chunk units, camera frame), or None.

    Children `<rotation>` (9 numbers, row-major) and `<translation>` (3); either may be missing (identity,
    zero). [Unconfirmed against a real export: the element layout follows Metashape's API, Shutter.rotation
    (a matrix) and Shutter.translation (a vector).]
    """
    if el is None:
        return None
    rot_el, tr_el = el.find("rotation"), el.find("translation")
    if rot_el is None and tr_el is None:
        if (el.text or "").strip():
            raise InputError(source, element, "expected <rotation> and <translation> children")
        return None
    r = np.eye(3)
    if rot_el is not None:
        r, scale = _polar(_floats(rot_el.text, 9, source, f"{element}/rotation").reshape(3, 3), source,
                          f"{element}/rotation")
        if abs(scale - 1.0) > _SIMILARITY_TOL:
            raise InputError(source, f"{element}/rotation", f"scaled by {scale:.9g}, expected a rotation")
    t = np.zeros(3) if tr_el is None else _floats(tr_el.text, 3, source, f"{element}/translation")
    return r, t


def _sensor_rolling_shutter(sensor: ET.Element) -> bool | None:
    """The sensor's rolling-shutter switch: True, False, or None when the file does not say."""
    props = {p.get("name"): p.get("value") for p in sensor.findall("property")}
    value = props.get("rolling_shutter")
    if value is None:
        child = sensor.find("rolling_shutter")
        if child is None:
            return None
        value = child.get("enabled", child.get("value", child.text or "true"))
    return value.strip().lower() not in ("false", "0", "disabled", "none", "")


def _rolling_shutter_gaps(cameras: list[Camera], rs_switch: dict) -> list[str]:
    """Warnings for sensors that declare rolling-shutter compensation whose aligned cameras carry no motion.

    Real 2.x exports declare it on the sensor (`<property name="rolling_shutter" value="true"/>`, with a
    `rolling_shutter_flags` property); the per-camera `<rolling_shutter>` block is what gives the motion.
    When none of a declaring sensor's cameras has one, the whole sensor is projected with a global shutter,
    which the user must be told about. (Some cameras without a block is what reeflift's own writer makes
    for cameras whose motion is unknown, so that alone is not reported.)
    """
    out = []
    for sid, on in rs_switch.items():
        if on is not True:
            continue
        mine = [c for c in cameras if c.sensor == str(sid)]
        bare = [c.label for c in mine if c.rolling_shutter is None]
        if mine and len(bare) == len(mine):
            out.append(f"sensor {sid} declares rolling-shutter compensation but none of its {len(mine)} "
                       f"aligned camera(s) carries <rolling_shutter> motion (e.g. {bare[0]}): "
                       "projected with a global shutter")
    return out


def _rolling_shutter_flags(sensor: ET.Element) -> dict:
    """`{"rolling_shutter_flags": int}` when the sensor has that property (seen as 63 in real 2.x files;
    which motion terms each bit enables is undocumented, so it is reported, not interpreted)."""
    for p in sensor.findall("property"):
        if p.get("name") == "rolling_shutter_flags":
            try:
                return {"rolling_shutter_flags": int(p.get("value", ""))}
            except ValueError:
                return {}
    return {}


def _to_world(cam_to_chunk: np.ndarray, sim: tuple[np.ndarray, float, np.ndarray] | None) -> np.ndarray:
    """camera-to-chunk (4, 4) -> camera-to-world (4, 4): rotation R @ Rc, centre s R c + t."""
    if sim is None:
        return cam_to_chunk.copy()
    r, s, t = sim
    pose = np.eye(4)
    u, _, vt = np.linalg.svd(r @ cam_to_chunk[:3, :3])
    pose[:3, :3] = u @ vt
    pose[:3, 3] = s * (r @ cam_to_chunk[:3, 3]) + t
    return pose


def _crs_kind(reference: ET.Element | None) -> tuple[str, str]:
    """(WKT text, core.georef.crs_kind of it), both "" without a chunk `<reference>`."""
    crs = (reference.text or "").strip() if reference is not None else ""
    return crs, crs_kind(crs)


def _metres_per_unit(scaled: bool, chunk_scale: float | None, reference: ET.Element | None, source
                     ) -> tuple[float | None, str]:
    """Metres per unit of the world frame the poses are in, and where that came from.

    A chunk (or component) transform exists once the chunk is referenced or scaled; the poses are then in
    its CRS frame, which is metric: geocentric metres for geographic, projected and geocentric CRSs, the
    local CRS's own UNIT for a local one (WKT `UNIT["name", metres per unit]`). Without a transform the
    poses are in Metashape's arbitrary internal units: unknown.
    """
    # The sources are read by people (`reeflift cameras info`, the survey page): one plain sentence each.
    if not scaled:
        return None, "unknown: the chunk has no transform, as it is neither referenced nor scaled in Metashape"
    crs, kind = _crs_kind(reference)
    what = f"the chunk transform (scale {chunk_scale:.6g})" if chunk_scale is not None else "the chunk transform"
    if not crs:
        return 1.0, f"{what} scales the model; the file names no coordinate system, so metres are assumed"
    if kind in _EARTH_CRS_KINDS:
        return 1.0, f"{what} georeferences the model ({kind} coordinate system), in geocentric metres"
    unit = crs_linear_unit(crs)
    if unit is None:
        return 1.0, f"{what} places the model in a {kind or 'local'} coordinate system that names no unit: metres assumed"
    name, value = unit
    if not (np.isfinite(value) and value > 0):
        raise InputError(source, "chunk/reference", f"CRS unit {name!r} has factor {value!r}, expected > 0")
    return value, f"{what} places the model in a coordinate system whose unit is {name!r} ({value:.6g} m)"


def _up_vector(reference: ET.Element | None, geocentric_centroid: np.ndarray | None) -> np.ndarray | None:
    crs, kind = _crs_kind(reference)
    if not crs:
        return None
    if kind in _EARTH_CRS_KINDS and geocentric_centroid is not None and np.linalg.norm(geocentric_centroid) > 1e6:
        return ellipsoid_up(geocentric_centroid)
    return np.array([0.0, 0.0, 1.0])


# -- markers and scale bars ------------------------------------------------------------------------------
def _optional_float(el: ET.Element, name: str, source, element: str) -> float | None:
    value = el.get(name)
    if value is None or value == "":
        return None
    try:
        out = float(value)
    except ValueError:
        raise InputError(source, f"{element}/@{name}", f"not a number: {value!r}") from None
    if not np.isfinite(out):
        raise InputError(source, f"{element}/@{name}", "NaN or infinity")
    return out


def _markers(chunk: ET.Element, camera_labels: dict[int, str], source) -> dict[int, Marker]:
    """chunk/markers/marker (label, reference) and their projections under chunk/frames/frame/markers."""
    markers: dict[int, Marker] = {}
    for i, el in enumerate(chunk.findall("markers/marker")):
        mid = _int_attr(el, "id", source, f"marker[{i}]")
        where = f"marker[id={mid}]"
        ref_el, ref, enabled = el.find("reference"), None, False
        if ref_el is not None:
            xyz = [_optional_float(ref_el, k, source, f"{where}/reference") for k in "xyz"]
            if all(v is not None for v in xyz):
                ref, enabled = np.array(xyz), _is_enabled(ref_el.get("enabled"))
        markers[mid] = Marker(mid, el.get("label") or str(mid), ref, enabled)
    for f_i, frame in enumerate(chunk.findall("frames/frame")):
        for el in frame.findall("markers/marker"):
            mid = _int_attr(el, "marker_id", source, f"frame[{f_i}]/marker")
            where = f"frame[{f_i}]/marker[marker_id={mid}]"
            if mid not in markers:
                raise InputError(source, f"{where}/@marker_id", f"refers to missing marker {mid}")
            for loc in el.findall("location"):
                cid = _int_attr(loc, "camera_id", source, f"{where}/location")
                if cid not in camera_labels:
                    raise InputError(source, f"{where}/location/@camera_id", f"refers to missing camera {cid}")
                u = _optional_float(loc, "x", source, f"{where}/location")
                v = _optional_float(loc, "y", source, f"{where}/location")
                if u is None or v is None:
                    raise InputError(source, f"{where}/location", "missing x or y")
                markers[mid].projections.append(
                    MarkerProjection(camera_labels[cid], u, v, _is_enabled(loc.get("pinned", "true"))))
    return markers


# Attribute pairs naming a scale bar's endpoints [unconfirmed: no public export with scale bars was seen]; two
# <endpoint marker_id=...> children are read too.
_SCALE_BAR_ENDS = (("marker_ids", "marker"), ("point_ids", "marker"), ("camera_ids", "camera"))
_SCALE_BAR_PAIRS = (("point0_id", "point1_id", "marker"), ("marker0_id", "marker1_id", "marker"),
                    ("camera0_id", "camera1_id", "camera"))


def _scale_bars(chunk: ET.Element, source) -> list[ScaleBar]:
    bars = []
    for i, el in enumerate(chunk.findall("scalebars/scalebar")):
        sid = _int_attr(el, "id", source, f"scalebar[{i}]")
        where = f"scalebar[id={sid}]"
        ends, problem = None, ""
        for attr, kind in _SCALE_BAR_ENDS:
            if el.get(attr) is not None:
                ids = el.get(attr).split()
                try:
                    a, b = (int(t) for t in ids)
                    ends = ((kind, a), (kind, b))
                except ValueError:
                    raise InputError(source, f"{where}/@{attr}", f"expected two ids, found {el.get(attr)!r}") from None
        for a_attr, b_attr, kind in _SCALE_BAR_PAIRS:
            if el.get(a_attr) is not None and el.get(b_attr) is not None:
                ends = ((kind, _int_attr(el, a_attr, source, where)), (kind, _int_attr(el, b_attr, source, where)))
        if ends is None:  # the layout another public reader expects: <endpoint marker_id="..."/> children
            kids = [(k, c.get(f"{k}_id")) for c in el.findall("endpoint") for k in ("marker", "camera")
                    if c.get(f"{k}_id") is not None]
            if len(kids) == 2 and kids[0][0] == kids[1][0]:
                ends = tuple((kind, _int_attr(el.findall("endpoint")[n], f"{kind}_id", source, f"{where}/endpoint[{n}]"))
                             for n, (kind, _) in enumerate(kids))
        if ends is None:
            problem = f"endpoints not understood (attributes {sorted(el.attrib)})"
        ref_el = el.find("reference")
        distance = accuracy = None
        enabled = True
        if ref_el is not None:
            distance = _optional_float(ref_el, "distance", source, f"{where}/reference")
            accuracy = _optional_float(ref_el, "accuracy", source, f"{where}/reference")
            enabled = _is_enabled(ref_el.get("enabled"))
            if distance is not None and distance <= 0:
                raise InputError(source, f"{where}/reference/@distance", f"must be positive, found {distance}")
        bars.append(ScaleBar(sid, el.get("label") or str(sid), ends, distance, accuracy, enabled, problem=problem))
    return bars


# -- reader ----------------------------------------------------------------------------------------------
def parse_metashape_xml(text: str | bytes, source="") -> CameraSet:
    """Metashape XML text -> CameraSet (pure; `read_metashape_xml` adds the file handling).

    The steps run in the order below, which is also the order in which a file with several faults
    reports them (the first one found).
    """
    chunk, new_style, version_text = _document_chunk(text, source)
    # Cameras first: sensor checks need to know which sensors are used.
    records, by_id = _camera_records(chunk, source)
    sensors = _sensors(chunk, records, new_style, source)
    transforms = _transforms(chunk, source)
    local = _chunk_poses(records, by_id, sensors.elements, source)
    cameras, unaligned, disabled, used_sims = _world_cameras(records, local, sensors, transforms, source)
    reference = _frame_reference(chunk, cameras, used_sims, transforms, source, version_text)
    reference = _marker_reference(chunk, records, cameras, reference, _scaled(used_sims), source)
    reference = replace(reference, warnings=reference.warnings + _rolling_shutter_gaps(cameras, sensors.switches))
    return CameraSet(cameras, unaligned=unaligned, disabled=disabled, sensors=sensors.descriptions,
                     reference=reference)


def _document_chunk(text: str | bytes, source) -> tuple[ET.Element, bool, str]:
    """The root `<document>` and its one chunk -> (chunk, whether the calibration layout is 1.4+'s,
    the version as the file writes it, or as the layout implies when it does not)."""
    root = parse_user_xml(text, source, "xml")
    if root.tag != "document":
        raise InputError(source, root.tag, "not a Metashape camera file (root element must be <document>)")
    version = _version(root.get("version"), source)
    chunks = root.findall("chunk") or root.findall("chunks/chunk")
    if not chunks:
        raise InputError(source, "document/chunk", "missing")
    if len(chunks) > 1:
        raise InputError(source, "document/chunk", f"{len(chunks)} chunks; export one chunk per file")
    chunk = chunks[0]
    if version is None:
        # No version attribute: the calibration's own elements tell the layout.
        version = (1, 4, 0) if chunk.find("sensors/sensor/calibration/f") is not None else (1, 2, 0)
    return chunk, version >= (1, 4), root.get("version") or ".".join(map(str, version))


def _camera_records(chunk: ET.Element, source) -> tuple[list[dict], dict[int, dict]]:
    """chunk/cameras//camera -> (one dict per camera in file order: element, label, where (for errors), id,
    sensor_id, component_id, master_id, enabled; the same dicts by camera id). Labels and ids are unique."""
    cams_el = chunk.find("cameras")
    cam_els = list(cams_el.iter("camera")) if cams_el is not None else []
    records = []
    labels_seen: set[str] = set()
    for i, el in enumerate(cam_els):
        label = el.get("label")
        if not label:
            raise InputError(source, f"camera[{i}]/@label", "missing")
        where = f"camera[label={label}]"
        if label in labels_seen:
            raise InputError(source, where, "duplicate camera label")
        labels_seen.add(label)
        records.append({
            "el": el, "label": label, "where": where,
            "id": _int_attr(el, "id", source, where),
            "sensor_id": _int_attr(el, "sensor_id", source, where),
            "component_id": _int_attr(el, "component_id", source, where, required=False),
            "master_id": _int_attr(el, "master_id", source, where, required=False),
            "enabled": _is_enabled(el.get("enabled")),
        })
    by_id = {r["id"]: r for r in records}
    if len(by_id) != len(records):
        raise InputError(source, "cameras", "duplicate camera id")
    return records, by_id


@dataclass(frozen=True)
class _Sensors:
    """The chunk's sensors by id: their elements, intrinsics (None: no calibration to go by), rolling-shutter
    switches (None: the file does not say) and descriptions (by str(id), for `CameraSet.sensors`)."""

    elements: dict[int, ET.Element]
    intrinsics: dict[int, Intrinsics | None]
    switches: dict[int, bool | None]
    descriptions: dict[str, dict]


def _sensors(chunk: ET.Element, records: list[dict], new_style: bool, source) -> _Sensors:
    """chunk/sensors/sensor, each checked as far as the cameras use it (an unused sensor of an unsupported
    type is no error)."""
    sensor_els = {}
    for i, s in enumerate(chunk.findall("sensors/sensor")):
        sid = _int_attr(s, "id", source, f"sensor[{i}]")
        sensor_els[sid] = s
    usage: dict[int, int] = {}
    for r in records:
        if r["sensor_id"] not in sensor_els:
            raise InputError(source, f"{r['where']}/@sensor_id", f"refers to missing sensor {r['sensor_id']}")
        usage[r["sensor_id"]] = usage.get(r["sensor_id"], 0) + 1
    out = _Sensors(sensor_els, {}, {}, {})
    for sid, s in sensor_els.items():
        out.intrinsics[sid], out.switches[sid], out.descriptions[str(sid)] = _sensor(
            s, sid, usage.get(sid, 0), new_style, source)
    return out


def _sensor(s: ET.Element, sid: int, used: int, new_style: bool, source
            ) -> tuple[Intrinsics | None, bool | None, dict]:
    """One `<sensor>` used by `used` cameras -> (its intrinsics or None, its rolling-shutter switch, its
    description)."""
    where = f"sensor[id={sid}]"
    stype = s.get("type", "frame")
    calib = _pick_calibration(s)
    ctype = calib.get("type", stype) if calib is not None else stype
    for t in (stype, ctype):
        if t not in SUPPORTED_SENSOR_TYPES and used:
            raise InputError(source, where, f"sensor type '{t}' is not supported (used by {used} "
                             f"camera(s)); reeflift reads {', '.join(SUPPORTED_SENSOR_TYPES)} sensors")
    projection = SENSOR_PROJECTIONS.get(ctype, "perspective")
    if used and SENSOR_PROJECTIONS.get(stype) != projection:
        raise InputError(source, f"{where}/calibration/@type",
                         f"calibration type '{ctype}' contradicts sensor type '{stype}'")
    size = _resolution(s.find("resolution"), source, f"{where}/resolution")
    intr = None
    if calib is not None:
        csize = _resolution(calib.find("resolution"), source, f"{where}/calibration/resolution") or size
        if csize is None:
            raise InputError(source, f"{where}/resolution", "missing")
        if size is not None and csize != size:
            raise InputError(source, f"{where}/calibration/resolution",
                             f"{csize[0]}x{csize[1]} differs from the sensor's {size[0]}x{size[1]}")
        intr = _calibration(calib, csize, new_style, source, f"{where}/calibration", projection)
    elif stype in SUPPORTED_SENSOR_TYPES:
        intr = _sensor_without_calibration(s, size, source, where, projection)
    switch = _sensor_rolling_shutter(s)
    desc = sensor_description(
        str(sid), intr, label=s.get("label", ""), type=stype, cameras=used,
        calibration=(calib.get("class", "adjusted") if calib is not None else "none"),
        **({"master_id": s.get("master_id")} if s.get("master_id") is not None else {}),
        **({"rolling_shutter": switch} if switch is not None else {}),
        **_rolling_shutter_flags(s),
    )
    return intr, switch, desc


@dataclass(frozen=True)
class _Transforms:
    """The chunk's similarity and its components' (id -> similarity or None), the component each camera
    id is a member of, and the component cameras without one belong to (None: no default)."""

    chunk: tuple | None
    components: dict[int, tuple | None]
    members: dict[int, int]
    default: int | None

    def for_camera(self, r: dict, source) -> tuple | None:
        """The similarity camera record r's chunk coordinates go through (its component's, else the
        chunk's; a component transform replaces the chunk's)."""
        cid = r["component_id"]
        if cid is None:
            cid = self.members.get(r["id"], self.default)
        elif cid not in self.components:
            raise InputError(source, f"{r['where']}/@component_id", f"refers to missing component {cid}")
        sim = self.components.get(cid) if cid is not None else None
        return sim if sim is not None else self.chunk


def _transforms(chunk: ET.Element, source) -> _Transforms:
    """chunk/transform, then chunk/components/component (transform and partition/camera_ids)."""
    chunk_sim = _similarity(chunk.find("transform"), source, "chunk/transform")
    comp_sims: dict[int, tuple | None] = {}
    comp_members: dict[int, int] = {}
    comps_el = chunk.find("components")
    for i, c in enumerate(comps_el.findall("component") if comps_el is not None else []):
        cid = _int_attr(c, "id", source, f"component[{i}]")
        comp_sims[cid] = _similarity(c.find("transform"), source, f"component[id={cid}]/transform")
        ids_el = c.find("partition/camera_ids")
        if ids_el is not None and (ids_el.text or "").strip():
            for tok in ids_el.text.split():
                try:
                    comp_members[int(tok)] = cid
                except ValueError:
                    raise InputError(source, f"component[id={cid}]/partition/camera_ids",
                                     f"not a camera id: {tok!r}") from None
    default_comp = None
    if comps_el is not None:
        default_comp = _int_attr(comps_el, "active_id", source, "components", required=False)
    if default_comp is None and len(comp_sims) == 1:
        default_comp = next(iter(comp_sims))
    return _Transforms(chunk_sim, comp_sims, comp_members, default_comp)


def _chunk_poses(records: list[dict], by_id: dict[int, dict], sensor_els: dict[int, ET.Element], source
                 ) -> dict[int, np.ndarray | None]:
    """Camera id -> camera-to-chunk (4, 4), None when not aligned: the cameras' own transforms, then rig
    slaves from their masters (a slave without a component takes its master's)."""
    local: dict[int, np.ndarray | None] = {}
    for r in records:
        t_el = r["el"].find("transform")
        local[r["id"]] = (None if t_el is None or not (t_el.text or "").strip()
                          else _camera_matrix(t_el.text, source, f"{r['where']}/transform"))
    for r in records:
        mid = r["master_id"]
        if local[r["id"]] is not None or mid is None or mid == r["id"]:
            continue
        if mid not in by_id:
            raise InputError(source, f"{r['where']}/@master_id", f"refers to missing camera {mid}")
        master = local[mid]
        if master is None:
            continue  # master not aligned: the slave is not either
        local[r["id"]] = master @ _rig_offset(sensor_els[r["sensor_id"]], r["sensor_id"], source)
        if r["component_id"] is None:
            r["component_id"] = by_id[mid]["component_id"]
    return local


def _rig_offset(s: ET.Element, sensor_id: int, source) -> np.ndarray:
    """A slave sensor's offset from its master, (4, 4) [R | loc] (identity / zero where missing)."""
    offset = np.eye(4)
    where = f"sensor[id={sensor_id}]"
    if s.find("rotation") is not None:
        rot = _floats(s.find("rotation").text, 9, source, f"{where}/rotation").reshape(3, 3)
        offset[:3, :3], scale = _polar(rot, source, f"{where}/rotation")
        if abs(scale - 1.0) > _SIMILARITY_TOL:
            raise InputError(source, f"{where}/rotation", f"scaled by {scale:.9g}, expected a rotation")
    if s.find("location") is not None:
        offset[:3, 3] = _floats(s.find("location").text, 3, source, f"{where}/location")
    return offset


def _world_cameras(records: list[dict], local: dict, sensors: _Sensors, transforms: _Transforms, source
                   ) -> tuple[list[Camera], list[str], list[str], list]:
    """The aligned, enabled cameras in world coordinates (with their rolling shutters), the unaligned and
    the disabled labels, and the similarity each aligned camera went through (None: no transform)."""
    cameras, unaligned, disabled, used_sims = [], [], [], []
    for r in records:
        if not r["enabled"]:
            disabled.append(r["label"])
            continue
        if local[r["id"]] is None:
            unaligned.append(r["label"])
            continue
        intr = sensors.intrinsics[r["sensor_id"]]
        if intr is None:
            raise InputError(source, f"sensor[id={r['sensor_id']}]/calibration",
                             f"missing, but aligned camera {r['label']} uses this sensor")
        sim = transforms.for_camera(r, source)
        used_sims.append(sim)
        pose = _to_world(local[r["id"]], sim)
        shutter = None
        motion = _rolling_shutter(r["el"].find("rolling_shutter"), source, f"{r['where']}/rolling_shutter")
        # A sensor switched off keeps stale per-camera values in some files: the switch wins.
        if motion is not None and sensors.switches[r["sensor_id"]] is not False:
            # The motion is in the camera frame, so only its length takes the chunk's scale.
            shutter = RollingShutter(motion[0], motion[1] * (sim[1] if sim is not None else 1.0))
        cameras.append(Camera(r["label"], intr, pose, str(r["sensor_id"]), shutter))
    return cameras, unaligned, disabled, used_sims


def _frame_reference(chunk: ET.Element, cameras: list[Camera], used_sims: list, transforms: _Transforms, source,
                     version_text: str) -> FileReference:
    """The record of what the chunk's transforms and `<reference>` say: up, the scale and its source, the
    CRS, the chunk-to-world transform, and the file's provenance (before markers and scale bars)."""
    centroid = _centroid(cameras)
    up = _up_vector(chunk.find("reference"),
                    centroid if transforms.chunk is not None or transforms.components else None)
    scales = sorted({round(sim[1], 12) for sim in used_sims if sim is not None})
    mpu, mpu_source = _metres_per_unit(_scaled(used_sims), scales[0] if len(scales) == 1 else None,
                                       chunk.find("reference"), source)
    return FileReference(source=str(source), format="metashape", format_version=version_text, up=up,
                         metres_per_unit=mpu, metres_per_unit_source=mpu_source,
                         crs=_crs_kind(chunk.find("reference"))[0], chunk_to_world=_chunk_to_world(used_sims))


def _centroid(cameras: list[Camera]) -> np.ndarray | None:
    """(3,) mean of the aligned cameras' world centres, None without any."""
    return np.mean([c.pose[:3, 3] for c in cameras], axis=0) if cameras else None


def _scaled(used_sims: list) -> bool:
    """Whether every aligned camera went through a transform (the chunk is referenced or scaled)."""
    return bool(used_sims) and all(sim is not None for sim in used_sims)


def _marker_reference(chunk: ET.Element, records: list[dict], cameras: list[Camera], reference: FileReference,
                      scaled: bool, source) -> FileReference:
    """`reference` with the chunk's markers and scale bars, the georeference the markers' references (or a
    geocentric chunk transform) give, and the scale they give when the chunk's transforms do not."""
    markers, bars = _markers_and_bars(chunk, records, cameras, source)
    bar_mpu, bar_source, warnings = scale_from_bars(bars, markers, {c.label: c.center for c in cameras})
    geo, geo_summary = _georeference(chunk, markers, cameras, scaled)
    mpu, mpu_source = reference.metres_per_unit, reference.metres_per_unit_source
    if mpu is None and bar_mpu is not None:
        mpu, mpu_source = bar_mpu, bar_source
    elif mpu is None and geo is not None:
        mpu, mpu_source = geo.scale * geo.metres_per_target_unit, geo_summary
    elif mpu is not None:
        warnings = _bar_checks(bars, mpu)  # the chunk's scale rules; bars are checked against it instead
    out = replace(reference, markers=markers, scale_bars=bars, warnings=warnings, metres_per_unit=mpu,
                  metres_per_unit_source=mpu_source)
    if geo is not None:
        # The references' vertical is the survey's up: outlines then lie in the CRS's horizontal plane.
        out = replace(out, georeference=geo, georeference_summary=geo_summary, up=geo.up)
    return out


def _markers_and_bars(chunk: ET.Element, records: list[dict], cameras: list[Camera], source
                      ) -> tuple[dict[int, Marker], list[ScaleBar]]:
    """The chunk's markers, triangulated through the aligned cameras, and its scale bars, camera endpoints
    by label (as everything else in a CameraSet)."""
    id_to_label = {r["id"]: r["label"] for r in records}
    markers = _markers(chunk, id_to_label, source)
    triangulate_markers(markers, {c.label: c for c in cameras})
    bars = _scale_bars(chunk, source)
    for bar in bars:
        if bar.endpoints is not None and bar.endpoints[0][0] == "camera":
            missing = [i for _, i in bar.endpoints if i not in id_to_label]
            if missing:
                raise InputError(source, f"scalebar[id={bar.id}]/@camera_ids", f"refers to missing camera {missing[0]}")
            bar.endpoints = tuple(("camera", id_to_label[i]) for _, i in bar.endpoints)
    return markers, bars


def _georeference(chunk: ET.Element, markers: dict[int, Marker], cameras: list[Camera], scaled: bool
                  ) -> tuple[Georeference | None, str]:
    """(the world -> CRS georeference or None, its summary): from the markers' references in the chunk's
    CRS, else, for an earth CRS, from every camera's transform to geocentric coordinates (camera centroid
    over 1000 km from the origin)."""
    crs_text, crs_word = _crs_kind(chunk.find("reference"))
    geo, geo_summary = georeference(markers, crs_text)
    centroid = _centroid(cameras)
    if geo is None and crs_word in _EARTH_CRS_KINDS and scaled and centroid is not None \
            and np.linalg.norm(centroid) > 1e6:
        geo, geo_summary = geocentric_frame_georeference(crs_text, centroid)
    return geo, geo_summary


def _bar_checks(bars: list[ScaleBar], mpu: float) -> list[str]:
    """Warnings for the enabled scale bars that measure over 1 % from their reference with scale `mpu`."""
    warnings = []
    for bar in bars:
        if bar.length is not None and bar.distance is not None and bar.enabled:
            err = bar.length * mpu / bar.distance - 1.0
            if abs(err) > 0.01:
                warnings.append(f"scale bar {bar.label!r} measures {bar.length * mpu:.6g} m with the chunk's "
                                f"scale, {100 * err:+.2f} % from its reference {bar.distance:.6g} m")
    return warnings


def _chunk_to_world(sims: list) -> np.ndarray | None:
    """(4, 4) [s R | t] that every aligned camera's chunk coordinates went through (identity without a
    transform); None when cameras used different transforms (components) or none is aligned."""
    mats = []
    for sim in sims:
        m = np.eye(4)
        if sim is not None:
            m[:3, :3], m[:3, 3] = sim[1] * sim[0], sim[2]
        mats.append(m)
    if not mats or any(not np.allclose(m, mats[0], rtol=1e-12, atol=0.0) for m in mats[1:]):
        return None
    return mats[0]


def read_metashape_xml(path: str | Path) -> CameraSet:
    """Read an Agisoft Metashape / PhotoScan camera XML file (module docstring for the rules)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(path, "file", "file not found") from None
    except OSError as exc:
        raise InputError(path, "file", f"cannot read: {exc}") from None
    return parse_metashape_xml(data, str(path))


# -- writer ----------------------------------------------------------------------------------------------
def _fmt(v: float) -> str:
    return repr(float(v))  # shortest text that reads back to the same double


def metashape_xml_text(cameras: CameraSet | list[Camera], chunk_transform: np.ndarray | None = None,
                       version: str = "1.4.0", source="") -> str:
    """Cameras -> Metashape 1.4+ XML text (pure; `write_metashape_xml` writes it to a file).

    chunk_transform : (4, 4) [s R | t] or None. Camera transforms are written in chunk coordinates so
    that reading back gives the same world poses.
    """
    v = _version(version, source)
    if v is None or v < (1, 4):
        raise InputError(source, "version", f"writer produces 1.4+ layouts only, asked for {version!r}")
    cams = list(cameras.values()) if isinstance(cameras, CameraSet) else list(cameras)
    sensors, sensor_ids = assign_sensors(cams)
    sim = None
    if chunk_transform is not None:
        m = np.asarray(chunk_transform, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)) or not np.allclose(m[3], [0, 0, 0, 1]):
            raise InputError(source, "chunk_transform", "expected a finite 4x4 matrix with last row 0 0 0 1")
        r, s = _polar(m[:3, :3], source, "chunk_transform")
        sim = (r, s, m[:3, 3].copy())

    doc = ET.Element("document", version=version)
    chunk = ET.SubElement(doc, "chunk", label="Chunk 1", enabled="true")
    sens_el = ET.SubElement(chunk, "sensors", next_id=str(len(sensors)))
    xml_id = {sid: i for i, sid in enumerate(sensors)}
    labels = cameras.sensors if isinstance(cameras, CameraSet) else {}
    for sid, intr in sensors.items():
        d = intr.distortion
        if d.d1 or d.d2 or d.d3 or d.sx1 or d.sy1:
            raise InputError(source, f"sensor[{sid}]/distortion",
                             "rational denominators d1..d3 and thin-prism sx1, sy1 cannot be written to "
                             "Metashape XML")
        stype = _TYPE_OF_PROJECTION[intr.projection]
        s_el = ET.SubElement(sens_el, "sensor", id=str(xml_id[sid]),
                             label=str(labels.get(sid, {}).get("label") or sid), type=stype)
        ET.SubElement(s_el, "resolution", width=str(intr.width), height=str(intr.height))
        if any(c.rolling_shutter is not None for c, i in zip(cams, sensor_ids) if i == sid):
            ET.SubElement(s_el, "property", name="rolling_shutter", value="true")
        c_el = ET.SubElement(s_el, "calibration", type=stype, **{"class": "adjusted"})
        ET.SubElement(c_el, "resolution", width=str(intr.width), height=str(intr.height))
        # fx != fy is written as f = fy, b1 = fx - fy (Metashape's affinity term); P1/P2 swapped.
        values = [("f", intr.fy), ("cx", intr.cx - intr.width / 2.0), ("cy", intr.cy - intr.height / 2.0),
                  ("b1", intr.fx - intr.fy), ("b2", intr.skew), ("k1", d.k1), ("k2", d.k2), ("k3", d.k3),
                  ("k4", d.k4), ("p1", d.p2), ("p2", d.p1), ("p3", d.p3), ("p4", d.p4)]
        for name, value in values:
            if name in ("f", "cx", "cy") or value != 0.0:
                ET.SubElement(c_el, name).text = _fmt(value)
    cams_el = ET.SubElement(chunk, "cameras")
    for i, (cam, sid) in enumerate(zip(cams, sensor_ids)):
        c_el = ET.SubElement(cams_el, "camera", id=str(i), sensor_id=str(xml_id[sid]), label=cam.label)
        local = cam.pose
        if sim is not None:
            r, s, t = sim
            local = np.eye(4)
            local[:3, :3] = r.T @ cam.pose[:3, :3]
            local[:3, 3] = r.T @ (cam.pose[:3, 3] - t) / s
        ET.SubElement(c_el, "transform").text = " ".join(_fmt(x) for x in local.ravel())
        if cam.rolling_shutter is not None:
            rs = cam.rolling_shutter
            rs_el = ET.SubElement(c_el, "rolling_shutter")
            ET.SubElement(rs_el, "rotation").text = " ".join(_fmt(x) for x in rs.rotation.ravel())
            t = rs.translation / (sim[1] if sim is not None else 1.0)
            ET.SubElement(rs_el, "translation").text = " ".join(_fmt(x) for x in t)
    if isinstance(cameras, CameraSet) and (cameras.unaligned or cameras.disabled):
        # Poseless entries keep their state on read-back; they need some sensor id.
        if not sensors:
            raise InputError(source, "sensors", "unaligned/disabled cameras need at least one sensor")
        n = len(cams)
        for j, label in enumerate(cameras.unaligned):
            ET.SubElement(cams_el, "camera", id=str(n + j), sensor_id="0", label=label)
        n += len(cameras.unaligned)
        for j, label in enumerate(cameras.disabled):
            ET.SubElement(cams_el, "camera", id=str(n + j), sensor_id="0", label=label, enabled="false")
    if isinstance(cameras, CameraSet) and (cameras.markers or cameras.scale_bars):
        ids = {cam.label: i for i, cam in enumerate(cams)}
        ids.update({label: len(cams) + j for j, label in enumerate(list(cameras.unaligned) + list(cameras.disabled))})
        _write_markers(chunk, cameras, ids, source)
    mpu = cameras.metres_per_unit if isinstance(cameras, CameraSet) else None
    if sim is None and mpu is not None:
        sim = (np.eye(3), 1.0, np.zeros(3))  # a known scale needs a transform to be read back as known
    if sim is not None:
        r, s, t = sim
        t_el = ET.SubElement(chunk, "transform")
        ET.SubElement(t_el, "rotation", locked="true").text = " ".join(_fmt(x) for x in r.ravel())
        ET.SubElement(t_el, "translation", locked="true").text = " ".join(_fmt(x) for x in t)
        ET.SubElement(t_el, "scale", locked="true").text = _fmt(s)
    if mpu is not None and mpu != 1.0:
        ET.SubElement(chunk, "reference").text = (f'LOCAL_CS["Local Coordinates",LOCAL_DATUM["Local Datum",0],'
                                                  f'UNIT["unit of {_fmt(mpu)} m",{_fmt(mpu)}]]')
    elif mpu is not None or (isinstance(cameras, CameraSet) and cameras.up is not None):
        ET.SubElement(chunk, "reference").text = 'LOCAL_CS["Local Coordinates (m)",LOCAL_DATUM["Local Datum",0],' \
                                                 'UNIT["metre",1]]'
    ET.indent(doc, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(doc, encoding="unicode") + "\n"


def _write_markers(chunk: ET.Element, cameras: CameraSet, camera_ids: dict[str, int], source) -> None:
    """Markers, their projections (under frames/frame, as exports have them) and scale bars."""
    markers_el = ET.SubElement(chunk, "markers", next_id=str(max(cameras.markers, default=-1) + 1))
    frame_markers = ET.SubElement(ET.SubElement(ET.SubElement(chunk, "frames"), "frame", id="0"), "markers")
    for mid, m in cameras.markers.items():
        m_el = ET.SubElement(markers_el, "marker", id=str(mid), label=m.label)
        if m.reference is not None:
            x, y, z = (_fmt(v) for v in m.reference)
            ET.SubElement(m_el, "reference", x=x, y=y, z=z, enabled="true" if m.reference_enabled else "false")
        if m.projections:
            f_el = ET.SubElement(frame_markers, "marker", marker_id=str(mid))
            for p in m.projections:
                if p.camera not in camera_ids:
                    raise InputError(source, f"marker[id={mid}]", f"projection in unknown camera {p.camera!r}")
                ET.SubElement(f_el, "location", camera_id=str(camera_ids[p.camera]),
                              pinned="true" if p.pinned else "false", x=_fmt(p.u), y=_fmt(p.v))
    if not cameras.scale_bars:
        return
    bars_el = ET.SubElement(chunk, "scalebars")
    for bar in cameras.scale_bars:
        if bar.endpoints is None:
            continue  # its endpoints were never understood: nothing to write
        (kind_a, a), (kind_b, b) = bar.endpoints
        if kind_a != kind_b:
            raise InputError(source, f"scalebar[id={bar.id}]", "mixed marker/camera endpoints cannot be written")
        if kind_a == "camera":
            a, b = camera_ids[a], camera_ids[b]
        b_el = ET.SubElement(bars_el, "scalebar", id=str(bar.id), label=bar.label,
                             **{f"{kind_a}_ids": f"{a} {b}"})
        if bar.distance is not None:
            ref = {"distance": _fmt(bar.distance), "enabled": "true" if bar.enabled else "false"}
            if bar.accuracy is not None:
                ref["accuracy"] = _fmt(bar.accuracy)
            ET.SubElement(b_el, "reference", **ref)


def write_metashape_xml(path: str | Path, cameras: CameraSet | list[Camera],
                        chunk_transform: np.ndarray | None = None, version: str = "1.4.0") -> None:
    """Write cameras as Metashape 1.4+ camera XML (f, cx/cy offsets, b1, b2, k1..k4, p1..p4).

    cameras : CameraSet or list of Camera (world poses). chunk_transform : (4, 4) [s R | t] or None.
    A CameraSet's known `metres_per_unit` is written as a local CRS with that UNIT factor (and an identity
    chunk transform when none is given), so it reads back; that local CRS also reads back `up` = +z.
    Raises InputError for distortion Metashape cannot hold (d1..d3) or a chunk transform that is not a
    similarity.
    """
    Path(path).write_text(metashape_xml_text(cameras, chunk_transform, version, source=str(path)), encoding="utf-8")
