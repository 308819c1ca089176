"""Edit operations on colonies (core/review/ops.py) on hand-built scenes with known answers."""
from __future__ import annotations

import numpy as np
import pytest

from core.errors import InputError
from core.lifting.measure import measure_colony
from core.lifting.outline import facet_outline, ground_coordinates, outline_measurements
from core.pipeline import run_pipeline
from core.review.ops import colony_from_faces, lift_box, merge, reshape, split_by_faces, split_by_line
from test_lifting_helpers import POSITIONS, TWO_BLOBS, grid_mesh, make_survey, nadir_cameras, oracle_boxes

UP = np.array([0.0, 0.0, 1.0])


def _expected(mesh, faces, n_views=0) -> dict:
    want = measure_colony(mesh, np.unique(faces), UP, n_views)
    want.update(outline_measurements(mesh, np.unique(faces), UP))
    return want


def _same_measurements(got: dict, want: dict) -> None:
    assert set(want) <= set(got)
    for k, v in want.items():
        if isinstance(v, float) and np.isnan(v):
            assert np.isnan(got[k]), k
        else:
            assert got[k] == v, k


def _flat_grid(n=20):
    """Flat n x n cells over [0, 1]^2: cell (i, j) has faces i*n + j and n*n + i*n + j (see grid_mesh)."""
    return grid_mesh(n, 1.0)


def _cells(n, i0, i1, j0, j1) -> np.ndarray:
    """Faces of cells with rows i0..i1-1 (y) and columns j0..j1-1 (x)."""
    ij = np.array([(i, j) for i in range(i0, i1) for j in range(j0, j1)])
    cell = ij[:, 0] * n + ij[:, 1]
    return np.sort(np.concatenate([cell, n * n + cell]))


def test_colony_from_faces_measures_like_the_pipeline():
    survey, dets = make_survey(TWO_BLOBS, POSITIONS)
    cols = run_pipeline(survey, dets, "consensus", up=UP)
    assert cols
    for c in cols:
        got = colony_from_faces(survey.mesh, c.face_ids, c.class_id, c.class_name, UP, colony_id=c.id,
                                score=c.score, image_ids=c.image_ids)
        np.testing.assert_array_equal(got.face_ids, c.face_ids)
        np.testing.assert_allclose(got.box, c.box)
        pipeline_own = {k: v for k, v in c.measurements.items() if k not in ("n_seen_views", "n_detected_views")}
        _same_measurements(got.measurements, pipeline_own)


def test_merge_is_the_union_measured_by_measure_colony():
    n = 20
    mesh = _flat_grid(n)
    a = colony_from_faces(mesh, _cells(n, 2, 8, 2, 6), 1, "A", UP, colony_id=4, score=0.4, image_ids=[1, 2],
                          detection_indices=[7])
    b = colony_from_faces(mesh, _cells(n, 2, 8, 6, 12), 2, "B", UP, colony_id=9, score=0.7, image_ids=[2, 5],
                          detection_indices=[3, 8])
    m = merge(mesh, [a, b], UP)
    union = _cells(n, 2, 8, 2, 12)
    np.testing.assert_array_equal(m.face_ids, union)
    _same_measurements(m.measurements, _expected(mesh, union, n_views=3))
    # the union covers the rectangle of 6 x 10 cells of 1/20; the measured outline rounds its corners by
    # under a facet (core/lifting/outline.py), so it is the rectangle's within 5 %
    assert facet_outline(mesh, union, UP).area == pytest.approx(60 / 400)
    assert m.measurements["outline_area"] == pytest.approx(60 / 400, rel=0.05)
    assert 0.9 * 2 * (6 + 10) / 20 <= m.measurements["perimeter"] <= 2 * (6 + 10) / 20
    assert m.id == -1 and m.score == 0.7
    assert (m.class_id, m.class_name) == (2, "B")  # the larger colony's class
    assert m.image_ids.tolist() == [1, 2, 5] and m.detection_indices.tolist() == [3, 7, 8]
    m2 = merge(mesh, [a, b], UP, class_id=5, class_name="E")
    assert (m2.class_id, m2.class_name) == (5, "E")
    with pytest.raises(InputError, match="two or more"):
        merge(mesh, [a], UP)
    with pytest.raises(InputError, match="given twice"):
        merge(mesh, [a, a], UP)


