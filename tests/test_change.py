"""Change between surveys: registration, matching, transitions, tracks, scoring, and `reeflift compare`."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.change.evaluate import score_transitions
from core.change.matching import classify_links, link_colonies, near_fractions
from core.change.registration import apply, register_meshes, transform_error
from core.change.tracks import assign_tracks
from core.mesh import Mesh
from fixtures_runs import oracle_run
from reeflift.cli import main as cli


def test_classify_links_gives_every_kind():
    # a0 -> b0 (1:1, bigger), a1 -> b1 + b2 (fission), a2 + a3 -> b3 (fusion), a4 dead, b4 born
    links = [(0, 0), (1, 1), (1, 2), (2, 3), (3, 3)]
    area_a = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    area_b = np.array([1.2, 0.4, 0.4, 2.0, 0.1])
    t = classify_links(5, 5, links, area_a, area_b, 1.05)
    got = {(x["type"], tuple(x["a"]), tuple(x["b"])) for x in t}
    assert got == {("grow", (0,), (0,)), ("fission", (1,), (1, 2)), ("fusion", (2, 3), (3,)),
                   ("dead", (4,), ()), ("born", (), (4,))}
    t = classify_links(1, 1, [(0, 0)], np.array([1.0]), np.array([1.04]), 1.05)
    assert t[0]["type"] == "same"
    t = classify_links(1, 1, [(0, 0)], np.array([1.0]), np.array([0.9]), 1.05)
    assert t[0]["type"] == "shrink"


def test_link_rule_needs_the_smaller_on_the_larger_and_same_class():
    rng = np.random.default_rng(0)
    big = rng.uniform(0, 1, (4000, 3)) * [1, 1, 0]
    part = big[big[:, 0] < 0.4]                    # 40 % of big, entirely on it
    speck = big[(big[:, 0] < 0.03) & (big[:, 1] < 0.03)]  # < 1 % of big
    far = big + [5, 0, 0]
    near_ab, near_ba = near_fractions([big], [part, speck, far], tol=0.03)
    assert near_ba[0, 0] == 1.0 and near_ba[0, 2] == 0.0
    links = link_colonies(near_ab, near_ba, np.array([1.0]), np.array([0.4, 0.001, 1.0]), np.array([3]),
                          np.array([3, 3, 3]))
    assert links == [(0, 0)]  # the speck covers too little of the big one; the far one nothing
    assert link_colonies(near_ab, near_ba, np.array([1.0]), np.array([0.4, 0.001, 1.0]), np.array([3]),
                         np.array([4, 4, 4])) == []


def test_tracks_persist_over_three_surveys_and_join_at_fusion():
    ids = [[0, 1, 2], [10, 11, 12], [20, 21]]
    links = [[(0, 10), (1, 11)], [(10, 20), (11, 21), (12, 21)]]  # 2 dies... no: 2 -> none, 12 born, 11+12 fuse
    tr = assign_tracks(ids, links)
    assert tr[0][0] == tr[1][10] == tr[2][20]
    assert tr[0][1] == tr[1][11] == tr[2][21] == tr[1][12]
    assert tr[0][2] not in {tr[0][0], tr[0][1]}
    assert len({tr[0][0], tr[0][1], tr[0][2]}) == 3
    with pytest.raises(ValueError):
        assign_tracks(ids, links[:1])


def test_score_transitions_counts_type_and_sides():
    truth = [{"type": "grow", "a": [1], "b": [1]}, {"type": "fission", "a": [2], "b": [5, 6]},
             {"type": "born", "a": [], "b": [7]}]
    rep_a = [1, 2, None]
    rep_b = [1, 5, 6, 7]
    pred = [{"type": "grow", "a": [0], "b": [0]}, {"type": "fission", "a": [1], "b": [1, 2]},
            {"type": "born", "a": [], "b": [3]}, {"type": "dead", "a": [2], "b": []}]
    s = score_transitions(pred, truth, rep_a, rep_b)
    assert s["transition_recall"] == 1.0 and s["transition_precision"] == 0.75
    pred[0]["type"] = "same"  # wrong type: not recovered
    pred[1]["b"] = [1]        # one child missing: not recovered
    s = score_transitions(pred, truth, rep_a, rep_b)
    assert s["n_recovered"] == 1
    # what went wrong, for reading: the grow was read as same, the fission lost a child; the dead
    # colony stands for no true one
    assert s["confusion"] == {"grow": {"same": 1}, "fission": {"fission": 1}, "born": {"ok": 1}}
    assert s["false_positives"] == {"same": {"grow": 1}, "fission": {"fission": 1}, "dead": {"no true colony": 1}}


def _terrain(n=120, seed=0):
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0, 6, n), np.linspace(0, 4, n))
    z = 0.15 * np.sin(1.3 * x) * np.cos(1.7 * y) + 0.05 * np.sin(4.1 * x + 1) + 0.03 * rng.standard_normal(x.shape)
    from core.synth.terrain import grid_faces

    return Mesh(np.stack([x.ravel(), y.ravel(), z.ravel()], 1), grid_faces(n, n), face_labels=np.zeros(2 * (n - 1) ** 2))


def test_registration_recovers_a_known_similarity():
    fixed = _terrain()
    m = np.eye(4)
    m[:3, :3] = 1.01 * Rotation.from_rotvec(np.radians(2.0) * np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])).as_matrix()
    centre = fixed.vertices.mean(axis=0)
    m[:3, 3] = centre - m[:3, :3] @ centre + [0.06, -0.07, 0.04]
    moving = Mesh(apply(m, fixed.vertices), fixed.faces, face_labels=fixed.face_labels)
    reg = register_meshes(moving, fixed, n_samples=20000)
    err = transform_error(reg.transform, np.linalg.inv(m), moving.vertices)
    assert err["rms"] < 0.005
    assert reg.residual_rms < 0.005 and abs(reg.scale - 1 / 1.01) < 2e-3
    assert transform_error(np.eye(4), np.linalg.inv(m), moving.vertices)["rms"] > 0.08


@pytest.fixture(scope="module")
def runs(tmp_path_factory, synth_cache, tiny_dir):
    root = tmp_path_factory.mktemp("change")
    # copies (the oracle run writes its detections into the survey) of the cached pair: b names its parent by
    # the sha256 of a's truth (core.synth.lineage), so the truth report still knows the copies as parent and child
    synth_cache.copy(tiny_dir, root / "a")
    synth_cache.copy(synth_cache.evolved(tiny_dir, 2.0, 3), root / "b")
    for s in ("a", "b"):
        oracle_run(root / s, root / f"run_{s}")
    return root


def test_compare_cli_on_an_evolved_tiny_survey(runs, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cli(["compare", str(runs / "run_a"), str(runs / "run_b"), "--out", str(out)]) == 0  # in process
    stdout = capsys.readouterr().out
    changes = json.loads((out / "changes.json").read_text())
    pair = changes["pairs"][0]
    assert pair["registration"]["residual_rms"] < 0.01 and changes["units"]["length"] == "m"
    # synthetic surveys carry no markers: auto registers by ICP and says why
    assert pair["registration"]["method"] == "icp" and "0 marker label(s)" in pair["registration"]["method_note"]
    assert "registration (icp)" in stdout
    kinds = {t["type"] for t in pair["transitions"]}
    assert {"born", "dead"} <= kinds
    report = json.loads((out / "report.json").read_text())
    assert report["registration_error_rms_m"] < 0.01 < report["misregistration_before_rms_m"]
    # nearly every structural true transition (fission, fusion, born, dead) is found (5 of 7 measured)
    structural = {k: v for k, v in report["per_type"].items() if k in ("fission", "fusion", "born", "dead")}
    assert sum(v["recovered"] for v in structural.values()) >= sum(v["n_true"] for v in structural.values()) - 2
    assert report["transition_precision"] > 0.5 and report["transition_recall"] > 0.5
    assert (out / "overlay_0_1.png").stat().st_size > 10000
    ids_a = {c["id"] for c in json.loads((runs / "run_a" / "colonies.json").read_text())["colonies"]}
    assert set(map(int, changes["tracks"][0]["track_of_colony"])) == ids_a


def test_compare_cli_refuses_bad_runs(runs, tmp_path, capsys):
    # in process: the refusals are the command's, not the interpreter's (a `reeflift` start is ~2 s of imports)
    assert cli(["compare", str(tmp_path), str(runs / "run_b"), "--out", str(tmp_path / "o")]) == 2
    assert "colonies.json" in capsys.readouterr().err
    assert cli(["compare", str(runs / "run_a"), str(runs / "run_b"), "--survey", str(runs / "a"), "--out",
                str(tmp_path / "o")]) == 2
    assert "--survey" in capsys.readouterr().err
    assert cli(["compare", str(runs / "run_a"), str(runs / "run_b"), "--registration", "markers", "--out",
                str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "markers" in err and "needs shared markers" in err


def test_small_fragments_do_not_make_a_fusion_or_fission():
    # a0 (big) + a1 (a 5 % fragment) -> b0: one colony that grew, with a fragment riding along
    t = classify_links(2, 1, [(0, 0), (1, 0)], np.array([1.0, 0.05]), np.array([1.3]), 1.05)
    assert t == [{"type": "grow", "a": [0], "b": [0], "fragments_a": [1], "fragments_b": []}]
    # two real parents of similar size still fuse
    t = classify_links(2, 1, [(0, 0), (1, 0)], np.array([1.0, 0.4]), np.array([1.5]), 1.05)
    assert t[0]["type"] == "fusion" and "fragments_a" not in t[0]


def _dome_mesh(n=61, size=1.2, radius=0.18, height=0.15):
    """A flat ground grid (2 cm) with a smooth dome (a massive coral) of `radius` at its centre."""
    from core.synth.terrain import grid_faces

    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    r = np.hypot(x - size / 2, y - size / 2)
    z = np.where(r < radius, height * np.sqrt(np.clip(1 - (r / radius) ** 2, 0, 1)), 0.0)
    m = Mesh(np.stack([x.ravel(), y.ravel(), z.ravel()], 1), grid_faces(n, n))
    c = m.face_centroids
    rc = np.hypot(c[:, 0] - size / 2, c[:, 1] - size / 2)
    return m, rc, c


def _labelled(mesh, labels):
    return Mesh(mesh.vertices, mesh.faces, face_labels=labels)


def test_ground_filter_finds_the_dome_and_not_the_ground():
    from core.change.surface_change import RAISED, ground_heights

    m, rc, c = _dome_mesh()
    h = ground_heights(m, np.array([0.0, 0.0, 1.0]))
    assert np.all(h[rc > 0.2] < 0.01)                       # the ground, bleed's place, is at height 0
    assert np.mean(h[rc < 0.1] > RAISED) > 0.9               # the dome's body stands off it


def test_pair_change_tells_partial_mortality_from_label_bleed_and_holes():
    from core.change.surface_change import SurfaceIndex, pair_change

    m, rc, c = _dome_mesh()
    dome = np.flatnonzero(rc < 0.18)
    wide = np.where(rc < 0.18 + 0.12, 3, 0)      # the earlier survey's labels bleed 12 cm onto the ground
    narrow = np.where(rc < 0.18 + 0.01, 3, 0)    # the later one's 1 cm: the facet sets differ by 2.4x
    a = _labelled(m, wide)
    ia = SurfaceIndex(a)
    faces_a = np.flatnonzero(wide == 3)
    rng = np.random.default_rng(0)
    same = pair_change(ia, SurfaceIndex(_labelled(m, narrow)), faces_a, np.flatnonzero(narrow == 3), 3, rng)
    assert m.face_areas[narrow == 3].sum() < 0.6 * m.face_areas[wide == 3].sum()  # TagLab's rule: "shrink"
    assert same["type"] == "same" and same["loss"] < 0.05
    # partial mortality: a dead disc on the dome's side turns substrate; the skeleton stays in place
    dead = narrow.copy()
    dead[np.hypot(c[:, 0] - 0.6 - 0.12, c[:, 1] - 0.6) < 0.1] = 0
    shrink = pair_change(ia, SurfaceIndex(_labelled(m, dead)), faces_a, np.flatnonzero(dead == 3), 3, rng)
    assert shrink["type"] == "shrink" and shrink["loss"] > 0.1 and max(shrink["moved_a"], shrink["moved_b"]) < 0.01
    # a hole in the later survey where the earlier one's labels bled (ground at the dome's foot its
    # cameras missed): the earlier colony's surface there has no counterpart, which is no change
    hole_at = (c[:, 0] > 0.55) & (rc > 0.19) & (rc < 0.3)
    keep = np.flatnonzero(~hole_at)
    holed = Mesh(m.vertices, m.faces[keep], face_labels=narrow[keep])
    d_far = SurfaceIndex(holed).closest(c[faces_a])[0] > 0.015
    assert np.mean(d_far) > 0.1  # a tenth of the earlier colony's facets lie over the hole
    hole = pair_change(ia, SurfaceIndex(holed), faces_a, np.flatnonzero(holed.face_labels == 3), 3, rng)
    assert hole["type"] == "same" and hole["moved_a"] < 0.02 and hole["loss"] < 0.05
    assert len(dome) > 100


def test_prune_links_drops_weak_links_and_splits_crossed_pairs():
    from core.change.matching import classify_links, prune_links

    # a0 -> b0 and a1 -> b1 (two neighbours), plus crossed links from one survey's loose segmentation
    near_ab = np.array([[0.95, 0.35], [0.72, 0.9]])
    near_ba = np.array([[0.8, 0.75], [0.2, 0.5]])
    area_a, area_b = np.array([0.7, 0.17]), np.array([0.9, 0.28])
    links = [(0, 0), (0, 1), (1, 0), (1, 1)]
    kept = prune_links(links, near_ab, near_ba, area_a, area_b)
    assert kept == [(0, 0), (1, 1)]
    assert {t["type"] for t in classify_links(2, 2, kept, area_a, area_b)} <= {"same", "grow", "shrink"}
    # a spurious piece a1 lying only partly (0.6 < STRONG) on b0: dropped, a0 -> b0 stays one pair
    near_ab = np.array([[0.8], [0.6]])
    near_ba = np.array([[0.7], [0.25]])
    kept = prune_links([(0, 0), (1, 0)], near_ab, near_ba, np.array([0.7, 0.3]), np.array([0.8]))
    assert kept == [(0, 0)]
    # a real fission keeps both children (each lies on the parent)
    near_ab = np.array([[0.55, 0.45]])
    near_ba = np.array([[0.99, 0.98]])
    assert prune_links([(0, 0), (0, 1)], near_ab, near_ba, np.array([0.25]), np.array([0.12, 0.08])) == [(0, 0), (0, 1)]
    # two colonies left with only weak links, each the other's best: their link comes back
    near_ab = np.array([[0.59, 0.35]])
    near_ba = np.array([[0.49, 0.55]])
    assert prune_links([(0, 0), (0, 1)], near_ab, near_ba, np.array([0.107]), np.array([0.133, 0.05])) == [(0, 0)]


def test_interleaved_pieces_ride_along_and_touching_colonies_still_fuse():
    from core.change.matching import absorb_pieces, classify_links, interleaved_pieces

    rng = np.random.default_rng(1)
    rods = rng.uniform(0, 0.4, (3000, 3)) * [1, 1, 0.5]            # one colony's branches
    half_a, half_b = rods[:1800], rods[1800:] + 0.004               # split by one survey's segmentation
    other = rods + [0.45, 0, 0]                                      # a touching neighbour of its class
    # split pieces interleave: a fusion of them is one colony that grew
    pieces = interleaved_pieces(2, 1, [(0, 0), (1, 0)], [half_a, half_b], [rods], np.array([0.6, 0.4]),
                                np.array([1.2]))
    assert pieces == ({1}, set())
    t = classify_links(2, 1, [(0, 0), (1, 0)], np.array([0.6, 0.4]), np.array([1.2]), 1.05, *pieces)
    assert t[0]["type"] != "fusion" and t[0]["fragments_a"] == [1]
    # two neighbours that touch do not interleave: a true fusion stays a fusion
    both = np.concatenate([rods, other])
    pieces = interleaved_pieces(2, 1, [(0, 0), (1, 0)], [rods, other], [both], np.array([1.0, 1.0]), np.array([2.0]))
    assert pieces == (set(), set())
    # a stray piece the links left "born", lying in its colony's branches, joins that colony's transition
    trans = [{"type": "same", "a": [0], "b": [0]}, {"type": "born", "a": [], "b": [1]},
             {"type": "born", "a": [], "b": [2]}]
    out = absorb_pieces(trans, [rods], [half_a, half_b, other + [0.3, 0, 0]], np.array([6]), np.array([6, 6, 6]))
    assert [t["type"] for t in out] == ["same", "born"] and out[0]["fragments_b"] == [1]


def test_held_by_other_tells_a_recruit_from_tissue_both_surveys_hold():
    from core.change.rejoin import HELD_CORAL, HELD_ON, held_by_other
    from core.change.surface_change import SurfaceIndex

    m, rc, c = _dome_mesh()
    dome = np.flatnonzero(rc < 0.18)
    rng = np.random.default_rng(0)
    # the earlier survey has the dome, labelled coral (here as a similar class, 4): tissue it holds
    on, coral = held_by_other(m, SurfaceIndex(_labelled(m, np.where(rc < 0.18, 4, 0))), dome, rng, 0.015)
    assert on > HELD_ON and coral > 0.95
    # the same place labelled substrate in the earlier survey: a colony newly labelled there
    on, coral = held_by_other(m, SurfaceIndex(_labelled(m, np.zeros(m.n_faces, np.int64))), dome, rng, 0.015)
    assert on > HELD_ON and coral < HELD_CORAL
    # a recruit: the earlier survey's ground is flat where the dome now stands
    flat = Mesh(m.vertices * [1, 1, 0], m.faces, face_labels=np.where(rc < 0.18, 3, 0))
    on, _ = held_by_other(m, SurfaceIndex(flat), dome, rng, 0.015)
    assert on < HELD_ON


def test_rejoin_held_makes_fission_fusion_and_keeps_pieces_and_recruits():
    from core.change.rejoin import rejoin_held

    rng = np.random.default_rng(2)
    body = rng.uniform(0, 0.4, (4000, 3)) * [1, 1, 0.3]
    left, right = body[body[:, 0] < 0.18], body[body[:, 0] > 0.22]     # a dead band splits it in two
    far = body + [3, 0, 0]
    cls = np.array([2, 2])
    held = {("b", 1): (1.0, 0.9), ("b", 2): (0.3, 0.0)}                # b2: new geometry, a recruit
    trans = [{"type": "shrink", "a": [0], "b": [0]}, {"type": "born", "a": [], "b": [1]},
             {"type": "born", "a": [], "b": [2]}]
    out = rejoin_held(trans, [body], [left, right, far], cls[:1], np.array([2, 2, 2]), np.array([0.16]),
                      np.array([0.07, 0.07, 0.16]), held, 0.03)
    assert sorted((t["type"], tuple(t["a"]), tuple(t["b"])) for t in out) == [("born", (), (2,)), ("fission", (0,), (0, 1))]
    # not held (labelled substrate in the other survey): the born colony stays born
    out = rejoin_held(trans, [body], [left, right, far], cls[:1], np.array([2, 2, 2]), np.array([0.16]),
                      np.array([0.07, 0.07, 0.16]), {("b", 1): (1.0, 0.1)}, 0.03)
    assert [t["type"] for t in out] == ["shrink", "born", "born"]
    # fusion: a0 left dead on the fused colony b0, which holds both parents' area
    trans = [{"type": "same", "a": [1], "b": [0]}, {"type": "dead", "a": [0], "b": []}]
    out = rejoin_held(trans, [left, right], [body], cls, cls[:1], np.array([0.07, 0.07]), np.array([0.16]),
                      {("a", 0): (1.0, 0.8)}, 0.03)
    assert [(t["type"], t["a"], t["b"]) for t in out] == [("fusion", [0, 1], [0])]
    # ... but a fused colony far smaller than its would-be parents: a0 is a piece of a1's colony
    out = rejoin_held(trans, [left, right], [body], cls, cls[:1], np.array([0.07, 0.07]), np.array([0.08]),
                      {("a", 0): (1.0, 0.8)}, 0.03)
    assert [(t["type"], t["a"], t["b"], t["fragments_a"]) for t in out] == [("same", [1], [0], [0])]
    # a dead and a born colony of one class lying on each other: one colony, matched 1 -> 1
    trans = [{"type": "dead", "a": [0], "b": []}, {"type": "born", "a": [], "b": [0]}]
    out = rejoin_held(trans, [body], [body + 0.002], cls[:1], cls[:1], np.array([0.16]), np.array([0.16]),
                      {("a", 0): (1.0, 0.9), ("b", 0): (1.0, 0.9)}, 0.03)
    assert [(t["a"], t["b"]) for t in out] == [([0], [0])]
