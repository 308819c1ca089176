"""Pretrained detector weights: torchvision's files read from a temporary hub cache that the tests fill with
randomly initialised torchvision models (nothing is downloaded, and any attempt would fail here), the
layouts they need, the class heads reset, fine-tuning freezes, worker processes, and `detector info`.

The MobileNetV3 model is the one trained here (ResNet-50 models are only built, never trained)."""
from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see core/detection/__init__.py

import json  # noqa: E402
import socket  # noqa: E402
import urllib.request  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402
import torchvision  # noqa: E402
from torchvision.models import mobilenet_v3_large, resnet18  # noqa: E402
from torchvision.models.detection import (  # noqa: E402
    fasterrcnn_mobilenet_v3_large_fpn, fasterrcnn_resnet50_fpn, retinanet_resnet50_fpn,
)

from core.detection.checkpoint import load_checkpoint  # noqa: E402
from core.devices import resolve_device  # noqa: E402
from core.detection.data import AugmentConfig  # noqa: E402
from core.detection.models import ModelSpec, build_model  # noqa: E402
from core.detection.pretrained import (  # noqa: E402
    hub_checkpoints_dir, load_pretrained, torchvision_file, upgrade_legacy_keys,
)
from core.detection.surveyview import load_image_survey  # noqa: E402
from core.detection.train import Cancelled, TrainConfig, fit_batch_size, resolve_weights, train_detector  # noqa: E402
from core.errors import InputError  # noqa: E402
from fixtures_detection import make_blob_survey  # noqa: E402
from reeflift.cli import main as cli  # noqa: E402

ARCH = "fasterrcnn_mobilenet_v3"
HEAD = ("roi_heads.box_predictor.cls_score.weight", "roi_heads.box_predictor.cls_score.bias",
        "roi_heads.box_predictor.bbox_pred.weight", "roi_heads.box_predictor.bbox_pred.bias")
FAST = dict(arch=ARCH, epochs=1, batch_size=2, min_size=72, max_size=96, augment=AugmentConfig.none(),
            optimizer="adamw", lr=1e-3, warmup_iters=1)


def _refuse(*args, **kwargs):
    raise AssertionError("a download was attempted")


@pytest.fixture(autouse=True)
def offline_hub(tmp_path, monkeypatch):
    """An empty torch hub cache of this test's own, and every way of reaching the network made to fail."""
    old = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))
    for mod, name in ((torch.hub, "load_state_dict_from_url"), (torch.hub, "download_url_to_file"),
                      (urllib.request, "urlopen"), (torchvision.models._api, "load_state_dict_from_url")):
        if hasattr(mod, name):
            monkeypatch.setattr(mod, name, _refuse)
    inet_connect = socket.socket.connect

    def local_only(sock, address):  # DataLoader workers talk over Unix sockets
        if sock.family in (socket.AF_INET, socket.AF_INET6):
            _refuse()
        return inet_connect(sock, address)

    monkeypatch.setattr(socket.socket, "connect", local_only)
    yield tmp_path / "hub"
    torch.hub.set_dir(old)


def _put(source: str, arch: str, state: dict) -> str:
    path = torchvision_file(source, arch)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return str(path)


def _coco_mobilenet() -> dict:
    torch.manual_seed(123)
    return fasterrcnn_mobilenet_v3_large_fpn(weights=None, weights_backbone=None, num_classes=91).state_dict()


@pytest.fixture
def blobs(tmp_path):
    return load_image_survey(make_blob_survey(tmp_path / "s", n_images=3, width=128, height=96, seed=1))


@pytest.mark.parametrize("arch, builder", [(ARCH, fasterrcnn_mobilenet_v3_large_fpn),
                                           ("retinanet_r50", retinanet_resnet50_fpn),
                                           ("fasterrcnn_r50", fasterrcnn_resnet50_fpn)])
