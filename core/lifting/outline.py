"""A colony's planar outline: the union of its facets projected on the survey's ground plane.

The ground plane is the one `core.lifting.measure.up_frame(up)` spans (its first two axes), so for
up = +z the outline's coordinates are the survey's own x and y. Holes (a ring of live tissue around a
dead centre) are kept. Units are the mesh's: area u^2, perimeter u.
"""
from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon, mapping, shape
from shapely.geometry.polygon import orient

from core.lifting.measure import up_frame
from core.mesh import Mesh

# Holes smaller than (this fraction of the outline's extent)^2 are rounding slivers, not dead tissue.
_SLIVER_FRACTION = 1e-4


def ground_coordinates(points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """points (..., 3) -> (..., 2) coordinates on the ground plane of `up` (the up_frame's first two axes)."""
    frame = up_frame(up)
    return np.asarray(points, dtype=np.float64) @ frame[:2].T


def outline_polygon(triangles2d: np.ndarray) -> MultiPolygon:
    """Union of 2D triangles (T, 3, 2) as a MultiPolygon (empty when no triangle has area)."""
    tri = np.asarray(triangles2d, dtype=np.float64).reshape(-1, 3, 2)
    if len(tri) == 0:
        return MultiPolygon()
    a = tri[:, 1] - tri[:, 0]
    b = tri[:, 2] - tri[:, 0]
    doubled = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    extent = float(np.ptp(tri.reshape(-1, 2), axis=0).max())
    if extent <= 0:
        return MultiPolygon()
    tri = tri[doubled > (1e-9 * extent) ** 2]  # edge-on facets (walls seen from above) add nothing
    if len(tri) == 0:
        return MultiPolygon()
    # no grid snapping: snapping each triangle on its own opens slivers along the shared edges
    merged = as_multipolygon(shapely.union_all(shapely.polygons(np.concatenate([tri, tri[:, :1]], axis=1))))
    min_hole = (_SLIVER_FRACTION * extent) ** 2
    return MultiPolygon([Polygon(p.exterior, [r for r in p.interiors if Polygon(r).area > min_hole])
                         for p in merged.geoms if p.area > min_hole])


def as_multipolygon(geom) -> MultiPolygon:
    """Polygon, MultiPolygon or a collection holding them -> MultiPolygon (lines and points dropped)."""
    if geom.is_empty:
        return MultiPolygon()
    if isinstance(geom, Polygon):
        return MultiPolygon([geom])
    if isinstance(geom, MultiPolygon):
        return geom
    parts = [g for g in getattr(geom, "geoms", []) if isinstance(g, (Polygon, MultiPolygon))]
    out: list[Polygon] = []
    for g in parts:
        out.extend(g.geoms if isinstance(g, MultiPolygon) else [g])
    return MultiPolygon(out)


def colony_outline(mesh: Mesh, face_ids: np.ndarray, up: np.ndarray) -> MultiPolygon:
    """The outline of facets `face_ids` (K,) of `mesh` on the ground plane of `up` (3,)."""
    face_ids = np.asarray(face_ids, dtype=np.int64).reshape(-1)
    return outline_polygon(ground_coordinates(mesh.triangles[face_ids], up))


def outline_to_json(outline: MultiPolygon, decimals: int = 6) -> dict:
    """GeoJSON geometry dict (MultiPolygon, rings closed, outer ring counter-clockwise)."""
    geom = MultiPolygon([orient(p, 1.0) for p in outline.geoms])
    return {"type": "MultiPolygon", "coordinates": _round(mapping(geom)["coordinates"], decimals)}


def outline_from_json(data: dict) -> MultiPolygon:
    return as_multipolygon(shape(data))


def _round(obj, nd: int):
    if isinstance(obj, (list, tuple)):
        return [_round(v, nd) for v in obj]
    return round(float(obj), nd)


def outline_measurements(mesh: Mesh, face_ids: np.ndarray, up: np.ndarray) -> dict:
    """{"outline": GeoJSON MultiPolygon in ground-plane coordinates, "outline_area": u^2,
    "perimeter": u (outer rings and holes, as TagLab and NOAA count it), "n_outline_parts"}."""
    poly = colony_outline(mesh, face_ids, up)
    return {"outline": outline_to_json(poly), "outline_area": float(poly.area), "perimeter": float(poly.length),
            "n_outline_parts": int(len(poly.geoms))}


def add_outlines(mesh: Mesh, colonies, up: np.ndarray) -> None:
    """Add outline, outline_area and perimeter to the measurements of every colony with facets (in place)."""
    for c in colonies:
        if c.face_ids is not None and len(c.face_ids):
            c.measurements.update(outline_measurements(mesh, c.face_ids, up))
