"""`reeflift detector train|predict|evaluate|import|info`: the 2D colony detector."""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import argparse
import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("detector", help="train, run and score the 2D colony detector")
    sub = p.add_subparsers(dest="detector_command", metavar="ACTION")

    t = sub.add_parser("train", help="train a detector on a survey's train split (checkpoint every epoch)")
    t.add_argument("survey", type=Path, help="survey folder (images/, annotations.json, split.json)")
    t.add_argument("--arch", default=None, help="retinanet_r50 | fasterrcnn_r50 | fasterrcnn_mobilenet_v3 | "
                   "retinanet_r18 | fasterrcnn_r18 (default: the --weights checkpoint's, else retinanet_r50)")
    t.add_argument("--weights", default="auto", metavar="coco|imagenet|none|PATH",
                   help="starting weights: torchvision's COCO detector or ImageNet trunk from the torch hub cache "
                   "(never downloaded), none (from scratch), or a state dict / reeflift checkpoint file. "
                   "Default: coco when its file is in the cache, else none")
    t.add_argument("--epochs", type=int, default=12)
    t.add_argument("--out", type=Path, required=True, help="checkpoint file (.pt), rewritten after every epoch")
    t.add_argument("--batch-size", default="auto", help="images per step, or auto: what fits the GPU's memory "
                   "(4 on the CPU)")
    t.add_argument("--lr", type=float, default=None, help="base learning rate (default: 0.01*batch/16 SGD, 1e-4 "
                   "AdamW; half that for pretrained weights)")
    t.add_argument("--optimizer", choices=("sgd", "adamw"), default="sgd")
    t.add_argument("--schedule", choices=("cosine", "step"), default="cosine")
    t.add_argument("--warmup-iters", type=int, default=200)
    t.add_argument("--resume", type=Path, default=None, help="continue this checkpoint's schedule")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--max-size", type=int, default=1333, help="longer image side fed to the model (px)")
    t.add_argument("--min-size", type=int, default=None, help="shorter side (default: max-size * 0.6)")
    t.add_argument("--split", default="train")
    t.add_argument("--no-augment", action="store_true")
    t.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: cuda when present")
    t.add_argument("--workers", type=int, default=None,
                   help="data-loading worker processes (default: 0 on the CPU, up to 4 with CUDA)")
    t.add_argument("--no-amp", action="store_true", help="full float32 on CUDA (default: mixed precision)")
    t.add_argument("--freeze-backbone", action="store_true", help="keep the whole trunk frozen (FPN and heads train)")
    t.add_argument("--freeze-backbone-epochs", type=int, default=0,
                   help="keep the whole trunk frozen for the first N epochs (pretrained weights)")
    t.add_argument("--trainable-backbone-layers", type=int, default=None,
                   help="trunk stages that train, counted from the top (torchvision's meaning; default 3 for "
                   "pretrained weights, all from scratch)")
    t.set_defaults(func=_train)

    pr = sub.add_parser("predict", help="detect on a survey's images; writes COCO results JSON")
    pr.add_argument("survey", type=Path)
    pr.add_argument("--checkpoint", type=Path, required=True)
    pr.add_argument("--split", default="test", help="train | test | all (default test)")
    pr.add_argument("--out", type=Path, required=True)
    pr.add_argument("--score-threshold", default="0.05",
                    help="one number, or per class: 'Orbicella=0.3,Sea Rods=0.2' (others 0.05)")
    pr.add_argument("--nms-iou", type=float, default=0.5)
    pr.add_argument("--max-detections", type=int, default=100, help="per image")
    pr.add_argument("--batch-size", type=int, default=2)
    pr.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    pr.set_defaults(func=_predict)

    e = sub.add_parser("evaluate", help="score detections: mAP over IoU 0.2..0.8 and per-class AP50, thesis beside")
    e.add_argument("survey", type=Path)
    e.add_argument("--detections", type=Path, required=True, help="COCO results JSON")
    e.add_argument("--out", type=Path, required=True, help="folder for detection_report.{json,md}, pr_curves.png")
    e.add_argument("--split", default="test")
    e.add_argument("--method", choices=("11point", "all"), default="11point")
    e.add_argument("--arch", default=None, help="compare with this thesis row only (retinanet_r50|fasterrcnn_r50)")
    e.set_defaults(func=_evaluate)

    c = sub.add_parser("check", help="check a detections file made elsewhere against the survey")
    c.add_argument("survey", type=Path)
    c.add_argument("--detections", type=Path, required=True)
    c.set_defaults(func=_check)

    i = sub.add_parser("info", help="describe a checkpoint: architecture, weights origin, vocabulary, training images")
    i.add_argument("checkpoint", type=Path)
    i.add_argument("--json", action="store_true", help="the description as JSON")
    i.set_defaults(func=_info)

    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _train(args: argparse.Namespace) -> int:
    from core.detection.data import AugmentConfig
    from core.detection.surveyview import open_survey
    from core.detection.train import TrainConfig, train_detector

    survey = open_survey(args.survey)
    min_size = args.min_size or max(1, round(args.max_size * 0.6))
    cfg = TrainConfig(arch=args.arch or _weights_arch(args.weights) or "retinanet_r50", epochs=args.epochs,
                      batch_size=_batch_size(args.batch_size), lr=args.lr, weights=args.weights,
                      optimizer=args.optimizer, schedule=args.schedule, warmup_iters=args.warmup_iters,
                      min_size=min_size, max_size=args.max_size, seed=args.seed, split=args.split,
                      augment=AugmentConfig.none() if args.no_augment else AugmentConfig(),
                      freeze_backbone=args.freeze_backbone, freeze_backbone_epochs=args.freeze_backbone_epochs,
                      trainable_backbone_layers=args.trainable_backbone_layers, num_workers=args.workers,
                      amp=False if args.no_amp else None)
    res = train_detector(survey, cfg, args.out, resume=args.resume, device=args.device,
                         log=lambda line: print(line, file=sys.stderr, flush=True))
    last = res.history[-1] if res.history else {}
    print(f"{args.out}: {res.epochs_done} epochs, last loss {last.get('loss', float('nan')):.4f}, "
          f"{res.seconds:.0f} s, batch {res.batch_size} on {res.device}{' (amp)' if res.amp else ''}")
    return 0


