"""Planar outlines of colonies: hand-built discs, annuli and domes with known areas and perimeters."""
from __future__ import annotations

import numpy as np
import pytest

from core.lifting.measure import measure_colony
from core.lifting.outline import (MIN_HOLE_M2, add_outlines, colony_outline, facet_union, ground_coordinates,
                                  min_hole_area, outline_from_json, outline_measurements, outline_to_json)
from core.mesh import Mesh

UP = np.array([0.0, 0.0, 1.0])


def polar_mesh(r_in: float, r_out: float, n_r: int, n_t: int, height=lambda r: 0.0 * r, centre=(0.0, 0.0)) -> Mesh:
    """A triangulated disc (r_in = 0) or annulus on rings of radii r_in..r_out, z = height(r)."""
    radii = np.linspace(r_in, r_out, n_r + 1)
    t = np.arange(n_t) * 2 * np.pi / n_t
    verts, faces = [], []
    start = 0
    if r_in == 0:
        verts.append([[centre[0], centre[1], float(height(np.array(0.0)))]])
        radii = radii[1:]
        for j in range(n_t):
            faces.append([0, 1 + j, 1 + (j + 1) % n_t])
        start = 1
    for k, r in enumerate(radii):
        verts.append(np.stack([centre[0] + r * np.cos(t), centre[1] + r * np.sin(t), np.full(n_t, height(r))], 1))
    for k in range(len(radii) - 1):
        a = start + k * n_t
        b = a + n_t
        for j in range(n_t):
            j1 = (j + 1) % n_t
            faces += [[a + j, b + j, b + j1], [a + j, b + j1, a + j1]]
    return Mesh(np.concatenate([np.asarray(v, float).reshape(-1, 3) for v in verts]), np.array(faces))


def test_disc_perimeter_and_area_match_circle():
    r = 0.3
    mesh = polar_mesh(0.0, r, 6, 256)
    m = outline_measurements(mesh, np.arange(mesh.n_faces), UP)
    assert abs(m["perimeter"] - 2 * np.pi * r) / (2 * np.pi * r) < 0.02
    assert abs(m["outline_area"] - np.pi * r * r) / (np.pi * r * r) < 0.02
    assert m["n_outline_parts"] == 1
    assert len(m["outline"]["coordinates"][0]) == 1  # no sliver holes between facets


def test_dome_outline_is_its_base_and_agrees_with_rasterised_planar_area():
    r = 0.25
    mesh = polar_mesh(0.0, r, 12, 180, height=lambda q: 0.2 * np.sqrt(np.clip(1 - (q / r) ** 2, 0, None)))
    faces = np.arange(mesh.n_faces)
    m = outline_measurements(mesh, faces, UP)
    planar = measure_colony(mesh, faces, UP)["planar_area"]
    assert abs(m["outline_area"] - planar) / planar < 0.02
    assert abs(m["perimeter"] - 2 * np.pi * r) / (2 * np.pi * r) < 0.02
    surface = mesh.face_areas.sum()
    assert surface > 1.2 * m["outline_area"]  # the 3D surface is larger than its footprint


def test_annulus_keeps_its_hole():
    r0, r1 = 0.1, 0.3
    mesh = polar_mesh(r0, r1, 4, 200)
    poly = colony_outline(mesh, np.arange(mesh.n_faces), UP)
    assert len(poly.geoms) == 1 and len(poly.geoms[0].interiors) == 1
    area = np.pi * (r1 ** 2 - r0 ** 2)
    assert abs(poly.area - area) / area < 0.02
    per = 2 * np.pi * (r0 + r1)
    assert abs(poly.length - per) / per < 0.02
    back = outline_from_json(outline_to_json(poly))
    assert abs(back.area - poly.area) < 1e-6 and len(back.geoms[0].interiors) == 1


def test_two_parts_and_tilted_up():
    a = polar_mesh(0.0, 0.1, 3, 64, centre=(0.0, 0.0))
    b = polar_mesh(0.0, 0.1, 3, 64, centre=(1.0, 0.0))
    mesh = Mesh(np.concatenate([a.vertices, b.vertices]), np.concatenate([a.faces, b.faces + a.n_vertices]))
    m = outline_measurements(mesh, np.arange(mesh.n_faces), UP)
    assert m["n_outline_parts"] == 2
    # the same scene rotated: outline on the rotated ground plane is unchanged
    ang = np.radians(30)
    rot = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]])
    turned = Mesh(mesh.vertices @ rot.T, mesh.faces)
    m2 = outline_measurements(turned, np.arange(mesh.n_faces), rot @ UP)
    assert m2["outline_area"] == pytest.approx(m["outline_area"], rel=1e-6)
    assert m2["perimeter"] == pytest.approx(m["perimeter"], rel=1e-6)


