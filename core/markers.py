"""Markers (ground control / coded targets) and scale bars: triangulation and the scale they give.

A marker's 3D position is triangulated from its image projections through `Camera.pixel_rays` (so
fisheye lenses and rolling shutters are honoured): the point closest to all rays, then Gauss-Newton on
the reprojection error. A scale bar with a reference distance D between two endpoints (markers or
cameras) at world distance d gives metres_per_unit = D / d.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.cameras import Camera

# Gauss-Newton on the reprojection error stops when the point moves less than this fraction of its range.
_GN_TOL = 1e-13
_GN_MAX_ITER = 20
# Two scale bars whose metres-per-unit differ by more than this fraction are reported.
SCALE_BAR_DISAGREEMENT = 0.01


@dataclass
class MarkerProjection:
    """Where a marker was seen: camera label, pixel (u, v) in the project's pixel convention, pinned
    (placed or confirmed by the user; unpinned ones are the software's guesses)."""

    camera: str
    u: float
    v: float
    pinned: bool = True


@dataclass
class Marker:
    """A marker: `reference` (3,) in the chunk's CRS when surveyed (with `reference_enabled`), its image
    projections, and `position` (3,) world coordinates once triangulated (None when it cannot be)."""

    id: int
    label: str
    reference: np.ndarray | None = None
    reference_enabled: bool = False
    projections: list[MarkerProjection] = field(default_factory=list)
    position: np.ndarray | None = None
    rms_px: float | None = None  # reprojection RMS of the projections used
    used: int = 0  # projections used for `position`


@dataclass
class ScaleBar:
    """A scale bar between two endpoints, each ("marker", marker id) or ("camera", label), with a reference
    distance in metres (None when it has none), its accuracy in metres, and the enabled flag."""

    id: int
    label: str
    endpoints: tuple[tuple[str, int | str], tuple[str, int | str]] | None
    distance: float | None = None
    accuracy: float | None = None
    enabled: bool = True
    length: float | None = None  # world-frame distance between the endpoints, when both are known
    problem: str = ""  # why the bar cannot be used, when it cannot


def closest_point_to_rays(origins: np.ndarray, directions: np.ndarray) -> np.ndarray | None:
    """origins (K, 3), unit directions (K, 3) -> (3,) the point with least squared distance to the lines,
    or None when the rays are (nearly) parallel or fewer than two."""
    if len(origins) < 2:
        return None
    eye = np.eye(3)
    proj = eye[None] - directions[:, :, None] * directions[:, None, :]  # (K, 3, 3)
    a = proj.sum(axis=0)
    b = np.einsum("kij,kj->i", proj, origins)
    if np.linalg.cond(a) > 1e10:
        return None
    return np.linalg.solve(a, b)


def triangulate(cameras: list[Camera], pixels: np.ndarray) -> tuple[np.ndarray | None, float | None]:
    """A point seen at pixels (K, 2), one per camera -> ((3,) world point, reprojection RMS in px).

    (None, None) with fewer than two usable views or parallel rays. The point minimises the squared
    reprojection error (Gauss-Newton from the rays' closest point, numeric Jacobian).
    """
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    rays = [cam.pixel_rays(px[None]) for cam, px in zip(cameras, pixels)]
    origins = np.array([o[0] for o, _ in rays])
    dirs = np.array([d[0] for _, d in rays])
    ok = np.all(np.isfinite(dirs), axis=1)
    cams = [c for c, k in zip(cameras, ok) if k]
    x = closest_point_to_rays(origins[ok], dirs[ok])
    if x is None:
        return None, None
    px = pixels[ok]

    def residual(p: np.ndarray) -> np.ndarray:
        return np.concatenate([cam.project(p[None])[0] - q for cam, q in zip(cams, px)])

    r = residual(x)
    if not np.all(np.isfinite(r)):
        return None, None
    for _ in range(_GN_MAX_ITER):
        h = 1e-7 * max(1.0, float(np.linalg.norm(x - origins[ok].mean(axis=0))))
        jac = np.column_stack([(residual(x + h * e) - residual(x - h * e)) / (2 * h) for e in np.eye(3)])
        if not np.all(np.isfinite(jac)):
            break
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        r_new = residual(x + step)
        if not np.all(np.isfinite(r_new)) or r_new @ r_new > r @ r:
            break
        x, r = x + step, r_new
        if np.linalg.norm(step) < _GN_TOL * max(1.0, float(np.linalg.norm(x))):
            break
    return x, float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2 @ np.ones(2))))


