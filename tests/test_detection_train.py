"""Detector training: overfitting the project's `tiny` synthetic survey, checkpoint round trip, per-class
thresholds, progress and cancel, and the CLI share one light model trained on a few of the survey's training
images, once for the code and inputs that decide it (kept by tests/synth_cache.py, as the surveys are); exact
resume runs on the (cheaper) blob fixture."""
from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see core/detection/__init__.py

import json  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import torchvision  # noqa: E402

from core.errors import InputError  # noqa: E402
from core.detection.checkpoint import Detector, load_checkpoint, load_detector  # noqa: E402
from core.detection.data import AugmentConfig, LabelMap  # noqa: E402
from core.detection.evaluate import evaluate_survey  # noqa: E402
from core.detection.models import ModelSpec  # noqa: E402
from core.detection.predict import predict_survey, write_detections  # noqa: E402
from core.detection.surveyview import load_image_survey, split_image_ids  # noqa: E402
from core.detection.train import Cancelled, TrainConfig, train_detector  # noqa: E402
from fixtures_detection import make_blob_survey  # noqa: E402
from synth_cache import content_hash, core_closure, manifest  # noqa: E402
from reeflift.cli import main as cli  # noqa: E402

pytestmark = pytest.mark.slow  # one training of a few minutes, when its code or inputs changed

# Small and fast on 2 CPU cores; the settings that let a from-scratch model memorise OVERFIT_N images of
# the tiny survey (640x360 renders of textured colonies; 6 of the 7 classes in the two images) at 192x108.
OVERFIT_N = 2
OVERFIT_ITERS = 80  # one batch per epoch, one checkpoint at the end; *measured*: see test_overfits_tiny_survey
OVERFIT = dict(arch="fasterrcnn_r18", batch_size=OVERFIT_N, lr=1e-3, optimizer="adamw", weight_decay=0.0,
               warmup_iters=4, min_size=108, max_size=192, augment=AugmentConfig.none(), checkpoint_every=OVERFIT_ITERS,
               model_extra={"rpn_pre_nms_top_n_train": 400, "rpn_post_nms_top_n_train": 200,
                            "rpn_pre_nms_top_n_test": 300, "rpn_post_nms_top_n_test": 100,
                            "box_batch_size_per_image": 64})


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory, synth_cache, tiny_dir):
    """A copy of the `tiny` synthetic survey, its train split cut to the OVERFIT_N training images whose smallest
    box is largest (a colony a few pixels wide at 192x108 is not learnt in a minute)."""
    root = synth_cache.copy(tiny_dir, tmp_path_factory.mktemp("det") / "tiny")
    survey = load_image_survey(root)
    smallest = {}
    for a in survey.annotations.annotations:
        smallest[a["image_id"]] = min(smallest.get(a["image_id"], 1e9), *a["bbox"][2:])
    train = sorted(split_image_ids(survey, "train"), key=lambda i: -smallest.get(i, 0))[:OVERFIT_N]
    split = {"train": [survey.images[i].file_name for i in sorted(train)], "test": survey.split["test"]}
    (root / "split.json").write_text(json.dumps(split))
    return root


# What decides the trained checkpoint's bytes: the core modules training and prediction run, the libraries, this
# file (settings, the split above) and the survey's files. Made once for them and kept (tests/synth_cache.py).
TRAINING_CODE = ("core.detection.train", "core.detection.predict", "core.detection.evaluate")
PREDICTION_FIELDS = ("image_ids", "class_ids", "boxes", "scores")


