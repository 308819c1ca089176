"""`reeflift fpointnet train|predict`: the Frustum PointNet v1 baseline of the thesis's chapter 4."""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import argparse
import json
from pathlib import Path

from reeflift.survey_args import add_survey_options, survey_inputs


def _write_colonies(out: Path, survey, colonies) -> None:
    """colonies.json/.csv (and .ply) in `reeflift run`'s layout; a JSON+CSV fallback of our own when the
    lifting command module is not importable."""
    try:
        from reeflift.commands.lifting import write_colonies
    except ImportError:  # pragma: no cover - the lifting command is part of the same tree
        write_colonies = None
    if write_colonies is not None:
        write_colonies(out, survey, colonies)
        return
    import csv

    from core.lifting.colony import colonies_to_json

    out.mkdir(parents=True, exist_ok=True)
    (out / "colonies.json").write_text(json.dumps({"colonies": colonies_to_json(colonies)}))
    with open(out / "colonies.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "class_id", "class_name", "score", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax"])
        for c in colonies:
            w.writerow([c.id, c.class_id, c.class_name, f"{c.score:.5f}", *[f"{v:.6g}" for v in c.box]])


def cmd_train(args) -> int:
    from core.fpointnet.train import TrainConfig, train
    from core.survey import load_survey

    survey = load_survey(args.survey, **survey_inputs(args))
    cfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, lr_step_epochs=args.lr_step,
                      seed=args.seed, n_points=args.n_points, n_object_points=args.n_object_points, width=args.width,
                      label_channel=args.label_channel, max_seconds=None if args.budget_min is None else 60 * args.budget_min,
                      threads=args.threads, device=args.device)
    res = train(survey, args.out, cfg, resume=args.resume)
    last = res.history[-1] if res.history else {}
    print(f"{res.stopped}: {res.epochs_done} epochs, {res.samples_seen} frustums seen ({res.n_train_frustums} per epoch), "
          f"{res.frustums_per_second:.1f} frustums/s (steps), {res.frustums_per_second_total:.1f} frustums/s (with "
          f"extraction); last loss {last.get('total', float('nan')):.3f}, seg acc {last.get('seg_acc', float('nan')):.3f}"
          f" -> {res.checkpoint}")
    return 0


def cmd_predict(args) -> int:
    from core.fpointnet.checkpoint import load_checkpoint
    from core.fpointnet.predict import mesh_scale, merge_frustum_boxes, predict_boxes
    from core.devices import resolve_device
    from core.io.coco import read_coco_results
    from core.survey import load_survey

    survey = load_survey(args.survey, **survey_inputs(args))
    dets = read_coco_results(args.detections, survey.annotations)
    if args.images != "all":
        dets = dets.for_images(survey.image_ids(args.images))
    dev = resolve_device(args.device)
    model, meta, _ = load_checkpoint(args.checkpoint, dev)
    fb = predict_boxes(survey, dets, model, meta, batch_size=args.batch_size, seed=args.seed, device=dev)
    colonies = merge_frustum_boxes(fb, survey.vocabulary, args.tau_merge, args.overlap, scale=mesh_scale(survey))
    out = Path(args.out)
    _write_colonies(out, survey, colonies)
    print(f"{len(dets)} detections -> {len(fb)} frustum boxes -> {len(colonies)} colonies (tau_merge {args.tau_merge})"
          f" -> {out / 'colonies.json'}, colonies.csv")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("fpointnet", help="Frustum PointNet v1 baseline (thesis chapter 4): train, predict")
    sub = p.add_subparsers(dest="fpointnet_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    t = sub.add_parser("train", help="train on a survey with truth (annotations with colony_id, truth/)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument("survey")
    add_survey_options(t)
    t.add_argument("--epochs", type=int, default=50)
    t.add_argument("--out", required=True, help="checkpoint file (.pt), written after every epoch")
    t.add_argument("--resume", action="store_true", help="continue from --out if it exists")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--batch-size", type=int, default=32)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--lr-step", type=int, default=20, help="halve the learning rate every N epochs")
    t.add_argument("--n-points", type=int, default=1024, help="points per frustum")
    t.add_argument("--n-object-points", type=int, default=512, help="masked points for the box networks")
    t.add_argument("--width", type=float, default=1.0, help="layer width multiplier (1 = the original)")
    t.add_argument("--label-channel", action="store_true", help="add the facet label one-hot to xyz")
    t.add_argument("--budget-min", type=float, default=None, help="stop after this many minutes")
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: CUDA when available)")
    t.set_defaults(func=cmd_train)

    r = sub.add_parser("predict", help="3D colonies from COCO detections with a trained checkpoint",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("survey")
    add_survey_options(r)
    r.add_argument("--detections", required=True, help="COCO results file")
    r.add_argument("--checkpoint", required=True)
    r.add_argument("--out", required=True, help="folder for colonies.json / colonies.csv")
    r.add_argument("--tau-merge", type=float, default=0.5, help="merge threshold (the thesis used 0.5)")
    r.add_argument("--overlap", choices=["iou", "ios"], default=None)
    r.add_argument("--images", choices=["all", "train", "test"], default="all", help="which images' detections")
    r.add_argument("--batch-size", type=int, default=32)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--device", default=None)
    r.set_defaults(func=cmd_predict)
