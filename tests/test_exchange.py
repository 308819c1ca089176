"""TagLab project export read back by a reader written from TagLab's format; mesh PLY with per-face ids."""
from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from shapely.geometry import MultiPolygon, Polygon

from core.change.registration import apply
from core.evaluation.truth3d import truth_colonies
from core.exchange.export import taglab_export, write_mesh_ply
from core.exchange.facets import face_ids_of
from core.exchange.ortho import OrthoGrid
from core.exchange import taglab as tl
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
def exported(tmp_path_factory, synth_cache, tiny_dir):
    root = tmp_path_factory.mktemp("taglab")
    (root / "a").symlink_to(tiny_dir)
    (root / "b").symlink_to(synth_cache.evolved(tiny_dir, 2.0, 3))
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
    # ground x 0.2 is the left edge of pixel 20, whose centre is at 20 in TagLab's frame: the outline is at
    # 19.5, the contour half a pixel in
    assert c[:, 0].min() == pytest.approx(20) and c[:, 1].min() == pytest.approx(40)
    assert r["bbox"] == [40 - 4, 20 - 4, 39 + 8, 39 + 8]
    assert r["perimeter"] == pytest.approx(4 * 40 + 4 * 10) and r["area"] == pytest.approx(1500)
    # the contour is inset half a pixel onto the boundary pixels' centres (20..59), the hole's ring as far out
    # (30..39): TagLab's fillPoly takes in 40 x 40 pixels and clears 10 x 10, by hand 1500, the outline's area
    c, h = np.array(r["contour"]), np.array(r["inner contours"][0])
    assert (c.min(axis=0).tolist(), c.max(axis=0).tolist()) == ([20, 40], [59, 79])
    assert (h.min(axis=0).tolist(), h.max(axis=0).tolist()) == ([30, 60], [39, 69])
    assert tl.taglab_mask(c, [h], r["bbox"]).sum() == 1500


@pytest.mark.parametrize("mm", [2, 5, 10])
def test_taglab_mask_area_agrees_with_the_outline_area(exported, mm):
    """The area TagLab shows (as written) is the outline's; the mask TagLab draws of the written contour (and
    computes areas from on an edit) agrees with it within 7 % (aim 5 %) for colony parts over 50 px at least about 4 px wide
    (area / perimeter >= 2 px); thinner parts (gorgonian fans: under a pixel wide at 10 mm/px) within a
    third of a pixel per pixel of outline, where the uninset contour is off by half a pixel per pixel."""
    from core.exchange.export import taglab_frame
    from core.lifting.outline import colony_outline

    _, a, _, _, _ = exported
    _, up, meshes, grid = taglab_frame([a], None, mm / 1000.0)
    cols = _true_colonies(a)
    outlines = {c.id: colony_outline(meshes[0], c.face_ids, up) for c in cols}
    regions, _, _ = tl.colony_regions(outlines, {c.id: ("x", (1, 2, 3)) for c in cols}, grid)
    compact = 0
    for r in regions:
        part = min(outlines[tl.region_colony(r)].geoms, key=lambda g: abs(g.area / grid.res ** 2 - r["area"]))
        assert r["area"] == pytest.approx(part.area / grid.res ** 2, abs=0.01)
        mask = tl.taglab_mask(np.array(r["contour"]), [np.array(h) for h in r["inner contours"]], r["bbox"]).sum()
        err = abs(mask - r["area"])
        if r["area"] > 50 and r["area"] / r["perimeter"] >= 2:
            compact += 1
            assert err / r["area"] < 0.07, (r["id"], mask, r["area"])  # median 0.1 %; worst 6.0 %: a Sea Rod, 5 mm/px
        assert err <= r["perimeter"] / 3 + 2, (r["id"], mask, r["area"], r["perimeter"])
    assert compact >= 10


def test_project_round_trips_through_the_reader(exported):
    root, a, b, trans, summary = exported
    got = read_taglab_project(root / "p.zip")
    maps = got["maps"]
    assert list(maps) == ["map1", "map2"] and maps["map1"]["date"] == "2025-01-01"
    assert maps["map1"]["mm_per_px"] == pytest.approx(10.0)
    assert maps["map1"]["image"].shape == (maps["map1"]["height"], maps["map1"]["width"], 3)
    assert maps["map1"]["image"].std() > 5  # sampled from the survey images, not blank
    ids_a = {c["id"] for c in a.truth.colonies}
    cols = maps["map1"]["colonies"]
    assert set(cols) <= ids_a and len(cols) >= len(ids_a) - 2
    assert any(len(c["regions"]) > 1 for c in cols.values())  # fragmented colonies: one region per part
    # TagLab's area in cm^2, summed over a colony's parts, agrees with the colony's planar area (m^2 * 1e4)
    true_planar = {c["id"]: c["planar_area"] for c in a.truth.colonies}
    big = [k for k in cols if true_planar[k] > 0.05]
    assert big
    for k in big:
        cm2 = area_cm2(cols[k]["area_px"], maps["map1"]["mm_per_px"])
        assert abs(cm2 - 1e4 * true_planar[k]) / (1e4 * true_planar[k]) < 0.15, k
        assert all(Polygon(maps["map1"]["regions"][r]["contour"]).is_valid for r in cols[k]["regions"])
    rows = got["correspondences"]["map1-map2"]
    actions = {row[6] for row in rows}
    assert {"born", "dead"} <= actions
    assert {"split", "fuse"} <= {row[7] for row in rows}
    fission = next(t for t in trans if t["type"] == "fission")
    split_rows = [row for row in got["colony_correspondences"]["map1-map2"] if row[6] == "split"]
    assert {row[1] for row in split_rows if row[0] == fission["a"][0]} == set(fission["b"])
    # survey b's outlines are drawn in survey a's frame: a "same" colony's region lands on the same pixels
    same = [t["a"][0] for t in trans if t["type"] == "same" and t["a"][0] in maps["map1"]["colonies"]
            and t["a"][0] in maps["map2"]["colonies"]]
    assert same
    for k in same:
        ca, cb = (np.array(maps[m]["regions"][k]["centroid"]) for m in ("map1", "map2"))
        assert np.linalg.norm(ca - cb) < 1.5  # pixels (1 cm each)
    assert summary["regions"] == sum(len(m["regions"]) for m in maps.values())
    assert summary["colonies"] == sum(len(m["colonies"]) for m in maps.values())


