"""Change between two surveys' colonies: register, match in 3D, classify; score against truth.

Inputs are loaded surveys (`core.survey.Survey`, with mesh) and their colonies (`Colony` with facets,
e.g. from `reeflift run`). Everything is expressed in the first survey's frame and mesh units; areas
of the second survey are rescaled by the registration's scale^2.
"""
from __future__ import annotations
# Deferred imports: the up estimate is needed only by surface comparisons given no up direction.

import json
from pathlib import Path
from typing import Callable

import numpy as np

from core.change.evaluate import score_transitions, stand_for
from core.change.matching import (DEFAULT_THRESHOLD, DEFAULT_TOL, classify_links, colony_points, link_colonies,
                                  absorb_pieces, interleaved_pieces, near_fractions, prune_links)
from core.change.rejoin import held_by_other, rejoin_held
from core.change.surface_change import DELTA, SurfaceIndex, pair_change
from core.change.registration import Registration, apply, register_surveys, transform_mesh
from core.errors import InputError
from core.synth.lineage import is_parent
from core.synth.sfm import plot_scale


def _area(mesh, colony) -> float:
    return float(mesh.face_areas[colony.face_ids].sum())


def compare_colonies(survey_a, colonies_a, survey_b, colonies_b, threshold: float = DEFAULT_THRESHOLD,
                     tol: float = DEFAULT_TOL, seed: int = 0, registration: Registration | None = None,
                     method: str = "surface", up: np.ndarray | None = None,
                     progress: Callable[[float, str | None], None] | None = None,
                     registration_method: str = "auto", refine: bool = True, rejoin: bool = True) -> dict:
    """{"registration": Registration, "mesh_b": survey b's mesh in a's frame, "transitions": [{"type",
    "a": [colony ids], "b": [colony ids], "area_a": [u^2], "area_b": [u^2]}], "links": [(id a, id b)]}.

    Areas are 3D surface areas of the colonies' facets (an upright gorgonian's footprint is a thin strip
    that hardly measures its change). method: "surface" (default) decides same/grow/shrink from the
    registered surfaces and labels (core/change/surface_change.py); "area": from the area ratio of the
    colonies' facets against `threshold` (TagLab's rule, as noisy as the facet sets). up: (3,) the first
    survey's up (default: from its cameras, `core.lifting.measure.estimate_up`), across which the surface
    rule's ground filter works. progress(fraction, message): called after registration, matching and the
    same/grow/shrink step. registration_method ("auto", "icp", "markers") and refine: how b is registered
    onto a when `registration` is not given (core/change/registration.py `register_surveys`). rejoin
    (surface method only): a colony left born or dead that the other survey still holds (its surface,
    labelled coral) joins the transition of the colony it lies on (core/change/rejoin.py)."""
    say = progress or (lambda f, m=None: None)
    if method not in ("surface", "area"):
        raise ValueError(f"method must be 'surface' or 'area', not {method!r}")
    for name, survey, cols in (("first", survey_a, colonies_a), ("second", survey_b, colonies_b)):
        bad = [c.id for c in cols if c.face_ids is None]
        if bad:
            raise InputError(survey.root, "colonies", f"{len(bad)} colonies of the {name} survey have no facets "
                             "(box-only method): compare needs facets (run with consensus, refine1 or refine2)")
    reg = registration or register_surveys(survey_b, survey_a, registration_method, refine=refine, seed=seed)
    say(0.5, "registered")
    mesh_b = transform_mesh(survey_b.mesh, reg.transform)
    rng = np.random.default_rng(seed)
    pa = [colony_points(survey_a.mesh, c.face_ids, rng) for c in colonies_a]
    pb = [colony_points(mesh_b, c.face_ids, rng) for c in colonies_b]
    area_a = np.array([_area(survey_a.mesh, c) for c in colonies_a])
    area_b = np.array([_area(mesh_b, c) for c in colonies_b])
    ca = np.array([c.class_id for c in colonies_a], dtype=np.int64)
    cb = np.array([c.class_id for c in colonies_b], dtype=np.int64)
    near_ab, near_ba = near_fractions(pa, pb, tol)
    links = prune_links(link_colonies(near_ab, near_ba, area_a, area_b, ca, cb), near_ab, near_ba, area_a, area_b)
    strength = {(i, j): min(near_ab[i, j], near_ba[i, j]) for i, j in links}
    pieces_a, pieces_b = interleaved_pieces(len(colonies_a), len(colonies_b), links, pa, pb, area_a, area_b, tol,
                                            strength)
    trans = classify_links(len(colonies_a), len(colonies_b), links, area_a, area_b, threshold, pieces_a, pieces_b)
    trans = absorb_pieces(trans, pa, pb, ca, cb, tol)
    say(0.7, "matched")
    if method == "surface":
        if up is None:
            from core.lifting.measure import estimate_up

            cams = getattr(survey_a, "cameras", None)
            up = estimate_up(cams.values() if cams is not None else None, camera_set_up=getattr(cams, "up", None))
        ia, ib = SurfaceIndex(survey_a.mesh, up), SurfaceIndex(mesh_b, up)
        delta = max(DELTA, 3 * reg.residual_p90)
        if rejoin:
            held, rng_held = {}, np.random.default_rng(seed + 1)  # its own draws: the rule below keeps its samples
            for t in trans:
                if t["type"] in ("born", "dead") and len(t["a"]) + len(t["b"]) == 1:
                    side, k = ("a", t["a"][0]) if t["a"] else ("b", t["b"][0])
                    own, other, cols = (survey_a.mesh, ib, colonies_a) if side == "a" else (mesh_b, ia, colonies_b)
                    held[(side, k)] = held_by_other(own, other, cols[k].face_ids, rng_held, delta)
            trans = rejoin_held(trans, pa, pb, ca, cb, area_a, area_b, held, tol)
        for t in trans:
            if len(t["a"]) == 1 and len(t["b"]) == 1:
                i, j = t["a"][0], t["b"][0]
                t.update(pair_change(ia, ib, colonies_a[i].face_ids, colonies_b[j].face_ids, int(ca[i]), rng,
                                     delta))
    say(1.0, "classified")
    out = []
    for t in trans:
        out.append({"type": t["type"], "a": [int(colonies_a[i].id) for i in t["a"]],
                    "b": [int(colonies_b[j].id) for j in t["b"]],
                    "class_name": (colonies_a[t["a"][0]] if t["a"] else colonies_b[t["b"][0]]).class_name,
                    "area_a": [float(area_a[i]) for i in t["a"]], "area_b": [float(area_b[j]) for j in t["b"]],
                    **{k: t[k] for k in ("moved_a", "moved_b", "label_ratio", "loss", "gain", "body_points") if k in t},
                    **{k: [int((colonies_a if k.endswith("a") else colonies_b)[x].id) for x in t[k]]
                       for k in ("fragments_a", "fragments_b") if k in t},
                    "_ia": t["a"], "_ib": t["b"]})
    return {"registration": reg, "mesh_b": mesh_b, "transitions": out,
            "links": [(int(colonies_a[i].id), int(colonies_b[j].id)) for i, j in links]}


