"""Coded targets (markers) and scale bars of a synthetic survey (`reeflift synth --markers N`).

- `place_targets`: N targets lying on bare substrate along the plots' edges (a band from 0.1 m inside to
  0.2 m outside each plot, spread around its perimeter so that they are not collinear), drawn from the
  survey's base seed, so every evolved generation of the site has them in the same world place.
- `observe`: each target's projection in each camera that sees it: seen (decided by the true camera, the
  pose the image was rendered with, its rolling-shutter motion included) when inside the image by a margin
  and not hidden by the reef (a ray from the camera, at the pixel's row, reaches the target); the position
  written is the target's in the reconstruction projected through the written camera (what a bundle
  adjustment makes the cameras and the pinned projections agree on), plus Gaussian pixel noise.
- `camera_set`: the cameras.xml cameras with those markers (references: the targets' true positions in
  metres in the site frame, as a surveyor measures them) and scale bars between consecutive pairs of
  targets with their true lengths, for `write_metashape_xml`.

truth/markers.json records each target's world position and its position in the survey's frame (where
triangulation through cameras.xml should put it).
"""
from __future__ import annotations

import numpy as np

from core.cameras import Camera, CameraSet, FileReference
from core.markers import Marker, MarkerProjection, ScaleBar
from core.mesh import Mesh
from core.raycast import RayCaster

BAND = (-0.35, 0.05)      # target distance outside the plot edge (m): the edge strip every survey line covers
EDGE_MARGIN_PX = 8.0      # a target this close to the image border is not detected (half a printed target)
OCCLUSION_TOL = 0.01      # m: a ray reaching within this of the target sees it (the target lies on the surface)
BAR_ACCURACY_M = 0.001    # accuracy written with each scale bar's reference distance
MAX_TRIES = 200


def place_targets(rng: np.random.Generator, mesh: Mesh, colony: np.ndarray, plot_bounds: list, n: int
                  ) -> np.ndarray:
    """(n, 3) world positions on the substrate of `mesh` (F faces, colony (F,) < 0 on substrate): target k
    on plot k mod n_plots, at the k-th of that plot's equal stretches of perimeter, at a random place in it,
    BAND metres from the edge; a spot whose surface is a colony is drawn again."""
    caster = RayCaster(mesh)
    top = float(mesh.bounds[1][2]) + 1.0
    out = np.zeros((n, 3))
    n_plots = len(plot_bounds)
    for k in range(n):
        x0, y0, x1, y1 = plot_bounds[k % n_plots]
        per_plot = (n - k % n_plots + n_plots - 1) // n_plots
        slot = k // n_plots
        w, h = x1 - x0, y1 - y0
        for _ in range(MAX_TRIES):
            s = (slot + rng.uniform()) / per_plot * 2 * (w + h)  # arc length along the perimeter
            off = rng.uniform(*BAND)
            if s < w:
                x, y = x0 + s, y0 - off
            elif s < w + h:
                x, y = x1 + off, y0 + (s - w)
            elif s < 2 * w + h:
                x, y = x1 - (s - w - h), y1 + off
            else:
                x, y = x0 - off, y1 - (s - 2 * w - h)
            hit = caster.cast(np.array([[x, y, top]]), np.array([[0.0, 0.0, -1.0]]))
            fid, dist = int(hit.face_ids[0]), float(hit.distances[0])
            if fid >= 0 and colony[fid] < 0:
                out[k] = (x, y, top - dist)
                break
        else:
            raise ValueError(f"no bare substrate found for target {k + 1} in {MAX_TRIES} draws")
    return out