def test_frozen_layout_is_torchvisions_architecture(arch, builder):
    """Every tensor of torchvision's COCO model has a twin of the same shape in reeflift's pretrained layout."""
    theirs = {k: tuple(v.shape) for k, v in builder(weights=None, weights_backbone=None, num_classes=91)
              .state_dict().items() if not k.endswith("num_batches_tracked")}
    model = build_model(ModelSpec(arch, 90, norm="frozen"))
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert ours == theirs
    assert any(isinstance(m, torchvision.ops.misc.FrozenBatchNorm2d) for m in model.modules())


def test_cache_path_is_torchvisions(offline_hub):
    path = torchvision_file("coco", ARCH)
    assert path == offline_hub / "checkpoints" / "fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7.pth"
    assert hub_checkpoints_dir() == offline_hub / "checkpoints"
    assert torchvision_file("imagenet", "retinanet_r50").name == "resnet50-0676ba61.pth"
    assert torchvision_file("coco", "retinanet_r18") is None


def test_coco_weights_are_the_files_and_class_head_is_new(blobs):
    state = _coco_mobilenet()
    _put("coco", ARCH, state)
    cfg, plan = resolve_weights(TrainConfig(**FAST, weights="coco"), blobs.vocabulary)
    assert cfg.norm == "frozen" and plan == {"source": "coco", "path": None, "reset_class_head": True}
    spec = ModelSpec(ARCH, len(blobs.vocabulary), 72, 96, norm="frozen")
    torch.manual_seed(0)
    model = build_model(spec)
    fresh_head = {k: model.state_dict()[k].clone() for k in HEAD}
    report = load_pretrained(model, ARCH, "coco")
    assert sorted(report.reinitialised) == sorted(HEAD) and report.source == "coco"
    loaded = model.state_dict()
    for k, v in state.items():
        if k.endswith("num_batches_tracked") or k in HEAD:
            continue
        torch.testing.assert_close(loaded[k], v, rtol=0, atol=0)  # the file's own tensors
    for k in HEAD:  # sized for the survey (7 classes + background), fresh from the build, not the file's
        assert loaded[k].shape[0] in (8, 32) and state[k].shape[0] in (91, 364)
        torch.testing.assert_close(loaded[k], fresh_head[k], rtol=0, atol=0)
    assert report.loaded == len(loaded) - len(HEAD)
    assert report.note and "not torchvision's published file" in report.note  # random weights, not the real file


def test_fine_tuning_freezes_trunk_then_resumes(blobs, tmp_path):
    """coco through train_detector: with the trunk frozen for the first epoch its tensors are still the file's
    after epoch 1; the first stages stay frozen for good (torchvision's 3 trainable layers); the checkpoint
    records the weights' origin and the training images; resume continues into the unfrozen epoch 2."""
    state = _coco_mobilenet()
    _put("coco", ARCH, state)
    out = tmp_path / "ft.pt"
    cfg = TrainConfig(**{**FAST, "epochs": 2}, weights="auto", freeze_backbone_epochs=1)
    lines = []
    calls = {"n": 0}

    def cancel_in_epoch_2() -> bool:
        calls["n"] += 1
        return calls["n"] == 3

    with pytest.raises(Cancelled):
        train_detector(blobs, cfg, out, show_progress_bar=False, log=lines.append, should_cancel=cancel_in_epoch_2)
    assert lines[0].startswith("weights: coco (")
    ckpt = load_checkpoint(out)
    trunk = [k for k in ckpt["model"] if k.startswith("backbone.body.") and "running" not in k]
    assert all(torch.equal(ckpt["model"][k], state[k]) for k in trunk)
    assert not torch.equal(ckpt["model"]["roi_heads.box_head.fc6.weight"], state["roi_heads.box_head.fc6.weight"])
    tr = ckpt["train"]
    assert tr["weights"]["source"] == "coco" and sorted(tr["weights"]["reinitialised"]) == sorted(HEAD)
    assert tr["weights"]["file"] == str(torchvision_file("coco", ARCH)) and len(tr["weights"]["sha256"]) == 64
    assert tr["images"] == sorted(blobs.split["train"]) == ["IMG_0000.jpg", "IMG_0001.jpg", "IMG_0002.jpg"]
    assert tr["config"]["weights"] == "coco" and ckpt["spec"]["norm"] == "frozen"
    assert tr["config"]["lr"] == 1e-3

    train_detector(blobs, TrainConfig(), out, resume=out, show_progress_bar=False)
    done = load_checkpoint(out)["model"]
    first, last = "backbone.body.0.0.weight", "backbone.body.16.0.weight"
    assert torch.equal(done[first], state[first])  # below torchvision's 3 trainable stages: never trains
    assert not torch.equal(done[last], state[last])  # unfrozen in epoch 2


