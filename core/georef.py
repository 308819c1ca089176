"""Georeferencing a survey from its markers: a similarity from the survey's world frame to the chunk's CRS.

Markers with enabled references (in the chunk's `<reference>` CRS) and a triangulated position give
target ~ s R world + t (Umeyama, core/markers.py `similarity`), fitted robustly: while four or more are
kept, the marker worst predicted by the fit of the others is dropped when that error is over 3x the
others' robust spread (1.4826 x median residual) and over `RESIDUAL_FLOOR_M`. Every referenced marker's
residual is reported, dropped ones marked. The target frame by CRS kind:

- local (LOCAL_CS / ENGCRS): the CRS's own coordinates in its unit (a local grid is Cartesian).
- projected (PROJCS / PROJCRS), geographic (GEOGCS / GEOGCRS: longitude, latitude, ellipsoidal height) and
  geocentric (GEOCCS / GEODCRS: ECEF): the references are converted by PROJ (pyproj's Transformer, with the
  CRS's datum shift to WGS84) to WGS84 ECEF metres, then to a local east-north-up tangent plane (metres) at
  their mean position. ENU is a rigid rotation of ECEF, so fitting in it approximates nothing: a projection's
  scale factor (UTM's 0.9996 to 1.001) and a vertical unit (US survey feet) no longer leak into the scale.
  `to_crs` goes back the same way: WGS84 longitude, latitude, height for geographic and geocentric CRSs, the
  CRS's own easting, northing (and height) for projected ones.
- compound CRSs (COMPD_CS / COMPOUNDCRS) take their horizontal part's kind and unit (pyproj's
  `sub_crs_list`); their vertical part's unit converts the heights. A vertical datum (NAVD88, EGM96) to
  the ellipsoid needs geoid grids PROJ does not ship: PROJ's "ballpark" transformation then converts the
  unit only, so heights keep the geoid separation (a constant offset over a plot: the fit's translation,
  not its scale or rotation) and `to_crs` undoes it exactly.

WGS84 itself (ECEF <-> geodetic, the ellipsoid's normal) is here and nowhere else: `geodetic_to_ecef`,
`ecef_to_geodetic`, `ellipsoid_up`.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError, ProjError

from core.markers import Marker, collinear, robust_similarity

# A marker is an outlier only when its residual is also over this (metres): survey-grade references are
# good to centimetres, so smaller residuals are noise, not a wrongly entered reference.
RESIDUAL_FLOOR_M = 0.05
_OUTLIER_FACTOR = 3.0
WGS84_GEODETIC = "EPSG:4979"  # WGS84 longitude, latitude (degrees), ellipsoidal height (m)
WGS84_ECEF = "EPSG:4978"  # WGS84 geocentric metres

_KINDS = {"PROJCS": "projected", "PROJCRS": "projected", "PROJECTEDCRS": "projected",
          "LOCAL_CS": "local", "ENGCRS": "local", "ENGINEERINGCRS": "local",
          "GEOGCS": "geographic", "GEOGCRS": "geographic", "GEOGRAPHICCRS": "geographic",
          "GEOCCS": "geocentric", "GEODCRS": "geocentric", "GEODETICCRS": "geocentric"}


@lru_cache(maxsize=64)
def parse_crs(wkt: str) -> CRS | None:
    """The WKT (1 or 2) as pyproj reads it, None when PROJ cannot (an incomplete WKT, or none)."""
    if not (wkt or "").strip():
        return None
    try:
        return CRS.from_wkt(wkt)
    except CRSError:
        return None


def horizontal_crs(wkt: str) -> CRS | None:
    """The horizontal CRS of the WKT: a compound CRS's first component (`sub_crs_list`), else itself."""
    crs = parse_crs(wkt)
    if crs is not None and crs.is_compound:
        return crs.sub_crs_list[0]
    return crs


def crs_kind(wkt: str) -> str:
    """"projected", "local", "geographic", "geocentric", or "" (no CRS / unknown keyword). A compound
    CRS answers for its first (horizontal) component."""
    crs = horizontal_crs(wkt)
    if crs is not None:
        if crs.is_projected:
            return "projected"
        if crs.is_geocentric:
            return "geocentric"
        if crs.is_geographic:
            return "geographic"
        if crs.type_name.startswith("Engineering"):
            return "local"
    words = re.findall(r"([A-Z_]+)\s*\[", (wkt or "").upper())
    if not words:
        return ""
    if words[0] in ("COMPD_CS", "COMPOUNDCRS"):
        return next((_KINDS[w] for w in words[1:] if w in _KINDS), "")
    return _KINDS.get(words[0], "")


