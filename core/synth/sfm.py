"""What a real SfM reconstruction gets wrong, applied to the mesh and cameras a synthetic survey writes
(the images are rendered from the true reef and true poses). Magnitudes and sources: docs/synth.md.

- `view_counts`: how many survey images see each facet (a face-id render per camera).
- `holes_and_overhangs`: facets the cameras saw too little of become holes, except hidden substrate
  under a colony, which is pulled up towards the colony above it (the surface MVS bridges under an
  overhang), as dense matching does under plates and ledges.
- `plot_scale`: a per-plot similarity (scale about the plot centre), the global scale error of a model
  scaled by its scale bars.
"""
from __future__ import annotations

import numpy as np

from core.mesh import Mesh
from core.cameras import RollingShutter
from core.raycast import RayCaster


def view_counts(mesh: Mesh, cameras, step: int = 2, caster: RayCaster | None = None) -> np.ndarray:
    """(F,) int64 number of cameras whose face-id render (every `step`-th pixel) shows each facet."""
    caster = caster or RayCaster(mesh)
    counter = ViewCounter(mesh.n_faces)
    for cam in cameras:
        counter.add(caster.render_face_ids(cam, step))
    return counter.counts


class ViewCounter:
    """Per facet, the number of renders that show it: `add(face_ids)` per render, then `counts` (F,) int64."""

    def __init__(self, n_faces: int) -> None:
        self.counts = np.zeros(n_faces, dtype=np.int64)
        self._mark = np.zeros(n_faces, dtype=bool)  # kept all False between renders

    def add(self, face_ids: np.ndarray) -> None:
        """face_ids: any shape, -1 where nothing is hit."""
        ids = face_ids.ravel()
        ids = ids[ids >= 0]
        # a mark per facet rather than np.unique (a sort of every sample) or a bincount over all F
        self._mark[ids] = True
        shown = np.flatnonzero(self._mark)
        self.counts[shown] += 1
        self._mark[shown] = False


def holes_and_overhangs(mesh: Mesh, colony: np.ndarray, counts: np.ndarray, min_views: int = 2,
                        fill: float = 0.6, reach: float = 1.5, caster: RayCaster | None = None
                        ) -> tuple[Mesh, np.ndarray, dict]:
    """The reconstruction of a reef seen `counts` (F,) times per facet.

    A vertex is seen when a facet using it is seen by >= min_views cameras. An unseen substrate vertex
    (colony (F,) < 0 on all its facets) with a colony facet straight above it within `reach` metres is
    raised by `fill` of that gap (an overhang filled in). Facets with a vertex neither seen nor raised
    are removed (holes). Returns (mesh with unused vertices dropped, (K,) kept facet indices, stats).
    `caster`: a RayCaster of `mesh` to reuse."""
    faces = mesh.faces
    v = mesh.vertices.copy()
    nv = len(v)
    seen_face = counts >= min_views
    v_seen = np.zeros(nv, bool)
    v_seen[faces[seen_face].ravel()] = True
    v_col = np.zeros(nv, bool)
    v_col[faces[colony >= 0].ravel()] = True
    cand = np.flatnonzero(~v_seen & ~v_col)
    raised = np.zeros(nv, bool)
    if len(cand):
        hits = (caster or RayCaster(mesh)).cast(v[cand] + np.array([0.0, 0.0, 1e-4]), np.tile([0.0, 0.0, 1.0], (len(cand), 1)))
        fid = hits.face_ids
        t = hits.distances
        ok = (fid >= 0) & np.isfinite(t) & (t < reach)
        ok[ok] &= colony[fid[ok]] >= 0
        v[cand[ok], 2] += fill * t[ok]
        raised[cand[ok]] = True
    good = v_seen | raised
    kept = np.flatnonzero(good[faces].all(axis=1))
    used = np.unique(faces[kept].ravel())
    remap = np.full(nv, -1, np.int64)
    remap[used] = np.arange(len(used))
    out = Mesh(v[used], remap[faces[kept]])
    stats = {"holes_faces": int(mesh.n_faces - len(kept)), "hole_fraction": float(1 - len(kept) / max(mesh.n_faces, 1)),
             "raised_vertices": int(raised.sum()), "unseen_faces": int((~seen_face).sum())}
    return out, kept, stats


def reconstruct(mesh: Mesh, colony: np.ndarray, cameras, n_plots: int, rng: np.random.Generator,
                hole_min_views: int, overhang_fill: float, scale_error: float, view_step: int = 2,
                counts: np.ndarray | None = None, caster: RayCaster | None = None
                ) -> tuple[Mesh, np.ndarray, dict, np.ndarray]:
    """The SfM reconstruction of the world `mesh` (F faces) as `cameras` saw it: holes and filled-in overhangs
    (`holes_and_overhangs`; none when hole_min_views is 0) and each plot's scale error (std `scale_error`,
    clipped at 2 std, drawn from `rng`). Returns (the reconstructed mesh, not yet scaled; kept (K,) int64 world
    face ids; stats incl. "plot_scales"; scales (n_plots,) float64, to apply with `plot_scale`).
    counts (F,): the `view_counts` of these cameras when the caller has them (its renders); caster: a
    RayCaster of `mesh` to reuse."""
    rec_mesh, kept, stats = mesh, np.arange(mesh.n_faces), {}
    if hole_min_views > 0:
        caster = caster or RayCaster(mesh)
        if counts is None:
            counts = view_counts(mesh, cameras, view_step, caster)
        rec_mesh, kept, stats = holes_and_overhangs(mesh, colony, counts, hole_min_views, overhang_fill,
                                                    caster=caster)
    scales = np.ones(n_plots)
    if scale_error > 0:
        e = rng.normal(0.0, scale_error, n_plots)
        scales = 1.0 + np.clip(e, -2 * scale_error, 2 * scale_error)
    stats["plot_scales"] = [float(v) for v in scales]
    return rec_mesh, kept, stats, scales


def plot_of_points(x: np.ndarray, plot_bounds: list) -> np.ndarray:
    """(N,) index of the plot whose centre is nearest along x (plots lie side by side along x)."""
    cx = np.array([0.5 * (b[0] + b[2]) for b in plot_bounds])
    return np.abs(np.asarray(x, float)[:, None] - cx[None, :]).argmin(axis=1)


def plot_scale(points: np.ndarray, plot_bounds: list, scales: np.ndarray) -> np.ndarray:
    """(N, 3) points scaled about their plot's centre (xy centre of the plot, z = 0) by that plot's scale."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    k = plot_of_points(p[:, 0], plot_bounds)
    c = np.array([[0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]), 0.0] for b in plot_bounds])
    return c[k] + np.asarray(scales, float)[k, None] * (p - c[k])


def scale_motion(camera, plot_bounds: list, scales: np.ndarray):
    """The camera with its rolling-shutter travel scaled by its plot's scale error (the reconstruction's
    units), itself when it has no rolling shutter."""
    rs = camera.rolling_shutter
    if rs is None:
        return camera
    from dataclasses import replace

    k = plot_of_points(camera.pose[:3, 3][None, 0], plot_bounds)[0]
    return replace(camera, rolling_shutter=RollingShutter(rs.rotation, float(scales[k]) * rs.translation))
