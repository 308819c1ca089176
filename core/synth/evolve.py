"""`evolve_survey`: a later survey of the same synthetic plots, with every true transition known.

Between two surveys each colony meets one fate (docs/change.md):

- dies (removed: bare substrate where it stood), probability 1 - (1 - P_DEATH)^years;
- fuses with a touching colony of its class (both keep their tissue, under one new id);
- fragments (fission): a dead band across the colony splits it into two new colonies;
- partial mortality (shrink): a dead patch on its edge becomes substrate (RUBBLE-like dead skeleton);
- grows: scaled by its class's annual radial extension (CLASS_EXTENSION_M) x years;
- stays the same size.
Recruits (small colonies of the mound and gorgonian classes) settle on free substrate.

A grow or shrink fate whose area change would stay under AMBIGUOUS_RATIO is held at "same" (the
colony is left unchanged), so that no true label sits on the edge of the 1.05 threshold and a
measured change can be judged against it; the truth's type is then derived from the true surface areas
with TagLab's rule (grow if A_b > 1.05 A_a, shrink if A_b < A_a / 1.05).

The second reconstruction is misregistered: its mesh and cameras are the world moved by a similarity
(rotation about a random axis through the plots' centre, a translation, a scale), written to
truth/misregistration.json as `world_to_survey` (4, 4). The images are the same views of the evolved
reef (a repeat survey flies a new lawn-mower pattern: the cameras' seed is the evolve seed). A survey
synthesized with --rolling-shutter evolves into one too: each camera its own readout motion (drawn with
the evolve seed), rendered row by row, written in the survey's units (truth/true_rolling_shutter.json).

State (every colony's building blocks) lives in truth/evolve.json, so an evolved survey can be evolved
again for three or more time points.
"""
from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from core.mesh import Mesh
from core.synth import colonies as colmod
from core.synth.assembly import MeshParts
from core.synth.distractors import patch_lut, place_distractors
from core.synth.labels import noisy_labels
from core.synth.lineage import parent_record
from core.synth import sfm as sfmmod
from core.synth.presets import SynthConfig, sfm_settings
from core.synth.render import Renderer, encode_jpeg, face_appearance, instance_boxes
from core.synth.survey_plan import chunk_transform, perturb_poses
from core.synth.targets import with_targets
from core.synth.terrain import RUBBLE, make_terrain
from core.synth.truth import colony_records
from core.synth.writer import (_DISTRACT, Reef, _dump, _rounded, build_reef, component_rng, distractors_record,
                               plan_survey, terrain_margin, write_true_motion)
from core.vocabulary import Vocabulary
from core.errors import InputError
from core.io.mesh import save_mesh
from core.io.metashape import write_metashape_xml

# annual radial extension (m / year) by class id: branching A. palmata fast, massive corals slow,
# gorgonians a few cm a year
CLASS_EXTENSION_M = {1: 0.07, 2: 0.008, 3: 0.004, 4: 0.006, 5: 0.04, 6: 0.04, 7: 0.05}
P_DEATH, P_DEATH_RECRUIT, P_FISSION, P_FUSION, P_SHRINK, P_GROW = 0.06, 0.15, 0.08, 0.4, 0.15, 0.7
RECRUITS_PER_M2_YEAR = 0.08
RECRUIT_CLASSES = (3, 4, 5, 6, 7)
FISSION_CLASSES = (1, 2, 4)
AMBIGUOUS_RATIO = 1.15
TRANSITION_THRESHOLD = 1.05  # TagLab's
# component keys of the evolve generators (beside writer.py's 1..9)
_FATE, _LABELS, _APPEAR, _RENDER, _CHUNK, _POSE, _TEXTURE, _MISREG, _SCALE, _TARGETS = range(101, 111)


