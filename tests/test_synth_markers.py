"""`reeflift synth --markers N`: coded targets with pinned projections, references and scale bars in
cameras.xml, carried by evolved surveys, triangulated and used by `reeflift compare --registration markers`."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from core.io.metashape import read_metashape_xml
from core.synth import preset
from fixtures_runs import oracle_run
from reeflift.cli import main as cli

PY = [sys.executable, "-m", "reeflift"]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("markers")
    subprocess.run(PY + ["synth", "--preset", "tiny", "--seed", "1", "--rolling-shutter", "--markers", "8",
                         "--no-images", "--quiet", "--out", str(root / "a")], check=True, capture_output=True)
    subprocess.run(PY + ["synth", "evolve", str(root / "a"), "--years", "1", "--seed", "2", "--out", str(root / "b")],
                   check=True, capture_output=True)
    return root


def _truth(survey):
    return json.loads((survey / "truth" / "markers.json").read_text())


def test_markers_and_scale_bars_read_back(pair):
    for s in ("a", "b"):
        cs = read_metashape_xml(pair / s / "cameras.xml")
        truth = _truth(pair / s)
        assert sorted(m.label for m in cs.markers.values()) == sorted(f"target {k}" for k in range(1, 9))
        for m, t in zip(sorted(cs.markers.values(), key=lambda m: m.id), truth["markers"]):
            # references: the true site positions, the same in both surveys
            assert m.reference_enabled and np.array_equal(m.reference, t["world"])
            assert sorted(p.camera for p in m.projections) == sorted(t["cameras"])
            assert all(p.pinned for p in m.projections)
            assert all(0 <= p.u <= 640 and 0 <= p.v <= 360 for p in m.projections)
        assert len(cs.scale_bars) == 4
        for bar, t in zip(cs.scale_bars, truth["scale_bars"]):
            assert bar.endpoints == (("marker", t["markers"][0]), ("marker", t["markers"][1]))
            assert bar.distance == t["distance_m"] and bar.enabled
    # the same world places in both generations
    assert [m["world"] for m in _truth(pair / "a")["markers"]] == [m["world"] for m in _truth(pair / "b")["markers"]]


def test_triangulated_markers_lie_at_the_truth_and_bars_measure_their_length(pair):
    for s in ("a", "b"):
        cs = read_metashape_xml(pair / s / "cameras.xml")
        truth = {m["label"]: (np.array(m["survey"]), len(m["cameras"])) for m in _truth(pair / s)["markers"]}
        done = [m for m in cs.markers.values() if m.position is not None]
        assert len(done) >= 6  # a few targets may be seen once or hidden under a grown colony
        err = []
        for m in done:
            pos, n_views = truth[m.label]
            assert n_views >= 2 and m.rms_px < 0.8
            err.append(np.linalg.norm(m.position - pos))
        # 0.2 px noise at ~1.2 m with f = 320 px: about a millimetre across the rays, more in depth with
        # two views on a short baseline
        assert max(err) < 0.015 and np.sqrt(np.mean(np.square(err))) < 0.006, err
        # the bars measure the survey's own scale: 1 for the first, the misregistration's for the evolved one
        scale = 1.0
        if s == "b":
            m = np.array(json.loads((pair / s / "truth" / "misregistration.json").read_text())["world_to_survey"])
            scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
        measured = [bar.length * cs.metres_per_unit / bar.distance for bar in cs.scale_bars if bar.length is not None]
        assert len(measured) >= 3
        assert all(abs(v / scale - 1) < 0.005 for v in measured), (measured, scale)


def test_rolling_shutter_ignored_triangulates_worse(pair):
    from dataclasses import replace

    from core.markers import triangulate_markers

    cs = read_metashape_xml(pair / "a" / "cameras.xml")
    flat = {k: replace(c, rolling_shutter=None) for k, c in cs.items()}
    markers = {k: replace(m, position=None, rms_px=None, used=0) for k, m in cs.markers.items()}
    triangulate_markers(markers, flat)

    def pooled(ms):
        used = [m for m in ms.values() if m.position is not None]
        return np.sqrt(sum(m.rms_px ** 2 * m.used for m in used) / sum(m.used for m in used))

    assert pooled(markers) > 1.3 * pooled(cs.markers)


def test_compare_registers_by_the_markers(pair, tmp_path):
    for s in ("a", "b"):
        oracle_run(pair / s, pair / f"run_{s}")
    out = tmp_path / "cmp"
    r = subprocess.run(PY + ["compare", str(pair / "run_a"), str(pair / "run_b"), "--registration", "markers",
                             "--no-refine", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    reg = json.loads((out / "changes.json").read_text())["pairs"][0]["registration"]
    assert reg["method"] == "markers" and reg["markers"]["n_used"] >= 6
    report = json.loads((out / "report.json").read_text())
    # a 10 cm / 2 degree / 1 % misregistration recovered by the targets alone to a few millimetres
    assert report["misregistration_before_rms_m"] > 0.05
    assert report["registration_error_rms_m"] < 0.005


def test_no_markers_by_default(tiny_dir, tmp_path, capsys):
    # tiny_dir: `reeflift synth --preset tiny --seed 0`, cached (the module's fixture runs synth as a process)
    assert not (tiny_dir / "truth" / "markers.json").exists()
    assert "<markers" not in (tiny_dir / "cameras.xml").read_text()
    assert "markers" not in json.loads((tiny_dir / "truth" / "synth.json").read_text())["config"]
    assert cli(["synth", "--preset", "tiny", "--markers", "-1", "--out", str(tmp_path / "t")]) == 2  # in process
    assert "--markers" in capsys.readouterr().err


def test_realistic_sfm_markers_agree_with_their_cameras_and_bars_reveal_the_plot_scale(synth_cache):
    """`--sfm realistic`: the pinned projections are those a bundle-adjusted project holds (the targets'
    reconstruction positions through the written cameras), so they reproject at the pixel noise; the error
    lies in the reconstruction's scale, which the bars (true lengths) reveal."""
    import re

    from core.io.metashape import parse_metashape_xml

    # `reeflift synth --preset tiny --sfm realistic --seed 4 --rolling-shutter --markers 8 --no-images`, cached
    s = synth_cache.survey("tiny-realistic-rs-m8", preset("tiny", sfm="realistic", rolling_shutter=True, markers=8,
                                                          images=False), 4)
    synth = json.loads((s / "truth" / "synth.json").read_text())
    (plot_scale,) = synth["stats"]["sfm"]["plot_scales"]  # tiny has one plot
    assert abs(plot_scale - 1) > 0.01  # seed 4's plot is 2 % large: a scale the bars must see
    cs = read_metashape_xml(s / "cameras.xml")
    cams = dict(cs.items())
    truth = {m["label"]: np.array(m["survey"]) for m in _truth(s)["markers"]}
    # the truth (reconstruction-frame) positions through the written, perturbed cameras: the 0.2 px noise
    # only (2D RMS sqrt(2) x 0.2 = 0.28 px); through the true poses they would be 3-8 px off
    res = np.array([cams[p.camera].project(truth[m.label][None])[0] - (p.u, p.v)
                    for m in cs.markers.values() for p in m.projections])
    assert len(res) >= 30 and np.sqrt(np.mean(np.sum(res ** 2, axis=1))) < 0.4 and np.abs(res).max() < 1.0
    done = [m for m in cs.markers.values() if m.position is not None]
    assert len(done) >= 6 and all(m.rms_px < 1.0 for m in done)
    assert max(np.linalg.norm(m.position - truth[m.label]) for m in done) < 0.015
    # the bars, read with the chunk transform removed, give metres_per_unit; over the chunk's true scale that
    # is 1 / plot scale. 0.3 %: the median of 4 bars is set by the middle two (0.7-0.9 m), whose ends lie
    # 1-2 mm off (the 3D error above): 2 mm over 0.7 m is 0.3 %; 7 x below the 2 % being measured
    text = (s / "cameras.xml").read_text()
    unscaled = re.sub(r"\n\s*<transform>\s*<rotation locked.*?</transform>", "", text, flags=re.S)
    assert unscaled != text
    mpu = parse_metashape_xml(unscaled.encode(), "unscaled").metres_per_unit
    chunk_scale = float(np.cbrt(np.linalg.det(np.array(synth["chunk_transform"])[:3, :3])))
    assert abs(mpu / chunk_scale * plot_scale - 1) < 0.003, (mpu / chunk_scale, 1 / plot_scale)
    # as written (metres by the chunk transform) the long bars read the plot's scale error
    for bar in cs.scale_bars:
        if bar.distance > 0.5:
            assert abs(bar.length * cs.metres_per_unit / bar.distance / plot_scale - 1) < 0.005