def observe(rng: np.random.Generator, cameras: list[Camera], mesh: Mesh, points: np.ndarray, noise_px: float,
            written: tuple[list[Camera], np.ndarray] | None = None) -> list[list[tuple[int, float, float]]]:
    """Per target, [(camera index, u, v)] in the cameras (true poses, world frame of `points` (N, 3) and of
    `mesh`, what the images show) that see it; u, v with N(0, noise_px) noise on each axis.

    `written` = (cameras as written, same order; the points (N, 3) in their frame): u, v are then the
    points' projections through those cameras (a bundle-adjusted project: cameras and pinned projections
    agree, the error lies in the reconstruction's shape and scale), and a target whose written projection
    leaves the image is not seen. Which cameras see a target is still decided by the true camera."""
    caster = RayCaster(mesh)
    seen: list[list[tuple[int, float, float]]] = [[] for _ in points]
    for i, cam in enumerate(cameras):
        uv = cam.project(points)
        m = EDGE_MARGIN_PX
        ok = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= m) & (uv[:, 0] <= cam.width - m) \
            & (uv[:, 1] >= m) & (uv[:, 1] <= cam.height - m)
        idx = np.flatnonzero(ok)
        noise = rng.normal(0.0, noise_px, (len(points), 2))  # drawn for every target: each camera's draws fixed
        if len(idx) == 0:
            continue
        origins, dirs = cam.pixel_rays(uv[idx])
        hits = caster.cast(origins, dirs)
        reach = np.linalg.norm(points[idx] - origins, axis=1)
        visible = np.isfinite(hits.distances) & (hits.distances >= reach - OCCLUSION_TOL)
        if written is not None:
            wcam = written[0][i]
            uv = wcam.project(written[1])
            visible &= np.all(np.isfinite(uv[idx]), axis=1) & (uv[idx, 0] >= 0) & (uv[idx, 0] <= wcam.width) \
                & (uv[idx, 1] >= 0) & (uv[idx, 1] <= wcam.height)
        for k in idx[visible]:
            seen[k].append((i, float(uv[k, 0] + noise[k, 0]), float(uv[k, 1] + noise[k, 1])))
    return seen


def camera_set(xml_cams: list[Camera], world: np.ndarray, seen: list[list[tuple[int, float, float]]]
               ) -> CameraSet:
    """The cameras of cameras.xml with markers "target 1".."target N" (reference: `world` (N, 3), metres,
    enabled; pinned projections `seen`) and scale bars between targets 1-2, 3-4, ... (true lengths)."""
    markers = {k: Marker(k, f"target {k + 1}", np.asarray(pos, dtype=np.float64), True,
                         [MarkerProjection(xml_cams[i].label, u, v, True) for i, u, v in obs])
               for k, (pos, obs) in enumerate(zip(world, seen))}
    bars = [ScaleBar(j, f"target {a + 1}_target {a + 2}", (("marker", a), ("marker", a + 1)),
                     float(np.linalg.norm(world[a] - world[a + 1])), BAR_ACCURACY_M)
            for j, a in enumerate(range(0, len(world) - 1, 2))]
    return CameraSet(xml_cams, reference=FileReference(markers=markers, scale_bars=bars))


def with_targets(rng: np.random.Generator, xml_cams: list[Camera], true_cams: list[Camera], render_mesh: Mesh,
                 world: np.ndarray, survey: np.ndarray, noise_px: float) -> tuple[CameraSet, dict]:
    """The targets at `world` (N, 3) seen by `true_cams` (world frame, with `render_mesh`), written with
    `xml_cams` (same labels and order, survey frame) -> (CameraSet for cameras.xml, truth/markers.json dict
    with `survey` (N, 3): the targets in the survey's frame, the reconstruction's, projected through
    `xml_cams` for the pinned projections)."""
    seen = observe(rng, true_cams, render_mesh, world, noise_px, (xml_cams, survey))
    return camera_set(xml_cams, world, seen), truth_record(world, survey, seen, noise_px, true_cams)


def truth_record(world: np.ndarray, survey: np.ndarray, seen: list, noise_px: float, cameras: list[Camera]) -> dict:
    """truth/markers.json: per target its label, world and survey-frame positions and the cameras seeing it."""
    return {"noise_px": noise_px, "frame": "world: the site (metres); survey: this survey's mesh and cameras",
            "markers": [{"id": k, "label": f"target {k + 1}", "world": [float(v) for v in world[k]],
                         "survey": [float(v) for v in survey[k]], "cameras": [cameras[i].label for i, _, _ in obs]}
                        for k, obs in enumerate(seen)],
            "scale_bars": [{"markers": [a, a + 1], "distance_m": float(np.linalg.norm(world[a] - world[a + 1]))}
                           for a in range(0, len(world) - 1, 2)]}
