"""A colony's planar outline as a biologist draws it: its facets projected on the survey's ground plane,
traced along the colony's edge at the mesh's resolution (docs/lifting.md, "Colony outlines").

The ground plane is the one `core.lifting.measure.up_frame(up)` spans (its first two axes), so for
up = +z the outline's coordinates are the survey's own x and y. Units are the mesh's: area u^2,
perimeter u.

The rule, with r = the mesh's resolution (median edge length of the colony's facets):
1. the projected facets are rasterised at r / CELLS_PER_EDGE;
2. closed then opened by a disc of radius SMOOTH_RADIUS * r: cracks between facets and notches narrower
   than two facets are filled, slivers and spurs of single projected facets (a facet hanging on by a
   vertex, a steep facet projected long and thin) are cut off. A connected part of which the opening would
   remove most (more than 1 - THIN_SHARE of its area) is a thin colony (a sea fan seen from above, a sea
   rod), not a sliver: it is kept as closed when at least MIN_PART_FACETS facets project into it. A colony
   of slivers only keeps its closed mask (and one too thin to trace, its facets' union): a colony with
   facets always has an outline;
3. a hole is kept only where the colony really has one: at least `min_hole_area` (MIN_HOLE_M2 m^2 when the
   survey's scale is known, never less than (MIN_HOLE_EDGES * r)^2);
4. traced with sub-cell accuracy (marching squares at 1/2 on the mask smoothed by a TRACE_SIGMA Gaussian), so
   the perimeter is measured on that outline, not on a staircase.

`facet_union` is the exact union of the projected facets (the outline before this rule).
"""
from __future__ import annotations

import contourpy
import cv2
import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon, mapping, shape
from shapely.geometry.polygon import orient

from core.lifting.measure import raster_triangles, up_frame
from core.mesh import Mesh

# Holes smaller than (this fraction of the outline's extent)^2 are rounding slivers, not dead tissue.
_SLIVER_FRACTION = 1e-4
# Raster cells per mesh resolution: fine enough that the cells do not show in area or perimeter.
CELLS_PER_EDGE = 4
# Radius of the closing and the opening, in mesh resolutions: gaps and spurs narrower than two facets go
# (chosen on the tuning seeds small 0-2: docs/lifting.md).
SMOOTH_RADIUS = 1.0
# A part the opening removes (most of) is kept when at least this many facets project into it ...
MIN_PART_FACETS = 3
# ... and when the opening left less than this share of its area.
THIN_SHARE = 0.5
# Smallest hole kept: MIN_HOLE_M2 when metres per unit are known, and never under (MIN_HOLE_EDGES r)^2.
MIN_HOLE_M2 = 25e-4
MIN_HOLE_EDGES = 1.5
# Gaussian (in cells) smoothing the mask before it is traced at 1/2: the staircase of the cells goes, a
# part one cell wide (a fan seen edge-on) stays.
TRACE_SIGMA = 0.6
# Largest raster side in cells: a huge facet set is traced on a coarser grid rather than run out of memory.
_MAX_CELLS = 2048