def test_split_by_line_across_a_grid():
    n = 20
    mesh = _flat_grid(n)
    block = _cells(n, 4, 14, 4, 16)  # x in [0.2, 0.8], y in [0.2, 0.7]
    c = colony_from_faces(mesh, block, 3, "C", UP, colony_id=2, score=0.5, image_ids=[4])
    # a straight line x = 0.5 (ground coordinates of up = +z are a rotation of x, y: map the line through them)
    world = np.array([[0.5, -1.0, 0.0], [0.5, 2.0, 0.0]])
    parts = split_by_line(mesh, c, ground_coordinates(world, UP), UP)
    assert len(parts) == 2
    cen = mesh.face_centroids
    left, right = _cells(n, 4, 14, 4, 10), _cells(n, 4, 14, 10, 16)
    got = sorted((p.face_ids.tolist() for p in parts), key=lambda f: cen[f[0], 0])
    assert got == [left.tolist(), right.tolist()]
    for p in parts:
        assert (p.class_id, p.score, p.image_ids.tolist(), p.id) == (3, 0.5, [4], -1)
        _same_measurements(p.measurements, _expected(mesh, p.face_ids, n_views=1))
    # a line drawn only part way across is extended along its end segments
    short = ground_coordinates(np.array([[0.5, 0.45, 0.0], [0.5, 0.5, 0.0]]), UP)
    got2 = sorted((p.face_ids.tolist() for p in split_by_line(mesh, c, short, UP)), key=lambda f: cen[f[0], 0])
    assert got2 == got
    # a U-shaped cut around the lower middle: the pocket is one side, the rest (two pieces joined
    # above it) the other
    u = ground_coordinates(np.array([[0.4, 0.0, 0], [0.4, 0.4, 0], [0.6, 0.4, 0], [0.6, 0.0, 0]]), UP)
    pocket = _cells(n, 4, 8, 8, 12)
    parts = split_by_line(mesh, c, u, UP)
    sets = sorted((p.face_ids.tolist() for p in parts), key=len)
    assert sets[0] == pocket.tolist()
    assert sets[1] == np.setdiff1d(block, pocket).tolist()


def test_split_by_line_refuses_a_line_beside_the_colony():
    n = 20
    mesh = _flat_grid(n)
    c = colony_from_faces(mesh, _cells(n, 4, 14, 4, 16), 3, "C", UP, colony_id=2)
    beside = ground_coordinates(np.array([[0.9, 0.0, 0.0], [0.9, 1.0, 0.0]]), UP)
    with pytest.raises(InputError, match="one side") as e:
        split_by_line(mesh, c, beside, UP)
    assert e.value.source == "edit" and e.value.element == "cut"
    for bad in ([[0.1, 0.2]], [[0.1, 0.2], [0.1, 0.2]], [[0.0, np.nan], [1.0, 1.0]], [[1, 2, 3], [4, 5, 6]], "x"):
        with pytest.raises(InputError):
            split_by_line(mesh, c, bad, UP)


def test_split_by_faces_validates_parts():
    n = 20
    mesh = _flat_grid(n)
    block = _cells(n, 4, 14, 4, 16)
    c = colony_from_faces(mesh, block, 3, "C", UP, colony_id=2)
    a, b = _cells(n, 4, 14, 4, 9), _cells(n, 4, 14, 9, 16)
    parts = split_by_faces(mesh, c, [a, b], UP)
    assert [p.face_ids.tolist() for p in parts] == [a.tolist(), b.tolist()]
    _same_measurements(parts[0].measurements, _expected(mesh, a))
    # facets in no part belong to no result
    trimmed = split_by_faces(mesh, c, [a[:10], b[:10]], UP)
    assert [len(p.face_ids) for p in trimmed] == [10, 10]
    with pytest.raises(InputError, match="overlap"):
        split_by_faces(mesh, c, [a, np.r_[b, a[:1]]], UP)
    with pytest.raises(InputError, match="not part of colony 2"):
        split_by_faces(mesh, c, [a, [0]], UP)
    with pytest.raises(InputError, match="two or more"):
        split_by_faces(mesh, c, [block], UP)
    with pytest.raises(InputError, match="no facets"):
        split_by_faces(mesh, c, [a, []], UP)
    with pytest.raises(InputError, match="out of range"):
        split_by_faces(mesh, c, [a, [mesh.n_faces]], UP)
    with pytest.raises(InputError, match="integers"):
        split_by_faces(mesh, c, [a, [1.5]], UP)


