"""Synthetic surveys (`reeflift synth`): the tiny preset generated once, checked against its own truth."""
from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from core.boxes import xywh_to_xyxy
from core.evaluation.ap import evaluate_2d
from core.io.coco import read_coco
from core.io.mesh import load_mesh
from core.raycast import RayCaster
from core.synth import generate_survey, preset
from core.synth.detections import ap_table, simulate_detections
from core.vocabulary import Vocabulary


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "tiny"
    stats = generate_survey("tiny", 0, out, progress=False)
    return out, stats


@pytest.fixture(scope="module")
def survey(tiny):
    from core.survey import load_survey

    return load_survey(tiny[0])


def test_layout_and_counts(tiny):
    out, stats = tiny
    for p in ("mesh.ply", "cameras.xml", "annotations.json", "split.json", "truth/face_labels.npy",
              "truth/face_colony.npy", "truth/colonies.json"):
        assert (out / p).exists(), p
    ann = read_coco(out / "annotations.json")
    assert ann.categories == Vocabulary.default().coco_categories()
    assert 10 <= len(ann.images) <= 16
    jpgs = sorted(p.stem for p in (out / "images").glob("*.jpg"))
    assert jpgs == sorted(Path(im["file_name"]).stem for im in ann.images)
    assert all(im["width"] == 640 and im["height"] == 360 for im in ann.images)
    assert 15_000 <= stats["n_faces"] <= 40_000
    # every class present at least twice, and annotated
    assert min(stats["colonies_per_class"].values()) >= 2
    assert {a["category_id"] for a in ann.annotations} == set(range(1, 8))
    split = json.loads((out / "split.json").read_text())
    assert set(split["train"]).isdisjoint(split["test"]) and split["test"]
    assert sorted(split["train"] + split["test"]) == sorted(im["file_name"] for im in ann.images)


def test_load_survey(survey, tiny):
    assert len(survey.images) == tiny[1]["n_images"]
    assert survey.truth is not None and len(survey.truth.face_labels) == survey.mesh.n_faces
    assert survey.image_ids("test") and survey.image_ids("train")
    assert not survey.warnings


def test_cameras_round_trip(tiny):
    from core.io.cameras import load_cameras

    out, _ = tiny
    cams = load_cameras(out / "cameras.xml")
    true = json.loads((out / "truth" / "true_poses.json").read_text())
    assert set(cams) == set(true)
    meta = json.loads((out / "truth" / "synth.json").read_text())
    T = np.array(meta["chunk_transform"])
    assert not np.allclose(T[:3, :3], np.eye(3) * np.cbrt(np.linalg.det(T[:3, :3])))  # non-trivial rotation
    assert abs(np.cbrt(np.linalg.det(T[:3, :3])) - 1) > 0.05 and np.linalg.norm(T[:3, 3]) > 1
    cfg = preset("tiny")
    for label, cam in cams.items():
        pose = np.array(true[label]).reshape(4, 4)
        np.testing.assert_allclose(cam.pose, pose, atol=1e-9, rtol=0)
        assert cam.width == 640 and cam.height == 360
        d = cam.intrinsics.distortion
        np.testing.assert_allclose([d.k1, d.k2, d.k3, d.p1, d.p2], cfg.distortion, atol=1e-12)


def test_boxes_equal_visible_extent(survey, tiny):
    """Re-render the instance map from the written mesh and cameras: every box is its colony's extent."""
    check_boxes_equal_visible_extent(survey)


def check_boxes_equal_visible_extent(survey) -> None:
    colony = np.append(survey.truth.face_colony, -1)
    caster = RayCaster(survey.mesh)
    anns = survey.annotations.annotations
    for image_id, info in survey.images.items():
        cam = survey.cameras[info.camera_label]
        inst = colony[caster.render_face_ids(cam)]
        mine = {a["colony_id"]: a for a in anns if a["image_id"] == image_id}
        ids, counts = np.unique(inst[inst >= 0], return_counts=True)
        for cid, n in zip(ids, counts):
            ys, xs = np.nonzero(inst == cid)
            box = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
            big = n >= 30 and box[2] - box[0] >= 4 and box[3] - box[1] >= 4
            assert (cid in mine) == big, (image_id, cid, n)
            if big:
                a = mine[cid]
                assert a["bbox"] == [box[0], box[1], box[2] - box[0], box[3] - box[1]]
                assert a["category_id"] == survey.truth.colony_by_id()[int(cid)]["class_id"]
                assert a["area"] == n


def test_visible_truth_facets_inside_boxes(survey):
    check_visible_truth_facets_inside_boxes(survey)