def test_a_colony_in_parts_is_a_region_per_part_and_reads_back_as_one(tmp_path):
    """Two squares and a sub-pixel speck of one colony in map1, matched 1:1 to a one-part colony in map2 and
    one dead two-part colony: a region per part (speck left out), 2 x 1 rows, regrouped by the reader."""
    grid = OrthoGrid((0.0, 0.0, 1.0), 0.0, 1.0, 0.01, 100, 100)
    sq = lambda x, y, w: Polygon([(x, y), (x + w, y), (x + w, y + w), (x, y + w)])  # noqa: E731
    speck = sq(0.9, 0.9, 0.005)  # a quarter of a pixel
    map1 = {5: MultiPolygon([sq(0.1, 0.1, 0.2), sq(0.5, 0.1, 0.1), speck]),
            9: MultiPolygon([sq(0.1, 0.6, 0.1), sq(0.4, 0.6, 0.05)])}
    map2 = {7: MultiPolygon([sq(0.1, 0.1, 0.25)])}
    cls = {c: ("Orbicella", (1, 2, 3)) for c in (5, 7, 9)}
    r1, notes1, small1 = tl.colony_regions(map1, cls, grid)
    r2, _, small2 = tl.colony_regions(map2, cls, grid)
    assert (small1, small2) == (1, 0) and "colony 5: 1 outline part(s) under 1 px left out" in notes1[0]
    assert sorted(r["id"] for r in r1) == [5, 9, 10, 11] and {r["class name"] for r in r1} == {"Orbicella"}
    assert [tl.region_colony(r) for r in r1] == [5, 5, 9, 9]

    def blobs(regions):
        out = {}
        for r in regions:
            out.setdefault(tl.region_colony(r), []).append((r["id"], area_cm2(r["area"], 10.0)))
        return out

    rows = tl.correspondence_rows([{"type": "grow", "a": [5], "b": [7]}, {"type": "dead", "a": [9], "b": []}],
                                  blobs(r1), blobs(r2), {5: "Orbicella", 7: "Orbicella", 9: "Orbicella"})
    assert [(r[1], r[2], r[6], r[7]) for r in rows] == [(5, 7, "n/s", "none"), (10, 7, "n/s", "none"),
                                                         (9, -1, "dead", "none"), (11, -1, "dead", "none")]
    images = [tl.image_block(m, m, d, f"{m}.png", 100, 100, 10.0, r)
              for m, d, r in (("map1", "2025-01-01", r1), ("map2", "2026-01-01", r2))]
    labels = {"Orbicella": {"id": "Orbicella", "name": "Orbicella", "fill": [1, 2, 3], "border": [0, 0, 0],
                            "visible": True, "description": ""}}
    project = tl.project_dict(images, labels,
                              {"map1-map2": {"source": "map1", "target": "map2", "correspondences": rows}})
    blank = tl.png_bytes(np.zeros((100, 100, 3), np.uint8))
    tl.write_project_zip(tmp_path / "p.zip", project, {"map1.png": blank, "map2.png": blank})
    got = read_taglab_project(tmp_path / "p.zip")
    c5 = got["maps"]["map1"]["colonies"][5]
    assert c5["regions"] == [5, 10] and set(got["maps"]["map1"]["colonies"]) == {5, 9}
    # the parts' areas sum to the colony's (400 + 100 px; the speck, a quarter pixel, is left out), as does
    # TagLab's mask of the inset contours
    assert c5["area_px"] == pytest.approx(500) and c5["mask_area_px"] == 500
    assert c5["perimeter_px"] == pytest.approx(80 + 40) and c5["contour_perimeter_px"] == pytest.approx(4 * 19 + 4 * 9)
    assert got["colony_correspondences"]["map1-map2"] == [
        [5, 7, area_cm2(c5["area_px"], 10.0), area_cm2(got["maps"]["map2"]["colonies"][7]["area_px"], 10.0),
         "Orbicella", "grow", "none"],
        [9, -1, area_cm2(got["maps"]["map1"]["colonies"][9]["area_px"], 10.0), 0.0, "Orbicella", "dead", "none"]]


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
