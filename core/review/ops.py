"""Edit operations on colonies: every result is a `Colony` measured by the pipeline's own functions.

Pure functions over a mesh and colonies, in mesh units (the services scale them). A result colony gets
`id = -1` (a new colony: the store numbers it) except `reshape`, which keeps the colony's id. Bad
arguments raise `core.errors.InputError("edit", element, problem)`. See docs/review.md.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from core.boxes import Detections2D
from core.cameras import Camera
from core.errors import InputError
from core.lifting.colony import Colony
from core.lifting.consensus import ConsensusParams, consensus_colonies
from core.lifting.measure import measure_colonies
from core.lifting.outline import add_outlines, ground_coordinates
from core.lifting.refine import faces_aabb
from core.mesh import Mesh
from core.raycast import RayCaster

SOURCE = "edit"


def _face_ids(mesh: Mesh, ids, element: str, allow_empty: bool = False) -> np.ndarray:
    """Sorted unique (K,) int64 facet ids; InputError when not integers, out of range or (unless
    allow_empty) empty."""
    a = np.asarray(ids if ids is not None else [])
    if a.size == 0:
        if allow_empty:
            return np.zeros(0, dtype=np.int64)
        raise InputError(SOURCE, element, "no facets given")
    a = a.reshape(-1)
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise InputError(SOURCE, element, "facet ids must be integers")
    elif a.dtype.kind not in "iub":
        raise InputError(SOURCE, element, f"facet ids must be integers, got {a.dtype}")
    a = a.astype(np.int64)
    bad = (a < 0) | (a >= mesh.n_faces)
    if bad.any():
        raise InputError(SOURCE, element, f"facet id {int(a[bad][0])} is out of range (the mesh has "
                                          f"{mesh.n_faces} facets, ids 0..{mesh.n_faces - 1})")
    return np.unique(a)


def _colony_faces(colony: Colony, element: str = "colony") -> np.ndarray:
    if colony.face_ids is None or len(colony.face_ids) == 0:
        raise InputError(SOURCE, element, f"colony {colony.id} has no facets (a box-only colony cannot be edited "
                                          "by facets)")
    return np.unique(colony.face_ids)


def colony_from_faces(mesh: Mesh, face_ids: np.ndarray, class_id: int, class_name: str, up: np.ndarray, *,
                      colony_id: int = -1, score: float = 1.0, image_ids=None, detection_indices=None) -> Colony:
    """A colony of facets `face_ids` (K,) int, measured exactly as `core.pipeline.run_pipeline` measures a
    lifted one (`measure_colonies` then `add_outlines`, mesh units). image_ids (V,) / detection_indices (D,)
    int: its provenance (default none)."""
    faces = _face_ids(mesh, face_ids, "faces")
    if not np.isfinite(score) or not 0.0 <= float(score) <= 1.0:
        raise InputError(SOURCE, "score", f"must be in [0, 1], got {score!r}")
    c = Colony(id=int(colony_id), class_id=int(class_id), class_name=str(class_name), score=float(score),
               box=faces_aabb(mesh, faces), face_ids=faces,
               detection_indices=np.unique(np.asarray([] if detection_indices is None else detection_indices,
                                                      dtype=np.int64)),
               image_ids=np.unique(np.asarray([] if image_ids is None else image_ids, dtype=np.int64)))
    measure_colonies(mesh, [c], up)
    add_outlines(mesh, [c], up)
    return c


def _provenance(colonies: Sequence[Colony]) -> tuple[np.ndarray, np.ndarray]:
    imgs = [np.asarray(c.image_ids, dtype=np.int64) for c in colonies]
    dets = [np.asarray(c.detection_indices, dtype=np.int64) for c in colonies]
    return np.unique(np.concatenate(imgs)) if imgs else np.zeros(0, np.int64), \
        np.unique(np.concatenate(dets)) if dets else np.zeros(0, np.int64)


def merge(mesh: Mesh, colonies: list[Colony], up: np.ndarray, *, class_id: int | None = None,
          class_name: str | None = None) -> Colony:
    """One colony of the union of the facets of two or more colonies. Its class is `class_id` /
    `class_name` when given (both or neither), else that of the colony with the largest surface area;
    score: the highest; provenance: the union of theirs."""
    if len(colonies) < 2:
        raise InputError(SOURCE, "colonies", f"a merge needs two or more colonies, got {len(colonies)}")
    ids = [int(c.id) for c in colonies]
    if len(set(ids)) != len(ids) and all(i >= 0 for i in ids):
        raise InputError(SOURCE, "colonies", f"colony {next(i for i in ids if ids.count(i) > 1)} is given twice")
    faces = [_colony_faces(c, f"colonies[{k}]") for k, c in enumerate(colonies)]
    if (class_id is None) != (class_name is None):
        raise InputError(SOURCE, "class_name", "give both class_id and class_name, or neither")
    if class_id is None:
        area = [float(mesh.face_areas[f].sum()) for f in faces]
        big = colonies[int(np.argmax(area))]
        class_id, class_name = big.class_id, big.class_name
    imgs, dets = _provenance(colonies)
    return colony_from_faces(mesh, np.concatenate(faces), int(class_id), str(class_name), up,
                             score=max(float(c.score) for c in colonies), image_ids=imgs, detection_indices=dets)


def split_by_faces(mesh: Mesh, colony: Colony, parts: list[np.ndarray], up: np.ndarray) -> list[Colony]:
    """Two or more colonies, one per part: parts are disjoint, non-empty facet sets inside the colony.
    Facets of the colony in no part belong to no result (a split can trim). Each part keeps the colony's
    class, score and provenance."""
    own = _colony_faces(colony)
    if len(parts) < 2:
        raise InputError(SOURCE, "parts", f"a split needs two or more parts, got {len(parts)}")
    sets = [_face_ids(mesh, p, f"parts[{k}]") for k, p in enumerate(parts)]
    for k, s in enumerate(sets):
        out = s[~np.isin(s, own)]
        if out.size:
            raise InputError(SOURCE, f"parts[{k}]", f"facet {int(out[0])} is not part of colony {colony.id}")
    allf = np.concatenate(sets)
    u, cnt = np.unique(allf, return_counts=True)
    if (cnt > 1).any():
        f = int(u[cnt > 1][0])
        which = [k for k, s in enumerate(sets) if f in s]
        raise InputError(SOURCE, "parts", f"parts {which[0]} and {which[1]} overlap (facet {f} is in both)")
    return [colony_from_faces(mesh, s, colony.class_id, colony.class_name, up, score=float(colony.score),
                              image_ids=colony.image_ids, detection_indices=colony.detection_indices)
            for s in sets]


def _cut_curve(line: np.ndarray, centre: np.ndarray, radius: float, arc_points: int = 64) -> np.ndarray:
    """(M, 2) closed curve: the polyline extended along its end segments to a circle of `radius` around
    `centre`, closed by an arc of that circle. Crossing the polyline (within the circle) flips the
    even-odd parity of this curve, so parity is "the side of the line"."""
    def to_circle(p: np.ndarray, d: np.ndarray) -> np.ndarray:
        d = d / np.linalg.norm(d)
        q = p - centre
        b = float(q @ d)
        t = -b + np.sqrt(max(b * b - float(q @ q) + radius * radius, 0.0))
        return p + t * d

    start = to_circle(line[0], line[0] - line[1])
    end = to_circle(line[-1], line[-1] - line[-2])
    a0 = np.arctan2(*(end - centre)[::-1])
    a1 = np.arctan2(*(start - centre)[::-1])
    if a1 <= a0:
        a1 += 2 * np.pi
    ang = np.linspace(a0, a1, arc_points)[1:-1]
    arc = centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return np.concatenate([[start], line, [end], arc])


def _even_odd(points: np.ndarray, curve: np.ndarray) -> np.ndarray:
    """(N,) bool: points (N, 2) inside the closed curve (M, 2) by the even-odd rule."""
    a, b = curve, np.roll(curve, -1, axis=0)
    px, py = points[:, 0:1], points[:, 1:2]
    straddle = (a[None, :, 1] > py) != (b[None, :, 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (b[None, :, 1] - a[None, :, 1])
    return ((straddle & (px < x)).sum(axis=1) % 2) == 1


def _check_line(line) -> np.ndarray:
    try:
        pts = np.asarray(line, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(SOURCE, "cut", "must be a list of [x, y] points") from None
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InputError(SOURCE, "cut", f"must be a list of [x, y] points, got shape {list(pts.shape)}")
    if not np.all(np.isfinite(pts)):
        raise InputError(SOURCE, "cut", "points must be finite numbers")
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0]
    pts = pts[keep]
    if len(pts) < 2:
        raise InputError(SOURCE, "cut", "needs two or more distinct points")
    return pts


def split_by_line(mesh: Mesh, colony: Colony, line: np.ndarray, up: np.ndarray) -> list[Colony]:
    """Two colonies: the colony's facets on each side of a cut line (K, 2) float64 in ground coordinates
    (`core.lifting.outline.ground_coordinates`, the stored outlines' frame, mesh units). A facet is sided
    by its centroid; the line is extended along its first and last segments past the colony, and crossing
    it flips the side (a zig-zag crossing the colony twice puts the outer pieces on one side). The facets
    of one side are one colony even when they are several pieces. A side with no facet: InputError."""
    own = _colony_faces(colony)
    pts = _check_line(line)
    g = ground_coordinates(mesh.face_centroids[own], up)
    allp = np.concatenate([g, pts])
    centre = 0.5 * (allp.min(axis=0) + allp.max(axis=0))
    radius = 4.0 * float(np.linalg.norm(allp.max(axis=0) - allp.min(axis=0))) + 1e-9
    side = _even_odd(g, _cut_curve(pts, centre, radius))
    if side.all() or not side.any():
        raise InputError(SOURCE, "cut", f"the line leaves every facet of colony {colony.id} on one side: "
                                        "draw it across the colony")
    # first result: the side of the first facet (a stable order for the same line)
    first = side[0]
    return split_by_faces(mesh, colony, [own[side == first], own[side != first]], up)


def reshape(mesh: Mesh, colony: Colony, up: np.ndarray, *, add_faces=(), remove_faces=()) -> Colony:
    """The colony with facets added and removed, measured again; keeps id, class, score and provenance.
    A removed facet must be in the colony, an added one must not be removed too; the result must keep at
    least one facet and differ from the colony."""
    own = _colony_faces(colony)
    add = _face_ids(mesh, add_faces, "add_faces", allow_empty=True)
    rem = _face_ids(mesh, remove_faces, "remove_faces", allow_empty=True)
    both = np.intersect1d(add, rem)
    if both.size:
        raise InputError(SOURCE, "add_faces", f"facet {int(both[0])} is both added and removed")
    missing = rem[~np.isin(rem, own)]
    if missing.size:
        raise InputError(SOURCE, "remove_faces", f"facet {int(missing[0])} is not part of colony {colony.id}")
    faces = np.union1d(np.setdiff1d(own, rem), add)
    if faces.size == 0:
        raise InputError(SOURCE, "remove_faces", f"removes every facet of colony {colony.id} (reject it instead)")
    if np.array_equal(faces, own):
        raise InputError(SOURCE, "add_faces", f"changes nothing: colony {colony.id} already has these facets")
    return colony_from_faces(mesh, faces, colony.class_id, colony.class_name, up, colony_id=colony.id,
                             score=float(colony.score), image_ids=colony.image_ids,
                             detection_indices=colony.detection_indices)


def _check_box(camera: Camera, box_xyxy) -> np.ndarray:
    try:
        b = np.asarray(box_xyxy, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(SOURCE, "box", "must be 4 numbers [x0, y0, x1, y1]") from None
    if b.size != 4 or not np.all(np.isfinite(b)):
        raise InputError(SOURCE, "box", "must be 4 finite numbers [x0, y0, x1, y1] (px)")
    if b[2] <= b[0] or b[3] <= b[1]:
        raise InputError(SOURCE, "box", f"has no area: {b.tolist()} (x1 > x0 and y1 > y0 needed)")
    if b[0] < 0 or b[1] < 0 or b[2] > camera.width or b[3] > camera.height:
        raise InputError(SOURCE, "box", f"{b.tolist()} is outside the {camera.width}x{camera.height} px image")
    return b


def lift_box(mesh: Mesh, caster: RayCaster, camera: Camera, box_xyxy: np.ndarray, class_id: int, class_name: str,
             up: np.ndarray, *, image_id: int | None = None, params: ConsensusParams | None = None,
             score: float = 1.0) -> Colony:
    """A missed colony from one box (4,) xyxy px drawn on one image: the facets `consensus` gives a colony
    supported by that one detection (`consensus_colonies` on it alone, its image the only view in scope,
    so its own view consensus keeps it), measured like `colony_from_faces`. image_id: the image's id, kept
    as provenance. A box that claims fewer than `params.min_faces` facets: InputError."""
    b = _check_box(camera, box_xyxy)
    iid = -1 if image_id is None else int(image_id)
    det = Detections2D([iid], [int(class_id)], b[None, :], [float(score)])
    found = consensus_colonies(mesh, caster, {iid: camera}, det, params or ConsensusParams(), scope_image_ids=[iid])
    if not found:
        raise InputError(SOURCE, "box", f"the box claims no facet of class {class_name} on the mesh (nothing of "
                                        "that class under it, or it misses the mesh)")
    best = max(found, key=lambda c: len(c.face_ids))
    return colony_from_faces(mesh, best.face_ids, int(class_id), str(class_name), up, score=float(score),
                             image_ids=[] if image_id is None else [iid])
