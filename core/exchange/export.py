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
from core.exchange.ortho import grid_for, orthomosaic
from core.lifting.measure import estimate_up
from core.lifting.outline import colony_outline
from core.mesh import Mesh


def chain_transforms(pair_transforms: list[np.ndarray]) -> list[np.ndarray]:
    """pair_transforms[k] maps survey k+1's frame onto survey k's -> transforms of every survey onto survey 0's."""
    out = [np.eye(4)]
    for t in pair_transforms:
        out.append(out[-1] @ np.asarray(t, dtype=np.float64))
    return out


def _camera_in(cam, transform: np.ndarray):
    """The camera seen through the similarity `transform` (4, 4); a rolling shutter's travel (camera
    frame, world units) scales with it."""
    from dataclasses import replace

    from core.cameras import RollingShutter

    s = float(np.cbrt(np.linalg.det(transform[:3, :3])))
    pose = cam.pose.copy()
    pose[:3, :3] = (transform[:3, :3] / s) @ cam.pose[:3, :3]
    pose[:3, 3] = apply(transform, cam.pose[:3, 3][None])[0]
    rs = cam.rolling_shutter
    if rs is not None:
        rs = RollingShutter(rs.rotation, s * rs.translation)
    return replace(cam, pose=pose, rolling_shutter=rs)


def _image_loader(survey):
    import cv2

    paths = {im.camera_label: im.path for im in survey.images.values() if im.path is not None}
    cache: dict[str, np.ndarray | None] = {}

    def load(cam):
        if cam.label not in cache:
            p = paths.get(cam.label)
            img = cv2.imread(str(p), cv2.IMREAD_COLOR) if p is not None else None
            cache.clear()  # one image in memory at a time: callers go camera by camera
            cache[cam.label] = None if img is None else img[:, :, ::-1]
        return cache[cam.label]

    return load


def face_ids_of(n_faces: int, colonies, track_of: dict[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(F,) colony id and (F,) track id per facet (-1 none); a facet claimed by two colonies goes to the
    higher-scoring one (the colonies' order after sorting by score)."""
    colony = np.full(n_faces, -1, np.int64)
    track = np.full(n_faces, -1, np.int64)
    for c in sorted(colonies, key=lambda c: c.score):  # best last, so it wins
        if c.face_ids is None:
            continue
        colony[c.face_ids] = c.id
        if track_of is not None and c.id in track_of:
            track[c.face_ids] = track_of[c.id]
    return colony, track


def write_mesh_ply(path: str | Path, mesh: Mesh, colonies, track_of: dict[int, int] | None = None) -> None:
    """The survey's mesh with per-face properties label, colony_id and track_id (-1 none)."""
    from core.io.ply import write_ply

    colony, track = face_ids_of(mesh.n_faces, colonies, track_of)
    props = {"colony_id": colony, "track_id": track}
    if mesh.face_labels is not None:
        props = {"label": mesh.face_labels, **props}
    write_ply(path, mesh.vertices, mesh.faces, face_properties=props,
              comments=["reeflift: colony_id / track_id per face, -1 = none"])


def taglab_export(path: str | Path, surveys: list, colonies: list[list], dates: list[str], names: list[str],
                  pair_transforms: list[np.ndarray] | None = None, pair_transitions: list[list[dict]] | None = None,
                  res: float = 0.005, metres_per_unit: float = 1.0, images: bool = True) -> dict:
    """Write a TagLab project zip. res: ground size of an ortho pixel in mesh units. Returns a summary
    {"maps", "regions", "rows", "notes"}."""
    n = len(surveys)
    transforms = chain_transforms(pair_transforms or [])
    if len(transforms) != n:
        raise ValueError(f"{n} surveys need {n - 1} registrations, got {len(transforms) - 1}")
    s0 = surveys[0]
    up = estimate_up(s0.cameras.values(), camera_set_up=getattr(s0.cameras, "up", None))
    meshes = [transform_mesh(s.mesh, t) for s, t in zip(surveys, transforms)]
    grid = grid_for(meshes, up, res)
    mm_per_px = res * metres_per_unit * 1000.0
    vocab = s0.vocabulary
    image_blocks, pngs, notes = [], {}, []
    blob_area: list[dict[int, float]] = []
    class_names: list[dict[int, str]] = []
    map_ids = [f"map{k + 1}" for k in range(n)]
    for k, (s, cols, mesh) in enumerate(zip(surveys, colonies, meshes)):
        outlines = {c.id: colony_outline(mesh, c.face_ids, up) for c in cols if c.face_ids is not None}
        class_of = {c.id: (c.class_name, vocab.colour(c.class_id) if c.class_id in vocab.ids else (255, 0, 0))
                    for c in cols}
        extra = {c.id: {"reeflift_colony_id": int(c.id), "score": float(c.score)} for c in cols}
        regions, nts = tl.colony_regions(outlines, class_of, grid, extra)
        notes += [f"{names[k]}: {x}" for x in nts]
        blob_area.append({r["id"]: tl.area_cm2(r["area"], mm_per_px) for r in regions})
        class_names.append({r["id"]: r["class name"] for r in regions})
        cams = [_camera_in(c, transforms[k]) for c in s.cameras.values()] if images else None
        rgb = orthomosaic(mesh, grid, cams, _image_loader(s) if images else None, vocab)
        png = f"ortho_{map_ids[k]}.png"
        pngs[png] = tl.png_bytes(rgb)
        image_blocks.append(tl.image_block(map_ids[k], names[k], dates[k], png, grid.width, grid.height, mm_per_px,
                                           regions))
    corr, n_rows = {}, 0
    for k, trans in enumerate(pair_transitions or []):
        keep = []
        for t in trans:
            missing = [i for i in t["a"] if i not in blob_area[k]] + [j for j in t["b"] if j not in blob_area[k + 1]]
            if missing:
                notes.append(f"{names[k]} -> {names[k + 1]}: {t['type']} {t['a']} -> {t['b']} left out "
                             f"(colonies {missing} have no region)")
                continue
            keep.append(t)
        rows = tl.correspondence_rows(keep, blob_area[k], blob_area[k + 1], {**class_names[k + 1], **class_names[k]})
        corr[f"{map_ids[k]}-{map_ids[k + 1]}"] = {"source": map_ids[k], "target": map_ids[k + 1],
                                                   "correspondences": rows}
        n_rows += len(rows)
    project = tl.project_dict(image_blocks, tl.labels_block(vocab), corr)
    summary = {"maps": n, "regions": sum(len(b["annotations"]["regions"]) for b in image_blocks), "rows": n_rows,
               "mm_per_px": mm_per_px, "width": grid.width, "height": grid.height, "notes": notes}
    tl.write_project_zip(path, project, pngs, {"reeflift_export.json": json.dumps(summary, indent=1).encode()})
    return summary
