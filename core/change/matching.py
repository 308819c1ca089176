"""Colonies of two registered surveys matched in 3D, and the matches classified as TagLab and NOAA do.

Each colony is a cloud of points sampled over its facets' area. Colony a of the first survey and b of the
second (same class) are linked when most of the smaller one lies on the other (within `tol`) and the
link covers a part of the larger one: `near(small -> large) >= MIN_SMALL` and `near(large -> small) >=
MIN_LARGE`. TagLab links a pair on mask overlap >= 0.6 x the smaller region; points on the surface are
the 3D form of that rule, and the second condition keeps a stray fragment lying on a big colony from
reading as a fission.

Connected components of the links give the transitions: 1 -> 0 dead, 0 -> 1 born, 1 -> 1 same / grow /
shrink by the area ratio (grow if A_b > threshold A_a, shrink if A_b < A_a / threshold), 1 -> k fission,
k -> 1 fusion, and k -> m "fusion" (TagLab: fuse wins; NOAA calls it FUSION_FISSION). In a component of
three or more, a colony under FRAGMENT x the area of the largest on its side is taken for a fragment of
the segmentation: it is listed in the transition's fragments_a / fragments_b and does not make the
transition a fission or fusion.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.change.registration import sample_surface
from core.mesh import Mesh

MIN_SMALL = 0.5
MIN_LARGE = 0.1
INTERLEAVE = 0.5            # of the smaller of two colonies of one survey within tol of the other: pieces of one
                            # (colonies that touch share a band of tol; on `tiny` fusing ones reach 0.30)
STRONG = 0.65               # in a component of three or more: a link's smaller colony on the larger
FRAGMENT = 0.15             # of the largest colony on its side of a component
DEFAULT_TOL = 0.03          # mesh units (3 cm on a metric mesh): registration error plus SfM surface noise
DEFAULT_THRESHOLD = 1.05    # TagLab's
POINTS_PER_UNIT2 = 20000    # samples per unit^2 of surface (2 per cm^2 on a metric mesh)
MAX_POINTS = 20000


def colony_points(mesh: Mesh, face_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) points over the facets' area, N proportional to it (at least 50, at most MAX_POINTS)."""
    face_ids = np.asarray(face_ids, dtype=np.int64)
    area = float(mesh.face_areas[face_ids].sum()) if len(face_ids) else 0.0
    n = int(np.clip(area * POINTS_PER_UNIT2, 50, MAX_POINTS)) if len(face_ids) else 0
    return sample_surface(mesh, face_ids, n, rng)


def near_fractions(points_a: list[np.ndarray], points_b: list[np.ndarray], tol: float) -> tuple[np.ndarray, np.ndarray]:
    """near_ab[i, j]: fraction of a_i's points within tol of b_j's; near_ba[i, j]: of b_j's within tol of a_i's."""
    na, nb = len(points_a), len(points_b)
    near_ab, near_ba = np.zeros((na, nb)), np.zeros((na, nb))
    if na == 0 or nb == 0:
        return near_ab, near_ba
    lo_a = np.array([p.min(axis=0) if len(p) else np.full(3, np.inf) for p in points_a]) - tol
    hi_a = np.array([p.max(axis=0) if len(p) else np.full(3, -np.inf) for p in points_a]) + tol
    lo_b = np.array([p.min(axis=0) if len(p) else np.full(3, np.inf) for p in points_b])
    hi_b = np.array([p.max(axis=0) if len(p) else np.full(3, -np.inf) for p in points_b])
    touch = np.all((lo_a[:, None] <= hi_b[None]) & (lo_b[None] <= hi_a[:, None]), axis=2)
    trees_b = {}
    trees_a = {}
    for i, j in zip(*np.nonzero(touch)):
        if j not in trees_b:
            trees_b[j] = cKDTree(points_b[j])
        if i not in trees_a:
            trees_a[i] = cKDTree(points_a[i])
        da, _ = trees_b[j].query(points_a[i], distance_upper_bound=tol)
        db, _ = trees_a[i].query(points_b[j], distance_upper_bound=tol)
        near_ab[i, j] = float(np.mean(np.isfinite(da)))
        near_ba[i, j] = float(np.mean(np.isfinite(db)))
    return near_ab, near_ba