@dataclass
class Body:
    """One built colony geometry and what became of it: `owner` is the colony id of its live facets;
    `scale` its growth since first placed; `cuts` half-planes (angle, offset, side) in its unscaled
    local frame (faces on the negative side are not its own; a band `band` wide on the positive side is
    dead); `dead` dead discs (dx, dy, r) in that frame."""

    colony: colmod.Colony
    plot: int
    owner: int
    scale: float = 1.0
    cuts: list = field(default_factory=list)
    dead: list = field(default_factory=list)
    band: float = 0.0

    def to_json(self) -> dict:
        c = self.colony
        return {"class_id": c.class_id, "x": c.x, "y": c.y, "heading": c.heading, "radius": c.radius,
                "touching": c.touching, "base_id": c.id, "params": {k: _plain(v) for k, v in c.params.items()},
                "plot": self.plot, "owner": self.owner, "scale": self.scale, "cuts": self.cuts, "dead": self.dead,
                "band": self.band}

    @staticmethod
    def from_json(d: dict) -> "Body":
        params = {k: (v if isinstance(v, str) else np.asarray(v)) for k, v in d["params"].items()}
        params = {k: (v.item() if isinstance(v, np.ndarray) and v.ndim == 0 else v) for k, v in params.items()}
        col = colmod.Colony(int(d["base_id"]), int(d["class_id"]), float(d["x"]), float(d["y"]), float(d["heading"]),
                            params, float(d["radius"]), int(d["touching"]))
        return Body(col, int(d["plot"]), int(d["owner"]), float(d["scale"]), [list(c) for c in d["cuts"]],
                    [list(x) for x in d["dead"]], float(d.get("band", 0.0)))


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


@dataclass
class ReefState:
    config: SynthConfig
    base_seed: int
    generation: int
    bodies: list[Body]
    next_id: int
    world_to_survey: np.ndarray


def config_from_dict(d: dict) -> SynthConfig:
    fields = SynthConfig.__dataclass_fields__
    vals = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in fields}
    return SynthConfig(**vals)


def load_state(survey_dir: str | Path) -> ReefState:
    """The reef behind a synthetic survey: truth/evolve.json of an evolved one, else rebuilt from
    truth/synth.json (config and seed) of one `reeflift synth` wrote."""
    root = Path(survey_dir)
    ev = root / "truth" / "evolve.json"
    if ev.exists():
        d = json.loads(ev.read_text())
        return ReefState(config_from_dict(d["config"]), int(d["base_seed"]), int(d["generation"]),
                         [Body.from_json(b) for b in d["bodies"]], int(d["next_id"]),
                         np.array(d["world_to_survey"], dtype=np.float64))
    meta_path = root / "truth" / "synth.json"
    if not meta_path.exists():
        raise InputError(meta_path, "truth/synth.json", "not found: evolve needs a survey written by `reeflift synth`")
    try:
        meta = json.loads(meta_path.read_text())
        cfg, seed = config_from_dict(meta["config"]), int(meta["seed"])
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(meta_path, "config/seed", f"unreadable: {exc}") from exc
    reef = build_reef(cfg, seed)
    plot_of = {}
    for c in reef.colonies:
        plot_of[c.id] = next(p for p, b in enumerate(reef.plot_bounds) if b[0] - 1e-9 <= c.x <= b[2] + 1e-9)
    bodies = [Body(c, plot_of[c.id], c.id) for c in reef.colonies]
    return ReefState(cfg, seed, 0, bodies, max([c.id for c in reef.colonies], default=-1) + 1, np.eye(4))


# -- geometry -------------------------------------------------------------------------------------------
def _terrains(cfg: SynthConfig, seed: int) -> tuple[list, list]:
    W, H = cfg.plot_size
    mx, my = terrain_margin(cfg)
    terrains, bounds = [], []
    for p in range(cfg.n_plots):
        ox = p * (W + cfg.plot_gap)
        terrains.append(make_terrain(component_rng(seed, 1, p), (W + 2 * mx, H + 2 * my), cfg.spacing, cfg.relief,
                                     origin=(ox - mx, -my), inner=(ox, 0.0, ox + W, H), outer_stride=cfg.outer_stride))
        bounds.append((ox, 0.0, ox + W, H))
    return terrains, bounds


