"""Exports of the filtered colonies (same filters as GET /colonies, no paging), streamed:
CSV, GeoJSON (footprint polygons, site coordinates) and ASCII PLY (world boxes as wireframe edges).

Every figure is converted with its survey's current scale (core/units.py) and says its `units`:
"m" when the survey's metres_per_unit is known, "model" (mesh units) when not."""
from __future__ import annotations

import csv
import io
import json
from typing import Iterator

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse
from sqlalchemy import func, select

from services.api.colonies import ColonyFilters, Filters, colony_conditions, colony_fields, survey_scales
from services.api.deps import ReadKey
from services.api.georef_export import common_crs, crs_member, survey_georeferences, to_crs_geometry
from services.store.models import Colony, Site, Survey

router = APIRouter(tags=["exports"])

CSV_FIELDS = ["site", "survey", "survey_date", "plot", "id", "survey_id", "site_id", "job_id", "method", "class_id",
              "class_name", "track_id", "score", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax", "cx", "cy", "cz",
              "surface_area", "planar_area", "height", "max_diameter", "perpendicular_width", "hemi_ellipsoid_volume", "convex_hull_volume",
              "outline_area", "perimeter", "rugosity", "n_views", "n_faces", "units", "metres_per_unit"]


def _rows(request: Request, f: ColonyFilters, lab_id: int) -> Iterator[dict]:
    """Colonies in id order as output fields (in their survey's units), in batches, from a session of its
    own (the response outlives the route)."""
    session = request.app.state.session_factory()
    try:
        q = select(Colony).where(*colony_conditions(f, lab_id, session)).order_by(Colony.id)
        last = 0
        while True:
            batch = list(session.scalars(q.where(Colony.id > last).limit(2000)))
            if not batch:
                break
            ids = {c.survey_id for c in batch}
            scales = survey_scales(session, ids)
            # site and survey on every row, so that a table of several surveys can be told apart
            names = {r.id: r for r in session.execute(
                select(Survey.id, Survey.name, Survey.date, Survey.plot, Site.name.label("site"))
                .join(Site, Site.id == Survey.site_id).where(Survey.id.in_(ids)))}
            for c in batch:
                n = names[c.survey_id]
                yield {"site": n.site, "survey": n.name, "survey_date": n.date.isoformat(), "plot": n.plot,
                       **colony_fields(c, scales.get(c.survey_id))}
            last = batch[-1].id
            session.expunge_all()
    finally:
        session.close()


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def spreadsheet_safe(value):
    """A CSV cell a spreadsheet will not run (OWASP CSV injection): a text starting with = + - @ tab or CR gets a
    leading `'`, which spreadsheets show as text. Numbers are written as they are (a negative number is data).
    docs/security.md states the rule."""
    if isinstance(value, str) and value.startswith(FORMULA_STARTS):
        return "'" + value
    return value


def _count(request: Request, f: ColonyFilters, lab_id: int) -> int:
    with request.app.state.session_factory() as session:
        return int(session.scalar(select(func.count()).select_from(Colony).where(*colony_conditions(f, lab_id, session))))


@router.get("/exports/colonies.csv", summary="Colonies as CSV", response_class=StreamingResponse,
            responses={200: {"content": {"text/csv": {}}}})
def export_csv(request: Request, key: ReadKey, f: ColonyFilters = Filters):
    def gen():
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(CSV_FIELDS)
        for i, c in enumerate(_rows(request, f, key.lab_id)):
            w.writerow(["" if c.get(k) is None else spreadsheet_safe(c[k]) for k in CSV_FIELDS])
            if i % 500 == 499:
                yield buf.getvalue()
                buf.seek(0)
                buf.truncate()
        yield buf.getvalue()

    return StreamingResponse(gen(), media_type="text/csv; charset=utf-8",
                             headers={"Content-Disposition": 'attachment; filename="colonies.csv"'})


def _ring(c: dict) -> list[list[float]]:
    ring = [list(map(float, p[:2])) for p in (c["footprint"] or []) if isinstance(p, (list, tuple)) and len(p) >= 2]
    if len(ring) < 3:
        ring = [[c["xmin"], c["ymin"]], [c["xmax"], c["ymin"]], [c["xmax"], c["ymax"]], [c["xmin"], c["ymax"]]]
    if ring[0] != ring[-1]:
        ring.append(ring[0])
    return ring


