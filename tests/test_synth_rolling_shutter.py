"""`reeflift synth --rolling-shutter`: images rendered row by row from moving cameras, cameras.xml carrying
each camera's motion, and the truth boxes consistent with both."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from core.synth import preset
from tests.test_synth import check_boxes_equal_visible_extent, check_visible_truth_facets_inside_boxes


@pytest.fixture(scope="module")
def moving(synth_cache):
    """`tiny` of seed 0 with a rolling shutter (read-only, cached)."""
    return synth_cache.survey("tiny-rs", preset("tiny", rolling_shutter=True), 0)


@pytest.fixture(scope="module")
def survey(moving):
    from core.survey import load_survey

    return load_survey(moving)


def test_cameras_xml_carries_each_cameras_motion(moving):
    from core.io.cameras import load_cameras

    xml = (moving / "cameras.xml").read_text()
    cams = load_cameras(moving / "cameras.xml")
    assert xml.count("<rolling_shutter>") == len(cams) and 'name="rolling_shutter" value="true"' in xml
    true = json.loads((moving / "truth" / "true_rolling_shutter.json").read_text())
    poses = json.loads((moving / "truth" / "true_poses.json").read_text())
    assert set(true) == set(cams)
    cfg = json.loads((moving / "truth" / "synth.json").read_text())["config"]
    assert cfg["rolling_shutter"] is True and cfg["readout_ms"] == 20.0
    travel = []
    for label, cam in cams.items():
        rs = cam.rolling_shutter
        # Written in chunk units through a scaled chunk transform, read back in world units.
        np.testing.assert_allclose(rs.translation, true[label]["translation"], atol=1e-12)
        np.testing.assert_allclose(rs.rotation.ravel(), true[label]["rotation"], atol=1e-12)
        np.testing.assert_allclose(cam.pose.ravel(), poses[label], atol=1e-9)
        travel.append(np.linalg.norm(rs.translation))
        # The diver swims towards the image top (camera -y), about 0.4 m/s for 10 ms.
        assert rs.translation[1] < -0.6 * 0.004
    assert 0.0025 < np.median(travel) < 0.006


def test_truth_boxes_are_the_row_by_row_renders(survey):
    """The instance maps re-rendered from mesh.ply + cameras.xml (rays per row) give every box exactly."""
    check_boxes_equal_visible_extent(survey)


def test_truth_facets_project_into_their_boxes(survey):
    """Camera.project (the row solved per point) puts each visible colony facet inside its box."""
    check_visible_truth_facets_inside_boxes(survey)


def test_ignoring_the_rolling_shutter_misplaces_boxes(survey):
    from core.raycast import RayCaster
    from core.synth.render import instance_boxes

    colony = np.append(survey.truth.face_colony, -1)
    caster = RayCaster(survey.mesh)
    anns = survey.annotations.annotations
    moved, boxes, changed = [], 0, 0
    for image_id, info in survey.images.items():
        cam = survey.cameras[info.camera_label]
        still = colony[caster.render_face_ids(replace(cam, rolling_shutter=None))]
        moved.append((colony[caster.render_face_ids(cam)] != still).mean())
        seen = {cid: box for cid, box, _ in instance_boxes(still)}
        for a in (a for a in anns if a["image_id"] == image_id):
            x0, y0, w, h = a["bbox"]
            boxes += 1
            changed += seen.get(a["colony_id"]) != (x0, y0, x0 + w, y0 + h)
    # 4 mm of travel and a tenth of a degree per half readout: colony edges move in every image, and a
    # global-shutter reading gets a good share of the boxes wrong.
    assert min(moved) > 1e-4 and changed > 0.2 * boxes


def test_default_surveys_do_not_mention_it(tmp_path):
    cfg = preset("tiny")
    assert "rolling_shutter" not in cfg.to_dict() and "readout_ms" not in cfg.to_dict()
    assert preset("tiny", rolling_shutter=True).to_dict()["swim_speed"] == 0.4


def test_cli_option_and_its_refusals(tmp_path, moving, capsys):
    from reeflift.cli import main

    out = tmp_path / "cli"
    assert main(["synth", "--preset", "tiny", "--seed", "0", "--out", str(out), "--rolling-shutter", "--no-images",
                 "--quiet"]) == 0
    # The same survey as the fixture's (less the JPEGs): same seed, same bytes.
    assert (out / "cameras.xml").read_bytes() == (moving / "cameras.xml").read_bytes()
    assert (out / "annotations.json").read_bytes() == (moving / "annotations.json").read_bytes()
    for bad in (["--readout-ms", "15"], ["--rolling-shutter", "--readout-ms", "-3"]):
        # in process: the refusal is the command's (test_synth_markers runs `reeflift synth` as a process)
        assert main(["synth", "--preset", "tiny", "--out", str(tmp_path / "s"), *bad]) == 2
        assert "--readout-ms" in capsys.readouterr().err
        assert not (tmp_path / "s").exists()


def test_scale_error_scales_the_written_travel():
    from core.cameras import Camera, Intrinsics, RollingShutter
    from core.synth.sfm import scale_motion

    intr = Intrinsics(64, 36, 32.0, 32.0, 32.0, 18.0)
    motion = RollingShutter(np.eye(3), np.array([0.001, -0.004, 0.0]))
    bounds = [(0.0, 0.0, 4.0, 3.0), (8.0, 0.0, 12.0, 3.0)]
    for x, k in ((1.0, 0), (10.5, 1)):
        pose = np.eye(4)
        pose[:3, 3] = (x, 1.0, 1.5)
        got = scale_motion(Camera("c", intr, pose, rolling_shutter=motion), bounds, np.array([1.02, 0.97]))
        np.testing.assert_allclose(got.rolling_shutter.translation, [1.02, 0.97][k] * motion.translation)
    still = Camera("s", intr, np.eye(4))
    assert scale_motion(still, bounds, np.array([1.02, 0.97])) is still


@pytest.fixture(scope="module")
def evolved(moving, synth_cache):
    """`moving` a year later (evolve seed 3; read-only, cached)."""
    return synth_cache.evolved(moving, 1.0, 3)


def test_evolved_survey_moves_its_own_way_and_its_truth_boxes_project(moving, evolved):
    """evolve keeps the rolling shutter: its own readout motion per camera, rendered row by row, the travel
    written in the misregistered survey's units; boxes and projections agree with mesh.ply + cameras.xml."""
    from core.io.cameras import load_cameras
    from core.survey import load_survey

    cams = load_cameras(evolved / "cameras.xml")
    first = load_cameras(moving / "cameras.xml")
    true = json.loads((evolved / "truth" / "true_rolling_shutter.json").read_text())
    assert set(true) == set(cams) and (evolved / "cameras.xml").read_text().count("<rolling_shutter>") == len(cams)
    for label, cam in cams.items():  # tiny is sfm="ideal": the written motion is the true one
        np.testing.assert_allclose(cam.rolling_shutter.translation, true[label]["translation"], atol=1e-12)
        if label in first:  # a new dive, a new motion
            assert np.abs(cam.rolling_shutter.translation - first[label].rolling_shutter.translation).max() > 1e-4
    survey = load_survey(evolved)
    check_boxes_equal_visible_extent(survey)
    check_visible_truth_facets_inside_boxes(survey)