def triangulate_markers(markers: dict[int, Marker], cameras: dict[str, Camera]) -> None:
    """Set `position`, `rms_px` and `used` of each marker from its pinned projections in aligned cameras
    (all its projections when none is pinned). Markers seen in fewer than two cameras keep None."""
    for m in markers.values():
        proj = [p for p in m.projections if p.camera in cameras]
        pinned = [p for p in proj if p.pinned]
        use = pinned if len(pinned) >= 2 else proj
        if len(use) < 2:
            continue
        pos, rms = triangulate([cameras[p.camera] for p in use], np.array([[p.u, p.v] for p in use]))
        m.position, m.rms_px, m.used = pos, rms, (len(use) if pos is not None else 0)


def scale_from_bars(bars: list[ScaleBar], markers: dict[int, Marker], camera_centres: dict[str, np.ndarray]
                    ) -> tuple[float | None, str, list[str]]:
    """Set each bar's `length` (world units) and `problem`; -> (metres_per_unit or None, source, warnings).

    The estimate is the median of D / length over the enabled bars with a reference distance (with two
    bars, their mean); a warning names any pair that disagrees by more than 1 %.
    """
    estimates: list[tuple[float, ScaleBar]] = []
    for bar in bars:
        if bar.endpoints is None:
            bar.problem = bar.problem or "endpoints not understood"
            continue
        ends = []
        for kind, ident in bar.endpoints:
            if kind == "marker":
                m = markers.get(ident)
                p = m.position if m is not None else None
                if p is None:
                    bar.problem = f"marker {ident} " + ("missing" if m is None else "not triangulated")
            else:
                p = camera_centres.get(ident)
                if p is None:
                    bar.problem = f"camera {ident} not aligned"
            ends.append(p)
        if bar.problem:
            continue
        bar.length = float(np.linalg.norm(ends[0] - ends[1]))
        if bar.length <= 0:
            bar.problem = "endpoints coincide"
            continue
        if bar.distance is None:
            bar.problem = "no reference distance"
        elif not bar.enabled:
            bar.problem = "disabled"
        else:
            estimates.append((bar.distance / bar.length, bar))
    warnings = []
    for i, (a, bar_a) in enumerate(estimates):
        for b, bar_b in estimates[i + 1:]:
            if abs(a - b) > SCALE_BAR_DISAGREEMENT * min(a, b):
                warnings.append(f"scale bars {bar_a.label!r} and {bar_b.label!r} disagree by "
                                f"{100 * abs(a - b) / min(a, b):.2f} % ({a:.6g} vs {b:.6g} m per unit)")
    if not estimates:
        return None, "", warnings
    value = float(np.median([e for e, _ in estimates]))
    names = ", ".join(f"{bar.label!r}" for _, bar in estimates)
    return value, f"{len(estimates)} scale bar(s) ({names}), median", warnings


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Least-squares dst ~ s R src + t (Umeyama 1991). src, dst (K, 3), K >= 3 not collinear ->
    (s, R (3, 3), t (3,), RMS residual in dst units)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    u, sv, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    r = u @ np.diag(d) @ vt
    s = float((sv * d).sum() / (a * a).sum() * len(src))
    t = mu_d - s * r @ mu_s
    res = dst - (s * src @ r.T + t)
    return s, r, t, float(np.sqrt((res * res).sum(axis=1).mean()))


def collinear(points: np.ndarray) -> bool:
    """Whether points (K, 3) lie on one line (or one point): no similarity is defined by them."""
    pts = np.asarray(points, dtype=np.float64)
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    return bool(sv[1] <= 1e-9 * max(sv[0], 1e-300))


def robust_similarity(src: np.ndarray, dst: np.ndarray, floor: float, factor: float = 3.0
                      ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """dst ~ s R src + t over pairs (K, 3), K >= 3, dropping outliers: while four or more are kept, the pair
    worst predicted by the fit of the others is dropped when that error is over `factor` x the others'
    robust spread (1.4826 x median residual) and over `floor` (dst units).
    -> (s, R (3, 3), t (3,), kept (K,) bool, residuals (K,) of every pair under the final fit)."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    keep = np.ones(len(src), dtype=bool)
    while keep.sum() > 3:
        # Leave-one-out: each kept pair predicted by the fit of the others; a least-squares fit of all
        # would spread one bad pair over every residual.
        worst, worst_err, spread = -1, 0.0, 0.0
        for i in np.flatnonzero(keep):
            others = keep.copy()
            others[i] = False
            s, r, t, _ = similarity(src[others], dst[others])
            err = np.linalg.norm(dst - (s * src @ r.T + t), axis=1)
            if err[i] > worst_err:
                worst, worst_err, spread = i, float(err[i]), 1.4826 * float(np.median(err[others]))
        if worst_err <= max(factor * spread, floor):
            break
        keep[worst] = False
    s, r, t, _ = similarity(src[keep], dst[keep])
    return s, r, t, keep, np.linalg.norm(dst - (s * src @ r.T + t), axis=1)
