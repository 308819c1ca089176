"""Mesh evidence over box edges in consensus: the relief trim (core/lifting/relief.py) and the claim region of
a box cut by the image border (consensus.in_claim_region)."""
import numpy as np
from scipy.sparse import csgraph

from core.lifting.consensus import in_claim_region
from core.lifting.relief import _ground_heights, _prepared, trim_to_relief
from core.mesh import Mesh

UP = np.array([0.0, 0.0, 1.0])


def grid_mesh(n: int = 20, h: float = 0.05, bump=None) -> Mesh:
    """An n x n grid of 2n^2 triangles of edge h on z = 0; bump(x, y) -> z raises vertices."""
    xs = np.arange(n + 1) * h
    x, y = np.meshgrid(xs, xs, indexing="ij")
    z = np.zeros_like(x) if bump is None else bump(x, y)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    k = lambda i, j: i * (n + 1) + j  # noqa: E731
    faces = []
    for i in range(n):
        for j in range(n):
            faces += [[k(i, j), k(i + 1, j), k(i + 1, j + 1)], [k(i, j), k(i + 1, j + 1), k(i, j + 1)]]
    return Mesh(v, np.array(faces))


def test_trim_peels_a_bled_flat_rim_and_keeps_the_mound():
    mound = lambda x, y: 0.4 * np.clip(1 - ((x - 0.5) ** 2 + (y - 0.5) ** 2) / 0.2 ** 2, 0, None)  # noqa: E731
    m = grid_mesh(bump=mound)
    r = np.linalg.norm(m.face_centroids[:, :2] - 0.5, axis=1)
    raised = m.face_centroids[:, 2] > 0.02
    labels = np.where(r < 0.26, 2, 0)  # the class bled 1-2 facets onto the flat ground around the mound
    m.face_labels = labels
    faces = np.flatnonzero(labels == 2)
    assert (~raised[faces]).sum() > 20
    kept = trim_to_relief(m, faces, UP, height=0.5, flat_cos=0.9, rings=8)
    assert set(np.flatnonzero(raised & (labels == 2))) <= set(kept.tolist())  # the mound stays whole
    assert (~raised[kept]).sum() < 0.2 * (~raised[faces]).sum()  # most of the bled rim is gone
    assert np.array_equal(trim_to_relief(m, faces, UP, 0.5, 0.9, rings=0), faces)


def _trim_over_the_whole_mesh(m, faces, up, height, flat_cos, rings):
    """The trim as it was first written, on (F,) arrays of the whole mesh: the reference."""
    pre = _prepared(m, up)
    adj, f = m.adjacency_matrix, m.n_faces
    ground_like = (_ground_heights(pre, faces) < height * pre["size"]) & (pre["nup"][faces] >= flat_cos)
    if not ground_like.any():
        return faces
    keep = np.zeros(f, dtype=bool)
    keep[faces] = True
    cand = np.zeros(f, dtype=bool)
    cand[faces[ground_like]] = True
    deg = np.diff(adj.indptr)
    for _ in range(rings):
        rows = np.flatnonzero(cand & keep)
        if rows.size == 0:
            break
        on_outline = adj[rows] @ keep.astype(np.int64) < np.maximum(deg[rows], 3)
        if not on_outline.any():
            break
        keep[rows[on_outline]] = False
    out = np.flatnonzero(keep)
    return out if out.size >= 0.25 * faces.size else faces


def test_adjacency_rows_and_component_labels_match_the_sparse_slices():
    rng = np.random.default_rng(3)
    m = grid_mesh(12)
    for trial in range(20):
        faces = np.unique(rng.choice(m.n_faces, size=int(rng.integers(2, 120)), replace=False))
        cnt, nb, w = m.adjacency_rows(faces)
        sub = m.adjacency_matrix[faces]
        np.testing.assert_array_equal(cnt, np.diff(sub.indptr))
        np.testing.assert_array_equal(nb, sub.indices)
        np.testing.assert_array_equal(w, sub.data)
        # the components by scipy on the (K, K) sub-graph sliced both ways: the reference labelling
        ref_n, ref = csgraph.connected_components(m.adjacency_matrix[faces][:, faces], directed=False)
        n, lab = m.component_labels(faces)
        assert n == ref_n and np.array_equal(lab, ref)
    assert n > 1  # the random sets do fall apart


