"""Planar outlines of colonies: hand-built discs, annuli and domes with known areas and perimeters."""
from __future__ import annotations

import numpy as np
import pytest

from core.lifting.measure import measure_colony
from core.lifting.outline import (add_outlines, colony_outline, outline_from_json, outline_measurements,
                                  outline_to_json)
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


def test_synthetic_colonies_outline_area_agrees_with_rasterised_planar_area(tmp_path_factory):
    from core.survey import load_survey
    from core.synth import generate_survey

    root = tmp_path_factory.mktemp("tiny")
    generate_survey("tiny", 0, root, progress=False)
    survey = load_survey(root)
    fc = survey.truth.face_colony
    for rec in survey.truth.colonies:
        faces = np.flatnonzero(fc == rec["id"])
        m = outline_measurements(survey.mesh, faces, UP)
        planar = measure_colony(survey.mesh, faces, UP)["planar_area"]
        assert abs(m["outline_area"] - planar) / planar < 0.02, rec["id"]
        assert m["perimeter"] >= 2 * np.sqrt(np.pi * m["outline_area"]) * 0.999  # isoperimetric bound
