"""`reeflift synth evolve`: a later survey of the same plots with every true transition known."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from core.survey import load_survey
from core.synth.evolve import TRANSITION_THRESHOLD, build_state_reef, evolve_survey, load_state
from core.synth.lineage import is_parent, parent_folder
from reeflift.cli import main as cli


@pytest.fixture(scope="module")
def surveys(tmp_path_factory, synth_cache, tiny_dir):
    """a, b two years later, c one year after b: links to cached surveys (synth_cache.evolved is evolve_survey)."""
    root = tmp_path_factory.mktemp("evolve")
    b = synth_cache.evolved(tiny_dir, 2.0, 3)
    for name, folder in (("a", tiny_dir), ("b", b), ("c", synth_cache.evolved(b, 1.0, 5))):
        (root / name).symlink_to(folder)
    return root


def _transitions(path):
    return json.loads((path / "truth" / "transitions.json").read_text())["transitions"]


def test_base_state_rebuilds_the_first_survey_exactly(surveys):
    reef = build_state_reef(load_state(surveys / "a"))
    a = load_survey(surveys / "a")
    assert np.array_equal(reef.colony, a.truth.face_colony)
    assert np.array_equal(reef.mesh.vertices, a.mesh.vertices)


def test_transitions_account_for_every_colony_once(surveys):
    for before, after in (("a", "b"), ("b", "c")):
        ta = {c["id"] for c in json.loads((surveys / before / "truth" / "colonies.json").read_text())}
        tb = {c["id"] for c in json.loads((surveys / after / "truth" / "colonies.json").read_text())}
        trans = _transitions(surveys / after)
        left = [k for t in trans for k in t["a"]]
        right = [k for t in trans for k in t["b"]]
        assert sorted(left) == sorted(ta) and sorted(right) == sorted(tb)
        kinds = {t["type"] for t in trans}
        assert kinds <= {"same", "grow", "shrink", "born", "dead", "fission", "fusion"}
        for t in trans:
            n = {"born": (0, 1), "dead": (1, 0), "fission": (1, 2), "fusion": (2, 1)}.get(t["type"], (1, 1))
            assert (len(t["a"]), len(t["b"])) == n, t
            if t["type"] in ("same", "grow", "shrink"):
                r = t["area_b"][0] / t["area_a"][0]
                expect = "grow" if r > TRANSITION_THRESHOLD else "shrink" if r < 1 / TRANSITION_THRESHOLD else "same"
                assert t["type"] == expect
    kinds = {t["type"] for t in _transitions(surveys / "b")}
    assert {"fission", "fusion", "dead", "born", "shrink"} <= kinds  # seed 3 over two years has them all


def test_same_colonies_keep_their_facets_and_fission_children_partition_the_parent(surveys):
    a = load_survey(surveys / "a").truth
    b = load_survey(surveys / "b").truth
    na = {c["id"]: c["n_faces"] for c in a.colonies}
    nb = {c["id"]: c["n_faces"] for c in b.colonies}
    for t in _transitions(surveys / "b"):
        if t["type"] == "same":
            assert nb[t["b"][0]] == na[t["a"][0]]
        if t["type"] == "fission":
            kids = [nb[k] for k in t["b"]]
            assert min(kids) > 0 and sum(kids) < na[t["a"][0]] * max(1.0, 1.6 ** 2)
            assert sum(t["area_b"]) < t["area_a"][0]  # the dead band between them


def test_misregistration_moves_the_substrate_by_the_stated_similarity(surveys):
    a = load_survey(surveys / "a")
    b = load_survey(surveys / "b")
    m = np.array(json.loads((surveys / "b" / "truth" / "misregistration.json").read_text())["world_to_survey"])
    s = np.cbrt(np.linalg.det(m[:3, :3]))
    assert abs(abs(s - 1) - 0.01) < 1e-9
    rot = m[:3, :3] / s
    assert np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1))) == pytest.approx(2.0, abs=1e-6)
    # the terrain comes first in both meshes, the same vertices in the world
    n = int(np.flatnonzero(a.truth.face_colony >= 0)[0])
    va = a.mesh.vertices[np.unique(a.mesh.faces[:n])]
    vb = b.mesh.vertices[np.unique(b.mesh.faces[:n])]
    assert np.abs(va @ m[:3, :3].T + m[:3, 3] - vb).max() < 1e-9
    centre = 0.5 * (a.mesh.bounds[0] + a.mesh.bounds[1])
    assert np.linalg.norm(centre @ m[:3, :3].T + m[:3, 3] - centre) == pytest.approx(0.10, abs=0.02)


def test_evolved_survey_is_a_survey_and_deterministic(surveys, tmp_path):
    b = load_survey(surveys / "b")
    assert b.annotations is not None and len(b.annotations.annotations) > 0
    ids = {c["id"] for c in b.truth.colonies}
    assert {a["colony_id"] for a in b.annotations.annotations} <= ids
    evolve_survey((surveys / "a").resolve(), 2.0, 3, tmp_path / "again")  # b names its source folder
    for rel in ("truth/transitions.json", "truth/colonies.json", "mesh.ply", "annotations.json", "cameras.xml"):
        assert (tmp_path / "again" / rel).read_bytes() == (surveys / "b" / rel).read_bytes(), rel


def test_a_moved_pair_is_still_parent_and_child(surveys, tmp_path):
    """The parent is recorded by its truth's fingerprint and a relative path: copies elsewhere (a cache entry, another
    machine) keep the pair, and with it the transitions' truth report (core.change.compare.truth_report)."""
    a, b, c = (surveys / n for n in "abc")
    assert parent_folder(b).resolve() == a.resolve() and parent_folder(a) is None
    assert not Path(json.loads((b / "truth" / "synth.json").read_text())["evolved_from"]).is_absolute()
    a2 = shutil.copytree(a, tmp_path / "one" / "a")
    b2 = shutil.copytree(b, tmp_path / "two" / "deeper" / "b")
    assert is_parent(a2, b2) and is_parent(b, c)
    assert not is_parent(b2, a2) and not is_parent(a2, c) and not is_parent(c, b)