@pytest.fixture(scope="module")
def trained(tiny_root, synth_cache):
    """(survey, checkpoint, its stored training state, seconds the training took) of the OVERFIT training, and the
    predictions the trained model made in memory before it was saved (for the round trip)."""
    survey = load_image_survey(tiny_root)

    def make(out):
        out.mkdir(parents=True)
        t = time.perf_counter()
        res = train_detector(survey, TrainConfig(epochs=OVERFIT_ITERS, **OVERFIT), out / "model.pt",
                             show_progress_bar=False)
        seconds = time.perf_counter() - t
        state = load_checkpoint(out / "model.pt")
        in_memory = Detector(res.model.eval(), ModelSpec.from_dict(state["spec"]), survey.vocabulary,
                             LabelMap(survey.vocabulary), state)
        dets = predict_survey(survey, in_memory, split="train")
        np.savez(out / "in_memory_predictions.npz", **{f: getattr(dets, f) for f in PREDICTION_FIELDS})
        (out / "training.json").write_text(json.dumps({"seconds": seconds}))

    digest = content_hash(core_closure(*TRAINING_CODE), f"torch {torch.__version__} torchvision "
                          f"{torchvision.__version__} numpy {np.__version__}", Path(__file__).read_text(),
                          json.dumps(manifest(tiny_root), sort_keys=True))
    folder = synth_cache.made("overfit-detector", digest, make)
    ckpt = folder / "model.pt"
    seconds = json.loads((folder / "training.json").read_text())["seconds"]
    return survey, ckpt, load_checkpoint(ckpt), seconds, dict(np.load(folder / "in_memory_predictions.npz"))


def test_overfits_tiny_survey(trained):
    survey, ckpt, state, seconds, _ = trained
    history = state["train"]["history"]
    dets = predict_survey(survey, ckpt, split="train")
    report = evaluate_survey(survey, dets, split="train")
    print(f"overfit: mAP50 {report.map[0.5]:.1f} after {OVERFIT_ITERS} iterations trained in {seconds:.0f} s (when "
          "its code or inputs last changed)")  # -rP shows it
    assert report.map[0.5] > 90.0, (report.map, history[-1], seconds)
    assert history[-1]["loss"] < history[0]["loss"]


def test_checkpoint_round_trip_identical_predictions(trained, tmp_path):
    survey, ckpt, state, _, in_memory = trained
    assert state["spec"]["arch"] == OVERFIT["arch"] and state["spec"]["max_size"] == OVERFIT["max_size"]
    assert state["vocabulary"]["names"] == list(survey.vocabulary.names)
    assert state["train"]["epochs_done"] == OVERFIT_ITERS and state["train"]["finished"]
    assert {"optimizer", "scheduler", "history", "seed"} <= set(state["train"])
    # the trained model's predictions in memory (made before it was saved) are the reloaded checkpoint's
    b = predict_survey(survey, ckpt, split="train")
    assert len(in_memory["scores"]) > 0
    for f in PREDICTION_FIELDS:
        np.testing.assert_array_equal(in_memory[f], getattr(b, f))
    out = tmp_path / "dets.json"
    write_detections(out, b)
    rows = json.loads(out.read_text())
    assert set(rows[0]) == {"image_id", "category_id", "bbox", "score"}


def test_per_class_thresholds_and_cancel(trained):
    survey, ckpt, _, _, _ = trained
    det = load_detector(ckpt, vocabulary=survey.vocabulary)
    base = predict_survey(survey, det, split="train", score_threshold=0.05)
    high = predict_survey(survey, det, split="train", score_threshold={"Acropora palmata": 1.01})
    assert 1 not in set(high.class_ids.tolist()) and len(high) == int((base.class_ids != 1).sum())
    with pytest.raises(InputError, match="unknown class"):
        predict_survey(survey, det, score_threshold={"Kelp": 0.5})
    seen = []
    predict_survey(survey, det, split="train", batch_size=1, progress=lambda f, m: seen.append(f))
    assert seen == sorted(seen) and seen[-1] == 1.0 and len(seen) == OVERFIT_N
    with pytest.raises(Cancelled):
        predict_survey(survey, det, split="train", should_cancel=lambda: True)