def ground_coordinates(points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """points (..., 3) -> (..., 2) coordinates on the ground plane of `up` (the up_frame's first two axes)."""
    frame = up_frame(up)
    return np.asarray(points, dtype=np.float64) @ frame[:2].T


def _with_area(tri: np.ndarray) -> np.ndarray:
    """Triangles (T, 3, 2) less the edge-on ones (walls seen from above), which add no area."""
    if len(tri) == 0:
        return tri
    a = tri[:, 1] - tri[:, 0]
    b = tri[:, 2] - tri[:, 0]
    doubled = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    extent = float(np.ptp(tri.reshape(-1, 2), axis=0).max())
    if extent <= 0:
        return tri[:0]
    return tri[doubled > (1e-9 * extent) ** 2]


def facet_union(triangles2d: np.ndarray) -> MultiPolygon:
    """The exact union of 2D triangles (T, 3, 2) as a MultiPolygon (empty when no triangle has area);
    holes under (1e-4 x extent)^2 (rounding slivers) dropped. Spiky where single facets stick out."""
    tri = _with_area(np.asarray(triangles2d, dtype=np.float64).reshape(-1, 3, 2))
    if len(tri) == 0:
        return MultiPolygon()
    extent = float(np.ptp(tri.reshape(-1, 2), axis=0).max())
    # no grid snapping: snapping each triangle on its own opens slivers along the shared edges
    merged = as_multipolygon(shapely.union_all(shapely.polygons(np.concatenate([tri, tri[:, :1]], axis=1))))
    min_hole = (_SLIVER_FRACTION * extent) ** 2
    return MultiPolygon([Polygon(p.exterior, [r for r in p.interiors if Polygon(r).area > min_hole])
                         for p in merged.geoms if p.area > min_hole])


def triangle_resolution(triangles: np.ndarray) -> float:
    """The resolution of a facet set: the median edge length of triangles (T, 3, D), D = 2 or 3 (0 if none)."""
    tri = np.asarray(triangles, dtype=np.float64)
    if len(tri) == 0:
        return 0.0
    d = tri - tri[:, [2, 0, 1]]
    # the norm's sum of squares spelled out: a reduction over an axis of 2 or 3 costs several times more
    sq = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
    if d.shape[-1] == 3:
        sq = sq + d[..., 2] * d[..., 2]
    return float(np.median(np.sqrt(sq)))


def min_hole_area(resolution: float, metres_per_unit: float | None = None) -> float:
    """Smallest hole an outline keeps (u^2): MIN_HOLE_M2 in model units when the scale is known, and at
    least (MIN_HOLE_EDGES x resolution)^2 (a hole the mesh cannot resolve is no hole)."""
    floor = (MIN_HOLE_EDGES * resolution) ** 2
    if metres_per_unit is None:
        return floor
    return max(floor, MIN_HOLE_M2 / float(metres_per_unit) ** 2)


def _disc(radius: float) -> np.ndarray:
    k = int(np.ceil(radius - 1e-9))
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    return (xx * xx + yy * yy <= radius * radius + 1e-9).astype(np.uint8)


def outline_mask(mask: np.ndarray, radius: float, part_of: np.ndarray, min_facets: int, min_hole: float,
                 thin_lines: np.ndarray | None = None) -> np.ndarray:
    """Steps 2-3 of the rule on a raster: mask (H, W) bool with a background border wider than
    2 * radius + 1 cells; radius and min_hole in cells / cells^2; part_of (T, 2) int cell (x, y) of each
    facet's centroid (to count the facets of a part); thin_lines (H, W) uint8 or None: the cells that the
    edges of facets projected thinner than a cell cross (they make thin parts, never widen thick ones).
    Returns (H, W) bool."""
    disc = _disc(radius)
    m = mask.astype(np.uint8)
    closed = cv2.erode(cv2.dilate(m, disc), disc)
    opened = cv2.dilate(cv2.erode(closed, disc), disc) & closed
    whole = closed if thin_lines is None else cv2.erode(cv2.dilate(m | thin_lines, disc), disc)
    n, parts = cv2.connectedComponents(whole, connectivity=8)
    if n > 1:
        size = np.bincount(parts.ravel(), minlength=n)
        left = np.bincount(parts[opened > 0], minlength=n)
        facets = np.bincount(parts[part_of[:, 1], part_of[:, 0]], minlength=n)
        # the opening took most of it, yet many facets: a thin colony, not a sliver of one
        thin = (left < THIN_SHARE * size) & (facets >= min_facets)
        thin[0] = False
        opened |= thin[parts].astype(np.uint8)
    if not opened.any():  # a colony of a few slivers only: it keeps them rather than vanish
        opened = whole
    n, holes = cv2.connectedComponents(1 - opened, connectivity=4)
    if n > 2:
        size = np.bincount(holes.ravel(), minlength=n)
        fill = size < min_hole
        fill[0] = False
        fill[holes[0, 0]] = False  # the outside
        opened |= fill[holes].astype(np.uint8)
    return opened > 0


def outline_polygon(triangles2d: np.ndarray, resolution: float | None = None,
                    min_hole: float | None = None) -> MultiPolygon:
    """The outline of 2D triangles (T, 3, 2) by the module's rule, as a MultiPolygon (empty when no
    triangle has area). resolution: the mesh's (u; default the triangles' median edge length in 2D);
    min_hole: smallest hole kept (u^2; default `min_hole_area(resolution)`)."""
    tri = _with_area(np.asarray(triangles2d, dtype=np.float64).reshape(-1, 3, 2))
    if len(tri) == 0:
        return MultiPolygon()
    res = float(resolution) if resolution else triangle_resolution(tri)
    lo = tri.reshape(-1, 2).min(axis=0)
    hi = tri.reshape(-1, 2).max(axis=0)
    h = res / CELLS_PER_EDGE
    if not h > 0:
        return MultiPolygon()
    radius = SMOOTH_RADIUS * res
    h = max(h, float((hi - lo).max() + 4 * radius) / (_MAX_CELLS - 8))
    pad = int(np.ceil(2 * radius / h)) + 3
    lo = lo - pad * h
    nx, ny = (np.ceil((hi - lo) / h).astype(np.int64) + pad)
    mask = raster_triangles(tri, lo, h, int(nx), int(ny))
    min_hole = min_hole_area(res) if min_hole is None else float(min_hole)
    centroid = (tri[:, 0] + tri[:, 1] + tri[:, 2]) / 3  # tri.mean(axis=1), without its slow short reduction
    centre = np.clip(((centroid - lo) / h).astype(np.int64), 0, [nx - 1, ny - 1])
    # a facet projected thinner than a cell may cover no cell centre: the cells its edges cross stand for it
    a, b = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    small = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) < 2 * h * h  # area under a cell
    if small.any():
        lines = np.zeros(mask.shape, dtype=np.uint8)
        cv2.polylines(lines, list(np.round(((tri[small] - lo) / h - 0.5) * 16).astype(np.int32)), True, 1,
                      lineType=cv2.LINE_8, shift=4)
    else:
        lines = None
    mask = outline_mask(mask, radius / h, centre, MIN_PART_FACETS, min_hole / (h * h), lines)
    if not mask.any():
        return facet_union(tri)
    field = cv2.GaussianBlur(mask.astype(np.float64), (7, 7), TRACE_SIGMA, borderType=cv2.BORDER_CONSTANT)
    gen = contourpy.contour_generator(z=field, fill_type=contourpy.FillType.OuterOffset, name="serial")
    points, offsets = gen.filled(0.5, 2.0)
    polys = []
    for pts, off in zip(points, offsets):
        xy = lo + (pts + 0.5) * h  # contour coordinates are cell indices (x = column); cell centres
        rings = [xy[a:b] for a, b in zip(off[:-1], off[1:])]
        poly = Polygon(rings[0], [r for r in rings[1:] if len(r) >= 4])
        if poly.area > 0:
            polys.append(poly)
    if not polys:  # thinner than the trace resolves: the facets themselves
        return facet_union(tri)
    out = as_multipolygon(shapely.make_valid(MultiPolygon(polys)))
    # vertices closer than a quarter cell to the chord are marching-squares steps, not shape
    return as_multipolygon(shapely.simplify(out, 0.25 * h, preserve_topology=True))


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