def test_imagenet_loads_the_trunk_only():
    torch.manual_seed(5)
    trunk = mobilenet_v3_large(weights=None).state_dict()
    _put("imagenet", ARCH, trunk)
    model = build_model(ModelSpec(ARCH, 3, 72, 96, norm="frozen"))
    fpn_before = model.state_dict()["backbone.fpn.inner_blocks.0.0.weight"].clone()
    report = load_pretrained(model, ARCH, "imagenet")
    got = model.state_dict()
    body = [k for k in got if k.startswith("backbone.body.")]
    assert report.loaded == len(body) and report.reinitialised == []
    for k in body:
        assert torch.equal(got[k], trunk["features." + k[len("backbone.body."):]])
    assert torch.equal(got["backbone.fpn.inner_blocks.0.0.weight"], fpn_before)
    assert report.unused == 0  # the classifier, no detector tensor, is dropped when the keys are mapped


def test_path_state_dict_and_reeflift_checkpoint(blobs, tmp_path):
    """A torchvision state dict (91 COCO classes) as PATH: everything but the class head loads, the head is
    listed. A reeflift checkpoint as PATH: its arch and layout are taken; the class head is kept for the
    same vocabulary and re-initialised and listed for another one."""
    state = _coco_mobilenet()
    mine = tmp_path / "my_coco_model.pth"
    torch.save({"model": state, "epoch": 26}, mine)  # torchvision's reference scripts save this shape
    res = train_detector(blobs, TrainConfig(**FAST, weights=str(mine)), tmp_path / "a.pt", show_progress_bar=False)
    assert res.weights.source == "path" and sorted(res.weights.reinitialised) == sorted(HEAD)
    a = load_checkpoint(tmp_path / "a.pt")
    assert a["spec"]["norm"] == "frozen"

    cfg, plan = resolve_weights(TrainConfig(arch=ARCH, weights=str(tmp_path / "a.pt")), blobs.vocabulary)
    assert plan["reset_class_head"] is False and cfg.norm == "frozen"
    model = build_model(ModelSpec(ARCH, len(blobs.vocabulary), 72, 96, norm="frozen"))
    report = load_pretrained(model, ARCH, "path", tmp_path / "a.pt", reset_class_head=False)
    assert report.reinitialised == []
    assert all(torch.equal(v, a["model"][k]) for k, v in model.state_dict().items())

    other = tmp_path / "other"
    make_blob_survey(other, n_images=3, width=128, height=96, seed=1)
    (other / "vocabulary.json").write_text(json.dumps({"classes": [
        {"id": 1, "name": "Acropora palmata"}, {"id": 3, "name": "Siderastrea"}, {"id": 5, "name": "Gorgonia ventalina"}]}))
    other_survey = load_image_survey(other)
    res = train_detector(other_survey, TrainConfig(**FAST, weights=str(tmp_path / "a.pt")), tmp_path / "b.pt",
                         show_progress_bar=False)
    assert sorted(res.weights.reinitialised) == sorted(HEAD)
    with pytest.raises(InputError, match="pass --arch fasterrcnn_mobilenet_v3"):
        resolve_weights(TrainConfig(arch="retinanet_r18", weights=str(tmp_path / "a.pt")), blobs.vocabulary)


