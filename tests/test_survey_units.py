"""Survey scale: core/units.py conversions, and `reeflift run` outputs in metres or model units."""
from __future__ import annotations

import json

import numpy as np
import pytest

from core.units import POWERS, check_metres_per_unit, scale_fields, scale_value, unit_label, units_name
from test_lifting_helpers import POSITIONS, TWO_BLOBS, make_survey
from core.cameras import CameraSet, FileReference
from core.io.coco import detections_to_coco_results
from core.io.coco import write_coco, write_coco_results
from core.io.mesh import save_mesh
from core.io.metashape import write_metashape_xml
from core.units import scale_sentence
from reeflift.cli import main
from services.api.uploads import _take_camera_scale
from services.store.models import Survey
from services.store.validation import camera_scale


def test_scale_powers_by_kind():
    f = {"height": 2.0, "planar_area": 8.0, "convex_hull_volume": 16.0, "rugosity": 1.5, "n_faces": 7,
         "centroid": [1.0, 2.0, 3.0], "footprint": [[1.0, 2.0], [3.0, 4.0]], "score": 0.5, "max_diameter": None}
    out = scale_fields(f, 0.5)
    assert out["height"] == 1.0 and out["planar_area"] == 2.0 and out["convex_hull_volume"] == 2.0
    assert out["rugosity"] == 1.5 and out["n_faces"] == 7 and out["score"] == 0.5 and out["max_diameter"] is None
    assert out["centroid"] == [0.5, 1.0, 1.5] and out["footprint"] == [[0.5, 1.0], [1.5, 2.0]]
    assert out["units"] == "m" and f["height"] == 2.0  # a copy
    same = scale_fields(f, None)
    assert same["units"] == "model" and {k: same[k] for k in f} == f
    assert scale_value("box", np.array([1.0, 2.0]), 2.0) == [2.0, 4.0]
    assert unit_label(2, 0.1) == "m^2" and unit_label(3, None) == "model^3" and units_name(None) == "model"
    assert {POWERS[k] for k in ("surface_area", "planar_area")} == {2}


@pytest.mark.parametrize("bad", [0, -1, float("nan"), float("inf"), "abc"])
def test_bad_scales_are_refused(bad):
    with pytest.raises(ValueError, match="metres_per_unit"):
        check_metres_per_unit(bad)
    assert check_metres_per_unit(None) is None and check_metres_per_unit("0.25") == 0.25


def write_survey_folder(root, dets_of=None):
    """The hand-built two-blob survey on disk (PLY with labels, Metashape XML without a scale, COCO)."""
    survey, dets = make_survey(TWO_BLOBS, POSITIONS[:5])
    root.mkdir(parents=True)
    save_mesh(root / "mesh.ply", survey.mesh)
    write_metashape_xml(root / "cameras.xml", survey.cameras)
    write_coco(root / "annotations.json", survey.annotations)
    write_coco_results(root / "dets.json", dets)
    return survey, dets


def _run(root, out, *extra):
    return main(["run", str(root), "--detections", str(root / "dets.json"), "--method", "refine1",
                 "--out", str(out), *extra])


def test_run_outputs_model_units_then_metres(tmp_path, capsys):
    root = tmp_path / "s"
    write_survey_folder(root)
    assert _run(root, tmp_path / "model") == 0
    printed = capsys.readouterr().out
    assert printed.count("scale unknown") == 1
    model = json.loads((tmp_path / "model" / "colonies.json").read_text())
    assert model["units"] == "model" and model["metres_per_unit"] is None and model["colonies"]
    assert all(c["units"] == "model" for c in model["colonies"])
    assert _run(root, tmp_path / "m", "--metres-per-unit", "0.25") == 0
    assert "units: m (0.25 m per mesh unit)" in capsys.readouterr().out
    metric = json.loads((tmp_path / "m" / "colonies.json").read_text())
    assert metric["units"] == "m" and metric["metres_per_unit"] == 0.25
    assert len(metric["colonies"]) == len(model["colonies"])
    for a, b in zip(model["colonies"], metric["colonies"]):
        assert b["units"] == "m"
        assert b["box"] == pytest.approx([0.25 * v for v in a["box"]])
        ma, mb = a["measurements"], b["measurements"]
        for k in ("height", "max_diameter", "width", "equivalent_diameter"):
            assert mb[k] == pytest.approx(0.25 * ma[k]), k
        for k in ("surface_area", "planar_area"):
            assert mb[k] == pytest.approx(0.0625 * ma[k]), k
        for k in ("hemi_ellipsoid_volume", "convex_hull_volume"):
            assert mb[k] == pytest.approx(0.25 ** 3 * ma[k]), k
        assert mb["rugosity"] == ma["rugosity"] and mb["n_faces"] == ma["n_faces"]
    import csv

    rows = list(csv.DictReader(open(tmp_path / "m" / "colonies.csv")))
    assert {r["units"] for r in rows} == {"m"} and not any("m2" in k or k.endswith("_m") for k in rows[0])
    assert float(rows[0]["planar_area"]) == pytest.approx(metric["colonies"][0]["measurements"]["planar_area"],
                                                          rel=1e-5)
    rows = list(csv.DictReader(open(tmp_path / "model" / "colonies.csv")))
    assert {r["units"] for r in rows} == {"model"}


