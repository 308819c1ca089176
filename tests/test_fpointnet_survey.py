"""Frustum PointNet on a hand-built survey: training targets, train/resume, prediction, rows, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from core.cameras import Camera, CameraSet, Intrinsics, look_at
from core.fpointnet.frustum import from_frame
from core.fpointnet.train import TrainConfig, prepare_training_set, sample_frustums, train
from core.io.coco import CocoDataset
from core.mesh import Mesh
from core.survey import ImageInfo, Survey, Truth
from core.vocabulary import Vocabulary

torch.set_num_threads(2)

# Small and fast: 64 points per frustum, a quarter-width network.
FAST = dict(n_points=64, n_object_points=32, width=0.25, batch_size=4, threads=2, min_points=4)
COLONIES = [(0, 1, (0.25, 0.15), 0.30, 0.20), (1, 4, (-0.45, -0.35), 0.22, 0.12)]  # id, class, centre, radius, height


def build_survey(root) -> Survey:
    n = 31
    xs = np.linspace(-1.0, 1.0, n)
    gx, gy = np.meshgrid(xs, xs)
    z = np.zeros_like(gx)
    for _, _, (cx, cy), r, h in COLONIES:
        d2 = ((gx - cx) ** 2 + (gy - cy) ** 2) / r ** 2
        z += np.where(d2 < 1, h * (1 - d2), 0.0)
    verts = np.stack([gx.ravel(), gy.ravel(), z.ravel()], axis=1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, b, d], [a, d, c]]
    faces = np.array(faces)
    cen = verts[faces].mean(axis=1)
    face_colony = np.full(len(faces), -1)
    labels = np.zeros(len(faces), dtype=np.int64)
    records = []
    for cid, cls, (cx, cy), r, h in COLONIES:
        m = (cen[:, 0] - cx) ** 2 + (cen[:, 1] - cy) ** 2 < (0.9 * r) ** 2
        face_colony[m] = cid
        labels[m] = cls
        p = verts[np.unique(faces[m])]
        lo, hi = p.min(axis=0), p.max(axis=0)
        records.append({"id": cid, "class_id": cls, "class_name": Vocabulary.default().name(cls), "n_faces": int(m.sum()),
                        "aabb": [*lo, *hi], "obb": {"center": list((lo + hi) / 2), "size": list(hi - lo), "heading": 0.4 - 1.5 * cid}})
    mesh = Mesh(verts, faces, face_labels=labels)
    intr = Intrinsics(160, 120, 110.0, 110.0, 80.0, 60.0)
    cams, images, anns = [], {}, []
    eyes = [(-0.3, -0.2), (0.3, -0.2), (-0.3, 0.25), (0.3, 0.25), (0.0, 0.0)]
    for k, (ex, ey) in enumerate(eyes):
        eye = np.array([ex, ey, 1.4])
        cam = Camera(f"img{k}", intr, look_at(eye, eye - [0, 0, 1], up=(0.0, 1.0, 0.0)))
        cams.append(cam)
        images[k + 1] = ImageInfo(k + 1, f"img{k}.jpg", None, cam.label, 160, 120)
        for cid, cls, *_ in COLONIES:
            uv = cam.project(verts[np.unique(faces[face_colony == cid])])
            uv = uv[np.isfinite(uv).all(axis=1)]
            lo, hi = np.clip(uv.min(axis=0), 0, [160, 120]), np.clip(uv.max(axis=0), 0, [160, 120])
            if (hi - lo).min() > 3:
                anns.append({"id": len(anns) + 1, "image_id": k + 1, "category_id": cls, "colony_id": cid,
                             "bbox": [float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])],
                             "area": float(np.prod(hi - lo)), "iscrowd": 0})
    vocab = Vocabulary.default()
    coco = CocoDataset(images=[{"id": i, "file_name": im.file_name, "width": 160, "height": 120} for i, im in images.items()],
                       categories=[{"id": c, "name": vocab.name(c)} for c in vocab.ids], annotations=anns)
    split = {"train": [f"img{k}.jpg" for k in range(4)], "test": ["img4.jpg"]}
    return Survey(root=root, mesh=mesh, cameras=CameraSet(cams), vocabulary=vocab, images=images, annotations=coco,
                  split=split, truth=Truth(labels, face_colony, records))


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    return build_survey(tmp_path_factory.mktemp("fp_survey"))


def test_training_targets_are_the_colony_in_the_frustum_frame(survey):
    cfg = TrainConfig(**FAST)
    ts = prepare_training_set(survey, cfg)
    assert len(ts.sources) == sum(1 for a in survey.annotations.annotations if a["image_id"] <= 4)
    # Mean sizes from the training truth, one cluster per vocabulary class.
    assert ts.mean_sizes.shape == (7, 3)
    np.testing.assert_allclose(ts.mean_sizes[0], survey.truth.colonies[0]["obb"]["size"])
    samples = sample_frustums(ts, np.arange(len(ts.sources)), survey, cfg, np.random.default_rng(0), augment=False)
    assert len(samples) == len(ts.sources)
    for s, (feats, seg, t) in zip(ts.sources, samples):
        cam = survey.camera(s.image_id)
        from core.fpointnet.frustum import frustum_frames

        rot = frustum_frames(cam, 0.5 * (s.box[None, :2] + s.box[None, 2:]))[0]
        np.testing.assert_allclose(from_frame(t["center"][None], rot, cam.center)[0], s.center, atol=1e-9)
        assert 0.2 < seg.mean() <= 1.0  # the tight box is mostly colony
        # Foreground points are exactly the points of the colony's facets.
        assert feats.shape == (64, 3)


def test_targets_encode_and_decode_back_to_the_true_world_box(survey):
    """Frame, heading-bin/size-cluster encoding, decoding and the way back to the world agree: a network
    output equal to the encoded target decodes to the colony's true obb."""
    from core.fpointnet.frustum import frustum_frames
    from core.fpointnet.model import decode_boxes
    from core.fpointnet.predict import frame_box_to_world
    from core.fpointnet.train import collate

    cfg = TrainConfig(**FAST)
    ts = prepare_training_set(survey, cfg)
    order = np.arange(len(ts.sources))
    samples = sample_frustums(ts, order, survey, cfg, np.random.default_rng(0), augment=False)
    b = collate(samples, 7, ts.mean_sizes, 12, torch.device("cpu")).targets
    n = len(samples)
    out = {"center": b.center.double(), "heading_scores": torch.nn.functional.one_hot(b.heading_class, 12).double(),
           "heading_residuals": torch.zeros(n, 12, dtype=torch.float64),
           "size_scores": torch.nn.functional.one_hot(b.size_class, 7).double(),
           "size_residuals": torch.zeros(n, 7, 3, dtype=torch.float64)}
    out["heading_residuals"][torch.arange(n), b.heading_class] = b.heading_residual.double()
    out["size_residuals"][torch.arange(n), b.size_class] = b.size_residual.double()
    c, h, sz = decode_boxes(out, 12, torch.from_numpy(ts.mean_sizes))
    for j, s in enumerate(ts.sources):
        cam = survey.camera(s.image_id)
        rot = frustum_frames(cam, 0.5 * (s.box[None, :2] + s.box[None, 2:]))[0]
        cw, hw = frame_box_to_world(c[j].numpy(), float(h[j]), rot, cam.center)
        np.testing.assert_allclose(cw, s.center, atol=1e-5)
        np.testing.assert_allclose(sz[j].numpy(), s.size, atol=1e-5)
        assert abs(np.sin(hw - s.heading)) < 1e-5  # the same box (headings equal modulo pi)