def _batch_size(text: str) -> int | None:
    if str(text) == "auto":
        return None
    try:
        return int(text)
    except ValueError:
        from core.errors import InputError

        raise InputError("arguments", "--batch-size", f"a whole number or auto, not {text!r}") from None


def _weights_arch(weights: str) -> str | None:
    """The arch of a reeflift checkpoint given as --weights, so --arch need not repeat it."""
    if weights in ("auto", "coco", "imagenet", "none") or not Path(weights).is_file():
        return None
    from core.detection.checkpoint import FORMAT
    from core.detection.pretrained import read_weights_file

    obj = read_weights_file(weights)
    return str(obj["spec"]["arch"]) if obj.get("format") == FORMAT and isinstance(obj.get("spec"), dict) else None


def _parse_thresholds(text: str):
    text = str(text).strip()
    try:
        return float(text)
    except ValueError:
        pass
    out = {}
    for part in text.split(","):
        if "=" not in part:
            from core.errors import InputError

            raise InputError("arguments", "--score-threshold", f"expected NAME=VALUE, got {part!r}")
        k, v = part.rsplit("=", 1)
        out[k.strip()] = float(v)
    return out


def _predict(args: argparse.Namespace) -> int:
    from core.detection.predict import predict_survey, write_detections
    from core.detection.surveyview import open_survey

    survey = open_survey(args.survey)
    dets = predict_survey(survey, args.checkpoint, split=args.split, batch_size=args.batch_size,
                          score_threshold=_parse_thresholds(args.score_threshold), nms_iou=args.nms_iou,
                          max_detections=args.max_detections, device=args.device)
    write_detections(args.out, dets)
    print(f"{args.out}: {len(dets)} detections on {len(set(dets.image_ids.tolist()))} images")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from core.detection.evaluate import evaluate_survey, write_report
    from core.detection.importing import import_detections
    from core.detection.surveyview import open_survey

    survey = open_survey(args.survey)
    dets = import_detections(args.detections, survey)
    report = evaluate_survey(survey, dets, split=args.split, method=args.method, arch=args.arch)
    paths = write_report(report, args.out)
    print(report.to_markdown())
    print("written: " + ", ".join(str(p) for p in paths.values()))
    return 0


def _check(args: argparse.Namespace) -> int:
    from core.detection.importing import import_detections
    from core.detection.surveyview import open_survey

    dets = import_detections(args.detections, open_survey(args.survey))
    print(f"{args.detections}: {len(dets)} detections on {len(set(dets.image_ids.tolist()))} images: OK")
    return 0


def _info(args: argparse.Namespace) -> int:
    from core.detection.checkpoint import describe, load_checkpoint
    from core.detection.pretrained import WeightsReport

    d = describe(load_checkpoint(args.checkpoint))
    if args.json:
        print(json.dumps(d, indent=1))
        return 0
    w = d["weights"]
    lines = [f"{args.checkpoint}: {d['arch']} ({d['norm']} normalisation), images resized to a shorter side of "
             f"{d['min_size']} px, longer side at most {d['max_size']} px",
             WeightsReport.from_dict(w).summary() if w else "weights: not recorded (checkpoint older than the record)",
             "vocabulary: " + ", ".join(f"{c['id']}={c['name']}" for c in d["vocabulary"]),
             f"trained: {d['epochs_done']} of {d['epochs']} epochs"
             + (f", last loss {d['last_loss']:.4f}" if d["last_loss"] is not None else "")
             + (", finished" if d["finished"] else ", not finished")]
    images = d["training_images"]
    if images is None:
        lines.append(f"training images: not recorded ({d['n_train_images']} images of {d['survey']})")
    else:
        lines.append(f"training images ({len(images)}, survey {d['survey']}):")
        lines += [f"  {name}" for name in images]
    print("\n".join(lines))
    return 0