def crs_name(wkt: str) -> str:
    """"EPSG:code" from the WKT's last EPSG authority (the whole CRS's in WKT1 and WKT2), else its name."""
    codes = re.findall(r'(?:AUTHORITY|ID)\[\s*"EPSG"\s*,\s*"?(\d+)"?\s*\]', wkt or "")
    if codes:
        return f"EPSG:{codes[-1]}"
    m = re.match(r'\s*[A-Z_]+\s*\[\s*"([^"]*)"', wkt or "")
    return m.group(1) if m else ""


_ANGULAR_UNITS = ("degree", "grad", "radian", "arc-second")


def crs_linear_unit(wkt: str) -> tuple[str, float] | None:
    """(name, metres per unit) of the horizontal axes of a projected or local WKT CRS (a compound CRS's
    horizontal part: UTM 17N + NAVD88 in US survey feet is metres); None for angular axes or without a
    unit. From pyproj's axis information; a WKT PROJ cannot read falls back to its last WKT1 `UNIT` or WKT2
    `LENGTHUNIT` that is not angular, before any vertical component. The factor is as written (nan where it
    is no number): readers check it is > 0."""
    crs = horizontal_crs(wkt)
    if crs is not None and crs.axis_info:
        axis = crs.axis_info[0]
        if axis.unit_name.lower() in _ANGULAR_UNITS or axis.unit_name.lower().startswith(("degree", "arc")):
            return None
        if axis.unit_name and axis.unit_name.lower() != "unknown":
            return axis.unit_name, float(axis.unit_conversion_factor)
    head = re.split(r"\b(?:VERT_CS|VERTCRS|VERTICALCRS)\s*\[", wkt or "", maxsplit=1)[0]
    units = re.findall(r'(?:UNIT|LENGTHUNIT)\[\s*"([^"]*)"\s*,\s*([-+0-9.eE]+)', head)
    linear = [(name, _number(factor)) for name, factor in units if name.lower() not in _ANGULAR_UNITS]
    return linear[-1] if linear else None


def crs_unit_factor(wkt: str) -> float:
    """Metres per CRS unit of a projected or local CRS (crs_linear_unit; 1.0 without a usable one)."""
    unit = crs_linear_unit(wkt)
    return unit[1] if unit is not None and np.isfinite(unit[1]) and unit[1] > 0 else 1.0


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return float("nan")


@lru_cache(maxsize=64)
def _transformer(src: str, dst: str) -> Transformer:
    """A 3D Transformer between two CRSs given as WKT or "EPSG:code" (2D ones promoted to 3D, so heights
    travel), x/y in easting-northing / longitude-latitude order."""
    def crs3d(text: str) -> CRS:
        crs = CRS.from_user_input(text)
        return crs.to_3d() if len(crs.axis_info) == 2 else crs

    return Transformer.from_crs(crs3d(src), crs3d(dst), always_xy=True)