def body_geometry(body: Body, edge: float, coarse: bool, terrain) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World vertices (V, 3), faces (F, 3) and per-face owner (F,) (-1 dead, -2 not this body's) of a body."""
    g = colmod.build(body.colony.params, edge, coarse=coarse)
    scaled = colmod.ColonyGeom(g.vertices * body.scale, g.faces, g.ground)
    verts = colmod.place_geometry(scaled, body.colony, terrain)
    local = g.vertices[g.faces].mean(axis=1)[:, :2]  # unscaled local frame, before the heading
    owner = np.full(len(g.faces), body.owner, np.int64)
    for ang, off, side in body.cuts:
        d = side * (local @ np.array([np.cos(ang), np.sin(ang)]) - off)
        owner[(d < body.band) & (owner != -2)] = -1
        owner[d < 0] = -2
    for dx, dy, r in body.dead:
        hit = np.hypot(local[:, 0] - dx, local[:, 1] - dy) < r
        owner[hit & (owner >= 0)] = -1
    return verts, g.faces, owner


def build_state_reef(state: ReefState) -> Reef:
    """The reef of a state, built like `writer.build_reef` (same terrains), bodies in their order."""
    cfg = state.config
    terrains, bounds = _terrains(cfg, state.base_seed)
    keys = ("render", "mesh")
    parts = {k: MeshParts() for k in keys}
    material = []
    for p, terrain in enumerate(terrains):
        for k in keys:
            parts[k].add_substrate(terrain.vertices, terrain.faces)
        material.append(terrain.material)
        for b in (b for b in state.bodies if b.plot == p):
            coarse_mesh = cfg.coarse and b.colony.params["kind"] in ("fan", "rods", "plumes")
            for k in keys:
                v, f, owner = body_geometry(b, cfg.spacing, coarse_mesh and k == "mesh", terrain)
                keep = owner != -2
                used, f_new = np.unique(f[keep], return_inverse=True)
                o = owner[keep]
                parts[k].add(v[used], f_new.reshape(-1, 3), np.where(o >= 0, b.colony.class_id, 0),
                             np.where(o >= 0, o, -1))
                if k == "render":
                    material.append(np.where(o >= 0, -1, RUBBLE).astype(np.int64))
    built = {k: parts[k].build() for k in keys}
    m = {k: b[0] for k, b in built.items()}
    L = {k: b[1] for k, b in built.items()}
    C = {k: b[2] for k, b in built.items()}
    return Reef(mesh=m["mesh"], labels=L["mesh"], colony=C["mesh"], render_mesh=m["render"],
                render_labels=L["render"], render_colony=C["render"], render_material=np.concatenate(material),
                colonies=[b.colony for b in state.bodies], terrains=terrains, plot_bounds=bounds)


def owner_areas(state: ReefState, owners=None) -> dict[int, float]:
    """True 3D surface area (m^2) of each colony id's live facets (mesh variant)."""
    cfg = state.config
    terrains, _ = _terrains(cfg, state.base_seed)
    out: dict[int, float] = {}
    for b in state.bodies:
        if owners is not None and b.owner not in owners:
            continue
        coarse = cfg.coarse and b.colony.params["kind"] in ("fan", "rods", "plumes")
        v, f, o = body_geometry(b, cfg.spacing, coarse, terrains[b.plot])
        tri = v[f[o == b.owner]]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        out[b.owner] = out.get(b.owner, 0.0) + float(area)
    return out


# -- fates ----------------------------------------------------------------------------------------------
def _copy(b: Body, **kw) -> Body:
    return replace(b, cuts=[list(c) for c in b.cuts], dead=[list(d) for d in b.dead], **kw)


def evolve_state(state: ReefState, years: float, rng: np.random.Generator) -> tuple[ReefState, list[dict]]:
    """The state `years` later and the true transitions (types before the area check: see evolve_survey)."""
    if years <= 0:
        raise ValueError("years must be positive")
    cfg = state.config
    bodies = [_copy(b) for b in state.bodies]
    owners = sorted({b.owner for b in bodies})
    by_owner = {k: [b for b in bodies if b.owner == k] for k in owners}
    recruits_prev = {b.owner for b in bodies if b.colony.id < 0}
    next_id = state.next_id
    fate: dict[int, str] = {}
    transitions: list[dict] = []
    u = {k: rng.uniform(0, 1, 4) for k in owners}  # fixed draws per colony

    for k in owners:
        p = P_DEATH_RECRUIT if k in recruits_prev else P_DEATH
        if u[k][0] < 1 - (1 - p) ** years:
            fate[k] = "dead"
    # fusion: pairs of live colonies of one class whose footprints touch
    for k in owners:
        if k in fate:
            continue
        for j in owners:
            if j <= k or j in fate or k in fate:
                continue
            bk, bj = by_owner[k], by_owner[j]
            if bk[0].colony.class_id != bj[0].colony.class_id or bk[0].plot != bj[0].plot:
                continue
            d = min(np.hypot(a.colony.x - b.colony.x, a.colony.y - b.colony.y) - a.colony.radius * a.scale
                    - b.colony.radius * b.scale for a in bk for b in bj)
            if d < 0 and u[k][1] < 1 - (1 - P_FUSION) ** years:
                fate[k] = fate[j] = "fused"
                new = next_id
                next_id += 1
                for b in bk + bj:
                    b.owner = new
                transitions.append({"type": "fusion", "a": [k, j], "b": [new]})
    for k in owners:
        if k in fate:
            continue
        bs = by_owner[k]
        r = max(b.colony.radius * b.scale for b in bs)
        if (len(bs) == 1 and bs[0].colony.class_id in FISSION_CLASSES and r >= 0.12 and not bs[0].cuts
                and u[k][2] < 1 - (1 - P_FISSION) ** years):
            b = bs[0]
            ang = rng.uniform(0, np.pi)
            off = rng.uniform(-0.15, 0.15) * b.colony.radius
            band = max(0.02, 0.05 * b.colony.radius) / b.scale
            ids = [next_id, next_id + 1]
            left = _copy(b, owner=ids[0], band=band)
            left.cuts.append([ang, off, 1.0])
            right = _copy(b, owner=ids[1], band=band)
            right.cuts.append([ang, off, -1.0])
            bodies.remove(b)
            bodies.extend([left, right])
            next_id += 2
            fate[k] = "fission"
            transitions.append({"type": "fission", "a": [k], "b": ids})
            continue
        v = rng.uniform(0, 1)
        if v < P_SHRINK:
            fate[k] = "shrink"
            b = bs[int(rng.integers(len(bs)))]
            ang = rng.uniform(0, 2 * np.pi)
            R = b.colony.radius
            b.dead.append([0.7 * R * np.cos(ang), 0.7 * R * np.sin(ang), rng.uniform(0.55, 0.8) * R])
        elif v < P_SHRINK + P_GROW * (1 - P_SHRINK):
            fate[k] = "grow"
            for b in bs:
                ext = CLASS_EXTENSION_M[b.colony.class_id] * years * rng.uniform(0.6, 1.4)
                b.scale *= float(min(1.0 + ext / max(b.colony.radius * b.scale, 1e-3), 1.6))
        else:
            fate[k] = "same"
    # the area check: a change too small to tell from measurement noise is held at "same"
    before = owner_areas(state, {k for k, f in fate.items() if f in ("grow", "shrink")})
    changed = [k for k, f in fate.items() if f in ("grow", "shrink")]
    after = owner_areas(ReefState(cfg, state.base_seed, 0, [b for b in bodies if b.owner in changed], 0, np.eye(4)))
    for k in changed:
        ratio = after.get(k, 0.0) / max(before.get(k, 0.0), 1e-12)
        if 1 / AMBIGUOUS_RATIO < ratio < AMBIGUOUS_RATIO:
            fate[k] = "same"
            for i, b in enumerate(bodies):
                if b.owner == k:
                    orig = [o for o in state.bodies if o.owner == k and o.colony is b.colony]
                    if orig:
                        bodies[i] = _copy(orig[0])
    bodies = [b for b in bodies if fate.get(b.owner) != "dead"]
    for k in owners:
        if fate[k] == "dead":
            transitions.append({"type": "dead", "a": [k], "b": []})
        elif fate[k] in ("grow", "shrink", "same"):
            transitions.append({"type": "?", "a": [k], "b": [k]})
    # recruits
    terrains, bounds = _terrains(cfg, state.base_seed)
    n_new = rng.poisson(RECRUITS_PER_M2_YEAR * years * cfg.plot_size[0] * cfg.plot_size[1] * cfg.n_plots)
    n_new = max(int(n_new), 1)
    for _ in range(n_new):
        cid = int(rng.choice(RECRUIT_CLASSES))
        params = colmod.draw_params(rng, cid, 0.6 * cfg.size_scale)
        r = params["radius"]
        p = int(rng.integers(cfg.n_plots))
        x0, y0, x1, y1 = bounds[p]
        for _try in range(60):
            x, y = rng.uniform(x0 + r, x1 - r), rng.uniform(y0 + r, y1 - r)
            if all(np.hypot(x - b.colony.x, y - b.colony.y) > 1.1 * (r + b.colony.radius * b.scale)
                   for b in bodies if b.plot == p):
                heading = rng.uniform(0, 2 * np.pi)
                # recruits carry a negative base id: a colony placed by evolve, not by the first survey
                col = colmod.Colony(-1 - next_id, cid, float(x), float(y), float(heading), params, float(r))
                bodies.append(Body(col, p, next_id))
                transitions.append({"type": "born", "a": [], "b": [next_id]})
                next_id += 1
                break
    return ReefState(cfg, state.base_seed, state.generation + 1, bodies, next_id, state.world_to_survey), transitions


def misregistration(rng: np.random.Generator, centre: np.ndarray, shift_m: float, rot_deg: float,
                    scale: float) -> np.ndarray:
    """(4, 4) similarity: rotation by rot_deg about a random axis through `centre`, scale 1 +- scale about it,
    then a shift of shift_m in a random direction."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    d = rng.standard_normal(3)
    d /= np.linalg.norm(d)
    s = 1.0 + scale * (1 if rng.uniform() < 0.5 else -1)
    R = Rotation.from_rotvec(axis * np.radians(rot_deg)).as_matrix()
    m = np.eye(4)
    m[:3, :3] = s * R
    m[:3, 3] = centre - s * R @ centre + shift_m * d
    return m


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:3, :3].T + m[:3, 3]


def previous_targets(survey_dir: str | Path) -> np.ndarray:
    """(N, 3) world positions of the coded targets of a synthetic survey (its truth/markers.json)."""
    path = Path(survey_dir) / "truth" / "markers.json"
    try:
        return np.array([m["world"] for m in json.loads(path.read_text())["markers"]], dtype=np.float64).reshape(-1, 3)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(path, "markers", f"unreadable, but the survey's config has markers: {exc}") from exc


def evolve_survey(survey_dir: str | Path, years: float, seed: int, out: str | Path, shift_m: float = 0.10,
                  rot_deg: float = 2.0, scale: float = 0.01, progress: bool = False,
                  vocabulary: Vocabulary | None = None) -> dict:
    """Write the survey `years` after `survey_dir` to `out` (layout of `reeflift synth`, plus
    truth/transitions.json, truth/misregistration.json and truth/evolve.json). Returns a summary."""
    state = load_state(survey_dir)
    cfg = state.config
    vocab = vocabulary or Vocabulary.default()
    gen = state.generation + 1
    before_areas = owner_areas(state)
    new_state, transitions = evolve_state(state, years, component_rng(seed, _FATE, gen))
    reef = build_state_reef(new_state)
    centre = 0.5 * (reef.mesh.bounds[0] + reef.mesh.bounds[1])
    M = misregistration(component_rng(seed, _MISREG, gen), centre, shift_m, rot_deg, scale)
    new_state.world_to_survey = M
    after_areas = owner_areas(new_state)
    for t in transitions:
        t["area_a"] = [round(before_areas.get(k, 0.0), 6) for k in t["a"]]
        t["area_b"] = [round(after_areas.get(k, 0.0), 6) for k in t["b"]]
        if t["type"] == "?":
            ratio = after_areas[t["b"][0]] / max(before_areas[t["a"][0]], 1e-12)
            t["type"] = ("grow" if ratio > TRANSITION_THRESHOLD else
                         "shrink" if ratio < 1 / TRANSITION_THRESHOLD else "same")
    transitions.sort(key=lambda t: (min(t["a"] + t["b"]), t["type"]))

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(exist_ok=True)
    cam_seed = int(np.random.SeedSequence([int(seed), gen]).generate_state(1)[0])
    cams, split, _ = plan_survey(cfg, cam_seed, reef)
    # the new reconstruction has the SfM errors of `reeflift synth` (writer.generate_survey): holes and
    # filled overhangs where this survey's cameras saw little, its own scale error per plot; then the
    # misregistration M. x_this_survey = M @ plot_scale(x_world).
    sfm = sfm_settings(cfg)
    rec_mesh, kept, sfm_stats, scales = sfmmod.reconstruct(
        reef.mesh, reef.colony, cams, cfg.n_plots, component_rng(seed, _SCALE, gen), sfm["hole_min_views"],
        cfg.overhang_fill, sfm["scale_error"], cfg.view_step)

    def to_survey(points: np.ndarray) -> np.ndarray:
        return _apply(M, sfmmod.plot_scale(points, reef.plot_bounds, scales))

    plot_area = cfg.plot_size[0] * cfg.plot_size[1] * cfg.n_plots
    rec_labels, rec_colony = reef.labels[kept], reef.colony[kept]
    pred, lstats = noisy_labels(component_rng(seed, _LABELS, gen), rec_mesh.face_centroids, rec_labels, rec_colony,
                                cfg.label_accuracy, cfg.bleed, cfg.substrate_fp_patches, plot_area)
    moved = Mesh(to_survey(rec_mesh.vertices), rec_mesh.faces, face_labels=pred)
    save_mesh(out / "mesh.ply", moved)
    np.save(out / "truth" / "face_labels.npy", rec_labels.astype(np.int64))
    np.save(out / "truth" / "face_colony.npy", rec_colony.astype(np.int64))
    class_of = {b.owner: b.colony.class_id for b in new_state.bodies}
    names = {i: vocab.name(i) for i in vocab.ids}
    # every colony, also one the reconstruction lost to holes (writer.py's records are of the full reef too)
    records = colony_records(Mesh(to_survey(reef.mesh.vertices), reef.mesh.faces), reef.colony, class_of, names)
    plot_of = {b.owner: b.plot for b in new_state.bodies}
    for r in records:
        r["touching"] = -1
        r["plot"] = int(plot_of[r["id"]])
    _dump(out / "truth" / "colonies.json", records, indent=1)

    s_mis = float(np.cbrt(np.linalg.det(M[:3, :3])))
    rot = M[:3, :3] / s_mis

    def pose_in_survey(c, with_scale: bool):
        pose = c.pose.copy()
        pose[:3, :3] = rot @ c.pose[:3, :3]
        centre = c.pose[:3, 3][None]
        pose[:3, 3] = (to_survey(centre) if with_scale else _apply(M, centre))[0]
        # a rolling shutter's travel lies in the camera frame, which turns with the pose: the similarity
        # only scales it (by its own scale, times the plot's SfM scale error where the centres have it)
        travel_scale = s_mis * (scales if with_scale else np.ones(cfg.n_plots))
        return sfmmod.scale_motion(c, reef.plot_bounds, travel_scale).with_pose(pose)

    survey_cams = [pose_in_survey(c, False) for c in cams]  # the rendered poses, in this survey's frame
    xml_cams = [pose_in_survey(c, True) for c in perturb_poses(component_rng(seed, _POSE, gen), cams,
                                                                 sfm["pose_noise_deg"], sfm["pose_noise_m"])]
    T = chunk_transform(component_rng(seed, _CHUNK, gen))
    written = xml_cams
    if cfg.markers > 0:  # the same targets, in the same world place (the first survey's draws), seen anew
        world = previous_targets(survey_dir)
        written, record = with_targets(component_rng(seed, _TARGETS, gen), xml_cams, cams, reef.render_mesh, world,
                                       to_survey(world), cfg.marker_noise_px)
        _dump(out / "truth" / "markers.json", record, indent=1, exact=True)
    write_metashape_xml(out / "cameras.xml", written, chunk_transform=T, version="1.4.0")
    _dump(out / "split.json", split, indent=1)
    _dump(out / "truth" / "true_poses.json", {c.label: [float(v) for v in c.pose.ravel()] for c in survey_cams},
          exact=True)
    if cfg.rolling_shutter:  # the motion the images were rendered with, in this survey's frame
        write_true_motion(out / "truth" / "true_rolling_shutter.json", survey_cams)

    app = face_appearance(component_rng(seed, _APPEAR, gen), reef.render_mesh, reef.render_labels,
                          reef.render_colony, reef.render_material)
    renderer = Renderer(reef.render_mesh, app, component_rng(seed, _TEXTURE, gen), cfg.sensor_noise)
    colony_lut = np.append(reef.render_colony, -1)
    # the look-alike patches (sponges, shadows, rubble) a simulated detector fires on: the first survey's
    # draws (base seed), so a patch still clear of every colony lies where it lay a year before
    patches = place_distractors(component_rng(state.base_seed, _DISTRACT), reef.render_mesh.face_centroids,
                                reef.render_colony, reef.plot_bounds, cfg.distractor_density)
    for p in patches:
        p["center"] = [float(v) for v in to_survey(np.array([p["center"]]))[0]]
    dlut = patch_lut(reef.render_mesh.n_faces, patches)
    images, annotations, distractor_boxes = [], [], []
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = []
        for i, cam in enumerate(cams):  # rendered in the true world: a similarity changes no pixel
            name = cam.label + ".jpg"
            if cfg.images:
                rgb, fids = renderer.render(cam, component_rng(seed, _RENDER, gen, i))
                pending.append(pool.submit(lambda a, p: p.write_bytes(encode_jpeg(a, cfg.jpeg_quality)), rgb,
                                           out / "images" / name))
            else:  # a survey synthesized with --no-images: the instance map only, the renderer's own rays
                fids = renderer.caster.render_face_ids(cam)
            images.append({"id": i + 1, "file_name": name, "width": cam.width, "height": cam.height})
            for pid, (x0, y0, x1, y1), npx in instance_boxes(dlut[fids], cfg.min_box_pixels, cfg.min_box_side):
                distractor_boxes.append({"image_id": i + 1, "patch_id": int(pid), "bbox": [x0, y0, x1 - x0, y1 - y0],
                                         "area": npx})
            for cid, (x0, y0, x1, y1), npx in instance_boxes(colony_lut[fids], cfg.min_box_pixels, cfg.min_box_side):
                annotations.append({"id": len(annotations) + 1, "image_id": i + 1, "category_id": int(class_of[cid]),
                                    "bbox": [x0, y0, x1 - x0, y1 - y0], "area": npx, "iscrowd": 0,
                                    "colony_id": int(cid)})
            if progress and i % 20 == 0:
                print(f"evolve: rendered {i + 1}/{len(cams)} images", flush=True)
        for f in pending:
            f.result()
    coco = {"info": {"description": f"reeflift synthetic survey, evolved {years} years from {Path(survey_dir).name}"},
            "images": images, "categories": vocab.coco_categories(), "annotations": annotations}
    _dump(out / "annotations.json", coco)
    _dump(out / "truth" / "distractors.json", distractors_record(patches, distractor_boxes, annotations, len(images)))

    counts = {}
    for t in transitions:
        counts[t["type"]] = counts.get(t["type"], 0) + 1
    _dump(out / "truth" / "transitions.json", {"years": years, "threshold": TRANSITION_THRESHOLD,
                                               "area": "surface_area (m^2)", "transitions": transitions}, indent=1)
    _dump(out / "truth" / "misregistration.json",
          {"world_to_survey": M.tolist(), "previous_world_to_survey": state.world_to_survey.tolist(),
           "plot_scales": sfm_stats["plot_scales"], "plot_bounds": [list(b) for b in reef.plot_bounds],
           "shift_m": shift_m, "rotation_deg": rot_deg, "scale": scale,
           "note": "x_this_survey = world_to_survey @ plot_scale(x_world): each plot scaled by its plot_scales "
                   "entry about its centre (SfM scale error), then the misregistration; the first survey is "
                   "plot_scale(x_world) with the plot_scales of its truth/synth.json"}, indent=1,
          exact=True)
    (out / "truth" / "evolve.json").write_text(json.dumps({
        "config": cfg.to_dict(), "base_seed": state.base_seed, "generation": gen, "next_id": new_state.next_id,
        "world_to_survey": M.tolist(), "bodies": [b.to_json() for b in new_state.bodies]}, sort_keys=True))
    stats = {"n_faces": int(moved.n_faces), "n_colonies": len(records), "n_images": len(cams),
             "n_annotations": len(annotations), "transitions": counts, "labels": lstats,
             "sfm": {"mode": cfg.sfm, **sfm, **sfm_stats}}
    meta = {"seed": int(state.base_seed), "evolve_seed": int(seed), "years": years, "generation": gen,
            **parent_record(survey_dir, out), "config": cfg.to_dict(), "stats": _rounded(stats),
            "chunk_transform": T.tolist(), "plot_bounds": [list(b) for b in reef.plot_bounds]}
    _dump(out / "truth" / "synth.json", meta, indent=1, exact=True)
    return stats