def link_colonies(near_ab: np.ndarray, near_ba: np.ndarray, area_a: np.ndarray, area_b: np.ndarray,
                  class_a: np.ndarray, class_b: np.ndarray) -> list[tuple[int, int]]:
    """Pairs (i, j) of same-class colonies linked by the overlap rule of this module's docstring."""
    links = []
    for i, j in zip(*np.nonzero((near_ab > 0) | (near_ba > 0))):
        if class_a[i] != class_b[j]:
            continue
        small, large = (near_ab[i, j], near_ba[i, j]) if area_a[i] <= area_b[j] else (near_ba[i, j], near_ab[i, j])
        if small >= MIN_SMALL and large >= MIN_LARGE:
            links.append((int(i), int(j)))
    return links


def _components(n_a: int, n_b: int, links: list[tuple[int, int]]) -> list[tuple[list[int], list[int]]]:
    """Connected components of the links: ([indices a], [indices b])."""
    parent = list(range(n_a + n_b))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in links:
        parent[find(i)] = find(n_a + j)
    comps: dict[int, tuple[list, list]] = {}
    for k in range(n_a + n_b):
        side = comps.setdefault(find(k), ([], []))
        (side[0].append(k) if k < n_a else side[1].append(k - n_a))
    return list(comps.values())


def prune_links(links: list[tuple[int, int]], near_ab: np.ndarray, near_ba: np.ndarray, area_a: np.ndarray,
                area_b: np.ndarray) -> list[tuple[int, int]]:
    """The links of a component of three or more colonies, where a segmentation error can join colonies
    that have nothing to do with each other, kept only when they are strong, then split into pairs:

    1. a link whose smaller colony lies less than STRONG on the larger is dropped (a real fission child
       lies on its parent, a fusing colony on the fused one; a spurious piece of one survey's
       segmentation overlaps only partly);
    2. a component of k >= 2 and m >= 2 colonies in which every colony's best partner (by the smaller
       of the two near fractions) is mutual and pairs all of them is k 1 -> 1 matches, not one
       fusion-fission (two neighbours whose boxes overlapped in one survey);
    3. two colonies step 1 left with no link, each the other's best partner, keep their link."""
    n_a, n_b = near_ab.shape
    strength = {(i, j): min(near_ab[i, j], near_ba[i, j]) for i, j in links}

    def small_side(i, j):
        return near_ab[i, j] if area_a[i] <= area_b[j] else near_ba[i, j]

    out = []
    for a, b in _components(n_a, n_b, links):
        comp = [(i, j) for i, j in links if i in a and j in b]
        if len(a) + len(b) <= 2:
            out += comp
            continue
        comp = [(i, j) for i, j in comp if small_side(i, j) >= STRONG]
        for a2, b2 in _components(n_a, n_b, comp):
            sub = [(i, j) for i, j in comp if i in a2 and j in b2]
            if len(a2) >= 2 and len(a2) == len(b2):
                best_a = {i: max((l for l in sub if l[0] == i), key=strength.get) for i in a2}
                best_b = {j: max((l for l in sub if l[1] == j), key=strength.get) for j in b2}
                mutual = [best_a[i] for i in a2 if best_b[best_a[i][1]] == best_a[i]]
                if len(mutual) == len(a2):
                    sub = mutual
            out += sub
        # two colonies the first step left with no link at all, each the other's best partner, are one
        # colony whose segmentation differs (a weak overlap, but nothing else claims either)
        kept_a, kept_b = {i for i, _ in out}, {j for _, j in out}
        orphans = [l for l in links if l[0] in a and l[0] not in kept_a and l[1] not in kept_b]
        for i, j in sorted(orphans, key=strength.get, reverse=True):
            best_i = max((l for l in orphans if l[0] == i), key=strength.get)
            best_j = max((l for l in orphans if l[1] == j), key=strength.get)
            if best_i == best_j == (i, j) and i not in kept_a and j not in kept_b:
                out.append((i, j))
                kept_a.add(i)
                kept_b.add(j)
    return sorted(out)