def transform_points(points: np.ndarray, src: str, dst: str) -> np.ndarray:
    """(N, 3) from CRS `src` to `dst` (WKT or "EPSG:code") through PROJ. ValueError when PROJ cannot
    read a CRS or gives no finite result."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    try:
        out = np.column_stack(_transformer(src, dst).transform(p[:, 0], p[:, 1], p[:, 2], errcheck=True))
    except (CRSError, ProjError) as exc:
        raise ValueError(f"PROJ cannot transform these coordinates: {exc}") from None
    if not np.all(np.isfinite(out)):
        raise ValueError("PROJ gave no finite coordinates (outside the CRS's area, or a missing grid)")
    return out


def geodetic_to_ecef(lon_deg: np.ndarray, lat_deg: np.ndarray, h: np.ndarray) -> np.ndarray:
    """WGS84 longitude, latitude (degrees), ellipsoidal height (m), each (N,) -> (N, 3) ECEF metres."""
    return transform_points(np.column_stack([np.ravel(lon_deg), np.ravel(lat_deg), np.ravel(h)]),
                            WGS84_GEODETIC, WGS84_ECEF)


def ecef_to_geodetic(p: np.ndarray) -> np.ndarray:
    """(N, 3) ECEF metres -> (N, 3) WGS84 longitude, latitude (degrees), ellipsoidal height (m)."""
    return transform_points(p, WGS84_ECEF, WGS84_GEODETIC)


def ellipsoid_up(ecef_point: np.ndarray) -> np.ndarray:
    """(3,) the WGS84 ellipsoid normal (unit, ECEF) at the geodetic position of an ECEF point."""
    lon, lat, _ = ecef_to_geodetic(np.asarray(ecef_point, dtype=np.float64)[None])[0]
    return enu_frame(lon, lat)[2]


def enu_frame(lon_deg: float, lat_deg: float) -> np.ndarray:
    """(3, 3) rows east, north, up (ECEF directions) at a WGS84 longitude and latitude."""
    lon, lat = np.radians(lon_deg), np.radians(lat_deg)
    east = np.array([-np.sin(lon), np.cos(lon), 0.0])
    north = np.array([-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)])
    up = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    return np.stack([east, north, up])


@dataclass
class Georeference:
    """world (survey frame, mesh units) -> target: `matrix` (4, 4) = [s R | t]. `target` is the CRS's
    coordinates (projected, local) or an ENU plane in metres at `origin` = (lon, lat, h) (geographic,
    geocentric). `residuals`: marker label -> (residual in target units, used in the fit)."""

    matrix: np.ndarray
    crs: str
    kind: str
    origin: tuple[float, float, float] | None = None
    residuals: dict[str, tuple[float, bool]] = field(default_factory=dict)

    @property
    def scale(self) -> float:
        return float(np.cbrt(np.linalg.det(self.matrix[:3, :3])))

    @property
    def rms(self) -> float:
        used = [r for r, u in self.residuals.values() if u]
        return float(np.sqrt(np.mean(np.square(used)))) if used else 0.0

    @property
    def metres_per_target_unit(self) -> float:
        return 1.0 if self.origin is not None else crs_unit_factor(self.crs)  # ENU metres, or a local grid

    @property
    def up(self) -> np.ndarray:
        """(3,) the target's vertical as a world direction (unit)."""
        v = self.matrix[2, :3]
        return v / np.linalg.norm(v)

    @property
    def _projects(self) -> bool:
        """True when `to_crs` goes from the ENU plane back into a projected CRS PROJ reads."""
        return self.origin is not None and self.kind == "projected" and parse_crs(self.crs) is not None

    @property
    def output_crs(self) -> str:
        """The CRS `to_crs` answers in: "EPSG:4326" (lon, lat) for geographic/geocentric, else crs_name."""
        return "EPSG:4326" if self.origin is not None and not self._projects else crs_name(self.crs)

    def to_target(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (N, 3) target coordinates."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.matrix[:3, :3].T + self.matrix[:3, 3]

    def from_target(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) target coordinates -> (N, 3) world (the similarity's inverse)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.linalg.solve(self.matrix[:3, :3], (p - self.matrix[:3, 3]).T).T

    def to_ecef(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (N, 3) WGS84 ECEF metres (earth CRSs only: `origin` set)."""
        lon, lat, h = self.origin
        centre = geodetic_to_ecef(np.array([lon]), np.array([lat]), np.array([h]))[0]
        return centre + self.to_target(points) @ enu_frame(lon, lat)

    def from_ecef(self, ecef: np.ndarray) -> np.ndarray:
        """(N, 3) WGS84 ECEF metres -> (N, 3) world (earth CRSs only)."""
        lon, lat, h = self.origin
        centre = geodetic_to_ecef(np.array([lon]), np.array([lat]), np.array([h]))[0]
        return self.from_target((np.asarray(ecef, dtype=np.float64).reshape(-1, 3) - centre) @ enu_frame(lon, lat).T)

    def to_crs(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (N, 3) in `output_crs`: longitude, latitude (degrees), height (m) for geographic
        and geocentric CRSs, the CRS's own coordinates (by PROJ from the ENU plane) otherwise."""
        if self.origin is None:
            return self.to_target(points)
        ecef = self.to_ecef(points)
        if self._projects:
            return transform_points(ecef, WGS84_ECEF, self.crs)
        return ecef_to_geodetic(ecef)

    def to_dict(self) -> dict:
        return {"matrix": self.matrix.tolist(), "crs": self.crs, "kind": self.kind, "output_crs": self.output_crs,
                "origin": list(self.origin) if self.origin is not None else None, "scale": self.scale,
                "rms": self.rms, "residuals": {k: {"residual": r, "used": u} for k, (r, u) in self.residuals.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "Georeference":
        return cls(np.asarray(d["matrix"], dtype=np.float64), d["crs"], d["kind"],
                   tuple(d["origin"]) if d.get("origin") is not None else None,
                   {k: (float(v["residual"]), bool(v["used"])) for k, v in d.get("residuals", {}).items()})


def georeference(markers: dict[int, Marker], crs: str) -> tuple[Georeference | None, str]:
    """-> (the georeference, a one-line summary) or (None, why not). Needs the chunk's CRS and three or
    more triangulated markers with enabled references, not collinear."""
    kind = crs_kind(crs)
    if not kind:
        return None, "no chunk CRS" if not crs.strip() else "chunk CRS kind not recognised"
    use = [m for m in markers.values() if m.reference_enabled and m.reference is not None and m.position is not None]
    if len(use) < 3:
        return None, f"{len(use)} triangulated marker(s) with enabled references (3 needed)"
    pos = np.array([m.position for m in use])
    ref = np.array([m.reference for m in use], dtype=np.float64)
    origin, how = None, ""
    if kind != "local":  # earth CRSs: fitted in an ENU plane of WGS84 ECEF metres
        ecef, how = _references_to_ecef(ref, crs, kind)
        if ecef is None:
            return None, how
        lon, lat, h = ecef_to_geodetic(ecef.mean(axis=0)[None])[0]
        origin = (float(lon), float(lat), float(h))
        centre = geodetic_to_ecef(np.array([lon]), np.array([lat]), np.array([h]))[0]
        ref = (ecef - centre) @ enu_frame(lon, lat).T
    if collinear(pos) or collinear(ref):
        return None, "marker references are collinear"
    floor = RESIDUAL_FLOOR_M / (1.0 if origin is not None else crs_unit_factor(crs))
    s, r, t, keep, res = robust_similarity(pos, ref, floor, _OUTLIER_FACTOR)
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = s * r, t
    geo = Georeference(matrix, crs, kind, origin,
                       {m.label: (float(e), bool(k)) for m, e, k in zip(use, res, keep)})
    dropped = [m.label for m, k in zip(use, keep) if not k]
    unit = "m" if origin is not None or crs_unit_factor(crs) == 1.0 else "CRS units"
    note = f"; outliers dropped: {', '.join(dropped)}" if dropped else ""
    return geo, f"{int(keep.sum())} marker references (similarity, RMS {geo.rms:.3g} {unit}{how}{note})"


def _references_to_ecef(ref: np.ndarray, crs: str, kind: str) -> tuple[np.ndarray | None, str]:
    """Marker references (K, 3) in an earth CRS -> (WGS84 ECEF metres (K, 3), a note for the summary), or
    (None, why not). Through PROJ; a geographic or geocentric WKT PROJ cannot read is taken as WGS84 (and
    the note says so); a projected one it cannot read cannot be converted."""
    if parse_crs(crs) is None:
        if kind == "projected":
            return None, "the chunk's projected CRS cannot be read by PROJ (incomplete WKT?): references not converted"
        note = "; CRS not readable by PROJ: taken as WGS84"
        return (geodetic_to_ecef(ref[:, 0], ref[:, 1], ref[:, 2]) if kind == "geographic" else ref), note
    try:
        return transform_points(ref, crs, WGS84_ECEF), f"; {crs_name(crs) or kind} to WGS84 by PROJ"
    except ValueError as exc:
        return None, f"marker references not converted to WGS84: {exc}"


def geocentric_frame_georeference(crs: str, centroid: np.ndarray) -> tuple[Georeference, str]:
    """For a chunk whose transform already maps to geocentric (ECEF) metres (a geographic, projected or
    geocentric CRS: Metashape's internal convention): the exact rotation into east-north-up at the
    cameras' `centroid` (3,), no markers needed. -> (georeference, summary)."""
    lon, lat, h = ecef_to_geodetic(np.asarray(centroid, dtype=np.float64)[None])[0]
    enu = enu_frame(lon, lat)
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = enu, -enu @ geodetic_to_ecef(np.array([lon]), np.array([lat]), np.array([h]))[0]
    return (Georeference(matrix, crs, crs_kind(crs), (float(lon), float(lat), float(h))),
            "chunk transform to geocentric coordinates (no markers needed)")
