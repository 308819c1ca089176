"""Exports of one or more surveys' colonies: a TagLab project zip and a mesh PLY with per-face ids.

Surveys after the first are drawn in the first one's frame (the registrations of `reeflift compare`), so
their orthographic images share one pixel grid, as TagLab's multi-temporal comparison expects.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from core.change.registration import apply, transform_mesh
from core.exchange import taglab as tl
from core.exchange.facets import face_ids_of
from core.exchange.geotiff import MapFrame, MapGrid, write_geotiff
from core.exchange.ortho import cast_down, grid_for, image_loader
from core.lifting.measure import estimate_up
from core.lifting.outline import colony_outline
from core.mesh import Mesh
from core.cameras import RollingShutter
from core.io.ply import write_ply
from core.markers import similarity


def chain_transforms(pair_transforms: list[np.ndarray]) -> list[np.ndarray]:
    """pair_transforms[k] maps survey k+1's frame onto survey k's -> transforms of every survey onto survey 0's."""
    out = [np.eye(4)]
    for t in pair_transforms:
        out.append(out[-1] @ np.asarray(t, dtype=np.float64))
    return out


def align_by_links(mesh_a: Mesh, faces_a: dict[int, np.ndarray], mesh_b: Mesh, faces_b: dict[int, np.ndarray],
                   links: list[tuple[int, int]]) -> tuple[np.ndarray | None, float, int]:
    """A similarity (4, 4) mapping survey b's frame onto a's, fitted (Umeyama) to the area-weighted facet
    centroids of colonies linked one to one (id in a, id in b); faces_x: colony id -> facet ids.
    -> (transform or None when fewer than 3 links or they are collinear, RMS centroid residual in a's
    units, links used). Colonies that grew move their centroids, so this is coarser than the ICP of
    `reeflift compare`; the residual says by how much."""
    def centroid(mesh, ids):
        w = mesh.face_areas[ids]
        return (mesh.triangles[ids].mean(axis=1) * w[:, None]).sum(axis=0) / max(float(w.sum()), 1e-300)

    use = [(i, j) for i, j in links if i in faces_a and j in faces_b and len(faces_a[i]) and len(faces_b[j])]
    if len(use) < 3:
        return None, float("nan"), len(use)
    src = np.array([centroid(mesh_b, faces_b[j]) for _, j in use])
    dst = np.array([centroid(mesh_a, faces_a[i]) for i, _ in use])
    sv = np.linalg.svd(src - src.mean(axis=0), compute_uv=False)
    if sv[1] <= 1e-9 * max(sv[0], 1e-300):
        return None, float("nan"), len(use)
    s, r, t, rms = similarity(src, dst)
    out = np.eye(4)
    out[:3, :3] = s * r
    out[:3, 3] = t
    return out, rms, len(use)


def _camera_in(cam, transform: np.ndarray):
    """The camera seen through the similarity `transform` (4, 4); a rolling shutter's travel (camera
    frame, world units) scales with it."""
    from dataclasses import replace

    s = float(np.cbrt(np.linalg.det(transform[:3, :3])))
    pose = cam.pose.copy()
    pose[:3, :3] = (transform[:3, :3] / s) @ cam.pose[:3, :3]
    pose[:3, 3] = apply(transform, cam.pose[:3, 3][None])[0]
    rs = cam.rolling_shutter
    if rs is not None:
        rs = RollingShutter(rs.rotation, s * rs.translation)
    return replace(cam, pose=pose, rolling_shutter=rs)


def write_mesh_ply(path: str | Path, mesh: Mesh, colonies, track_of: dict[int, int] | None = None,
                   comments: list[str] | None = None) -> None:
    """The survey's mesh with per-face properties label, colony_id and track_id (-1 none); `comments`: more
    header comments (the unit, say)."""
    colony, track = face_ids_of(mesh.n_faces, colonies, track_of)
    props = {"colony_id": colony, "track_id": track}
    if mesh.face_labels is not None:
        props = {"label": mesh.face_labels, **props}
    write_ply(path, mesh.vertices, mesh.faces, face_properties=props,
              comments=["reeflift: colony_id / track_id per face, -1 = none", *(comments or [])])


def taglab_frame(surveys: list, pair_transforms: list[np.ndarray] | None, res: float):
    """(transforms onto survey 0's frame, up (3,), the meshes in that frame, the OrthoGrid covering them) of
    a TagLab export; cheap next to the rendering, so callers can check the image size first."""
    n = len(surveys)
    transforms = chain_transforms(pair_transforms or [])
    if len(transforms) != n:
        raise ValueError(f"{n} surveys need {n - 1} registrations, got {len(transforms) - 1}")
    s0 = surveys[0]
    up = estimate_up(s0.cameras.values(), camera_set_up=getattr(s0.cameras, "up", None))
    meshes = [transform_mesh(s.mesh, t) for s, t in zip(surveys, transforms)]
    return transforms, up, meshes, grid_for(meshes, up, res)


