"""A colony as the survey images see it: its facets projected through a camera, and the images that see it best.

What a reviewer checks a colony against is the photographs, so the outline drawn on a crop is the union of the
colony's *visible* facets projected to pixels (a facet hidden behind another colony or rock is not drawn), by the
same camera model the lifting raycasts through (distortion, rolling shutter: `Camera.project`).
"""
from __future__ import annotations

from typing import Hashable, Mapping

import numpy as np
from shapely.geometry import box

from core.cameras import Camera
from core.lifting.outline import as_multipolygon, facet_union
from core.mesh import Mesh
from core.raycast import RayCaster

# Facets tested per colony when choosing its views: enough to rank cameras, cheap for a 914K-facet mesh.
_SAMPLE = 400


def _sample(face_ids: np.ndarray, n: int) -> np.ndarray:
    face_ids = np.asarray(face_ids, dtype=np.int64).reshape(-1)
    if len(face_ids) <= n:
        return face_ids
    return face_ids[np.linspace(0, len(face_ids) - 1, n).round().astype(np.int64)]


def visible_facets(mesh: Mesh, camera: Camera, face_ids: np.ndarray, caster: RayCaster) -> np.ndarray:
    """face_ids : (N,) int64 -> the subset whose centroid the camera sees unoccluded (`RayCaster.visible`)."""
    face_ids = np.asarray(face_ids, dtype=np.int64).reshape(-1)
    if len(face_ids) == 0:
        return face_ids
    centroids = mesh.vertices[mesh.faces[face_ids]].mean(axis=1)
    return face_ids[caster.visible(camera, centroids)]


def outline_pixels(mesh: Mesh, camera: Camera, face_ids: np.ndarray, caster: RayCaster | None = None) -> list[np.ndarray]:
    """The colony's outline in the image, pixels (x right, y down): a list of closed rings, each (K, 2) float64
    (exteriors and holes alike; drawn with the even-odd rule they give the outline), clipped to the image. Only visible facets count
    when `caster` is given; facets with a vertex behind the camera or outside the lens model are left out.
    [] when no facet of the colony projects into the image."""
    ids = np.asarray(face_ids, dtype=np.int64).reshape(-1)
    if caster is not None:
        ids = visible_facets(mesh, camera, ids, caster)
    if len(ids) == 0:
        return []
    tri = camera.project(mesh.vertices[mesh.faces[ids]].reshape(-1, 3)).reshape(-1, 3, 2)
    tri = tri[np.isfinite(tri).all(axis=(1, 2))]
    if len(tri) == 0:
        return []
    # the exact union: a person checks the drawn facets against the photo, not the smoothed measured outline
    seen = as_multipolygon(facet_union(tri).intersection(box(0, 0, camera.width, camera.height)))
    rings = []
    for poly in seen.geoms:
        rings.append(np.asarray(poly.exterior.coords, dtype=np.float64))
        rings.extend(np.asarray(r.coords, dtype=np.float64) for r in poly.interiors)
    return rings


def best_views(mesh: Mesh, cameras: Mapping[Hashable, Camera], face_ids: np.ndarray, caster: RayCaster,
               limit: int = 6, prefer: set | None = None) -> list[tuple[Hashable, float]]:
    """The cameras that see most of the colony: [(key, fraction of its sampled facets seen unoccluded)], best first
    (`prefer`'s keys first, e.g. the images a detection of it came from), then ties by how close the colony's
    projection lies to the image centre; cameras that see none are left out; at most `limit`."""
    ids = _sample(face_ids, _SAMPLE)
    if len(ids) == 0:
        return []
    centroids = mesh.vertices[mesh.faces[ids]].mean(axis=1)
    prefer = prefer or set()
    ranked = []
    for key, cam in cameras.items():
        seen = caster.visible(cam, centroids)
        if not seen.any():
            continue
        px = cam.project(centroids[seen]).mean(axis=0)
        off = float(np.hypot(px[0] / cam.width - 0.5, px[1] / cam.height - 0.5))
        ranked.append((key not in prefer, -float(seen.mean()), off, str(key), key))
    ranked.sort(key=lambda r: r[:4])
    return [(r[4], -r[1]) for r in ranked[:limit]]
