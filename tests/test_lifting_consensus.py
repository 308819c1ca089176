"""Consensus internals and the fast refine helpers (hand-built scenes with known answers)."""
from __future__ import annotations

import numpy as np

from core.boxes import iou_3d
from core.lifting.consensus import ConsensusParams, _constrained_union
from core.lifting.refine import faces_in_box
from test_lifting_helpers import POSITIONS, grid_mesh, make_survey


def test_faces_in_box_matches_brute_force():
    mesh = grid_mesh(40, 4.0, ((1.5, 2.0, 0.6, 0.4, 1), (3.0, 1.0, 0.5, 0.3, 1), (2.5, 3.0, 0.4, 0.3, 2)))
    rng = np.random.default_rng(0)
    cen = mesh.face_centroids
    for _ in range(40):
        lo = rng.uniform(-0.5, 4.0, 3)
        hi = lo + rng.uniform(0.0, 2.5, 3)
        lo[2], hi[2] = -1.0, 1.0 if rng.random() < 0.5 else 0.2
        box = np.r_[lo, hi]
        for cls in (1, 2, 5, None):
            of_class = np.ones(mesh.n_faces, bool) if cls is None else mesh.face_labels == cls
            want = np.flatnonzero(of_class & np.all((cen >= lo) & (cen <= hi), axis=1))
            np.testing.assert_array_equal(faces_in_box(mesh, box, cls), want)
    assert faces_in_box(mesh, np.r_[10, 10, 0, 11, 11, 1.0], 1).size == 0


def _bfs_components(mesh, ids) -> list[list[int]]:
    """Second implementation: breadth-first search over shared edges, in pure Python."""
    ids = set(int(i) for i in ids)
    by_edge: dict[tuple[int, int], list[int]] = {}
    for f in ids:
        a, b, c = (int(v) for v in mesh.faces[f])
        for e in ((a, b), (b, c), (c, a)):
            by_edge.setdefault(tuple(sorted(e)), []).append(f)
    nbrs: dict[int, set[int]] = {f: set() for f in ids}
    for fs in by_edge.values():
        for f in fs:
            nbrs[f].update(g for g in fs if g != f)
    seen, comps = set(), []
    for f in sorted(ids):
        if f in seen:
            continue
        stack, comp = [f], []
        seen.add(f)
        while stack:
            x = stack.pop()
            comp.append(x)
            for y in nbrs[x] - seen:
                seen.add(y)
                stack.append(y)
        comps.append(sorted(comp))
    comps.sort(key=lambda c: (-len(c), c[0]))
    return comps


def test_mesh_connected_components_match_breadth_first_search():
    mesh = grid_mesh(30, 3.0)
    rng = np.random.default_rng(1)
    for frac in (0.05, 0.3, 0.7):
        ids = np.flatnonzero(rng.random(mesh.n_faces) < frac)
        got = mesh.connected_components(ids)
        assert [c.tolist() for c in got] == _bfs_components(mesh, ids)
        n, lab = mesh.component_labels(np.unique(ids))
        assert n == len(got) and lab.shape == ids.shape
    assert mesh.connected_components([]) == []
    assert [c.tolist() for c in mesh.connected_components([7])] == [[7]]


def test_constrained_union_never_joins_two_detections_of_one_view():
    # detections 0, 1 in image 10 (two neighbours); 2 in image 11 links to both, 3 in image 12 to 1 only
    image_ids = np.array([10, 10, 11, 12])
    i, j, w = np.array([0, 1, 1]), np.array([2, 2, 3]), np.array([0.9, 0.6, 0.8])
    lab = _constrained_union(4, image_ids, i, j, w)
    assert lab[0] == lab[2]  # strongest link first
    assert lab[1] == lab[3] and lab[1] != lab[0]
    # without a same-view conflict the links chain as plain union-find
    lab = _constrained_union(4, np.array([1, 2, 3, 4]), i, j, w)
    assert len(set(lab.tolist())) == 1


def test_consensus_splits_overlapping_same_class_neighbours():
    """Two same-class blobs overlapping (one label component; their boxes overlap in every view): two
    boxes in one image are two colonies, so consensus finds both, each mostly one true colony."""
    from core.pipeline import run_pipeline

    blobs = ((1.6, 2.0, 0.5, 0.4, 1), (2.4, 2.0, 0.5, 0.35, 1))
    survey, dets = make_survey(blobs, POSITIONS)
    truth = np.array([c["aabb"] for c in survey.truth.colonies])
    cols = run_pipeline(survey, dets, "consensus")
    assert len(cols) == 2
    iou = iou_3d(np.array([c.box for c in cols]), truth)
    assert sorted(iou.argmax(axis=1).tolist()) == [0, 1]
    assert (iou.max(axis=1) > 0.6).all()
    col = survey.mesh.face_properties["colony"]
    for c in cols:
        _, cnt = np.unique(col[c.face_ids], return_counts=True)
        assert cnt.max() / cnt.sum() > 0.85
    plain = run_pipeline(survey, dets, "consensus", consensus_params=ConsensusParams(one_per_view=False))
    assert 1 <= len(plain) <= 2  # the switch runs (this scene is easy enough for plain union-find too)


def test_label_components_cache_follows_label_changes():
    from core.lifting.consensus import label_components

    mesh = grid_mesh(20, 2.0, ((0.7, 1.0, 0.35, 0.2, 1), (1.3, 1.0, 0.35, 0.2, 1)))
    a = label_components(mesh)
    assert len(np.unique(a[a >= 0])) == 1  # the two touching blobs form one label component
    assert label_components(mesh) is a
    mesh.face_labels[mesh.face_centroids[:, 0] > 1.0] = 0  # relabel in place: the cache must notice
    b = label_components(mesh)
    assert b is not a and (b[mesh.face_centroids[:, 0] > 1.0] == -1).all()
