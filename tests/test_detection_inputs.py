"""Detector inputs without training: annotation checks, splits, imports, checkpoints, AP, reports."""
from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: see core/detection/__init__.py

import dataclasses
import json

import numpy as np
import pytest
import torch

from core.errors import InputError
from core.vocabulary import Vocabulary
from core.boxes import Detections2D, iou_2d
from core.evaluation.ap import match_ranked
from core.detection.checkpoint import check_vocabulary, load_checkpoint, load_detector, save_checkpoint
from core.detection.data import AugmentConfig, DetectionDataset, LabelMap, augment_sample, collect_targets
from core.detection.evaluate import evaluate_detections, evaluate_survey, write_report
from core.detection.importing import import_detections
from core.detection.models import ARCHS, LIGHT_ARCHS, ModelSpec, build_model, default_anchors, no_frozen_norm
from core.detection.surveyview import load_image_survey, split_image_ids
from core.detection.train import TrainConfig, lr_factor, train_detector
from fixtures_detection import edit_annotations, make_blob_survey


@pytest.fixture()
def survey_dir(tmp_path):
    return make_blob_survey(tmp_path / "s", n_images=3, split={"train": [0, 1], "test": [2]})


def test_fixture_survey_loads(survey_dir):
    s = load_image_survey(survey_dir)
    assert sorted(s.images) == [1, 2, 3]
    assert split_image_ids(s, "train") == [1, 2] and split_image_ids(s, "test") == [3]
    t = collect_targets(s)
    assert sum(len(v[0]) for v in t.values()) == len(s.annotations.annotations) > 0


def test_unknown_image_in_annotations(survey_dir):
    edit_annotations(survey_dir, lambda d: d["annotations"][0].update(image_id=99))
    with pytest.raises(InputError) as e:
        collect_targets(load_image_survey(survey_dir))
    assert "annotations.json" in e.value.source and "annotations[0]" in e.value.element and "99" in e.value.problem


def test_box_outside_image(survey_dir):
    edit_annotations(survey_dir, lambda d: d["annotations"][1].update(bbox=[300, 200, 80, 80]))
    with pytest.raises(InputError) as e:
        collect_targets(load_image_survey(survey_dir))
    assert "annotations[1]" in e.value.element and "outside" in e.value.problem


def test_box_slightly_outside_is_clipped(survey_dir):
    edit_annotations(survey_dir, lambda d: d["annotations"][0].update(bbox=[-1.0, -1.5, 40, 30], image_id=1))
    t = collect_targets(load_image_survey(survey_dir))
    assert t[1][0].min() >= 0


def test_category_outside_vocabulary(survey_dir):
    edit_annotations(survey_dir, lambda d: (d["annotations"][0].update(category_id=42),
                                            d["categories"].append({"id": 42, "name": "Kelp"})))
    with pytest.raises(InputError) as e:
        collect_targets(load_image_survey(survey_dir))
    assert "42" in e.value.problem and "vocabulary" in e.value.problem


def test_empty_and_missing_splits(survey_dir):
    (survey_dir / "split.json").write_text(json.dumps({"train": [], "test": ["IMG_0002.jpg"]}))
    s = load_image_survey(survey_dir)
    with pytest.raises(InputError, match="empty"):
        split_image_ids(s, "train")
    with pytest.raises(InputError, match="no 'val' split"):
        split_image_ids(s, "val")
    (survey_dir / "split.json").write_text(json.dumps({"train": ["nope.jpg"], "test": []}))
    with pytest.raises(InputError, match="nope.jpg"):
        split_image_ids(load_image_survey(survey_dir), "train")
    with pytest.raises(InputError, match="empty"):
        train_detector(dataclasses.replace(load_image_survey(survey_dir), split={"train": []}),
                       TrainConfig(arch="retinanet_r18", epochs=1), survey_dir / "m.pt", show_progress_bar=False)


def test_missing_image_file(survey_dir):
    (survey_dir / "images" / "IMG_0001.jpg").unlink()
    s = load_image_survey(survey_dir)
    with pytest.raises(InputError, match="missing"):
        DetectionDataset(s, [1, 2], collect_targets(s), LabelMap(s.vocabulary), 120, 160)