def test_reshape_round_trip_keeps_id_and_measures_again():
    n = 20
    mesh = _flat_grid(n)
    block = _cells(n, 4, 10, 4, 10)
    c = colony_from_faces(mesh, block, 1, "A", UP, colony_id=17, score=0.8, image_ids=[3, 4])
    extra = _cells(n, 10, 12, 4, 10)
    grown = reshape(mesh, c, UP, add_faces=extra)
    assert grown.id == 17 and grown.score == 0.8 and grown.class_id == 1
    np.testing.assert_array_equal(grown.face_ids, np.union1d(block, extra))
    _same_measurements(grown.measurements, _expected(mesh, grown.face_ids, n_views=2))
    assert grown.measurements["outline_area"] == pytest.approx(48 / 400, rel=0.05)  # corners rounded, as above
    back = reshape(mesh, grown, UP, remove_faces=extra)
    np.testing.assert_array_equal(back.face_ids, c.face_ids)
    np.testing.assert_allclose(back.box, c.box)
    _same_measurements(back.measurements, c.measurements)
    with pytest.raises(InputError, match="not part of colony 17"):
        reshape(mesh, c, UP, remove_faces=extra)
    with pytest.raises(InputError, match="both added and removed"):
        reshape(mesh, c, UP, add_faces=extra, remove_faces=extra)
    with pytest.raises(InputError, match="removes every facet"):
        reshape(mesh, c, UP, remove_faces=block)
    with pytest.raises(InputError, match="changes nothing"):
        reshape(mesh, c, UP, add_faces=block[:3])
    with pytest.raises(InputError, match="out of range"):
        reshape(mesh, c, UP, add_faces=[-1])


def test_colony_from_faces_refuses_bad_facets():
    mesh = _flat_grid(4)
    with pytest.raises(InputError, match="no facets") as e:
        colony_from_faces(mesh, [], 1, "A", UP)
    assert e.value.source == "edit" and e.value.element == "faces"
    with pytest.raises(InputError, match="out of range"):
        colony_from_faces(mesh, [0, 32], 1, "A", UP)
    with pytest.raises(InputError, match="score"):
        colony_from_faces(mesh, [0, 1], 1, "A", UP, score=1.5)


def test_lift_box_recovers_the_facets_of_a_known_colony():
    blobs = ((1.2, 2.0, 0.45, 0.35, 1), (2.6, 2.2, 0.4, 0.3, 3))
    mesh = grid_mesh(80, 4.0, blobs)
    from core.raycast import RayCaster

    caster = RayCaster(mesh)
    cam = next(iter(nadir_cameras([(2.0, 2.0)]).values()))
    truth = mesh.face_properties["colony"]
    boxes = {k: (cls, box) for k, cls, box in oracle_boxes(mesh, cam)}
    for k, (cx, cy, r, h, cls) in enumerate(blobs):
        got = lift_box(mesh, caster, cam, boxes[k][1], cls, f"class {cls}", UP, image_id=7)
        want = np.flatnonzero(truth == k)
        # every facet claimed is the colony's; the few left out lie on its rim, outside the box's
        # inscribed ellipse (the claim rule of consensus)
        assert np.isin(got.face_ids, want).all()
        missed = np.setdiff1d(want, got.face_ids)
        assert len(missed) <= 0.1 * len(want)
        rim = np.hypot(*(mesh.face_centroids[missed, :2] - [cx, cy]).T) / r
        assert rim.min() >= 0.85, (k, rim.min())
        assert got.class_id == cls and got.image_ids.tolist() == [7] and got.id == -1
        _same_measurements(got.measurements, _expected(mesh, got.face_ids, n_views=1))
    # a box over bare substrate claims nothing of the class
    with pytest.raises(InputError, match="claims no facet"):
        lift_box(mesh, caster, cam, np.array([5.0, 5.0, 40.0, 40.0]), 1, "class 1", UP)
    with pytest.raises(InputError, match="outside"):
        lift_box(mesh, caster, cam, np.array([-5.0, 5.0, 40.0, 40.0]), 1, "class 1", UP)
    with pytest.raises(InputError, match="no area"):
        lift_box(mesh, caster, cam, np.array([50.0, 5.0, 40.0, 40.0]), 1, "class 1", UP)