def check_visible_truth_facets_inside_boxes(survey) -> None:
    """Visible truth facets project (`Camera.project`) into their colony's box in every image."""
    mesh, truth = survey.mesh, survey.truth
    caster = survey.caster
    cents = mesh.face_centroids
    anns = survey.annotations.annotations
    checked = 0
    for image_id, info in survey.images.items():
        cam = survey.cameras[info.camera_label]
        for a in (a for a in anns if a["image_id"] == image_id):
            faces = np.flatnonzero(truth.face_colony == a["colony_id"])
            vis = caster.visible(cam, cents[faces], margin=1.0)
            px = cam.project(cents[faces][vis])
            x0, y0, x1, y1 = xywh_to_xyxy(np.array([a["bbox"]]))[0]
            tol = 1.5
            inside = (px[:, 0] >= x0 - tol) & (px[:, 0] <= x1 + tol) & (px[:, 1] >= y0 - tol) & (px[:, 1] <= y1 + tol)
            assert inside.size == 0 or inside.mean() >= 0.995, (image_id, a["colony_id"], inside.mean())
            checked += int(vis.sum())
    assert checked > 1000


def test_truth_records(survey):
    truth, mesh = survey.truth, survey.mesh
    recs = truth.colonies
    assert recs and {r["class_id"] for r in recs} == set(range(1, 8))
    areas = mesh.face_areas
    for r in recs:
        faces = np.flatnonzero(truth.face_colony == r["id"])
        assert r["n_faces"] == len(faces) > 0
        assert np.all(truth.face_labels[faces] == r["class_id"])
        v = mesh.vertices[np.unique(mesh.faces[faces])]
        np.testing.assert_allclose(r["aabb"], np.r_[v.min(0), v.max(0)], atol=1e-6)
        assert r["class_name"] == Vocabulary.default().name(r["class_id"])
        np.testing.assert_allclose(r["surface_area"], areas[faces].sum(), rtol=1e-5)
        l, w, h = r["obb"]["size"]
        assert l >= w > 0 and h > 0 and -np.pi / 2 < r["obb"]["heading"] <= np.pi / 2
        ax, ay = r["aabb"][3] - r["aabb"][0], r["aabb"][4] - r["aabb"][1]
        assert 0 < r["planar_area"] <= ax * ay * 1.05 + 1e-3
    assert np.all(truth.face_labels[truth.face_colony < 0] == 0)
    assert any(r["touching"] >= 0 for r in recs)


def test_label_accuracy_band(survey, tiny):
    truth = survey.truth
    col = truth.face_colony >= 0
    acc = np.mean(survey.mesh.face_labels[col] == truth.face_labels[col])
    assert 0.84 <= acc <= 0.91
    assert tiny[1]["labels"]["colony_accuracy"] == pytest.approx(acc)
    # labels bleed into the substrate near colonies
    assert np.mean(survey.mesh.face_labels[~col] != 0) > 0.005


def test_simulated_detections(survey, tiny):
    out, _ = tiny
    ann = survey.annotations
    ids = sorted(survey.images)
    gt = ann.boxes_for(ids)
    oracle = simulate_detections(out, "oracle", 0)
    assert evaluate_2d(oracle, gt, range(1, 8))["map"] == pytest.approx(100.0)
    for prof in ("noisy", "thesis-retinanet", "thesis-faster-rcnn"):
        d = simulate_detections(survey, prof, 3)
        res = evaluate_2d(d, gt, range(1, 8))
        assert 20 < res["map"] < 95, (prof, res["map"])
        curves = res["curves"]
        tp = np.concatenate([c.scores[c.tp] for c in curves.values()])
        fp = np.concatenate([c.scores[~c.tp] for c in curves.values()])
        assert tp.mean() > fp.mean() and fp.max() > tp.min()
    a = simulate_detections(out, "thesis-retinanet", 5)
    b = simulate_detections(out, "thesis-retinanet", 5)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert ap_table(out, "oracle", split="test")["map"] == pytest.approx(100.0)


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_determinism(tmp_path):
    cfg = replace(preset("tiny"), image_size=(320, 180), colonies_per_class=(1, 1, 1, 1, 1, 1, 2), plot_size=(2.4, 1.6))
    a = generate_survey(cfg, 11, tmp_path / "a", progress=False)
    generate_survey(cfg, 11, tmp_path / "b", progress=False)
    da, db = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert da == db and len(da) > 8
    c = generate_survey(cfg, 12, tmp_path / "c", progress=False)
    assert _digest(tmp_path / "c")["mesh.ply"] != da["mesh.ply"]
    assert a["n_images"] >= 2 and c["n_images"] >= 2