def test_augmentation_keeps_boxes_on_their_blobs(survey_dir):
    """After flips and scale jitter, the box centre pixels are still the blob's bright colour."""
    s = load_image_survey(survey_dir)
    ds = DetectionDataset(s, [1, 2, 3], collect_targets(s), LabelMap(s.vocabulary), 240, 320,
                          augment=AugmentConfig(colour_prob=0, scale_prob=1.0, scale_min=0.8, scale_max=1.25))
    checked = 0
    for epoch in range(4):
        ds.set_epoch(epoch)
        for k in range(len(ds)):
            img, tgt, _ = ds[k]
            for b in tgt["boxes"].numpy():
                cx, cy = int((b[0] + b[2]) / 2), int((b[1] + b[3]) / 2)
                assert img[:, cy, cx].max() > 0.75, (epoch, k, b)
                checked += 1
    assert checked > 5
    # Same (seed, epoch, index) -> same sample: the basis of exact resume.
    ds.set_epoch(2)
    a, b = ds[1][0], ds[1][0]
    assert torch.equal(a, b)


def test_colour_jitter_changes_colours_only():
    rng = np.random.default_rng(0)
    img = (rng.random((40, 50, 3)) * 255).astype(np.uint8)
    boxes = np.array([[5.0, 5, 20, 30]])
    out, b2, _ = augment_sample(img, boxes, np.array([1]), AugmentConfig(hflip=0, vflip=0, scale_prob=0, colour_prob=1),
                                np.random.default_rng(1))
    assert out.shape == img.shape and out.dtype == np.uint8 and not np.array_equal(out, img)
    np.testing.assert_array_equal(b2, boxes)


@pytest.mark.parametrize("arch", ARCHS)
def test_architectures_build_trainable_norms(arch):
    spec = ModelSpec(arch, num_classes=3, min_size=96, max_size=128)
    model = build_model(spec)
    assert no_frozen_norm(model)
    assert all(p.requires_grad for p in model.parameters())
    if arch in LIGHT_ARCHS:  # the ResNet-50 forwards cost seconds and test nothing more
        model.eval()
        with torch.inference_mode():
            out = model([torch.rand(3, 96, 128)])
        assert set(out[0]) == {"boxes", "labels", "scores"}


def test_anchors_cover_thin_and_frame_filling():
    a = default_anchors("retinanet_r50", 1333)
    assert max(a.aspect_ratios) >= 4 and min(a.aspect_ratios) <= 0.25
    assert max(max(s) for s in a.sizes) >= 800


def _tiny_ckpt(path, vocabulary: Vocabulary):
    spec = ModelSpec("retinanet_r18", num_classes=len(vocabulary), min_size=64, max_size=96)
    save_checkpoint(path, {"spec": spec.to_dict(), "vocabulary": {"ids": list(vocabulary.ids),
                    "names": list(vocabulary.names)}, "model": build_model(spec).state_dict()})


