"""Issue 11 item 4: meshes without facet labels, and detections of classes no facet carries.

base and consensus run (class from the detections, extent from the mesh geometry); refine1/refine2 refuse
with an InputError naming "mesh labels" (the CLI exits 2 with one line)."""
from __future__ import annotations

import numpy as np
import pytest

from core.boxes import Detections2D, iou_3d
from core.errors import InputError
from core.mesh import Mesh
from core.pipeline import METHODS, run_pipeline
from test_lifting_helpers import POSITIONS, make_survey

BLOBS = ((1.0, 1.0, 0.4, 0.35, 1), (2.8, 1.2, 0.45, 0.3, 2), (2.0, 3.0, 0.35, 0.4, 3))


def _with_labels(survey, labels):
    m = survey.mesh
    survey.mesh = Mesh(m.vertices, m.faces, labels, m.face_properties)
    survey.__dict__.pop("caster", None)  # the cached ray caster belongs to the old mesh
    return survey


def _scene(labels: str = "none"):
    """The three-blob scene with labels "none" (unlabelled mesh), "all", or "no class 2" (the class-2 blob's
    facets relabelled substrate)."""
    survey, dets = make_survey(BLOBS, POSITIONS)
    if labels == "none":
        _with_labels(survey, None)
    elif labels == "no class 2":
        lab = survey.mesh.face_labels.copy()
        lab[lab == 2] = 0
        _with_labels(survey, lab)
    return survey, dets


def _check_consensus_finds_every_blob(survey, dets, classes=(1, 2, 3)):
    truth = np.array([c["aabb"] for c in survey.truth.colonies])
    cols = run_pipeline(survey, dets, "consensus")
    assert len(cols) == 3
    colony = survey.mesh.face_properties["colony"]
    iou = iou_3d(np.array([c.box for c in cols]), truth)
    assert sorted(iou.argmax(axis=1).tolist()) == [0, 1, 2]
    for k, c in enumerate(cols):
        t = int(iou[k].argmax())
        assert c.class_id == BLOBS[t][4] and c.class_name == survey.vocabulary.name(c.class_id)
        if c.class_id in classes:
            assert iou[k, t] > 0.8
            # the facet set is the colony, with at most a little substrate from the ellipse's edge
            assert np.mean(colony[c.face_ids] == t) > 0.85
            assert (colony == t).sum() * 0.85 <= len(c.face_ids)
        assert c.measurements["surface_area"] > 0 and c.measurements["n_detected_views"] == 9


def test_consensus_on_an_unlabelled_mesh_takes_class_from_detections_and_extent_from_geometry():
    survey, dets = _scene("none")
    _check_consensus_finds_every_blob(survey, dets)


def test_consensus_claims_by_geometry_for_a_class_without_labelled_facets():
    survey, dets = _scene("no class 2")
    _check_consensus_finds_every_blob(survey, dets)
    only2 = dets.subset(dets.class_ids == 2)
    cols = run_pipeline(survey, only2, "consensus")
    assert len(cols) == 1 and cols[0].class_id == 2


@pytest.mark.parametrize("labels", ["none", "no class 2"])
def test_base_runs_without_labels(labels):
    survey, dets = _scene(labels)
    ref_survey, _ = _scene("all")
    got = run_pipeline(survey, dets, "base")
    want = run_pipeline(ref_survey, dets, "base")  # base never reads labels
    assert len(got) == len(want) and {c.class_id for c in got} == {1, 2, 3}
    for a, b in zip(got, want):
        np.testing.assert_allclose(a.box, b.box)
        assert a.class_id == b.class_id and a.face_ids is None


@pytest.mark.parametrize("method", ["refine1", "refine2"])
def test_refinements_refuse_an_unlabelled_mesh(method):
    survey, dets = _scene("none")
    with pytest.raises(InputError, match="mesh labels") as exc:
        run_pipeline(survey, dets, method)
    assert exc.value.element == "mesh labels" and "base or consensus" in exc.value.problem


@pytest.mark.parametrize("method", ["refine1", "refine2"])
def test_refinements_refuse_detections_of_classes_no_facet_carries(method):
    survey, dets = _scene("no class 2")
    with pytest.raises(InputError, match="mesh labels"):
        run_pipeline(survey, dets.subset(dets.class_ids == 2), method)
    # with other classes labelled, the class-2 box keeps its base box (no facet set), the others refine
    cols = run_pipeline(survey, dets, method)
    assert {c.class_id for c in cols} == {1, 2, 3}
    assert all((c.face_ids is None) == (c.class_id == 2) for c in cols)


@pytest.mark.parametrize("labels", ["none", "no class 2", "all"])
@pytest.mark.parametrize("method", METHODS)
def test_no_traceback_for_empty_or_unmatched_detections(method, labels):
    survey, dets = _scene(labels)
    empty, no_camera = Detections2D.empty(), Detections2D([999], [1], [[0, 0, 10, 10]], [0.5])
    unlabelled_class = Detections2D([1], [6], [[0, 0, 1, 1]], [0.5])  # a class no facet carries, a 1-px box
    for d in (empty, no_camera, unlabelled_class):
        if method.startswith("refine") and (labels == "none" or d is unlabelled_class):
            with pytest.raises(InputError, match="mesh labels"):
                run_pipeline(survey, d, method)
        else:
            assert isinstance(run_pipeline(survey, d, method), list)


def test_cli_exits_2_with_one_line_for_refine_on_an_unlabelled_mesh(tmp_path, capsys):
    from core.io.coco import write_coco, write_coco_results
    from core.io.metashape import write_metashape_xml
    from core.io.ply import write_ply
    from reeflift.cli import main

    survey, dets = _scene("none")
    write_ply(tmp_path / "mesh.ply", survey.mesh.vertices, survey.mesh.faces)
    write_metashape_xml(tmp_path / "cameras.xml", survey.cameras)
    write_coco(tmp_path / "annotations.json", survey.annotations)
    write_coco_results(tmp_path / "dets.json", dets)
    args = ["run", str(tmp_path), "--detections", str(tmp_path / "dets.json"), "--out", str(tmp_path / "out")]
    for method in ("refine1", "refine2"):
        assert main(args + ["--method", method]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "mesh labels" in err and method in err
    assert main(args + ["--method", "consensus"]) == 0
    assert "3 colonies" in capsys.readouterr().out
