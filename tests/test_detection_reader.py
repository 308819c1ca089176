"""The one detection reader (core/io/detections.py): image references by name or id (annotations, or the
documented rule: images sorted by file name, ids 1..N), and every refusal, at the start of `reeflift run`."""
from __future__ import annotations

import json

import numpy as np
import pytest

from core.errors import InputError
from core.io.detections import ImageRef, ImageTable, check_detections, read_detections
from test_survey_units import write_survey_folder


def _entry(**kw):
    d = {"image_id": 1, "category_id": 1, "bbox": [10, 10, 20, 20], "score": 0.5}
    d.update(kw)
    return d


def test_name_rule_ids_follow_sorted_file_names():
    t = ImageTable.by_name_rule(["img_b.jpg", "img_a.jpg", "img_c.jpg"], {"img_a.jpg": (100, 80)})
    assert {i: im.file_name for i, im in t.by_id.items()} == {1: "img_a.jpg", 2: "img_b.jpg", 3: "img_c.jpg"}
    assert t.by_id[1].width == 100 and t.by_id[2].width is None
    assert t.find("img_b").id == 2 and t.find("photos/img_c.jpg").id == 3 and t.find("nope.jpg") is None


def test_names_ids_and_string_ids_resolve_alike():
    t = ImageTable([ImageRef(5, "a.jpg", 100, 80), ImageRef(9, "dir/b.png", 100, 80)], "test ids")
    box = {"category_id": 1, "bbox": [10, 10, 20, 20]}
    entries = [{"image_id": 5, **box}, {"file_name": "a.jpg", **box}, {"image_name": "b", **box},
               {"image_id": "b.png", **box}, {"image_id": 1, "file_name": "a.jpg", **box}, {"image_id": 9.0, **box}]
    d = check_detections(entries, t, [1, 2], "f.json")
    assert d.image_ids.tolist() == [5, 5, 9, 9, 5, 9]  # a name wins over an id
    np.testing.assert_allclose(d.boxes[0], [10, 10, 30, 30])


def test_missing_score_is_one_and_near_edge_boxes_are_clipped():
    t = ImageTable([ImageRef(1, "a.jpg", 100, 80)], "test ids")
    d = check_detections([{"image_id": 1, "category_id": 2, "bbox": [-1, 70, 50, 11]}], t, [2], "f.json")
    assert d.scores.tolist() == [1.0] and d.boxes.tolist() == [[0.0, 70.0, 49.0, 80.0]]


BAD = [  # (entry, element, words of the problem)
    (_entry(file_name="ghost.jpg"), "detections[1].file_name", "names no image"),
    (_entry(image_name="ghost"), "detections[1].image_name", "names no image"),
    (_entry(image_id=99), "detections[1].image_id", "unknown image id 99"),
    (_entry(category_id=12), "detections[1].category_id", "category 12 is not in the survey's vocabulary"),
    (_entry(category_id=1.5), "detections[1].category_id", "not an integer"),
    (_entry(bbox=[600, 10, 100, 20]), "detections[1].bbox", "outside image"),
    (_entry(bbox=[10, 10, 0, 20]), "detections[1].bbox", "negative or zero size"),
    (_entry(score=float("nan")), "detections[1].score", "non-finite score"),
    (_entry(score=1.5), "detections[1].score", "outside [0, 1]"),
    (_entry(score=-0.1), "detections[1].score", "outside [0, 1]"),
    ({"category_id": 1, "bbox": [1, 1, 2, 2]}, "detections[1]", "missing 'image_id'"),
]


@pytest.mark.parametrize("entry,element,problem", BAD)
def test_bad_entries_are_refused_naming_entry_and_field(tmp_path, entry, element, problem):
    t = ImageTable([ImageRef(1, "img000.jpg", 640, 480)], "test ids")
    p = tmp_path / "bad.json"
    p.write_text(json.dumps([_entry(), entry]))
    with pytest.raises(InputError) as e:
        read_detections(p, t, [1, 2, 3])
    assert str(e.value.source).endswith("bad.json") and e.value.element == element and problem in e.value.problem


# ----------------------------------------------------------------------------------- reeflift run
def _run(root, dets_path, out):
    from reeflift.cli import main

    return main(["run", str(root), "--detections", str(dets_path), "--method", "base", "--out", str(out)])


