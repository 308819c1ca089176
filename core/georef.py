"""Georeferencing a survey from its markers: a similarity from the survey's world frame to the chunk's CRS.

Markers with enabled references (in the chunk's `<reference>` CRS) and a triangulated position give
target ~ s R world + t (Umeyama, core/markers.py `similarity`), fitted robustly: while four or more are
kept, the marker worst predicted by the fit of the others is dropped when that error is over 3x the
others' robust spread (1.4826 x median residual) and over `RESIDUAL_FLOOR_M`. Every referenced marker's
residual is reported, dropped ones marked. The target frame by CRS kind:

- projected (PROJCS / PROJCRS) and local (LOCAL_CS / ENGCRS): the CRS's own coordinates (easting,
  northing, height in the CRS unit). A map projection is a similarity only locally; over a reef plot the
  residuals say how good that is.
- geographic (GEOGCS / GEOGCRS, references longitude, latitude, ellipsoidal height on WGS84) and
  geocentric (GEOCCS / GEODCRS, references ECEF metres): a local east-north-up tangent plane (metres) at
  the references' mean position. ENU is a rigid rotation of ECEF, so nothing is approximated by fitting
  in it; `to_crs` goes back to WGS84 longitude, latitude, height exactly (the datum is taken as WGS84:
  another datum's ellipsoid shifts positions by metres at most, and pyproj is not a dependency).
- compound CRSs (COMPD_CS / COMPOUNDCRS) take their horizontal part's kind.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from core.markers import Marker, collinear, geodetic_to_ecef, robust_similarity

# A marker is an outlier only when its residual is also over this (metres): survey-grade references are
# good to centimetres, so smaller residuals are noise, not a wrongly entered reference.
RESIDUAL_FLOOR_M = 0.05
_OUTLIER_FACTOR = 3.0
_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3

_KINDS = {"PROJCS": "projected", "PROJCRS": "projected", "PROJECTEDCRS": "projected",
          "LOCAL_CS": "local", "ENGCRS": "local", "ENGINEERINGCRS": "local",
          "GEOGCS": "geographic", "GEOGCRS": "geographic", "GEOGRAPHICCRS": "geographic",
          "GEOCCS": "geocentric", "GEODCRS": "geocentric", "GEODETICCRS": "geocentric"}


def crs_kind(wkt: str) -> str:
    """"projected", "local", "geographic", "geocentric", or "" (no CRS / unknown keyword). A compound
    CRS answers for its first (horizontal) component."""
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
    """(name, metres per unit) of a projected or local WKT CRS's linear unit: its last WKT1 `UNIT` or WKT2
    `LENGTHUNIT` that is not angular (WKT1 writes the whole CRS's unit last); None without one. The factor
    is as written (nan where it is no number): readers check it is > 0."""
    units = re.findall(r'(?:UNIT|LENGTHUNIT)\[\s*"([^"]*)"\s*,\s*([-+0-9.eE]+)', wkt or "")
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


def ecef_to_geodetic(p: np.ndarray) -> np.ndarray:
    """(N, 3) ECEF metres -> (N, 3) WGS84 longitude, latitude (degrees), ellipsoidal height (m)."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    lon = np.arctan2(p[:, 1], p[:, 0])
    rho = np.hypot(p[:, 0], p[:, 1])
    lat = np.arctan2(p[:, 2], rho * (1 - _WGS84_E2))
    h = np.zeros(len(p))
    for _ in range(8):  # converges to well below a millimetre in 3-4 steps near the surface
        n = _WGS84_A / np.sqrt(1 - _WGS84_E2 * np.sin(lat) ** 2)
        h = rho / np.cos(lat) - n
        lat = np.arctan2(p[:, 2], rho * (1 - _WGS84_E2 * n / (n + h)))
    return np.column_stack([np.degrees(lon), np.degrees(lat), h])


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
        return 1.0 if self.origin is not None else crs_unit_factor(self.crs)

    @property
    def up(self) -> np.ndarray:
        """(3,) the target's vertical as a world direction (unit)."""
        v = self.matrix[2, :3]
        return v / np.linalg.norm(v)

    @property
    def output_crs(self) -> str:
        """The CRS `to_crs` answers in: "EPSG:4326" (lon, lat) for geographic/geocentric, else crs_name."""
        return "EPSG:4326" if self.origin is not None else crs_name(self.crs)

    def to_target(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (N, 3) target coordinates."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.matrix[:3, :3].T + self.matrix[:3, 3]

    def to_crs(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (N, 3) in `output_crs`: longitude, latitude (degrees), height (m) for geographic
        and geocentric CRSs, the CRS's own coordinates otherwise."""
        t = self.to_target(points)
        if self.origin is None:
            return t
        lon, lat, h = self.origin
        ecef = geodetic_to_ecef(np.array([lon]), np.array([lat]), np.array([h]))[0] + t @ enu_frame(lon, lat)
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
    origin = None
    if kind in ("geographic", "geocentric"):
        ecef = geodetic_to_ecef(ref[:, 0], ref[:, 1], ref[:, 2]) if kind == "geographic" else ref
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
    return geo, f"{int(keep.sum())} marker references (similarity, RMS {geo.rms:.3g} {unit}{note})"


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