def test_vertical_facets_have_no_footprint_and_add_outlines_fills_colonies():
    wall = Mesh(np.array([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1.0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    m = outline_measurements(wall, np.arange(2), UP)
    assert m["outline_area"] == 0 and m["perimeter"] == 0 and m["outline"]["coordinates"] == []
    from core.lifting.colony import Colony

    disc = polar_mesh(0.0, 0.2, 3, 64)
    cols = [Colony(0, 1, "x", 1.0, np.zeros(6), np.arange(disc.n_faces), [], []),
            Colony(1, 1, "x", 1.0, np.zeros(6), None, [], [])]
    add_outlines(disc, cols, UP)
    assert cols[0].measurements["outline_area"] > 0 and "outline" not in cols[1].measurements


def test_synthetic_colonies_outline_area_agrees_with_rasterised_planar_area(tiny_dir):
    from core.survey import load_survey

    survey = load_survey(tiny_dir)
    fc = survey.truth.face_colony
    hard = {1, 2, 3, 4}  # stony corals; fans, rods and plumes are thinner than tiny's facets from above
    errors = []
    for rec in survey.truth.colonies:
        faces = np.flatnonzero(fc == rec["id"])
        m = outline_measurements(survey.mesh, faces, UP, survey.metres_per_unit)
        planar = measure_colony(survey.mesh, faces, UP)["planar_area"]
        union = facet_union(ground_coordinates(survey.mesh.triangles[faces], UP))
        assert m["perimeter"] >= 2 * np.sqrt(np.pi * m["outline_area"]) * 0.999  # isoperimetric bound
        assert m["perimeter"] <= union.length * 1.05, rec["id"]  # never spikier than the facets' union
        if rec["class_id"] in hard:
            errors.append(abs(m["outline_area"] - planar) / planar)
    # the opening rounds colonies only a few facets across: each within 8 %, the median within 2 %
    assert max(errors) < 0.08 and np.median(errors) < 0.02, errors


def _disc_with_spur(r=0.3, spur=0.25):
    """A disc (polar mesh) and one long thin facet hanging on to its rim by a vertex."""
    disc = polar_mesh(0.0, r, 6, 96)
    v = np.concatenate([disc.vertices, [[r + spur, 0.01, 0.0], [r + spur, -0.01, 0.0]]])
    rim = disc.n_vertices - 96  # first vertex of the outer ring, at angle 0
    f = np.concatenate([disc.faces, [[rim, disc.n_vertices, disc.n_vertices + 1]]])
    return Mesh(v, f)


def test_single_facet_sliver_is_cut_off_but_the_union_keeps_it():
    r = 0.3
    mesh = _disc_with_spur(r)
    faces = np.arange(mesh.n_faces)
    union = facet_union(ground_coordinates(mesh.triangles[faces], UP))
    m = outline_measurements(mesh, faces, UP)
    assert union.length > 2 * np.pi * r + 0.45  # the sliver's two long sides
    assert abs(m["perimeter"] - 2 * np.pi * r) / (2 * np.pi * r) < 0.02
    assert m["n_outline_parts"] == 1


def test_holes_below_the_minimum_are_filled_and_the_minimum_is_in_metres_when_scaled():
    r0, r1 = 0.1, 0.3  # hole area 0.031 u^2, facets ~0.04 u: a hole the mesh resolves
    mesh = polar_mesh(r0, r1, 4, 64)
    faces = np.arange(mesh.n_faces)
    hole = np.pi * r0 ** 2
    assert min_hole_area(0.06) < hole
    assert len(colony_outline(mesh, faces, UP).geoms[0].interiors) == 1  # scale unknown: resolution floor
    # 1 u = 0.1 m: the hole is 3.1e-4 m^2, under MIN_HOLE_M2, so it is no hole
    assert hole * 0.1 ** 2 < MIN_HOLE_M2
    assert len(colony_outline(mesh, faces, UP, metres_per_unit=0.1).geoms[0].interiors) == 0
    # 1 u = 1 m: 314 cm^2 is kept
    assert len(colony_outline(mesh, faces, UP, metres_per_unit=1.0).geoms[0].interiors) == 1


def test_a_missing_facet_is_no_hole():
    mesh = polar_mesh(0.0, 0.3, 6, 96)
    faces = np.delete(np.arange(mesh.n_faces), 96 + 2 * 96 + 10)  # one facet of the second ring
    poly = colony_outline(mesh, faces, UP)
    assert len(poly.geoms) == 1 and len(poly.geoms[0].interiors) == 0
    assert len(facet_union(ground_coordinates(mesh.triangles[faces], UP)).geoms[0].interiors) == 1


def test_thin_upright_fan_keeps_a_thin_outline():
    # a vertical wavy strip 0.6 u long, 0.2 u high: its footprint is far thinner than its facets
    x = np.linspace(0, 0.6, 13)
    y = 0.004 * np.sin(x * 20)
    v = np.concatenate([np.stack([x, y, 0 * x], 1), np.stack([x, y + 0.003, 0 * x + 0.2], 1)])
    n = len(x)
    f = [[i, i + 1, n + i] for i in range(n - 1)] + [[i + 1, n + i + 1, n + i] for i in range(n - 1)]
    mesh = Mesh(v, np.array(f))
    m = outline_measurements(mesh, np.arange(mesh.n_faces), UP)
    assert m["n_outline_parts"] >= 1 and m["outline_area"] > 0
    assert 1.0 < m["perimeter"] < 1.6  # about twice its length


def test_a_colony_of_single_slivers_still_has_an_outline():
    # two separate thin facets: each a sliver, together a colony whose outline must not vanish
    v = np.array([[0, 0, 0], [0.3, 0.01, 0], [0.3, -0.01, 0], [1, 0, 0], [1.3, 0.01, 0], [1.3, -0.01, 0.0]])
    mesh = Mesh(v, np.array([[0, 1, 2], [3, 4, 5]]))
    m = outline_measurements(mesh, np.arange(2), UP)
    assert m["outline_area"] > 0 and m["perimeter"] > 0