def interleaved_pieces(n_a: int, n_b: int, links: list[tuple[int, int]], points_a: list[np.ndarray],
                       points_b: list[np.ndarray], area_a: np.ndarray, area_b: np.ndarray,
                       tol: float = DEFAULT_TOL, strength: dict | None = None) -> tuple[set[int], set[int]]:
    """Colonies of one survey that are pieces of another in that survey's segmentation: in a component,
    two colonies on one side whose surfaces interleave (>= INTERLEAVE of the smaller within tol of the
    larger; two colonies cannot hold one surface, while colonies that fuse only touch). Returns, of
    each such pair, the one whose strongest link to the other side is the weaker (`strength[(i, j)]`,
    e.g. the smaller of the link's near fractions; without it, the smaller), on side a and on side b."""
    pieces: tuple[set[int], set[int]] = (set(), set())
    for comp in _components(n_a, n_b, links):
        for side, pts, areas, out in ((comp[0], points_a, area_a, pieces[0]), (comp[1], points_b, area_b, pieces[1])):
            if len(side) < 2:
                continue
            near, _ = near_fractions([pts[k] for k in side], [pts[k] for k in side], tol)
            is_a = side is comp[0]

            def rank(k):  # the weaker member of an interleaved pair is the piece
                own = [v for (i, j), v in (strength or {}).items() if (i if is_a else j) == k]
                return (max(own) if own else 0.0, float(areas[k]))

            for x, i in enumerate(side):
                for y, j in enumerate(side):
                    if x != y and areas[i] <= areas[j] and near[x, y] >= INTERLEAVE:
                        out.add(i if rank(i) <= rank(j) else j)
    return pieces


def classify_links(n_a: int, n_b: int, links: list[tuple[int, int]], area_a: np.ndarray, area_b: np.ndarray,
                   threshold: float = DEFAULT_THRESHOLD, pieces_a: set[int] = frozenset(),
                   pieces_b: set[int] = frozenset()) -> list[dict]:
    """Transitions {"type", "a": [indices], "b": [indices]} from the links' connected components."""
    out = []
    for a, b in _components(n_a, n_b, links):
        frag_a, frag_b = [], []
        if len(a) + len(b) > 2:
            # a member far smaller than the largest on its side is a segmentation fragment, not a colony
            # that fused or split off: it rides along with the transition instead of changing its type
            for side, areas, frag, pieces in ((a, area_a, frag_a, pieces_a), (b, area_b, frag_b, pieces_b)):
                if len(side) > 1:
                    big = max(float(areas[k]) for k in side)
                    frag += [k for k in side if float(areas[k]) < FRAGMENT * big or k in pieces]
            a = [k for k in a if k not in frag_a]
            b = [k for k in b if k not in frag_b]
        if not a:
            kind = "born"
        elif not b:
            kind = "dead"
        elif len(a) == 1 and len(b) == 1:
            r = float(area_b[b[0]]) / max(float(area_a[a[0]]), 1e-300)
            kind = "grow" if r > threshold else "shrink" if r < 1.0 / threshold else "same"
        elif len(a) == 1:
            kind = "fission"
        else:
            kind = "fusion"
        t = {"type": kind, "a": sorted(a), "b": sorted(b)}
        if frag_a or frag_b:
            t["fragments_a"], t["fragments_b"] = sorted(frag_a), sorted(frag_b)
        out.append(t)
    out.sort(key=lambda t: (min(t["a"]) if t["a"] else n_a + min(t["b"]), t["type"]))
    return out


def absorb_pieces(transitions: list[dict], points_a: list[np.ndarray], points_b: list[np.ndarray],
                  class_a: np.ndarray, class_b: np.ndarray, tol: float = DEFAULT_TOL) -> list[dict]:
    """A colony left born or dead whose surface interleaves a colony of its class in its own survey
    (>= INTERLEAVE of it within tol of that one, which takes part in another transition) is a piece of
    that colony in the segmentation, not a recruit or a death: it joins that transition's fragments."""
    owner_a = {i: n for n, t in enumerate(transitions) for i in t["a"]}
    owner_b = {j: n for n, t in enumerate(transitions) for j in t["b"]}
    drop = set()
    for n, t in enumerate(transitions):
        if t["type"] not in ("born", "dead") or len(t["a"]) + len(t["b"]) != 1:
            continue
        side, pts, cls, owner = (("a", points_a, class_a, owner_a) if t["a"] else ("b", points_b, class_b, owner_b))
        k = t[side][0]
        others = [x for x, m in owner.items() if m != n and cls[x] == cls[k] and transitions[m]["type"] not in ("born", "dead")]
        if not others or len(pts[k]) == 0:
            continue
        near, _ = near_fractions([pts[k]], [pts[x] for x in others], tol)
        best = int(np.argmax(near[0]))
        if near[0, best] >= INTERLEAVE:
            host = transitions[owner[others[best]]]
            host.setdefault("fragments_a", [])
            host.setdefault("fragments_b", [])
            host[f"fragments_{side}"] = sorted(host[f"fragments_{side}"] + [k])
            drop.add(n)
    return [t for n, t in enumerate(transitions) if n not in drop]