def test_corrupt_and_truncated_checkpoint(tmp_path):
    good = tmp_path / "good.pt"
    _tiny_ckpt(good, Vocabulary.default())
    load_detector(good)
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 3])
    with pytest.raises(InputError) as e:
        load_checkpoint(bad)
    assert "truncated.pt" in str(e.value)
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    with pytest.raises(InputError, match="junk.pt"):
        load_detector(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(InputError, match="not a reeflift detector checkpoint"):
        load_checkpoint(other)
    with pytest.raises(InputError, match="not found"):
        load_checkpoint(tmp_path / "absent.pt")


def test_vocabulary_mismatch_is_input_error(tmp_path):
    ckpt = tmp_path / "m.pt"
    _tiny_ckpt(ckpt, Vocabulary(ids=(1, 2), names=("Orbicella", "Sea Rods")))
    with pytest.raises(InputError) as e:
        load_detector(ckpt, vocabulary=Vocabulary.default())
    assert e.value.element == "vocabulary" and "m.pt" in e.value.source and "only in the survey" in e.value.problem
    with pytest.raises(InputError, match="different order"):
        check_vocabulary(Vocabulary((1, 2), ("a", "b")), Vocabulary((2, 1), ("b", "a")), "x.pt")


# ------------------------------------------------------------------------------------------------ import


def _write(path, rows):
    path.write_text(json.dumps(rows))
    return path


def test_import_detections_ok_and_by_name(survey_dir, tmp_path):
    s = load_image_survey(survey_dir)
    p = _write(tmp_path / "d.json", [
        {"image_id": 1, "category_id": 1, "bbox": [10, 10, 30, 20], "score": 0.9},
        {"image_name": "IMG_0001.jpg", "category_id": 5, "bbox": [-1, 0, 30, 20]},  # within tolerance: clipped
        {"image_id": "IMG_0002", "category_id": 3, "bbox": [300, 220, 21, 21], "score": 0.2},
    ])
    d = import_detections(p, s)
    assert d.image_ids.tolist() == [1, 2, 3] and d.class_ids.tolist() == [1, 5, 3]
    np.testing.assert_allclose(d.boxes[0], [10, 10, 40, 30])
    assert d.boxes[1, 0] == 0 and d.scores[1] == 1.0 and d.boxes[2, 2] == 320


@pytest.mark.parametrize("row,element,problem", [
    ({"image_id": 7, "category_id": 1, "bbox": [1, 1, 5, 5]}, "detections[1].image_id", "unknown image id 7"),
    ({"image_id": 1, "category_id": 9, "bbox": [1, 1, 5, 5]}, "detections[1].category_id", "not in the survey's vocabulary"),
    ({"image_id": 1, "category_id": 1, "bbox": [1, 1, -5, 5]}, "detections[1].bbox", "negative or zero size"),
    ({"image_id": 1, "category_id": 1, "bbox": [300, 1, 50, 5]}, "detections[1].bbox", "outside image"),
    ({"image_id": 1, "category_id": 1, "bbox": [1, 1, 5]}, "detections[1].bbox", "must be [x, y, width, height]"),
    ({"image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5], "score": "high"}, "detections[1].score", "not a number"),
    ({"category_id": 1, "bbox": [1, 1, 5, 5]}, "detections[1]", "missing 'image_id'"),
])
def test_import_detections_errors(survey_dir, tmp_path, row, element, problem):
    s = load_image_survey(survey_dir)
    p = _write(tmp_path / "bad.json", [{"image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5], "score": 1}, row])
    with pytest.raises(InputError) as e:
        import_detections(p, s)
    assert e.value.source.endswith("bad.json") and e.value.element == element and problem in e.value.problem


def test_import_not_json(survey_dir, tmp_path):
    p = tmp_path / "x.json"
    p.write_text("[{")
    with pytest.raises(InputError, match="invalid JSON"):
        import_detections(p, load_image_survey(survey_dir))


# -------------------------------------------------------------------------------------------- evaluation


def test_ground_truth_scores_100(survey_dir):
    s = load_image_survey(survey_dir)
    t = collect_targets(s)
    ids = sorted(t)
    dets = Detections2D(np.concatenate([[i] * len(t[i][1]) for i in ids]), np.concatenate([t[i][1] for i in ids]),
                        np.concatenate([t[i][0] for i in ids]), np.ones(sum(len(t[i][1]) for i in ids)))
    r = evaluate_survey(s, dets, split="all")
    assert all(abs(v - 100.0) < 1e-9 for v in r.map.values())
    present = [c for c in r.class_names if r.n_gt[c] > 0]
    assert len(present) == 3 and all(r.ap[c][0.5] is None for c in r.class_names if c not in present)


def _match(boxes, scores, gt, threshold=0.5):
    """core.evaluation.ap.match_ranked on one image, flags in descending score order."""
    tp = match_ranked(np.ones(len(boxes)), scores, np.ones(len(gt)), lambda p, g: iou_2d(boxes[p], gt[g]), threshold)
    return tp[np.argsort(-scores, kind="stable")].tolist()


def test_matching_worked_example():
    """Two GT, three ranked detections: TP, duplicate (FP), TP at IoU 0.5.
    Recall 1/2, 1/2, 1; precision 1, 1/2, 2/3: 11-point AP = (6*1 + 5*(2/3))/11."""
    gt = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], float)
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 9], [20, 20, 30, 31]], float)
    assert _match(boxes, np.array([0.9, 0.8, 0.7]), gt) == [True, False, True]
    voc = Vocabulary((1,), ("a",))
    dets = Detections2D([1, 1, 1], [1, 1, 1], boxes, [0.9, 0.8, 0.7])
    r = evaluate_detections(dets, {1: (gt, np.array([1, 1]))}, voc, iou_thresholds=(0.5,))
    assert r.map[0.5] == pytest.approx(100 * (6 * 1 + 5 * (2 / 3)) / 11)
    # A detection on an image outside the evaluated set is ignored.
    dets2 = Detections2D([1, 1, 1, 2], [1, 1, 1, 1], np.vstack([boxes, [[0, 0, 5, 5]]]), [0.9, 0.8, 0.7, 0.95])
    r2 = evaluate_detections(dets2, {1: (gt, np.array([1, 1]))}, voc, image_ids=[1], iou_thresholds=(0.5,))
    assert r2.map[0.5] == r.map[0.5]


def test_matching_takes_best_unmatched_ground_truth():
    """The project's convention (as the 3D evaluation): a detection whose best-IoU ground truth is taken
    falls back to the best unmatched one. Here VOC's devkit would count the second detection a FP."""
    gt = np.array([[0, 0, 10, 10], [0, 2, 10, 12]], float)
    boxes = np.array([[0, 0, 10, 10], [0, 1, 10, 11]], float)  # IoU 0.82 with both; the first is taken
    assert _match(boxes, np.array([0.9, 0.8]), gt) == [True, True]
    dets = Detections2D([1, 1], [1, 1], boxes, [0.9, 0.8])
    r = evaluate_detections(dets, {1: (gt, np.array([1, 1]))}, Vocabulary((1,), ("a",)), iou_thresholds=(0.5,))
    assert r.map[0.5] == pytest.approx(100.0)


def test_report_files(survey_dir, tmp_path):
    s = load_image_survey(survey_dir)
    dets = Detections2D([1], [1], [[0, 0, 10, 10]], [0.5])
    r = evaluate_survey(s, dets, split="test", arch="retinanet_r50")
    paths = write_report(r, tmp_path / "rep")
    data = json.loads(paths["json"].read_text())
    assert set(data["map"]) == {"0.2", "0.3", "0.4", "0.5", "0.6", "0.7", "0.8"}
    assert data["thesis"]["retinanet_r50"]["map"][3] == 60.44
    md = paths["markdown"].read_text()
    assert "thesis retinanet_r50" in md and "60.44" in md and "Acropora palmata" in md
    assert paths["pr_curves"].stat().st_size > 1000


def test_lr_schedule_warmup_then_cosine():
    cfg = TrainConfig(warmup_iters=10, warmup_factor=0.001, min_lr_factor=0.0)
    f = [lr_factor(i, 100, cfg) for i in range(100)]
    assert f[0] == pytest.approx(0.001) and f[10] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(f[10:], f[11:])) and f[-1] < 0.01
    step = TrainConfig(schedule="step", warmup_iters=0, step_milestones=(0.5,), step_gamma=0.1)
    assert lr_factor(49, 100, step) == 1.0 and lr_factor(50, 100, step) == pytest.approx(0.1)