def _survey_frame(root: Path):
    """A synthetic survey's frame as a map of world points (N, 3) -> survey points and back: each plot
    scaled about its centre by its SfM scale error, then (evolved surveys) the misregistration."""
    root = Path(root)
    mis = root / "truth" / "misregistration.json"
    meta = json.loads((root / "truth" / "synth.json").read_text())
    M, scales, bounds = np.eye(4), None, meta.get("plot_bounds")
    if mis.exists():
        d = json.loads(mis.read_text())
        M = np.array(d["world_to_survey"], dtype=np.float64)
        scales, bounds = d.get("plot_scales"), d.get("plot_bounds", bounds)
    else:
        scales = meta.get("stats", {}).get("sfm", {}).get("plot_scales")
    if scales is None or not bounds:  # a survey written before SfM scale errors: one similarity
        scales, bounds = [1.0], [[0.0, 0.0, 0.0, 0.0]]
    s = np.asarray(scales, dtype=np.float64)
    Minv = np.linalg.inv(M)

    def forward(w):
        return apply(M, plot_scale(w, bounds, s))

    def back(x):
        return plot_scale(apply(Minv, x), bounds, 1.0 / s)
    return forward, back


def truth_report(survey_a, colonies_a, survey_b, colonies_b, result: dict) -> dict | None:
    """report dict (transition_precision, transition_recall, registration error against the true
    transform) when survey b was evolved from survey a and both carry truth; None otherwise."""
    meta_b = Path(survey_b.root) / "truth" / "synth.json"
    trans_b = Path(survey_b.root) / "truth" / "transitions.json"
    if survey_a.truth is None or survey_b.truth is None or not trans_b.exists() or not meta_b.exists():
        return None
    if not is_parent(survey_a.root, survey_b.root):
        return None
    truth = json.loads(trans_b.read_text())["transitions"]

    def reps(survey, cols):
        t = survey.truth
        boxes = {int(c["id"]): np.array(c["aabb"], dtype=np.float64) for c in t.colonies}
        classes = {int(c["id"]): int(c["class_id"]) for c in t.colonies}
        return stand_for([c.face_ids for c in cols], np.array([c.box for c in cols]).reshape(-1, 6), t.face_colony,
                         survey.mesh.face_areas, boxes, np.array([c.class_id for c in cols]), classes)

    ra, rb = reps(survey_a, colonies_a), reps(survey_b, colonies_b)
    pred = [{"type": t["type"], "a": t["_ia"], "b": t["_ib"]} for t in result["transitions"]]
    rep = score_transitions(pred, truth, ra, rb)
    # the true map of b's points into a's frame, point by point (a per-plot scale error is no one similarity)
    to_a, _ = _survey_frame(survey_a.root)
    _, from_b = _survey_frame(survey_b.root)
    x = survey_b.mesh.vertices
    truth_x = to_a(from_b(x))
    err = np.linalg.norm(apply(result["registration"].transform, x) - truth_x, axis=1)
    before = np.linalg.norm(x - truth_x, axis=1)
    rep["registration_error_rms_m"] = float(np.sqrt(np.mean(err ** 2)))
    rep["registration_error_max_m"] = float(err.max())
    rep["misregistration_before_rms_m"] = float(np.sqrt(np.mean(before ** 2)))
    return rep