def test_mesh_ply_has_one_label_property(tiny):
    out, _ = tiny
    head = (out / "mesh.ply").read_bytes()[:600].split(b"end_header")[0].decode()
    assert "binary_little_endian" in head
    face_props = head.split("element face")[1].splitlines()[1:]
    assert [ln.split()[-1] for ln in face_props if ln.startswith("property")] == ["vertex_indices", "label"]
    m = load_mesh(out / "mesh.ply")
    assert m.face_labels is not None and m.face_labels.max() <= 7


def test_cli(tmp_path, tiny):
    from reeflift.cli import main

    out, _ = tiny
    assert main(["synth", "detections", str(out), "--profile", "noisy", "--seed", "1", "--out",
                 str(tmp_path / "d.json")]) == 0
    dets = json.loads((tmp_path / "d.json").read_text())
    assert dets and {"image_id", "category_id", "bbox", "score"} <= set(dets[0])
    cfgdir = tmp_path / "cli"
    assert main(["synth", "--preset", "tiny", "--seed", "2", "--out", str(cfgdir), "--image-size", "160", "90",
                 "--quiet", "--colony-scale", "0.5"]) == 0
    assert (cfgdir / "annotations.json").exists()


def test_area_split_keeps_test_colonies_out_of_training_images():
    from core.cameras import Camera, Intrinsics, look_at
    from core.synth.writer import area_split

    intr = Intrinsics(100, 80, 50.0, 50.0, 50.0, 40.0)
    cams = [Camera(f"c{k}", intr, look_at(np.array([x, 0.0, 1.5]), np.array([x, 0.0, 0.0]), up=(1.0, 0.0, 0.0)))
            for k, x in enumerate([0.5, 1.5, 2.5, 3.5])]
    seen = [np.array([1]), np.array([1, 2]), np.array([2, 3]), np.array([3])]
    split, buffer = area_split(cams, seen, (3.0, -1.0, 4.0, 1.0))
    # c3 is over the area; it sees colony 3, which c2 also sees: c2 is in neither portion
    assert split == {"train": ["c0.jpg", "c1.jpg"], "test": ["c3.jpg"]} and buffer == ["c2.jpg"]


def test_area_split_survey(tmp_path):
    from dataclasses import replace

    cfg = replace(preset("tiny"), n_plots=2, split="area", test_area="plot")
    stats = generate_survey(cfg, 3, tmp_path, progress=False)
    split = json.loads((tmp_path / "split.json").read_text())
    assert split["test"] and all(n.startswith("P2_") for n in split["test"])
    assert split["train"] and all(n.startswith("P1_") for n in split["train"])
    assert stats["split"] == "area" and stats["n_train"] + stats["n_test"] + stats["n_buffer"] == stats["n_images"]
    ann = read_coco(tmp_path / "annotations.json")
    name = {im["id"]: im["file_name"] for im in ann.images}
    test_cols = {a["colony_id"] for a in ann.annotations if name[a["image_id"]] in set(split["test"])}
    train_cols = {a["colony_id"] for a in ann.annotations if name[a["image_id"]] in set(split["train"])}
    assert test_cols and train_cols and test_cols.isdisjoint(train_cols)


def _matched(dets, gt, image_id, box):
    """Detections of one image overlapping `box` (xyxy) at IoU >= 0.5, best first."""
    from core.boxes import iou_2d

    m = dets.image_ids == image_id
    if not m.any():
        return np.zeros(0, int), np.zeros(0)
    iou = iou_2d(np.asarray(box, float)[None], dets.boxes[m])[0]
    idx = np.flatnonzero(m)[np.argsort(-iou)]
    return idx, np.sort(iou)[::-1]


CLEAN = dict(difficulty=(0.0,) * 7, merge_prob=0.0, split_prob=0.0, confusion=0.0)


def test_lookalike_patches_persist_across_views(survey):
    from core.synth.detections import Profile, _Holder

    ann = survey.annotations
    ids = sorted(survey.images)[:4]
    # a survey of 100 images, 4 of which show the patch: its class's false positives (0.2 an image) are
    # more than the patch can carry, so it fires in every view
    dis = {"patches": [{"id": 0, "n_views": 4}], "n_images": 100, "class_box_median": {},
           "boxes": [{"image_id": i, "patch_id": 0, "bbox": [300, 150, 40, 30]} for i in ids]}
    holder = _Holder(ann, survey.split, dis)
    prof = Profile(difficulty=(0.3,) * 7, persistent_share=1.0, patch_fire=1.0)
    dets = simulate_detections(holder, prof, 2, image_ids=ids)
    classes = set()
    for i in ids:
        idx, iou = _matched(dets, None, i, [300, 150, 340, 180])
        assert len(iou) and iou[0] > 0.6  # the patch is boxed in every view ...
        classes.add(int(dets.class_ids[idx[0]]))
    assert len(classes) == 1  # ... as the same class
    indep = simulate_detections(holder, Profile(difficulty=(0.3,) * 7), 2, image_ids=ids)
    assert sum(bool((_matched(indep, None, i, [300, 150, 340, 180])[1] > 0.6).any()) for i in ids) < 2
    with pytest.raises(Exception, match="distractors"):
        simulate_detections(_Holder(ann, survey.split, None), prof, 2, image_ids=ids)


