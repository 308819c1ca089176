"""Colonies left born or dead that the other survey still holds: rejoined to a transition by geometry.

A recruit settles on bare substrate and a dead colony is removed (bare substrate left): either way one
survey has a surface, or coral labels, where the other has neither. A predicted colony left born or dead
by the links whose surface the other survey reconstructed (>= HELD_ON of its points within `delta` of
the other mesh) and labels coral there (>= HELD_CORAL of those points, any coral class: a labeller's
confusions between similar classes are no death) is tissue that was there in both surveys. The links
missed it because the segmentation drew it differently: a fission child on part of its parent (a dead
band splits one body into two, the tissue stays where it was), one of two fusing colonies, or a colony
the other survey cut in two. It joins the transition of the same-class colony of the other survey its
surface lies on most (>= REJOIN_NEAR of its points within `tol`): a 1 -> 1 match becomes a fission
(a later colony joined) or a fusion (an earlier one), unless the colony is a piece of a colony on its
side (under FRAGMENT x the largest's area, or interleaving it: `interleaved`), which rides along as a
fragment; so does an earlier colony whose joining would leave the fused colony under FUSED_MASS x its
parents' area together. A born and a dead colony of one class that lie on each other become one 1 -> 1 match.
"""
from __future__ import annotations

import numpy as np

from core.change.matching import FRAGMENT, INTERLEAVE, near_fractions
from core.change.registration import sample_surface

HELD_ON = 0.8        # share of the colony's surface on the other survey's mesh (true recruits and deaths: <= 0.78 on small seeds 0-2)
HELD_CORAL = 0.3     # share of that surface the other survey labels coral (true recruits and deaths: <= 0.09 where on >= 0.8)
REJOIN_NEAR = 0.2    # share of the colony's points within tol of its partner's
FUSED_MASS = 0.9     # a fused colony's area over its parents' together, at least
N_POINTS = 2000


def held_by_other(own_mesh, other_index, face_ids: np.ndarray, rng: np.random.Generator,
                  delta: float) -> tuple[float, float]:
    """(share of the colony's surface within delta of the other mesh, share of those points the other
    survey labels coral) for facets face_ids of own_mesh; other_index a `SurfaceIndex` in the same frame."""
    p = sample_surface(own_mesh, face_ids, N_POINTS, rng)
    if len(p) == 0:
        return 0.0, 0.0
    d, f = other_index.closest(p)
    on = d < delta
    labels = other_index.mesh.face_labels
    if not on.any() or labels is None:
        return float(on.mean()), 0.0
    return float(on.mean()), float(np.mean(labels[f[on]] != 0))


def _retype(t: dict) -> None:
    a, b = t["a"], t["b"]
    t["type"] = ("born" if not a else "dead" if not b else "fission" if len(a) == 1 and len(b) > 1
                 else "fusion" if len(a) > 1 else t["type"])


def rejoin_held(transitions: list[dict], points_a: list[np.ndarray], points_b: list[np.ndarray],
                class_a: np.ndarray, class_b: np.ndarray, area_a: np.ndarray, area_b: np.ndarray,
                held: dict[tuple[str, int], tuple[float, float]], tol: float) -> list[dict]:
    """transitions ({"type", "a", "b"} in colony indices, as `classify_links` gives) with each born or dead
    colony that `held[(side, index)]` (from `held_by_other`) says the other survey holds moved into the
    transition of its best partner (module docstring). 1 -> 1 transitions that gain a member lose their
    same/grow/shrink type; the caller classifies those left 1 -> 1."""
    out = [dict(t) for t in transitions]
    drop = set()
    singles = [n for n, t in enumerate(out) if t["type"] in ("born", "dead") and len(t["a"]) + len(t["b"]) == 1]
    for n in singles:
        if n in drop:
            continue
        t = out[n]
        side, other = ("b", "a") if t["b"] else ("a", "b")
        k = t[side][0]
        on, coral = held.get((side, k), (0.0, 0.0))
        if on < HELD_ON or coral < HELD_CORAL:
            continue
        own_pts, other_pts = (points_b, points_a) if side == "b" else (points_a, points_b)
        own_cls, other_cls = (class_b, class_a) if side == "b" else (class_a, class_b)
        cand = [(x, m) for m, u in enumerate(out) if m != n and m not in drop for x in u[other]
                if other_cls[x] == own_cls[k]]
        if not cand or len(own_pts[k]) == 0:
            continue
        near, _ = near_fractions([own_pts[k]], [other_pts[x] for x, _ in cand], tol)
        best = int(np.argmax(near[0]))
        if near[0, best] < REJOIN_NEAR:
            continue
        m = cand[best][1]
        host = out[m]
        areas = area_b if side == "b" else area_a
        mates = host[side]
        piece = False
        if mates:
            big = max(float(areas[x]) for x in mates)
            inter, _ = near_fractions([own_pts[k]], [own_pts[x] for x in mates], tol)
            piece = float(areas[k]) < FRAGMENT * big or float(inter.max()) >= INTERLEAVE
            if side == "a" and host[other]:
                # colonies that fuse keep their tissue: the fused colony is no smaller than most of its
                # parents together, while a piece of one colony in the earlier segmentation adds nothing
                piece |= float(area_b[host["b"]].sum()) < FUSED_MASS * (float(area_a[mates].sum()) + float(areas[k]))
        if piece:
            key = f"fragments_{side}"
            host.setdefault("fragments_a", [])
            host.setdefault("fragments_b", [])
            host[key] = sorted(host[key] + [k])
        else:
            host[side] = sorted(mates + [k])
            if host["type"] in ("born", "dead"):  # a born and a dead colony on each other: one colony
                host["type"] = "same"
            else:
                _retype(host)
        host["rejoined"] = sorted(host.get("rejoined", []) + [f"{side}{k}"])
        drop.add(n)
    return [t for n, t in enumerate(out) if n not in drop]