def test_the_trim_works_on_the_set_alone_and_matches_the_whole_mesh_version():
    rng = np.random.default_rng(7)
    bumps = lambda x, y: 0.15 * np.sin(9 * x) * np.cos(7 * y) + 0.02 * rng.normal(size=x.shape)  # noqa: E731
    m = grid_mesh(40, bump=bumps)
    m.face_labels = np.where(rng.random(m.n_faces) < 0.6, 0, 2)
    changed = 0
    for trial in range(60):
        c = rng.uniform(0, 2.0, 2)
        r = np.linalg.norm(m.face_centroids[:, :2] - c, axis=1)
        faces = np.flatnonzero(r < rng.uniform(0.1, 0.8))  # sets that reach the mesh's border too
        for rings in (1, 3, 8):
            want = _trim_over_the_whole_mesh(m, faces, UP, 0.5, 0.6, rings)
            got = trim_to_relief(m, faces, UP, 0.5, 0.6, rings)
            np.testing.assert_array_equal(got, want)
            changed += len(got) < len(faces)
    assert changed > 30  # the trims compared do peel facets


def test_trim_keeps_an_encrusting_colony_that_is_low_and_flat_all_over():
    m = grid_mesh()
    r = np.linalg.norm(m.face_centroids[:, :2] - 0.5, axis=1)
    m.face_labels = np.where(r < 0.25, 3, 0)
    faces = np.flatnonzero(m.face_labels == 3)
    assert np.array_equal(trim_to_relief(m, faces, UP, 0.5, 0.9, rings=64), faces)


def test_claim_region_runs_past_a_border_cut_side_only():
    box = np.array([100.0, 900.0, 200.0, 1000.0])  # its bottom side lies on the border of a 1000 px image
    centre, half = 0.5 * (box[:2] + box[2:]), 0.5 * (box[2:] - box[:2])
    below, above = np.array([[150.0, 1150.0]]), np.array([[150.0, 760.0]])
    cut = np.array([False, False, False, True])
    assert not in_claim_region(below, box, centre, half, cut, 0.0)[0]
    assert in_claim_region(below, box, centre, half, cut, 3.0)[0]
    assert not in_claim_region(above, box, centre, half, cut, 3.0)[0]  # the uncut top side still ends there
    assert not in_claim_region(np.array([[130.0, 1420.0]]), box, centre, half, cut, 3.0)[0]  # past the reach
    assert not in_claim_region(np.array([[np.nan, np.nan]]), box, centre, half, cut, 3.0)[0]


def test_ground_heights_asked_piecemeal_are_those_of_one_query_over_every_facet():
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(2)
    m = grid_mesh(30, bump=lambda x, y: 0.1 * np.sin(8 * x + 3 * y))
    m.face_labels = np.where(rng.random(m.n_faces) < 0.5, 0, 3)
    sub = np.flatnonzero(m.face_labels == 0)
    pre = _prepared(m, UP)
    local = pre["local"]  # centroids in the (horizontal, horizontal, up) frame
    _, j = cKDTree(local[sub, :2]).query(local[:, :2], k=8)
    want = local[:, 2] - np.median(local[sub, 2][j], axis=1)
    order = rng.permutation(m.n_faces)
    got = np.concatenate([_ground_heights(pre, order[a:a + 97]) for a in range(0, m.n_faces, 97)])
    np.testing.assert_array_equal(got, want[order])
    assert np.isnan(pre["height"]).sum() == 0 and np.ptp(want) > 0.05
