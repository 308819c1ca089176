"""Issue 11 item 7: every ConsensusParams field settable (core builder, `reeflift run --param`), boxes of one
image that claim the same facets joining one colony, and single-view colonies kept when uncontradicted."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.boxes import Detections2D
from core.errors import InputError
from core.lifting.consensus import ConsensusParams, consensus_params_from_dict
from core.mesh import Mesh
from core.pipeline import run_pipeline
from test_lifting_helpers import POSITIONS, make_survey

# a valid value other than the default, per field, as JSON would carry it and as a command line types it
OTHER = {"grid": (12, "12"), "inset": (0.1, "0.1"), "ellipse_scale": (0.9, "0.9"), "min_share": (0.4, "0.4"),
         "facet_vote": (0.25, "0.25"), "min_faces": (5, "5"), "min_view_ratio": (0.2, "0.2"),
         "n_samples": (24, "24"), "one_per_view": (False, "false"), "min_kept": (0.5, "0.5"),
         "same_view_iou": (0.8, "0.8"), "keep_single_view": (True, "true"), "border_px": (4.0, "4"),
         "border_reach": (0.0, "0"), "trim_rings": (0, "0"), "trim_height": (0.3, "0.3"), "trim_flat": (0.8, "0.8"),
         "lone_yield": (False, "false"), "apart_views": (3, "3"), "apart_ratio": (0.5, "0.5"),
         "apart_hold": (0.7, "0.7")}


def test_every_field_is_settable_from_json_values_and_strings():
    names = [f.name for f in dataclasses.fields(ConsensusParams)]
    assert sorted(names) == sorted(OTHER)  # a new field must be added here (and so be settable)
    default = ConsensusParams()
    for name, (value, text) in OTHER.items():
        assert getattr(default, name) != value
        for v in (value, text):
            p = consensus_params_from_dict({name: v})
            assert getattr(p, name) == value and type(getattr(p, name)) is type(value)
            assert all(getattr(p, o) == getattr(default, o) for o in names if o != name)
    assert consensus_params_from_dict({}) == default
    assert consensus_params_from_dict({"min_faces": 4.0}).min_faces == 4  # an integral JSON number is an int


@pytest.mark.parametrize("values, element, problem", [
    ({"gird": 12}, "gird", "unknown consensus parameter"),
    ({"grid": "twelve"}, "grid", "expected an integer"),
    ({"grid": 1.5}, "grid", "expected an integer"),
    ({"grid": True}, "grid", "expected an integer"),
    ({"grid": 0}, "grid", "must be >= 1"),
    ({"inset": 0.7}, "inset", "<= 0.5"),
    ({"ellipse_scale": 0}, "ellipse_scale", "must be > 0"),
    ({"min_share": "nan"}, "min_share", "finite"),
    ({"facet_vote": -0.1}, "facet_vote", ">= 0"),
    ({"min_view_ratio": [0.3]}, "min_view_ratio", "expected a number"),
    ({"one_per_view": 1}, "one_per_view", "true or false"),
    ({"keep_single_view": "maybe"}, "keep_single_view", "true or false"),
])
def test_bad_names_and_values_are_refused_naming_them(values, element, problem):
    with pytest.raises(InputError) as exc:
        consensus_params_from_dict(values, source="params.consensus")
    assert exc.value.source == "params.consensus" and exc.value.element == element and problem in exc.value.problem


BLOBS = ((1.0, 1.0, 0.4, 0.35, 1), (2.8, 1.2, 0.45, 0.3, 2), (2.0, 3.0, 0.35, 0.4, 3))


def test_two_boxes_of_one_colony_in_one_image_join_when_they_claim_the_same_facets():
    survey, dets = make_survey(BLOBS, POSITIONS)
    # image 5 (the centre view) boxes blob 0 a second time, shrunk by a few pixels: the same colony
    k = int(np.flatnonzero((dets.image_ids == 5) & (dets.class_ids == 1))[0])
    twin = dets.boxes[k] + np.array([3.0, 3.0, -3.0, -3.0])
    d = Detections2D(np.r_[dets.image_ids, 5], np.r_[dets.class_ids, 1], np.r_[dets.boxes, twin[None]],
                     np.r_[dets.scores, 0.8])
    joined = run_pipeline(survey, d, "consensus")  # default same_view_iou 0.6
    assert len(joined) == 3
    host = [c for c in joined if c.class_id == 1][0]
    assert {k, len(dets)} <= set(host.detection_indices.tolist())
    assert host.measurements["n_detected_views"] == 9
    # off (> 1), the second box stays apart from the colony (and its lone claim steals the colony's facets:
    # the failure this rule removes)
    apart = run_pipeline(survey, d, "consensus", consensus_params=ConsensusParams(same_view_iou=2.0))
    assert not any({k, len(dets)} <= set(c.detection_indices.tolist()) for c in apart)
    # two touching neighbours boxed in one image claim different facets: never joined
    survey2, d2 = make_survey(((1.6, 2.0, 0.5, 0.4, 1), (2.4, 2.0, 0.5, 0.35, 1)), POSITIONS)
    assert len(run_pipeline(survey2, d2, "consensus")) == 2


def _single_view_scene(contradict: bool):
    """Unlabelled mesh (claims by geometry); blob 2 boxed only in image 5 of the views that see it; with
    `contradict`, another view boxes the same place as another class."""
    survey, dets = make_survey(BLOBS, POSITIONS)
    m = survey.mesh
    survey.mesh = Mesh(m.vertices, m.faces, None, m.face_properties)
    blob2 = dets.class_ids == 3
    keep = ~blob2 | (dets.image_ids == 5)
    d = dets.subset(keep)
    if contradict:
        cand = np.flatnonzero(blob2 & (dets.image_ids != 5))
        area = np.prod(dets.boxes[cand, 2:] - dets.boxes[cand, :2], axis=1)
        other = int(cand[np.argmax(area)])  # the view that sees it best, other than image 5
        d = Detections2D(np.r_[d.image_ids, dets.image_ids[other]], np.r_[d.class_ids, 4],
                         np.r_[d.boxes, dets.boxes[other][None]], np.r_[d.scores, 0.9])
    return survey, d


def test_a_colony_detected_in_one_view_only_is_kept_when_nothing_contradicts_it():
    survey, d = _single_view_scene(contradict=False)
    assert sorted(c.class_id for c in run_pipeline(survey, d, "consensus")) == [1, 2]  # 1 of 9 views: dropped
    kept = run_pipeline(survey, d, "consensus", consensus_params=ConsensusParams(keep_single_view=True))
    assert sorted(c.class_id for c in kept) == [1, 2, 3]
    single = [c for c in kept if c.class_id == 3][0]
    assert single.measurements["n_detected_views"] == 1 and single.measurements["n_seen_views"] >= 3
    assert single.score < min(c.score for c in kept if c.class_id != 3)  # ranked below the well-seen ones
    survey, d = _single_view_scene(contradict=True)
    got = run_pipeline(survey, d, "consensus", consensus_params=ConsensusParams(keep_single_view=True))
    assert sorted(c.class_id for c in got) == [1, 2]  # another view boxed it as another class: both dropped


def test_run_param_option(tmp_path, capsys):
    from core.io.coco import write_coco, write_coco_results
    from core.io.metashape import write_metashape_xml
    from core.io.ply import write_ply
    from reeflift.cli import main

    survey, dets = make_survey(BLOBS, POSITIONS)
    write_ply(tmp_path / "mesh.ply", survey.mesh.vertices, survey.mesh.faces,
              face_properties={"label": survey.mesh.face_labels})
    write_metashape_xml(tmp_path / "cameras.xml", survey.cameras)
    write_coco(tmp_path / "annotations.json", survey.annotations)
    write_coco_results(tmp_path / "dets.json", dets)
    base = ["run", str(tmp_path), "--detections", str(tmp_path / "dets.json"), "--out", str(tmp_path / "out")]
    assert main(base) == 0 and "3 colonies" in capsys.readouterr().out
    # the value reaches the method: no colony has 100000 facets
    assert main(base + ["--param", "min_faces=100000", "--param", "grid=12"]) == 0
    assert "0 colonies" in capsys.readouterr().out
    for bad, name in ((["--param", "min_faces=many"], "min_faces"), (["--param", "colour=red"], "colour"),
                      (["--param", "grid"], "grid"), (["--method", "refine2", "--param", "grid=12"], "grid")):
        assert main(base + bad) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "--param" in err and name in err