def test_vocabulary_mismatch_on_predict(trained, tmp_path):
    survey, ckpt, _, _, _ = trained
    other = tmp_path / "other"
    shutil.copytree(survey.root, other)
    names = list(survey.vocabulary.names)
    names[0] = "Acropora cervicornis"
    (other / "vocabulary.json").write_text(json.dumps({"classes": [{"id": i + 1, "name": n} for i, n in enumerate(names)]}))
    with pytest.raises(InputError) as e:
        predict_survey(load_image_survey(other), ckpt)
    assert e.value.element == "vocabulary" and "Acropora cervicornis" in e.value.problem


RESUME = dict(arch="retinanet_r18", epochs=3, batch_size=2, lr=1e-3, optimizer="adamw", warmup_iters=2,
              min_size=72, max_size=96, seed=3, augment=AugmentConfig(scale_prob=0.5, colour_prob=0.5))


def test_resume_continues_schedule_exactly(tmp_path):
    root = make_blob_survey(tmp_path / "s", n_images=3, width=128, height=96, seed=1)
    survey = load_image_survey(root)
    full = train_detector(survey, TrainConfig(**RESUME), tmp_path / "full.pt", show_progress_bar=False)
    # Interrupted run: cancelled in epoch 2 (after 1 epoch = 2 iterations); its checkpoint holds epoch 1.
    calls = {"n": 0}

    def cancel_in_epoch_2() -> bool:
        calls["n"] += 1
        return calls["n"] == 4

    with pytest.raises(Cancelled):
        train_detector(survey, TrainConfig(**RESUME), tmp_path / "part.pt", should_cancel=cancel_in_epoch_2,
                       show_progress_bar=False)
    part = load_checkpoint(tmp_path / "part.pt")
    assert part["train"]["epochs_done"] == 1 and not part["train"]["finished"]
    fractions = []
    resumed = train_detector(survey, TrainConfig(arch="fasterrcnn_r18"), tmp_path / "part.pt",
                             resume=tmp_path / "part.pt", progress=lambda f, m: fractions.append(f),
                             show_progress_bar=False)
    assert fractions[0] == pytest.approx(3 / 6) and fractions[-1] == pytest.approx(1.0)
    a, b = load_checkpoint(tmp_path / "full.pt"), load_checkpoint(tmp_path / "part.pt")
    assert a["spec"]["arch"] == b["spec"]["arch"] == "retinanet_r18"  # the stored config won over the argument
    assert a["train"]["scheduler"]["last_epoch"] == b["train"]["scheduler"]["last_epoch"] == 6
    assert a["train"]["scheduler"]["_last_lr"] == b["train"]["scheduler"]["_last_lr"]
    assert [h["lr"] for h in a["train"]["history"]] == [h["lr"] for h in b["train"]["history"]]
    assert a["train"]["history"][0]["loss"] == b["train"]["history"][0]["loss"]
    for k, v in a["model"].items():
        torch.testing.assert_close(v, b["model"][k], rtol=1e-4, atol=1e-5)
    assert resumed.epochs_done == full.epochs_done == 3


def test_cli_train_predict_evaluate(trained, tmp_path, capsys):
    survey, ckpt, _, _, _ = trained
    root = survey.root
    out = tmp_path / "cli.pt"
    assert cli(["detector", "train", str(root), "--arch", "retinanet_r18", "--epochs", "1", "--out", str(out),
                "--batch-size", "3", "--max-size", "96", "--lr", "0.001", "--optimizer", "adamw"]) == 0
    assert load_checkpoint(out)["train"]["epochs_done"] == 1
    dets = tmp_path / "dets.json"
    assert cli(["detector", "predict", str(root), "--checkpoint", str(ckpt), "--split", "test", "--out", str(dets),
                "--score-threshold", "0.05"]) == 0
    assert cli(["detector", "evaluate", str(root), "--detections", str(dets), "--out", str(tmp_path / "rep")]) == 0
    text = capsys.readouterr().out
    assert "mAP50" in text and "thesis retinanet_r50" in text
    assert (tmp_path / "rep" / "pr_curves.png").exists()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 100)
    assert cli(["detector", "predict", str(root), "--checkpoint", str(bad), "--out", str(dets)]) == 2
    assert "bad.pt" in capsys.readouterr().err