@router.get("/exports/colonies.geojson", summary="Colony outlines as GeoJSON polygons (site coordinates)",
            description="A FeatureCollection; each colony's planar outline (union of its facets on the ground "
                        "plane, holes kept; its footprint, or its world box's top-down rectangle, for colonies "
                        "stored without one). When every survey exported is georeferenced by its markers into "
                        "one CRS, coordinates are in it (the collection's `crs` member and each feature's `crs` "
                        "property name it: CRS84 longitude/latitude for geographic chunks, the CRS's easting/"
                        "northing for projected and local ones); otherwise they are site-local, not WGS84 "
                        "(`crs` \"reeflift:site-local\"): metres when the colony's `units` property is \"m\", "
                        "mesh units when it is \"model\".",
            response_class=StreamingResponse, responses={200: {"content": {"application/geo+json": {}}}})
def export_geojson(request: Request, key: ReadKey, f: ColonyFilters = Filters):
    def gen():
        with request.app.state.session_factory() as session:
            geos, ids = survey_georeferences(session, colony_conditions(f, key.lab_id, session))
        crs = common_crs(geos, ids)  # georeferenced only when every survey shares one CRS
        member = crs_member(crs) if crs else {"type": "name", "properties": {"name": "reeflift:site-local"}}
        yield '{"type":"FeatureCollection","crs":' + json.dumps(member, separators=(",", ":")) + ',"features":['
        for i, c in enumerate(_rows(request, f, key.lab_id)):
            props = {k: c[k] for k in CSV_FIELDS}
            props["crs"] = crs or "reeflift:site-local"
            geometry = c["outline"] or {"type": "Polygon", "coordinates": [_ring(c)]}
            if crs:
                geometry = to_crs_geometry(geometry, c, geos[c["survey_id"]])
            feat = {"type": "Feature", "id": c["id"], "geometry": geometry, "properties": props}
            yield ("," if i else "") + json.dumps(feat, separators=(",", ":"))
        yield "]}"

    return StreamingResponse(gen(), media_type="application/geo+json",
                             headers={"Content-Disposition": 'attachment; filename="colonies.geojson"'})


_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


@router.get("/exports/colonies.ply", summary="Colony world boxes as an ASCII PLY wireframe",
            description="8 vertices and 12 edges per colony; vertex properties `colony` (the colony id) and "
                        "`track_id` (its track over the site's surveys, -1: none, as in the survey mesh export). "
                        "Coordinates in metres for surveys with a known scale, mesh units otherwise (see the "
                        "CSV's `units`).",
            response_class=StreamingResponse, responses={200: {"content": {"application/octet-stream": {}}}})
def export_ply(request: Request, key: ReadKey, f: ColonyFilters = Filters):
    n = _count(request, f, key.lab_id)

    def gen():
        yield ("ply\nformat ascii 1.0\ncomment reeflift colony boxes (world coordinates; metres where the survey's "
               "scale is known, mesh units otherwise: see colonies.csv units)\n"
               f"element vertex {8 * n}\nproperty double x\nproperty double y\nproperty double z\nproperty int colony\n"
               "property int track_id\n"
               f"element edge {12 * n}\nproperty int vertex1\nproperty int vertex2\nend_header\n")
        edges = io.StringIO()
        written = 0
        for c in _rows(request, f, key.lab_id):
            if written >= n:  # rows added since the count: the header is already out
                break
            base = 8 * written
            lines, track = [], -1 if c["track_id"] is None else c["track_id"]
            for k in range(8):
                x = c["xmax"] if k & 1 else c["xmin"]
                y = c["ymax"] if k & 2 else c["ymin"]
                z = c["zmax"] if k & 4 else c["zmin"]
                lines.append(f"{x!r} {y!r} {z!r} {c['id']} {track}\n")
            yield "".join(lines)
            edges.write("".join(f"{base + a} {base + b}\n" for a, b in _EDGES))
            written += 1
        for _ in range(written, n):  # rows deleted since the count: pad with degenerate boxes
            yield "0 0 0 0 -1\n" * 8
            base = 8 * written
            edges.write("".join(f"{base + a} {base + b}\n" for a, b in _EDGES))
            written += 1
        yield edges.getvalue()

    return StreamingResponse(gen(), media_type="application/octet-stream",
                             headers={"Content-Disposition": 'attachment; filename="colonies.ply"'})