def test_missing_and_wrong_files(blobs, tmp_path, offline_hub, capsys):
    path = torchvision_file("coco", ARCH)
    assert cli(["detector", "train", str(blobs.root), "--arch", ARCH, "--weights", "coco", "--epochs", "1",
                "--max-size", "96", "--out", str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and path.name in err and str(offline_hub / "checkpoints") in err
    assert not (tmp_path / "x.pt").exists()
    # Another network under torchvision's name: refused, naming the file.
    _put("coco", ARCH, resnet18(weights=None).state_dict())
    with pytest.raises(InputError, match="no tensor of the file fits"):
        train_detector(blobs, TrainConfig(**FAST, weights="coco"), tmp_path / "y.pt", show_progress_bar=False)
    with pytest.raises(InputError, match="not found"):
        resolve_weights(TrainConfig(**FAST, weights=str(tmp_path / "nope.pth")), blobs.vocabulary)
    with pytest.raises(InputError, match="publishes no coco weights"):
        load_pretrained(build_model(ModelSpec("retinanet_r18", 3, 72, 96, norm="frozen")), "retinanet_r18", "coco")
    with pytest.raises(InputError, match="'frozen' layout"):
        TrainConfig(**FAST, weights="coco", norm="group").validate()


def test_auto_without_file_trains_from_scratch_and_says_so(blobs, tmp_path, offline_hub, capsys):
    out = tmp_path / "scratch.pt"
    assert cli(["detector", "train", str(blobs.root), "--arch", ARCH, "--epochs", "1", "--max-size", "96",
                "--batch-size", "3", "--no-augment", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    first = err.splitlines()[0]
    assert first.startswith("weights: none") and str(torchvision_file("coco", ARCH)) in first
    ckpt = load_checkpoint(out)
    assert ckpt["spec"]["norm"] == "group" and ckpt["train"]["weights"]["source"] == "none"
    assert ckpt["train"]["config"]["batch_size"] == 3

    assert cli(["detector", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "fasterrcnn_mobilenet_v3 (group normalisation)" in text
    assert "weights: none (trained from scratch)" in text
    assert "1=Acropora palmata" in text and "training images (3," in text and "  IMG_0002.jpg" in text
    assert cli(["detector", "info", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["training_images"] == ["IMG_0000.jpg", "IMG_0001.jpg", "IMG_0002.jpg"] and d["weights"]["source"] == "none"


def test_info_shows_coco_origin(blobs, tmp_path, capsys):
    _put("coco", ARCH, _coco_mobilenet())
    out = tmp_path / "c.pt"
    assert cli(["detector", "train", str(blobs.root), "--epochs", "1", "--max-size", "96", "--batch-size", "3",
                "--arch", ARCH, "--freeze-backbone", "--out", str(out)]) == 0
    capsys.readouterr()
    assert cli(["detector", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"weights: coco ({torchvision_file('coco', ARCH)}): " in text and "4 re-initialised" in text
    # --weights with a reeflift checkpoint and no --arch: the checkpoint's arch
    assert cli(["detector", "train", str(blobs.root), "--epochs", "1", "--max-size", "96", "--batch-size", "3",
                "--weights", str(out), "--out", str(tmp_path / "d.pt")]) == 0
    d = load_checkpoint(tmp_path / "d.pt")
    assert d["spec"]["arch"] == ARCH and d["train"]["weights"]["source"] == "path"
    assert d["train"]["weights"]["reinitialised"] == []


def test_legacy_key_names_are_upgraded():
    """The published COCO files use torchvision's pre-0.13 names (RetinaNet head conv.{0,2,4,6}, RPN conv)."""
    t = torch.zeros(1)
    old = {f"head.classification_head.conv.{2 * i}.weight": t for i in range(4)}
    old |= {"head.regression_head.conv.6.bias": t, "head.classification_head.cls_logits.weight": t,
            "rpn.head.conv.weight": t, "rpn.head.conv.bias": t, "rpn.head.cls_logits.weight": t,
            "head.classification_head.conv.0.0.weight_new_style_kept": t}
    new = upgrade_legacy_keys(old)
    assert {f"head.classification_head.conv.{i}.0.weight" for i in range(4)} <= set(new)
    assert {"head.regression_head.conv.3.0.bias", "head.classification_head.cls_logits.weight",
            "rpn.head.conv.0.0.weight", "rpn.head.conv.0.0.bias", "rpn.head.cls_logits.weight"} <= set(new)
    assert len(new) == len(old)
    # ...and the result fits the model: an old-style file loads as fully as a new one.
    state = _coco_mobilenet()
    legacy = {("rpn.head.conv." + k.rsplit(".", 1)[1] if k.startswith("rpn.head.conv.0.0.") else k): v
              for k, v in state.items()}
    assert "rpn.head.conv.weight" in legacy
    _put("coco", ARCH, legacy)
    model = build_model(ModelSpec(ARCH, 3, 72, 96, norm="frozen"))
    report = load_pretrained(model, ARCH, "coco")
    assert sorted(report.reinitialised) == sorted(HEAD)
    assert torch.equal(model.state_dict()["rpn.head.conv.0.0.weight"], state["rpn.head.conv.0.0.weight"])


def test_resnet50_coco_uses_torchvisions_eps(blobs):
    """Resolution reads no weights (only that the file is there): placeholders stand in for them."""
    for source, arch in (("coco", "fasterrcnn_r50"), ("imagenet", ARCH)):
        path = torchvision_file(source, arch)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")
    with pytest.raises(InputError, match="publishes no coco weights for retinanet_r18"):
        resolve_weights(TrainConfig(arch="retinanet_r18", weights="coco"), blobs.vocabulary)
    cfg, _ = resolve_weights(TrainConfig(arch="fasterrcnn_r50", weights="coco"), blobs.vocabulary)
    assert cfg.norm == "frozen" and cfg.model_extra["frozen_bn_eps"] == 0.0 and cfg.pretrained
    assert cfg.resolved_lr() == pytest.approx(0.5 * TrainConfig(arch="fasterrcnn_r50", weights="none").resolved_lr())
    cfg, _ = resolve_weights(TrainConfig(arch=ARCH, weights="imagenet"), blobs.vocabulary)
    assert "frozen_bn_eps" not in cfg.model_extra and cfg.resolved_trainable_layers() == 3
    assert TrainConfig(arch=ARCH, weights="imagenet", norm="frozen", freeze_backbone=True).resolved_trainable_layers() == 0


def test_worker_processes_change_nothing(blobs, tmp_path):
    cfg = dict(arch="retinanet_r18", epochs=1, batch_size=2, lr=1e-3, optimizer="adamw", warmup_iters=1,
               min_size=72, max_size=96, seed=3, weights="none", augment=AugmentConfig(scale_prob=0.5, colour_prob=0.5))
    train_detector(blobs, TrainConfig(**cfg, num_workers=0), tmp_path / "w0.pt", show_progress_bar=False)
    train_detector(blobs, TrainConfig(**cfg, num_workers=2), tmp_path / "w2.pt", show_progress_bar=False)
    a, b = load_checkpoint(tmp_path / "w0.pt"), load_checkpoint(tmp_path / "w2.pt")
    # The same batches in the same order: the same loss and weights up to the CPU's multi-threaded reduction order
    # (it moved one weight in 10^4 by 2e-9 in one full-suite run); another sample order or augmentation moves the
    # weights of this one-epoch run by about the learning rate, 1e-3.
    assert a["train"]["history"][0]["loss"] == pytest.approx(b["train"]["history"][0]["loss"], rel=1e-6)
    for k, v in a["model"].items():
        torch.testing.assert_close(v, b["model"][k], rtol=1e-5, atol=1e-7)


def test_batch_size_fit_and_device_choice():
    gib = 1 << 30
    # 1.0 GiB at batch 1, 1.5 GiB at batch 2: 0.5 GiB fixed + 0.5 GiB an image; 6 GiB budget -> 11.
    assert fit_batch_size(gib, 3 * gib // 2, 6 * gib, cap=16) == 11
    assert fit_batch_size(gib, 3 * gib // 2, 6 * gib, cap=8) == 8
    assert fit_batch_size(gib, 3 * gib // 2, gib // 4, cap=16) == 1
    assert resolve_device("cpu").type == "cpu" and resolve_device("auto").type in ("cpu", "cuda")
    with pytest.raises(InputError, match="auto, cpu or cuda"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="no CUDA device"):
            resolve_device("cuda")
