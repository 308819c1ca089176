"""TagLab project export read back by a reader written from TagLab's format; mesh PLY with per-face ids."""
from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from shapely.geometry import Polygon

from core.change.registration import apply
from core.evaluation.truth3d import truth_colonies
from core.exchange.export import face_ids_of, taglab_export, write_mesh_ply
from core.exchange.ortho import OrthoGrid
from core.exchange.taglab import area_cm2, read_taglab_project, region_from_polygon
from core.errors import InputError
from core.io.ply import read_ply
from core.survey import load_survey


def _true_colonies(survey):
    cols = truth_colonies(survey.truth)
    for c, rec in zip(cols, survey.truth.colonies):
        c.id = int(rec["id"])
    return cols


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from core.synth import generate_survey
    from core.synth.evolve import evolve_survey

    root = tmp_path_factory.mktemp("taglab")
    generate_survey("tiny", 0, root / "a", progress=False)
    evolve_survey(root / "a", 2.0, 3, root / "b")
    a, b = load_survey(root / "a"), load_survey(root / "b")
    m = np.array(json.loads((root / "b" / "truth" / "misregistration.json").read_text())["world_to_survey"])
    trans = json.loads((root / "b" / "truth" / "transitions.json").read_text())["transitions"]
    summary = taglab_export(root / "p.zip", [a, b], [_true_colonies(a), _true_colonies(b)],
                            ["2025-01-01", "2027-01-01"], ["a", "b"], [np.linalg.inv(m)], [trans], res=0.01)
    return root, a, b, trans, summary


def test_region_of_a_square_follows_taglab_pixel_conventions():
    grid = OrthoGrid((0.0, 0.0, 1.0), 0.0, 1.0, 0.01, 100, 100)
    sq = Polygon([(0.2, 0.2), (0.6, 0.2), (0.6, 0.6), (0.2, 0.6)], [[(0.3, 0.3), (0.4, 0.3), (0.4, 0.4), (0.3, 0.4)]])
    r = region_from_polygon(sq, grid, 7, "Orbicella", (1, 2, 3), "colony 7")
    c = np.array(r["contour"])
    # ground x 0.2 is the left edge of pixel 20, whose centre is at 20 in TagLab's frame: 19.5
    assert c[:, 0].min() == pytest.approx(19.5) and c[:, 1].min() == pytest.approx(39.5)
    assert r["bbox"] == [int(39.5 - 4), int(19.5 - 4), 48, 48]
    assert r["perimeter"] == pytest.approx(4 * 40 + 4 * 10)
    assert abs(r["area"] - (40 * 40 - 10 * 10)) / 1500 < 0.1  # pixel mask with rounded vertices


def test_project_round_trips_through_the_reader(exported):
    root, a, b, trans, summary = exported
    got = read_taglab_project(root / "p.zip")
    maps = got["maps"]
    assert list(maps) == ["map1", "map2"] and maps["map1"]["date"] == "2025-01-01"
    assert maps["map1"]["mm_per_px"] == pytest.approx(10.0)
    assert maps["map1"]["image"].shape == (maps["map1"]["height"], maps["map1"]["width"], 3)
    assert maps["map1"]["image"].std() > 5  # sampled from the survey images, not blank
    ids_a = {c["id"] for c in a.truth.colonies}
    assert set(maps["map1"]["regions"]) <= ids_a and len(maps["map1"]["regions"]) >= len(ids_a) - 2
    # TagLab's area in cm^2 agrees with the colony's planar area (m^2 * 1e4)
    true_planar = {c["id"]: c["planar_area"] for c in a.truth.colonies}
    big = [k for k, r in maps["map1"]["regions"].items() if true_planar[k] > 0.05]
    assert big
    for k in big:
        r = maps["map1"]["regions"][k]
        cm2 = area_cm2(r["area_px"], maps["map1"]["mm_per_px"])
        assert abs(cm2 - 1e4 * true_planar[k]) / (1e4 * true_planar[k]) < 0.15, k
        assert Polygon(r["contour"]).is_valid
    rows = got["correspondences"]["map1-map2"]
    actions = {row[6] for row in rows}
    assert {"born", "dead"} <= actions
    assert {"split", "fuse"} <= {row[7] for row in rows}
    fission = next(t for t in trans if t["type"] == "fission")
    split_rows = [row for row in rows if row[7] == "split"]
    assert {row[2] for row in split_rows if row[1] == fission["a"][0]} == set(fission["b"])
    # survey b's outlines are drawn in survey a's frame: a "same" colony's region lands on the same pixels
    same = [t["a"][0] for t in trans if t["type"] == "same" and t["a"][0] in maps["map1"]["regions"]
            and t["a"][0] in maps["map2"]["regions"]]
    assert same
    for k in same:
        ca, cb = (np.array(maps[m]["regions"][k]["centroid"]) for m in ("map1", "map2"))
        assert np.linalg.norm(ca - cb) < 1.5  # pixels (1 cm each)
    assert summary["regions"] == sum(len(m["regions"]) for m in maps.values())


def _rewrite(src, dst, change):
    with zipfile.ZipFile(src) as z:
        files = {n: z.read(n) for n in z.namelist()}
    data = json.loads(files["project.json"])
    change(data)
    files["project.json"] = json.dumps(data).encode()
    with zipfile.ZipFile(dst, "w") as z:
        for n, v in files.items():
            z.writestr(n, v)


@pytest.mark.parametrize("change, field", [
    (lambda d: d.update(version="1"), "top level"),
    (lambda d: d["images"][0].update(acquisition_date="01/02/2025"), "acquisition_date"),
    (lambda d: d["images"][0]["annotations"]["regions"][1].update(id=d["images"][0]["annotations"]["regions"][0]["id"]), ".id"),
    (lambda d: d["images"][0]["annotations"]["regions"][0].pop("perimeter"), "perimeter"),
    (lambda d: d["correspondences"]["map1-map2"]["correspondences"].append([-1, 9999, -1, 1.0, 0.0, "x", "dead", "none"]), "correspondences"),
    (lambda d: d["images"][1].update(width=5), "width"),
])
def test_reader_rejects_what_taglab_would(exported, tmp_path, change, field):
    root = exported[0]
    _rewrite(root / "p.zip", tmp_path / "bad.zip", change)
    with pytest.raises(InputError) as e:
        read_taglab_project(tmp_path / "bad.zip")
    assert field in str(e.value)


def test_mesh_ply_carries_colony_and_track_ids(exported, tmp_path):
    _, a, _, _, _ = exported
    cols = _true_colonies(a)
    track = {c.id: 100 + c.id for c in cols}
    write_mesh_ply(tmp_path / "m.ply", a.mesh, cols, track)
    ply = read_ply(tmp_path / "m.ply")
    assert np.array_equal(ply.face["colony_id"], a.truth.face_colony)
    expect = np.where(a.truth.face_colony >= 0, a.truth.face_colony + 100, -1)
    assert np.array_equal(ply.face["track_id"], expect)
    assert np.array_equal(ply.face["label"], a.mesh.face_labels)
    colony, _ = face_ids_of(a.mesh.n_faces, cols)
    assert (colony >= 0).sum() == (a.truth.face_colony >= 0).sum()
    assert np.allclose(apply(np.eye(4), a.mesh.vertices[:3]), a.mesh.vertices[:3])
