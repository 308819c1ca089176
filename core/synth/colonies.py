"""Coral colony geometry for the seven thesis classes, and their placement on the substrate.

Each colony is its own closed-ish triangle mesh in a local frame (base centre at the origin, z up),
built from random parameters drawn first (`draw_params`) and geometry built from them (`build`), so the
same colony can be built thin (what the camera sees) and coarse (what an SfM mesh makes of it).

Classes (ids of `Vocabulary.default()`): 1 A. palmata (branching plates on a trunk), 2 Orbicella (lobed
mounds/boulders), 3 Siderastrea (small smooth domes), 4 P. astreoides (small lumpy mounds), 5 G. ventalina
(thin vertical fans), 6 Sea Rods (bunches of thin upright rods), 7 Antillogorgia (feathery plumes).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from core.synth.terrain import Terrain
from core.synth.terrain import grid_faces

PALMATA, ORBICELLA, SIDERASTREA, ASTREOIDES, VENTALINA, SEA_RODS, ANTILLOGORGIA = range(1, 8)


@dataclass
class ColonyGeom:
    """vertices (V, 3) float64 local; faces (F, 3) int64; ground (V,) bool: vertices snapped to the terrain."""

    vertices: np.ndarray
    faces: np.ndarray
    ground: np.ndarray


@dataclass
class Colony:
    """A placed colony: id, class id, world centre (x, y), heading (rad), parameters, footprint radius (m)."""

    id: int
    class_id: int
    x: float
    y: float
    heading: float
    params: dict
    radius: float
    touching: int = -1  # id of the same-class colony it was placed against, -1 if none


# -- mesh primitives ---------------------------------------------------------------------------------------
def _ring_faces(n_rings: int, n_u: int, offset: int = 0) -> np.ndarray:
    """Quads between consecutive rings of n_u vertices (wrapping), as (2*(n_rings-1)*n_u, 3) triangles."""
    i = np.arange(n_rings - 1)[:, None]
    j = np.arange(n_u)[None, :]
    a = offset + i * n_u + j
    b = offset + i * n_u + (j + 1) % n_u
    c, d = a + n_u, b + n_u
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])


def _pole_fan(pole: int, ring_start: int, n_u: int, reverse: bool) -> np.ndarray:
    j = np.arange(n_u)
    a, b = ring_start + j, ring_start + (j + 1) % n_u
    p = np.full(n_u, pole)
    return np.stack([p, b, a] if reverse else [p, a, b], axis=1)


def rings_mesh(rings: np.ndarray, top: np.ndarray | None = None, bottom: np.ndarray | None = None,
               ground_rings: int = 0) -> ColonyGeom:
    """Surface through rings (R, n_u, 3), optionally closed by a pole before the first ring (`top`) and after
    the last (`bottom`). The last `ground_rings` rings are flagged ground."""
    n_r, n_u = rings.shape[:2]
    verts = [rings.reshape(-1, 3)]
    faces = [_ring_faces(n_r, n_u)]
    ground = np.zeros(n_r * n_u, dtype=bool)
    if ground_rings:
        ground[(n_r - ground_rings) * n_u:] = True
    n = n_r * n_u
    extra = []
    if top is not None:
        verts.append(np.asarray(top, float).reshape(1, 3))
        faces.append(_pole_fan(n, 0, n_u, reverse=True))
        extra.append(False)
        n += 1
    if bottom is not None:
        verts.append(np.asarray(bottom, float).reshape(1, 3))
        faces.append(_pole_fan(n, (n_r - 1) * n_u, n_u, reverse=False))
        extra.append(ground_rings > 0)
        n += 1
    return ColonyGeom(np.concatenate(verts), np.concatenate(faces).astype(np.int64),
                      np.concatenate([ground, np.array(extra, dtype=bool)]))


def tube(axis: np.ndarray, radii: np.ndarray, n_seg: int, cap_top: bool = True, ground_base: bool = True,
         phase: float = 0.0, radial_mod=None) -> ColonyGeom:
    """Generalised cylinder along axis points (K, 3) with radii (K,); `radial_mod(k, phi) -> (K, n_seg)`."""
    axis = np.asarray(axis, float)
    t = np.gradient(axis, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    ref = np.where(np.abs(t[:, 2:3]) < 0.9, np.array([[0, 0, 1.0]]), np.array([[1.0, 0, 0]]))
    u = np.cross(t, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(t, u)
    phi = phase + np.arange(n_seg) * 2 * np.pi / n_seg
    r = radii[:, None] * (1.0 if radial_mod is None else radial_mod(np.arange(len(axis)), phi))
    rings = axis[:, None, :] + r[..., None] * (np.cos(phi)[None, :, None] * u[:, None, :]
                                                + np.sin(phi)[None, :, None] * v[:, None, :])
    # rings_mesh flags the *last* rings as ground: build base-last.
    geom = rings_mesh(rings[::-1], top=axis[-1] + 0.3 * radii[-1] * t[-1] if cap_top else None,
                      ground_rings=1 if ground_base else 0)
    return geom


def merge(parts: list[ColonyGeom]) -> ColonyGeom:
    verts, faces, ground, off = [], [], [], 0
    for p in parts:
        verts.append(p.vertices)
        faces.append(p.faces + off)
        ground.append(p.ground)
        off += len(p.vertices)
    return ColonyGeom(np.concatenate(verts), np.concatenate(faces), np.concatenate(ground))


def _bumps(dirs: np.ndarray, centres: np.ndarray, widths: np.ndarray, amps: np.ndarray) -> np.ndarray:
    """Sum of Gaussian bumps on the unit sphere: dirs (N, 3), centres (K, 3) -> (N,)."""
    if len(centres) == 0:
        return np.zeros(len(dirs))
    cos = dirs @ centres.T
    return (amps[None, :] * np.exp((cos - 1.0) / (widths[None, :] ** 2))).sum(axis=1)


def _unit(rng: np.random.Generator, k: int, zmin: float = 0.0) -> np.ndarray:
    v = rng.standard_normal((k, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = np.abs(v[:, 2]) * (1 - zmin) + zmin
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# -- class generators: parameters ------------------------------------------------------------------------
def draw_params(rng: np.random.Generator, class_id: int, scale: float = 1.0) -> dict:
    """Random shape parameters of one colony (fixed number of draws per class)."""
    s = scale
    if class_id in (ORBICELLA, SIDERASTREA, ASTREOIDES):
        if class_id == ORBICELLA:
            R = rng.uniform(0.25, 0.95) * s
            H = R * rng.uniform(0.45, 0.85)
            k, amp, wid = 14, rng.uniform(0.18, 0.32), (0.25, 0.45)
        elif class_id == SIDERASTREA:
            R = rng.uniform(0.08, 0.22) * s
            H = R * rng.uniform(0.5, 0.8)
            k, amp, wid = 4, rng.uniform(0.03, 0.07), (0.5, 0.8)
        else:
            R = rng.uniform(0.09, 0.3) * s
            H = R * rng.uniform(0.45, 0.75)
            k, amp, wid = 40, rng.uniform(0.08, 0.14), (0.15, 0.28)
        return dict(kind="mound", R=R, H=H, centres=_unit(rng, k, 0.1), widths=rng.uniform(*wid, k),
                    amps=amp * rng.uniform(0.4, 1.0, k), squash=rng.uniform(0.75, 1.0), radius=R)
    if class_id == PALMATA:
        span = rng.uniform(0.9, 2.6) * s
        n = 5
        az = np.sort(rng.uniform(0, 2 * np.pi, n))
        use = rng.uniform(0, 1, n) < 0.8
        use[:3] = True
        return dict(kind="palmata", span=span, trunk_r=rng.uniform(0.06, 0.12) * max(s, 0.5),
                    trunk_h=rng.uniform(0.15, 0.35) * max(s, 0.6), az=az, use=use,
                    length=span * rng.uniform(0.32, 0.5, n), width=rng.uniform(0.35, 0.6, n),
                    thick=rng.uniform(0.035, 0.06, n), pitch=np.radians(rng.uniform(8, 35, n)),
                    fingers=rng.integers(2, 5, n), finger_amp=rng.uniform(0.12, 0.3, n),
                    finger_phase=rng.uniform(0, 2 * np.pi, n), radius=span / 2)
    if class_id == VENTALINA:
        W = rng.uniform(0.3, 0.85) * s
        return dict(kind="fan", W=W, H=W * rng.uniform(0.8, 1.2), bend=rng.uniform(-0.4, 0.4),
                    wave_amp=rng.uniform(0.005, 0.02), wave_phase=rng.uniform(0, 2 * np.pi),
                    heading_jitter=rng.normal(0, 0.3), radius=W / 2)
    if class_id == SEA_RODS:
        n = 14
        height = rng.uniform(0.25, 0.7) * s
        base_r = rng.uniform(0.04, 0.12) * max(s, 0.6)
        ang = rng.uniform(0, 2 * np.pi, n)
        rad = base_r * np.sqrt(rng.uniform(0, 1, n))
        tilt = np.radians(rng.uniform(2, 25, n))
        return dict(kind="rods", n=int(rng.integers(5, n + 1)), height=height, ang=ang, rad=rad, tilt=tilt,
                    length=height * rng.uniform(0.6, 1.0, n), r0=rng.uniform(0.008, 0.014, n),
                    bend=rng.normal(0, 0.15, n), branch=rng.uniform(0, 1, n) < 0.35,
                    branch_at=rng.uniform(0.3, 0.6, n), branch_len=rng.uniform(0.35, 0.7, n),
                    branch_ang=np.radians(rng.uniform(20, 40, n)), branch_az=rng.uniform(0, 2 * np.pi, n),
                    radius=base_r + height * np.sin(np.radians(25)) * 0.8)
    if class_id == ANTILLOGORGIA:
        n = 7
        height = rng.uniform(0.3, 0.85) * s
        base_r = rng.uniform(0.03, 0.1) * max(s, 0.6)
        return dict(kind="plumes", n=int(rng.integers(3, n + 1)), height=height,
                    ang=rng.uniform(0, 2 * np.pi, n), rad=base_r * np.sqrt(rng.uniform(0, 1, n)),
                    tilt=np.radians(rng.uniform(3, 30, n)), length=height * rng.uniform(0.6, 1.0, n),
                    width=rng.uniform(0.035, 0.07, n) * max(s, 0.7), bend=rng.normal(0, 0.2, n),
                    fphase=rng.uniform(0, 2 * np.pi, (n, 2)),
                    radius=base_r + height * np.sin(np.radians(30)) * 0.8 + 0.05)
    raise ValueError(f"unknown class id {class_id}")


# -- class generators: geometry --------------------------------------------------------------------------
def _n(length: float, e: float, lo: int, hi: int) -> int:
    return int(np.clip(np.ceil(length / e), lo, hi))


def _mound(p: dict, e: float) -> ColonyGeom:
    R, H = p["R"], p["H"]
    n_u = _n(2 * np.pi * R, e, 12, 420)
    n_v = _n(0.5 * np.pi * max(R, H), e, 4, 200)
    theta = np.linspace(0, np.pi / 2, n_v + 1)[1:]
    phi = np.arange(n_u) * 2 * np.pi / n_u
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    dirs = np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), ct), axis=-1)  # (n_v, n_u, 3)
    f = 1.0 + _bumps(dirs.reshape(-1, 3), p["centres"], p["widths"], p["amps"]).reshape(n_v, n_u)
    rings = dirs * f[..., None] * np.array([R, R * p["squash"], H])
    rings[-1, :, 2] = 0.0
    ftop = 1.0 + _bumps(np.array([[0, 0, 1.0]]), p["centres"], p["widths"], p["amps"])[0]
    return rings_mesh(rings, top=np.array([0, 0, H * ftop]), ground_rings=1)


def _ellipsoid_plate(a: float, b: float, c: float, e: float, fingers: int, famp: float, fphase: float) -> ColonyGeom:
    """Flattened ellipsoid (semi-axes a along the branch, b lateral, c thickness) with finger lobes distally."""
    n_u = _n(np.pi * (a + b) * 1.1, e, 16, 400)
    n_v = _n(np.pi * max(a, b), e, 6, 200)
    theta = np.linspace(0, np.pi, n_v + 1)[1:-1]
    phi = np.arange(n_u) * 2 * np.pi / n_u
    g = 1.0 + famp * np.clip(np.cos(phi), 0, None) ** 1.5 * np.cos(fingers * 2 * phi + fphase)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    x = a * g * st * np.cos(phi)
    y = b * g * st * np.sin(phi)
    z = c * ct * (0.6 + 0.4 * st) + 0 * phi
    rings = np.stack(np.broadcast_arrays(x, y, z), axis=-1)
    return rings_mesh(rings, top=np.array([0, 0, c]), bottom=np.array([0, 0, -c]))


def _palmata(p: dict, e: float) -> ColonyGeom:
    parts = []
    th, tr = p["trunk_h"], p["trunk_r"]
    k = _n(th + 0.1, e, 3, 40)
    axis = np.stack([np.zeros(k), np.zeros(k), np.linspace(-0.03, th + 0.03, k)], 1)
    parts.append(tube(axis, np.linspace(tr * 1.3, tr, k), _n(2 * np.pi * tr, e, 8, 60)))
    for i in np.flatnonzero(p["use"]):
        L, W, T = p["length"][i], p["length"][i] * p["width"][i], p["thick"][i]
        plate = _ellipsoid_plate(L / 2, W / 2, T / 2, e, int(p["fingers"][i]), p["finger_amp"][i], p["finger_phase"][i])
        rot = Rotation.from_euler("yz", [-p["pitch"][i], p["az"][i]]).as_matrix()
        v = plate.vertices + np.array([L / 2 * 0.9, 0, 0])
        v = v @ rot.T + np.array([0, 0, th])
        parts.append(ColonyGeom(v, plate.faces, np.zeros(len(v), bool)))
    return merge(parts)


def _fan(p: dict, e: float, coarse: bool) -> ColonyGeom:
    W, H = p["W"], p["H"]
    ee = e * (1.6 if coarse else 1.0)
    nu = _n(W, ee, 6, 200) + 1
    nv = _n(H, ee, 6, 200) + 1
    t = np.linspace(0, 1, nv)[:, None]
    s = np.linspace(-1, 1, nu)[None, :]
    hw = 0.012 + (W / 2) * np.sqrt(np.clip(1 - ((t - 0.55) / 0.55) ** 2, 0, None)) * np.clip(t / 0.12, 0, 1)
    x = s * hw
    z = -0.03 + (H + 0.03) * t
    y = p["bend"] * x ** 2 + p["wave_amp"] * np.sin(2 * np.pi * x / 0.25 + p["wave_phase"]) * t
    sheet = np.stack(np.broadcast_arrays(x, y, z), axis=-1)

    faces = grid_faces(nv, nu)
    ground = np.zeros((nv, nu), bool)
    ground[0] = True
    if not coarse:
        return ColonyGeom(sheet.reshape(-1, 3), faces, ground.ravel())
    thick = 0.03 + 0.04 * np.clip(t, 0, 1)  # blobby slab: thicker upwards, as SfM fills the mesh
    front = sheet.copy(); front[..., 1] += thick
    back = sheet.copy(); back[..., 1] -= thick
    n = nv * nu
    return ColonyGeom(np.concatenate([front.reshape(-1, 3), back.reshape(-1, 3)]),
                      np.concatenate([faces, faces[:, ::-1] + n]), np.concatenate([ground.ravel(), ground.ravel()]))


def _curved_axis(base: np.ndarray, tilt: float, az: float, length: float, bend: float, k: int) -> np.ndarray:
    s = np.linspace(0, 1, k)
    ang = tilt + bend * s  # leaning more (or less) towards the tip
    horiz = length * np.cumsum(np.sin(ang)) / k
    vert = length * np.cumsum(np.cos(ang)) / k
    d = np.array([np.cos(az), np.sin(az)])
    pts = np.stack([base[0] + horiz * d[0], base[1] + horiz * d[1], base[2] + vert - vert[0]], 1)
    return pts


def _rods(p: dict, e: float, coarse: bool) -> ColonyGeom:
    parts = []
    infl = 3.0 if coarse else 1.0
    nseg = 5 if coarse else 6
    for i in range(p["n"]):
        base = np.array([p["rad"][i] * np.cos(p["ang"][i]), p["rad"][i] * np.sin(p["ang"][i]), -0.03])
        L = p["length"][i]
        k = _n(L, e * 1.2, 4, 60)
        axis = _curved_axis(base, p["tilt"][i], p["ang"][i], L, p["bend"][i], k)
        r = p["r0"][i] * np.linspace(1.0, 0.6, k) * infl
        parts.append(tube(axis, r, nseg))
        if p["branch"][i]:
            j = int(p["branch_at"][i] * (k - 1))
            Lb = L * p["branch_len"][i]
            kb = _n(Lb, e * 1.2, 3, 40)
            axb = _curved_axis(axis[j], p["tilt"][i] + p["branch_ang"][i], p["branch_az"][i], Lb, 0.0, kb)
            parts.append(tube(axb, r[j] * np.linspace(0.9, 0.55, kb), nseg, ground_base=False))
    return merge(parts)


def _plumes(p: dict, e: float, coarse: bool) -> ColonyGeom:
    parts = []
    for i in range(p["n"]):
        base = np.array([p["rad"][i] * np.cos(p["ang"][i]), p["rad"][i] * np.sin(p["ang"][i]), -0.03])
        L, w = p["length"][i], p["width"][i]
        k = _n(L, e * (0.9 if not coarse else 1.5), 6, 90)
        axis = _curved_axis(base, p["tilt"][i], p["ang"][i], L, p["bend"][i], k)
        s = np.linspace(0, 1, k)
        prof = np.where(s < 0.12, 0.012 / max(w, 1e-3) + s / 0.12 * (0.55 - 0.012 / max(w, 1e-3)), 0.55 + 0.45 * np.sin(np.pi * np.clip((s - 0.12) / 0.88, 0, 1) * 0.85 + 0.3))
        prof = np.maximum(prof * np.where(s > 0.9, (1 - s) / 0.1 * 0.8 + 0.2, 1.0), 0.02)
        r = w * prof * (1.25 if coarse else 1.0)
        nseg = 8 if coarse else 12
        ph = p["fphase"][i]
        if coarse:
            mod = None
        else:
            def mod(kk, phi, s=s, ph=ph, L=L):
                fr = np.sin(s[kk][:, None] * L / 0.025 * 2 * np.pi + ph[0]) * np.sin(3 * phi[None, :] + ph[1])
                return 1.0 + 0.45 * fr * (s[kk][:, None] > 0.12)
        parts.append(tube(axis, r, nseg, radial_mod=mod))
    return merge(parts)


def build(params: dict, edge: float, coarse: bool = False) -> ColonyGeom:
    """Geometry of a colony from `draw_params`, target edge length `edge` (m); `coarse` = SfM-like blobby."""
    kind = params["kind"]
    if kind == "mound":
        return _mound(params, edge)
    if kind == "palmata":
        return _palmata(params, edge)
    if kind == "fan":
        return _fan(params, edge, coarse)
    if kind == "rods":
        return _rods(params, edge, coarse)
    if kind == "plumes":
        return _plumes(params, edge, coarse)
    raise ValueError(kind)


def place_geometry(geom: ColonyGeom, colony: Colony, terrain: Terrain, embed: float = 0.02) -> np.ndarray:
    """World vertices (V, 3): rotated by the heading, moved to (x, y), sitting on the terrain (ground
    vertices snapped to the terrain height minus `embed`)."""
    c, s = np.cos(colony.heading), np.sin(colony.heading)
    v = geom.vertices @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T
    v[:, 0] += colony.x
    v[:, 1] += colony.y
    z0 = float(terrain.height(np.array([colony.x]), np.array([colony.y]))[0]) - embed
    v[:, 2] += z0
    g = geom.ground
    if g.any():
        v[g, 2] = terrain.height(v[g, 0], v[g, 1]) - embed - 0.02
    return v


# -- placement ------------------------------------------------------------------------------------------
def place_colonies(rng: np.random.Generator, counts: tuple[int, ...], bounds: tuple[float, float, float, float],
                   touch_prob: tuple[float, ...], scale: float, first_id: int = 0,
                   fan_heading: float | None = None) -> list[Colony]:
    """Draw and place colonies on a plot (xmin, ymin, xmax, ymax): largest first, no overlaps except
    colonies deliberately placed touching a same-class neighbour, and small colonies under A. palmata
    plates. Returns colonies in id order."""
    items = []
    for ci, n in enumerate(counts):
        for _ in range(n):
            items.append((ci + 1, draw_params(rng, ci + 1, scale)))
    items.sort(key=lambda it: -it[1]["radius"])
    fan_heading = rng.uniform(0, np.pi) if fan_heading is None else fan_heading
    placed: list[Colony] = []
    xmin, ymin, xmax, ymax = bounds

    def free(x, y, r, partner=None):
        if not (xmin + 0.6 * r <= x <= xmax - 0.6 * r and ymin + 0.6 * r <= y <= ymax - 0.6 * r):
            return False
        for q in placed:
            if q is partner:
                continue
            d = np.hypot(x - q.x, y - q.y)
            if q.class_id == PALMATA and r < 0.3:
                need = q.params["trunk_r"] * 1.5 + r
            else:
                need = 1.02 * (r + q.radius)
            if d < need:
                return False
        return True

    tries_u = rng.uniform(0, 1, (len(items), 64, 3))
    for k, (cid, params) in enumerate(items):
        r = params["radius"]
        same = [q for q in placed if q.class_id == cid]
        pos, partner = None, None
        if same and tries_u[k, 0, 0] < touch_prob[cid - 1]:
            for t in range(1, 24):
                q = same[int(tries_u[k, t, 0] * len(same)) % len(same)]
                ang = 2 * np.pi * tries_u[k, t, 1]
                d = (r + q.radius) * (0.7 + 0.22 * tries_u[k, t, 2])
                x, y = q.x + d * np.cos(ang), q.y + d * np.sin(ang)
                if free(x, y, r, partner=q):
                    pos, partner = (x, y), q
                    break
        if pos is None:
            for t in range(24, 64):
                x = xmin + (xmax - xmin) * tries_u[k, t, 0]
                y = ymin + (ymax - ymin) * tries_u[k, t, 1]
                if free(x, y, r):
                    pos = (x, y)
                    break
        if pos is None:
            continue
        heading = 2 * np.pi * tries_u[k, 63, 2]
        if cid == VENTALINA:
            heading = fan_heading + params["heading_jitter"]
        placed.append(Colony(-1, cid, float(pos[0]), float(pos[1]), float(heading), params, float(r),
                             touching=-1 if partner is None else id(partner)))
    # ids in (class, position) order, stable across runs
    placed.sort(key=lambda c: (c.class_id, round(c.x, 6), round(c.y, 6)))
    pyid = {id(c): i + first_id for i, c in enumerate(placed)}
    for i, c in enumerate(placed):
        c.id = i + first_id
    for c in placed:
        c.touching = pyid.get(c.touching, -1) if c.touching != -1 else -1
    return placed