def test_cli_refuses_bad_input(tmp_path, capsys):
    run = ["synth", "evolve", str(tmp_path), "--years", "1", "--out", str(tmp_path / "o")]
    assert cli(run) == 2  # in process: the refusal is the command's, not the interpreter's
    assert "synth.json" in capsys.readouterr().err
    assert cli(run[:4] + ["-1"] + run[5:]) == 2
    assert "--years" in capsys.readouterr().err


def test_evolved_survey_has_the_sfm_errors_and_look_alikes_of_its_predecessor(tmp_path, synth_cache):
    from scipy.spatial import cKDTree

    from core.change.compare import _survey_frame
    from core.synth import preset

    cfg = preset("tiny", sfm="realistic", images=False, distractor_density=2.0)
    a = synth_cache.survey("tiny-realistic-d2", cfg, 1)  # generate_survey, evolve_survey: cached, read-only
    folder = synth_cache.evolved(a, 1.0, 2)
    b = load_survey(folder)
    world = build_state_reef(load_state(folder)).mesh
    assert b.mesh.n_faces < world.n_faces                       # holes where its cameras saw too little
    assert len(b.truth.face_colony) == b.mesh.n_faces
    mis = json.loads((folder / "truth" / "misregistration.json").read_text())
    assert mis["plot_scales"][0] != 1.0
    # the truth's frame map takes the mesh back onto the world reef (overhang vertices were raised)
    _, back = _survey_frame(folder)
    d, _ = cKDTree(world.vertices).query(back(b.mesh.vertices))
    assert np.median(d) < 1e-6
    m = np.array(mis["world_to_survey"])
    d_similarity_only, _ = cKDTree(world.vertices).query((b.mesh.vertices - m[:3, 3]) @ np.linalg.inv(m[:3, :3]).T)
    assert np.median(d_similarity_only) > 1e-3                  # the plot's scale error is part of the frame
    dis = json.loads((folder / "truth" / "distractors.json").read_text())
    assert dis["patches"] and dis["boxes"]                      # what the thesis detector profiles need
    assert not list((folder / "images").glob("*.jpg"))          # a survey without images evolves without them
    assert cli(["synth", "detections", str(folder), "--profile", "thesis-retinanet", "--out",
                str(tmp_path / "dets.json")]) == 0