def colony_outline(mesh: Mesh, face_ids: np.ndarray, up: np.ndarray,
                   metres_per_unit: float | None = None) -> MultiPolygon:
    """The outline of facets `face_ids` (K,) of `mesh` on the ground plane of `up` (3,), by the module's
    rule at the facets' own resolution (median 3D edge length); metres_per_unit: the survey's scale
    (None: unknown), which sets the smallest hole kept."""
    face_ids = np.asarray(face_ids, dtype=np.int64).reshape(-1)
    tri = mesh.triangles[face_ids]
    res = triangle_resolution(tri)
    return outline_polygon(ground_coordinates(tri, up), res, min_hole_area(res, metres_per_unit))


def facet_outline(mesh: Mesh, face_ids: np.ndarray, up: np.ndarray) -> MultiPolygon:
    """What facets `face_ids` (K,) of `mesh` cover on the ground plane of `up` (3,): the exact union of the
    projected facets, spikes and all. The reference for rasters made facet by facet (a GeoTIFF's colony ids);
    `colony_outline` is the outline a colony is measured by."""
    tri = mesh.triangles[np.asarray(face_ids, dtype=np.int64).reshape(-1)]
    return facet_union(ground_coordinates(tri, up))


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


def outline_measurements(mesh: Mesh, face_ids: np.ndarray, up: np.ndarray,
                         metres_per_unit: float | None = None) -> dict:
    """{"outline": GeoJSON MultiPolygon in ground-plane coordinates, "outline_area": u^2,
    "perimeter": u (outer rings and holes, as TagLab and NOAA count it), "n_outline_parts"}."""
    poly = colony_outline(mesh, face_ids, up, metres_per_unit)
    return {"outline": outline_to_json(poly), "outline_area": float(poly.area), "perimeter": float(poly.length),
            "n_outline_parts": int(len(poly.geoms))}


def add_outlines(mesh: Mesh, colonies, up: np.ndarray, metres_per_unit: float | None = None) -> None:
    """Add outline, outline_area and perimeter to the measurements of every colony with facets (in place)."""
    for c in colonies:
        if c.face_ids is not None and len(c.face_ids):
            c.measurements.update(outline_measurements(mesh, c.face_ids, up, metres_per_unit))