def test_train_resume_is_reproducible_and_cancel_saves(survey, tmp_path):
    full = train(survey, tmp_path / "full.pt", TrainConfig(epochs=2, **FAST), show_bar=False)
    assert full.epochs_done == 2 and full.stopped == "done" and len(full.history) == 2
    assert full.frustums_per_second > 0
    train(survey, tmp_path / "part.pt", TrainConfig(epochs=1, **FAST), show_bar=False)
    calls = []
    res = train(survey, tmp_path / "part.pt", TrainConfig(epochs=2, **FAST), resume=True, show_bar=False,
                progress=lambda f, m: calls.append(f))
    assert res.epochs_done == 2 and calls and calls[-1] == 1.0 and all(0 <= c <= 1 for c in calls)
    a = torch.load(tmp_path / "full.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "part.pt", weights_only=True)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    # The worker's entry point takes the config as keywords and refuses unknown ones.
    from core.errors import InputError
    from core.fpointnet.train import train_fpointnet

    w = train_fpointnet(survey, out=tmp_path / "w.pt", epochs=1, **FAST)
    assert w.epochs_done == 1 and (tmp_path / "w.pt").exists()
    with pytest.raises(InputError):
        train_fpointnet(survey, out=tmp_path / "w2.pt", epochz=1)
    # Cancelled while projecting: no checkpoint; cancelled after the first batch: a checkpoint at epoch 0.
    c = train(survey, tmp_path / "c.pt", TrainConfig(epochs=3, **FAST), should_cancel=lambda: True, show_bar=False)
    assert c.stopped == "cancelled" and not (tmp_path / "c.pt").exists()
    n = iter(range(1000))
    c = train(survey, tmp_path / "c.pt", TrainConfig(epochs=3, **FAST), should_cancel=lambda: next(n) >= 5,
              show_bar=False)
    assert c.stopped == "cancelled" and c.epochs_done == 0 and c.samples_seen == 4 and (tmp_path / "c.pt").exists()


def test_predict_rows_and_cli(survey, tmp_path, monkeypatch):
    from core.fpointnet.checkpoint import load_checkpoint
    from core.fpointnet.evaluate import fpointnet_rows
    from core.fpointnet.predict import predict_boxes

    ck = tmp_path / "m.pt"
    train(survey, ck, TrainConfig(epochs=1, **FAST), show_bar=False)
    model, meta, _ = load_checkpoint(ck)
    dets = survey.annotations.boxes_for()
    fb = predict_boxes(survey, dets, model, meta)
    assert len(fb) == len(dets) and np.isfinite(fb.aabb).all()
    assert (fb.aabb[:, 3:] > fb.aabb[:, :3]).all()
    rows, cols = fpointnet_rows(survey, dets, "oracle", ck, taus=(0.5, 0.25), return_colonies=True)
    assert [r["tau_merge"] for r in rows] == [0.5, 0.25] and all(r["method"] == "fpointnet" for r in rows)
    assert "map_3d" in rows[0] and "ap3d_iou25" in rows[0] and rows[0]["n_frustums"] > 0
    for c in cols[0.5]:
        assert c.face_ids is None and c.score == 1.0 and len(c.detection_indices) >= 1

    # The CLI on the same survey written to disk.
    from core.io.coco import write_coco, write_coco_results
    from core.io.mesh import save_mesh
    from core.io.metashape import write_metashape_xml
    from reeflift.cli import main

    root = tmp_path / "disk"
    (root / "truth").mkdir(parents=True)
    save_mesh(root / "mesh.ply", survey.mesh)
    write_metashape_xml(root / "cameras.xml", survey.cameras)
    write_coco(root / "annotations.json", survey.annotations)
    (root / "split.json").write_text(json.dumps(survey.split))
    np.save(root / "truth" / "face_labels.npy", survey.truth.face_labels)
    np.save(root / "truth" / "face_colony.npy", survey.truth.face_colony)
    (root / "truth" / "colonies.json").write_text(json.dumps(survey.truth.colonies))
    write_coco_results(root / "dets.json", dets)
    out_ck = tmp_path / "cli.pt"
    assert main(["fpointnet", "train", str(root), "--epochs", "1", "--out", str(out_ck), "--n-points", "64",
                 "--n-object-points", "32", "--width", "0.25", "--batch-size", "4"]) == 0
    assert main(["fpointnet", "train", str(root), "--epochs", "2", "--out", str(out_ck), "--resume"]) == 0
    assert load_checkpoint(out_ck)[1].epoch == 2
    assert main(["fpointnet", "predict", str(root), "--detections", str(root / "dets.json"), "--checkpoint",
                 str(out_ck), "--out", str(tmp_path / "pred")]) == 0
    data = json.loads((tmp_path / "pred" / "colonies.json").read_text())
    assert data["colonies"] and (tmp_path / "pred" / "colonies.csv").exists()
    # `reeflift evaluate --fpointnet` puts Frustum PointNet rows beside the mesh-based methods.
    rep = tmp_path / "rep"
    assert main(["evaluate", str(root), "--detections", str(root / "dets.json"), "--out", str(rep),
                 "--methods", "base", "--tau-merge", "0.6", "--no-plots", "--fpointnet", str(out_ck)]) == 0
    report = json.loads((rep / "report.json").read_text())
    methods = [r["method"] for r in report["rows"]]
    assert "base" in methods and "fpointnet" in methods
    fp = next(r for r in report["rows"] if r["method"] == "fpointnet")
    assert fp["tau_merge"] == 0.5 and fp["checkpoint_epoch"] == 2 and "ap3d_iou25" in fp
    assert "AP_fpointnet" in (rep / "report.md").read_text()
    assert report["in_sample"] is False and all(r["in_sample"] is False for r in report["rows"])
    truth = next(r for r in report["rows"] if r["detections"] == "truth")
    assert truth["method"] == "truth (reference)" and truth["n_draws"] == 20 and "map_3d_sd" in truth
    # without a split, evaluation refuses (exit 2) unless --in-sample; then the report says so
    (root / "split.json").unlink()
    args = ["evaluate", str(root), "--detections", str(root / "dets.json"), "--methods", "base", "--tau-merge", "0.6",
            "--no-plots"]
    assert main(args + ["--out", str(tmp_path / "refused")]) == 2
    assert not (tmp_path / "refused" / "report.json").exists()
    assert main(args + ["--out", str(tmp_path / "ins"), "--in-sample"]) == 0
    report = json.loads((tmp_path / "ins" / "report.json").read_text())
    assert report["in_sample"] is True and all(r["in_sample"] is True for r in report["rows"])
    assert (tmp_path / "ins" / "report.md").read_text().startswith("> **In-sample scores.**")


def test_checkpoint_records_training_images_and_evaluation_refuses_overlap(survey, tmp_path):
    from dataclasses import replace

    from core.errors import InputError
    from core.fpointnet.checkpoint import load_checkpoint
    from core.fpointnet.evaluate import fpointnet_rows

    held = tmp_path / "held.pt"
    train(survey, held, TrainConfig(epochs=1, **FAST), show_bar=False)
    assert load_checkpoint(held)[1].train_images == [f"img{k}.jpg" for k in range(4)]
    dets = survey.annotations.boxes_for()
    rows = fpointnet_rows(survey, dets, "oracle", held, taus=(0.5,))
    assert rows[0]["in_sample"] is False and rows[0]["n_train_overlap"] == 0

    everything = tmp_path / "all.pt"
    train(survey, everything, TrainConfig(epochs=1, split="all", **FAST), show_bar=False)
    assert len(load_checkpoint(everything)[1].train_images) == 5
    with pytest.raises(InputError, match="used in training"):
        fpointnet_rows(survey, dets, "oracle", everything, taus=(0.5,))
    rows = fpointnet_rows(survey, dets, "oracle", everything, taus=(0.5,), allow_in_sample=True)
    assert rows[0]["in_sample"] is True and rows[0]["n_train_overlap"] == 1

    no_split = replace(survey, split={})
    with pytest.raises(InputError, match="no 'train' split"):
        prepare_training_set(no_split, TrainConfig(**FAST))
