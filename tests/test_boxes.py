"""Axis-aligned 3D boxes' corners and edges (core/boxes.py), as the thesis protocol projects them and the CLI draws them."""
import numpy as np

from core.boxes import AABB_EDGES, aabb_corners


def test_corners_are_the_box_s_and_the_edges_join_neighbours():
    boxes = np.array([[0.0, 0.0, 0.0, 1.0, 2.0, 3.0], [-5.0, 1.0, 2.0, -4.0, 1.5, 2.25]])
    cor = aabb_corners(boxes)
    assert cor.shape == (2, 8, 3)
    for b, c in zip(boxes, cor):
        assert {tuple(p) for p in c} == {(x, y, z) for x in (b[0], b[3]) for y in (b[1], b[4]) for z in (b[2], b[5])}
        d = c[AABB_EDGES[:, 1]] - c[AABB_EDGES[:, 0]]
        assert ((d != 0).sum(axis=1) == 1).all()  # an edge moves along one axis
        np.testing.assert_allclose(np.abs(d).sum(), 4 * (b[3:] - b[:3]).sum())  # the 12 edges: 4 of each side
    assert len({tuple(sorted(e)) for e in AABB_EDGES.tolist()}) == 12