def test_evolved_cameras_see_the_moved_world_as_the_rendering_cameras_saw_the_world(evolved):
    """Pixel for pixel: a world point through the camera evolve rendered with (world frame, true motion)
    lands where its misregistered image lands through cameras.xml; a travel left unscaled by the
    similarity's 1 % misses by hundredths of a pixel."""
    from core.io.cameras import load_cameras
    from core.synth.evolve import build_state_reef, load_state
    from core.synth.writer import plan_survey

    meta = json.loads((evolved / "truth" / "synth.json").read_text())
    state = load_state(evolved)
    reef = build_state_reef(state)
    cam_seed = int(np.random.SeedSequence([meta["evolve_seed"], meta["generation"]]).generate_state(1)[0])
    world_cams, _, _ = plan_survey(state.config, cam_seed, reef)
    m = np.array(json.loads((evolved / "truth" / "misregistration.json").read_text())["world_to_survey"])
    cams = load_cameras(evolved / "cameras.xml")
    s = np.cbrt(np.linalg.det(m[:3, :3]))
    worst, unscaled = 0.0, 0.0
    for wc in world_cams:
        x = reef.mesh.vertices[::7]
        px = wc.project(x)
        ok = np.all(np.isfinite(px), axis=1) & (px[:, 1] >= 0) & (px[:, 1] < wc.height)
        xb = x[ok] @ m[:3, :3].T + m[:3, 3]
        cam = cams[wc.label]
        worst = max(worst, float(np.abs(cam.project(xb) - px[ok]).max()))
        naive = replace(cam, rolling_shutter=replace(cam.rolling_shutter,
                                                     translation=cam.rolling_shutter.translation / s))
        unscaled = max(unscaled, float(np.abs(naive.project(xb) - px[ok]).max()))
    assert worst < 1e-6 and unscaled > 0.01, (worst, unscaled)