def taglab_geotiffs(cast, grid, metres_per_unit: float, name: str) -> tuple[bytes, bytes]:
    """(ortho GeoTIFF, DEM GeoTIFF) bytes of a TagLab map on its OrthoGrid: a local frame in metres (the grid's
    ground plane, survey 0's frame), heights in metres along up; no CRS (the maps of several surveys share
    survey 0's frame, which is not a CRS), said in the files' metadata."""
    import tempfile


    s = float(metres_per_unit)
    f = grid.frame
    frame = MapFrame(None, f"local frame of the TagLab project (ground plane of survey 0: x = {f[0].tolist()}, "
                     f"y = {f[1].tolist()}, up = {f[2].tolist()} in its mesh frame), metres", "m", "m", 1.0, f[2],
                     lambda p: (np.asarray(p).reshape(-1, 3) @ f.T) * s, lambda m: (np.asarray(m).reshape(-1, 3) / s) @ f)
    mgrid = MapGrid(grid.u0 * s, grid.v0 * s, grid.res * s, grid.width, grid.height)
    dem = np.full(len(cast.face_ids), np.nan, np.float32)
    hit = cast.face_ids >= 0
    dem[hit] = (cast.points[hit] @ f[2]) * s
    out = []
    with tempfile.TemporaryDirectory(prefix="reeflift-taglab-") as tmp:
        for kind, data, nodata in (("ortho", cast.rgb.reshape(grid.height, grid.width, 3), None),
                                   ("dem", dem.reshape(grid.height, grid.width), float("nan"))):
            path = Path(tmp) / f"{kind}.tif"
            write_geotiff(path, data, mgrid, frame, f"{kind} of TagLab map {name}", nodata=nodata)
            out.append(path.read_bytes())
    return out[0], out[1]


def taglab_export(path: str | Path, surveys: list, colonies: list[list], dates: list[str], names: list[str],
                  pair_transforms: list[np.ndarray] | None = None, pair_transitions: list[list[dict]] | None = None,
                  res: float = 0.005, metres_per_unit: float = 1.0, images: bool = True) -> dict:
    """Write a TagLab project zip. res: ground size of an ortho pixel in mesh units. Returns a summary
    {"maps", "regions" (one per outline part), "colonies", "parts_left_out" (under a pixel), "rows", "notes"}."""
    n = len(surveys)
    transforms, up, meshes, grid = taglab_frame(surveys, pair_transforms, res)
    s0 = surveys[0]
    mm_per_px = res * metres_per_unit * 1000.0
    vocab = s0.vocabulary
    image_blocks, pngs, notes, n_small = [], {}, [], 0
    blobs: list[dict[int, list[tuple[int, float]]]] = []  # per map: colony id -> [(blob id, area cm^2)]
    class_names: list[dict[int, str]] = []
    map_ids = [f"map{k + 1}" for k in range(n)]
    for k, (s, cols, mesh) in enumerate(zip(surveys, colonies, meshes)):
        outlines = {c.id: colony_outline(mesh, c.face_ids, up) for c in cols if c.face_ids is not None}
        class_of = {c.id: (c.class_name, vocab.colour(c.class_id) if c.class_id in vocab.ids else (255, 0, 0))
                    for c in cols}
        extra = {c.id: {"reeflift_colony_id": int(c.id), "score": float(c.score)} for c in cols}
        regions, nts, small = tl.colony_regions(outlines, class_of, grid, extra)
        notes += [f"{names[k]}: {x}" for x in nts]
        n_small += small
        parts: dict[int, list[tuple[int, float]]] = {}
        for r in regions:  # largest part first, as colony_regions writes them
            parts.setdefault(tl.region_colony(r), []).append((r["id"], tl.area_cm2(r["area"], mm_per_px)))
        blobs.append(parts)
        class_names.append({tl.region_colony(r): r["class name"] for r in regions})
        cams = [_camera_in(c, transforms[k]) for c in s.cameras.values()] if images else None
        cast = cast_down(mesh, grid.centres(), grid.frame[2], cams, image_loader(s) if images else None, vocab)
        ortho, dem = f"ortho_{map_ids[k]}.tif", f"dem_{map_ids[k]}.tif"
        pngs[ortho], pngs[dem] = taglab_geotiffs(cast, grid, metres_per_unit, f"{names[k]} ({dates[k]})")
        image_blocks.append(tl.image_block(map_ids[k], names[k], dates[k], ortho, grid.width, grid.height, mm_per_px,
                                           regions, dem))
    corr, n_rows = {}, 0
    for k, trans in enumerate(pair_transitions or []):
        keep = []
        for t in trans:
            missing = [i for i in t["a"] if i not in blobs[k]] + [j for j in t["b"] if j not in blobs[k + 1]]
            if missing:
                notes.append(f"{names[k]} -> {names[k + 1]}: {t['type']} {t['a']} -> {t['b']} left out "
                             f"(colonies {missing} have no region)")
                continue
            keep.append(t)
        rows = tl.correspondence_rows(keep, blobs[k], blobs[k + 1], {**class_names[k + 1], **class_names[k]})
        corr[f"{map_ids[k]}-{map_ids[k + 1]}"] = {"source": map_ids[k], "target": map_ids[k + 1],
                                                   "correspondences": rows}
        n_rows += len(rows)
    notes.append(f"outline parts under {tl.MIN_PART_PX:g} px (a pixel: {mm_per_px:.3g} x {mm_per_px:.3g} mm) "
                 f"left out: {n_small}")
    project = tl.project_dict(image_blocks, tl.labels_block(vocab), corr)
    summary = {"maps": n, "regions": sum(len(b["annotations"]["regions"]) for b in image_blocks),
               "colonies": sum(len(p) for p in blobs), "parts_left_out": n_small, "rows": n_rows,
               "mm_per_px": mm_per_px, "width": grid.width, "height": grid.height, "notes": notes}
    tl.write_project_zip(path, project, pngs, {"reeflift_export.json": json.dumps(summary, indent=1).encode()})
    return summary