def test_train_config_round_trip():
    cfg = TrainConfig(arch="fasterrcnn_r18", epochs=3, augment=AugmentConfig(hue=0.1), model_extra={"x": 1})
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert TrainConfig.from_dict({}) == TrainConfig()
    with pytest.raises(InputError, match="unknown architecture"):
        TrainConfig(arch="yolo").validate()


@pytest.mark.parametrize("kw,field,problem", [
    ({"epochs": 0}, "epochs", "must be >= 1, got 0"), ({"batch_size": 0}, "batch_size", "must be >= 1, got 0"),
    ({"lr": -0.1}, "lr", "must be > 0, got -0.1"), ({"optimizer": "adam"}, "optimizer", "unknown optimizer 'adam'"),
    ({"schedule": "linear"}, "schedule", "unknown schedule 'linear'"), ({"norm": "layer"}, "norm", "unknown normalisation"),
    ({"num_workers": -1}, "num_workers", "must be >= 0"), ({"checkpoint_every": 0}, "checkpoint_every", "must be >= 1"),
    ({"trainable_backbone_layers": 9}, "trainable_backbone_layers", "0..5 for retinanet_r50, not 9"),
    ({"weights": "coco", "norm": "group"}, "norm", "'frozen' layout"),
])
def test_train_config_refusals_name_the_field(kw, field, problem):
    with pytest.raises(InputError) as err:
        TrainConfig(**kw).validate()
    assert (err.value.source, err.value.element) == ("arguments", field) and problem in err.value.problem
    TrainConfig(batch_size=None, lr=None, norm=None, num_workers=None).validate()  # None: the code picks