def test_loose_boxes_take_in_background(survey):
    from core.synth.detections import Profile

    ids = sorted(survey.images)
    gt = survey.annotations.boxes_for(ids)
    area = lambda b: (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    ratios = {}
    for loose in (0.0, 0.1):
        d = simulate_detections(survey, Profile(**CLEAN, loose=loose), 4, image_ids=ids)
        r = []
        for k in range(len(gt)):
            idx, iou = _matched(d, gt, gt.image_ids[k], gt.boxes[k])
            if len(iou) and iou[0] > 0.5 and gt.boxes[k, 0] > 2 and gt.boxes[k, 2] < 638:
                r.append(area(d.boxes[idx[:1]])[0] / area(gt.boxes[k:k + 1])[0])
        ratios[loose] = np.median(r)
    assert ratios[0.0] == pytest.approx(1.0, abs=0.05) and ratios[0.1] > 1.12


def test_large_colonies_get_several_boxes_and_border_boxes_stop_short(survey):
    from core.synth.detections import Profile

    ids = sorted(survey.images)
    gt = survey.annotations.boxes_for(ids)
    big = np.flatnonzero((gt.boxes[:, 2] - gt.boxes[:, 0]) / 640 > 0.3)
    assert len(big)
    d = simulate_detections(survey, Profile(**{**CLEAN, "split_prob": 1.0}, split_size=0.3), 4, image_ids=ids)
    for k in big:
        b = gt.boxes[k]
        m = d.image_ids == gt.image_ids[k]
        inside = (d.boxes[m, 0] >= b[0] - 1) & (d.boxes[m, 2] <= b[2] + 1) & (d.class_ids[m] == gt.class_ids[k])
        assert inside.sum() >= 2
    left = np.flatnonzero((gt.boxes[:, 0] <= 1) & (gt.boxes[:, 2] - gt.boxes[:, 0] > 20))
    assert len(left)
    d = simulate_detections(survey, Profile(**CLEAN, border_cut=1.0, border_miss=1.0), 4, image_ids=ids)
    short = []
    for k in left:
        idx, iou = _matched(d, gt, gt.image_ids[k], gt.boxes[k])
        if len(iou) and iou[0] > 0.3:
            short.append(d.boxes[idx[0], 0] > 0.05 * (gt.boxes[k, 2] - gt.boxes[k, 0]))
    assert short and np.mean(short) > 0.8


def test_class_confusion_persists_per_colony(survey):
    from core.synth.detections import Profile

    ids = sorted(survey.images)
    ann = survey.annotations
    gt, col = ann.boxes_for(ids), ann.colony_ids(ids)
    d = simulate_detections(survey, Profile(**CLEAN, colony_confusion=1.0, colony_confusion_view=1.0), 4, image_ids=ids)
    by_colony: dict[int, set] = {}
    for k in range(len(gt)):
        idx, iou = _matched(d, gt, gt.image_ids[k], gt.boxes[k])
        if len(iou) and iou[0] > 0.8:
            by_colony.setdefault(int(col[k]), set()).add(int(d.class_ids[idx[0]]))
    cls = {int(c): int(k) for c, k in zip(col, gt.class_ids)}
    seen_twice = [c for c, s in by_colony.items() if s]
    assert seen_twice
    for c in seen_twice:
        assert len(by_colony[c]) == 1 and cls[c] not in by_colony[c]


def test_no_images_writes_the_same_annotations(tiny, tmp_path):
    from dataclasses import replace

    out, _ = tiny
    generate_survey(replace(preset("tiny"), images=False), 0, tmp_path, progress=False)
    assert not list((tmp_path / "images").glob("*.jpg"))
    for f in ("annotations.json", "split.json", "truth/distractors.json", "truth/colonies.json"):
        assert (tmp_path / f).read_bytes() == (out / f).read_bytes(), f


def test_calibration_fixture_simulates_like_the_survey(tiny):
    from core.synth.detections import calibration_fixture, fixture_holder

    out, _ = tiny
    fx = json.loads(json.dumps(calibration_fixture(out)))  # survives JSON
    for prof in ("thesis-retinanet", "thesis-faster-rcnn"):
        a, b = ap_table(fixture_holder(fx), prof, 3), ap_table(out, prof, 3)
        assert a["map"] == b["map"] and a["ap"].keys() == b["ap"].keys()
        np.testing.assert_array_equal(list(a["ap"].values()), list(b["ap"].values()))  # NaN: no test truth