@pytest.fixture()
def folder(tmp_path):
    survey, dets = write_survey_folder(tmp_path / "s")
    return tmp_path / "s", survey, dets


@pytest.mark.parametrize("entry,element,problem", BAD)
def test_run_refuses_bad_detections_with_exit_2(folder, tmp_path, capsys, entry, element, problem):
    root, _, _ = folder
    entries = json.loads((root / "dets.json").read_text())
    entries.insert(1, entry)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(entries))
    assert _run(root, bad, tmp_path / "out") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0] and element in err[0] and problem in err[0]
    assert not (tmp_path / "out").exists()


def test_run_accepts_the_worker_image_name_files(folder, tmp_path):
    root, survey, _ = folder
    by_id = json.loads((root / "dets.json").read_text())
    names = {im["id"]: im["file_name"] for im in survey.annotations.images}
    by_name = [{"image_name": names[e["image_id"]], **{k: v for k, v in e.items() if k != "image_id"}} for e in by_id]
    (tmp_path / "named.json").write_text(json.dumps(by_name))
    assert _run(root, root / "dets.json", tmp_path / "a") == 0
    assert _run(root, tmp_path / "named.json", tmp_path / "b") == 0
    a = json.loads((tmp_path / "a" / "colonies.json").read_text())
    b = json.loads((tmp_path / "b" / "colonies.json").read_text())
    assert a["colonies"] and a == b


def test_run_without_annotations_resolves_ids_by_sorted_file_names(folder, tmp_path):
    """No annotations.json: images/ sorted by file name get ids 1..N; an id file and a name file agree."""
    root, survey, _ = folder
    by_id = json.loads((root / "dets.json").read_text())
    old_names = {im["id"]: im["file_name"] for im in survey.annotations.images}
    (root / "annotations.json").unlink()
    (root / "images").mkdir()
    # an image without a camera that sorts first shifts every id by one
    order = sorted([*old_names.values(), "aaa_unaligned.jpg"])
    assert order[0] == "aaa_unaligned.jpg"
    for n in order:
        (root / "images" / n).write_bytes(b"\xff\xd8\xff")
    rule_id = {n: k + 1 for k, n in enumerate(order)}
    assert all(rule_id[n] == i + 1 for i, n in old_names.items())
    remapped = [{**e, "image_id": rule_id[old_names[e["image_id"]]]} for e in by_id]
    named = [{"file_name": old_names[e["image_id"]], **{k: v for k, v in e.items() if k != "image_id"}} for e in by_id]
    (tmp_path / "ids.json").write_text(json.dumps(remapped))
    (tmp_path / "names.json").write_text(json.dumps(named))
    assert _run(root, tmp_path / "ids.json", tmp_path / "a") == 0
    assert _run(root, tmp_path / "names.json", tmp_path / "b") == 0
    a = json.loads((tmp_path / "a" / "colonies.json").read_text())
    assert a["colonies"] and a == json.loads((tmp_path / "b" / "colonies.json").read_text())


def test_run_refuses_detections_that_leave_nothing_to_lift(folder, tmp_path, capsys):
    root, _, _ = folder
    (tmp_path / "empty.json").write_text("[]")
    assert _run(root, tmp_path / "empty.json", tmp_path / "o") == 2
    assert "nothing to lift" in capsys.readouterr().err


def test_stored_detection_sets_are_checked_like_files(folder):
    from core.io.detections import check_stored_detections
    from core.survey import load_survey

    root, _, dets = folder
    survey = load_survey(root)
    names = [survey.images[int(i)].file_name for i in dets.image_ids]
    got = check_stored_detections(names, dets.class_ids, dets.boxes, dets.scores, survey, "detection set 'x'")
    np.testing.assert_array_equal(got.image_ids, dets.image_ids)
    np.testing.assert_allclose(got.boxes, dets.boxes)
    with pytest.raises(InputError) as e:
        check_stored_detections(["ghost.jpg", *names[1:]], dets.class_ids, dets.boxes, dets.scores, survey,
                                "detection set 'x'")
    assert e.value.source == "detection set 'x'" and e.value.element == "detections[0].image_name"
    with pytest.raises(InputError, match="nothing to lift"):
        check_stored_detections([], [], np.zeros((0, 4)), [], survey, "detection set 'x'")
