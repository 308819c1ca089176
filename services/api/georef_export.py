"""GeoJSON in the chunk's CRS for surveys that markers georeference (core/georef.py, kept in the meta of
the survey's cameras upload).

A colony's outline is stored in ground-plane coordinates of the survey's up (mesh units); for a
georeferenced survey that up is the CRS's vertical (core/io/metashape.py sets it), so a vertex (g1, g2)
is the world point g1 e1 + g2 e2 + h up (up_frame's axes, h the colony centroid's height), mapped
through the georeference: longitude/latitude (EPSG:4326 / CRS84) for geographic and geocentric CRSs,
the CRS's own easting/northing for projected and local ones.
"""
from __future__ import annotations

import numpy as np
from sqlalchemy import func, select

from services.store.models import Colony, SurveyFile
from core.georef import Georeference
from core.lifting.measure import up_frame


def survey_georeferences(session, conditions) -> tuple[dict[int, object], list[int]]:
    """({survey id: Georeference} for the surveys whose latest cameras upload has one, every survey id of
    the colonies matching `conditions`)."""
    ids = sorted(session.scalars(select(Colony.survey_id).where(*conditions).distinct()))
    out: dict[int, object] = {}
    for i in range(0, len(ids), 500):
        latest = (select(SurveyFile.survey_id, func.max(SurveyFile.id).label("id"))
                  .where(SurveyFile.kind == "cameras", SurveyFile.survey_id.in_(ids[i:i + 500]))
                  .group_by(SurveyFile.survey_id).subquery())
        for sid, meta in session.execute(select(SurveyFile.survey_id, SurveyFile.meta)
                                         .join(latest, SurveyFile.id == latest.c.id)):
            if (meta or {}).get("georeference"):
                out[sid] = Georeference.from_dict(meta["georeference"])
    return out, ids


def common_crs(geos: dict[int, object], survey_ids: list[int]) -> str | None:
    """The output CRS when every survey is georeferenced into the same one, else None (site-local)."""
    names = {geos[s].output_crs if s in geos else None for s in survey_ids}
    return names.pop() if len(names) == 1 and None not in names else None


def crs_member(name: str) -> dict:
    """The GeoJSON (2008) "crs" member naming `name` (CRS84 for EPSG:4326: longitude first, as written)."""
    if name == "EPSG:4326":
        urn = "urn:ogc:def:crs:OGC:1.3:CRS84"
    elif name.startswith("EPSG:"):
        urn = f"urn:ogc:def:crs:EPSG::{name[5:]}"
    else:
        urn = name
    return {"type": "name", "properties": {"name": urn}}


def to_crs_geometry(geometry: dict, row: dict, geo) -> dict:
    """A Polygon/MultiPolygon of the output row (ground coordinates in the row's units) in `geo`'s CRS."""
    scale = row.get("metres_per_unit") or 1.0
    frame = up_frame(geo.up)
    height = float(np.array([row["cx"], row["cy"], row["cz"]]) @ frame[2]) / scale

    def ring(points: list) -> list:
        g = np.asarray([p[:2] for p in points], dtype=np.float64) / scale
        world = g @ frame[:2] + height * frame[2]
        return [[round(float(x), 9), round(float(y), 9)] for x, y, _ in geo.to_crs(world)]

    if geometry["type"] == "Polygon":
        return {"type": "Polygon", "coordinates": [ring(r) for r in geometry["coordinates"]]}
    return {"type": "MultiPolygon", "coordinates": [[ring(r) for r in poly] for poly in geometry["coordinates"]]}