@pytest.mark.parametrize("bad", ["0", "-2", "nan", "x"])
def test_run_refuses_a_bad_scale(tmp_path, bad, capsys):
    root = tmp_path / "s"
    write_survey_folder(root)
    with pytest.raises(SystemExit) as e:
        _run(root, tmp_path / "o", "--metres-per-unit", bad)
    assert e.value.code == 2 and "--metres-per-unit" in capsys.readouterr().err


def _write_off(path, mesh) -> None:
    lines = ["OFF", f"{len(mesh.vertices)} {len(mesh.faces)} 0"]
    lines += [" ".join(f"{v:.9g}" for v in p) for p in mesh.vertices]
    lines += ["3 " + " ".join(str(int(i)) for i in f) for f in mesh.faces]
    path.write_text("\n".join(lines) + "\n")


def test_run_on_an_unlabelled_off_mesh_with_unscaled_cameras(tmp_path, capsys):
    """A PhotoScan-style export: OFF mesh without facet labels, Metashape XML without a scale, images/ and
    detections naming images by file name (no annotations): colonies in model units, then x0.25 with a scale."""
    survey, dets = make_survey(TWO_BLOBS, POSITIONS[:5])
    root = tmp_path / "reef"
    (root / "images").mkdir(parents=True)
    _write_off(root / "mesh.off", survey.mesh)
    write_metashape_xml(root / "cameras.xml", survey.cameras)
    for im in survey.images.values():
        (root / "images" / im.file_name).write_bytes(b"\xff\xd8\xff")
    names = {i: im.file_name for i, im in survey.images.items()}
    entries = [{"file_name": names[e.pop("image_id")], **e} for e in detections_to_coco_results(dets)]
    (root / "dets.json").write_text(json.dumps(entries))
    runs = {}
    for tag, extra in (("model", []), ("m", ["--metres-per-unit", "0.25"])):
        assert main(["run", str(root), "--detections", str(root / "dets.json"), "--method", "base",
                     "--out", str(tmp_path / tag), *extra]) == 0
        runs[tag] = json.loads((tmp_path / tag / "colonies.json").read_text())
    assert capsys.readouterr().out.count("scale unknown") == 1
    assert runs["model"]["units"] == "model" and runs["m"]["units"] == "m" and runs["model"]["colonies"]
    for a, b in zip(runs["model"]["colonies"], runs["m"]["colonies"]):
        assert b["box"] == pytest.approx([0.25 * v for v in a["box"]])


def test_camera_file_scale_sets_the_survey_unless_the_user_set_one():
    """The survey follows the camera file's CameraSet.metres_per_unit (when the reader found one); a scale
    the user set is kept; new cameras without a scale drop a camera-derived one."""
    cams = CameraSet()
    assert camera_scale(cams, "c.xml") == {"metres_per_unit": None, "metres_per_unit_source": None}
    cams = CameraSet(reference=FileReference(metres_per_unit=0.02, metres_per_unit_source="chunk transform"))
    meta = camera_scale(cams, "c.xml")
    assert meta == {"metres_per_unit": 0.02, "metres_per_unit_source": "cameras:chunk transform"}
    sv = Survey(metres_per_unit=None, metres_per_unit_source=None)
    assert _take_camera_scale(sv, meta, "c.xml") == [] and sv.metres_per_unit == 0.02
    none = {"metres_per_unit": None, "metres_per_unit_source": None}
    assert "scale unknown" in _take_camera_scale(sv, none, "d.xml")[0] and sv.metres_per_unit is None
    user = Survey(metres_per_unit=0.5, metres_per_unit_source="user")
    note = _take_camera_scale(user, meta, "c.xml")
    assert user.metres_per_unit == 0.5 and "keeps the 0.5" in note[0]
    assert _take_camera_scale(user, none, "d.xml") == [] and user.metres_per_unit == 0.5
    # A camera set cannot hold a bad scale (FileReference refuses it); camera_scale still checks what it reads.
    with pytest.raises(ValueError, match="metres_per_unit"):
        FileReference(metres_per_unit=-1.0)


def test_scale_sentence_says_the_scale_and_where_it_came_from():
    assert scale_sentence(0.25, "user") == "0.25 m per model unit, set by the user"
    assert scale_sentence(1.0, "cameras:the chunk transform (scale 2.5) scales the model; the file names no "
                               "coordinate system, so metres are assumed") == (
        "1 m per model unit, from the camera file: the chunk transform (scale 2.5) scales the model; the file names "
        "no coordinate system, so metres are assumed")
    assert scale_sentence(None, "unknown: COLMAP models carry no scale") == (
        "unknown, so lengths stay in model units: COLMAP models carry no scale")
    assert scale_sentence(None, None) == "unknown, so lengths stay in model units"
