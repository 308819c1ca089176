"""`reeflift synth`: synthetic reef surveys with full ground truth, and simulated 2D detectors.

    reeflift synth --preset tiny --seed 0 --out DIR          (same as `reeflift synth generate ...`)
    reeflift synth detections DIR --profile thesis-retinanet --seed 0 --out dets.json
"""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import argparse
import json
import sys


def _add_generate_args(p: argparse.ArgumentParser, required: bool) -> None:
    p.add_argument("--preset", default=None if not required else None, choices=("tiny", "small", "standard", "large"),
                   required=required, help="size of the survey")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    p.add_argument("--out", required=required, default=None, help="output survey folder")
    k = p.add_argument_group("knobs (override the preset)")
    k.add_argument("--plots", type=int, dest="n_plots", help="number of plots (side by side in one mesh)")
    k.add_argument("--colony-scale", type=float, default=None,
                   help="multiply the number of colonies per class")
    k.add_argument("--label-accuracy", type=float, help="target facet accuracy on colony faces (0..1)")
    k.add_argument("--bleed", type=float, help="mean width (m) of labels bleeding into the substrate")
    k.add_argument("--pose-noise-deg", type=float, help="rotation error of the poses in cameras.xml (deg)")
    k.add_argument("--pose-noise-m", type=float, help="position error of the poses in cameras.xml (m)")
    k.add_argument("--coarse", action=argparse.BooleanOptionalAction, default=None,
                   help="blobby rods/fans/plumes in mesh.ply (images keep them thin)")
    k.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"))
    k.add_argument("--sensor-noise", type=float)
    k.add_argument("--split", choices=("area", "portions"), default=None,
                   help="area: test images over a held-out area whose colonies no training image shows "
                        "(default except tiny); portions: the thesis's first 82%% of each plot for training")
    k.add_argument("--test-area", choices=("half", "plot"), default=None,
                   help="held-out area of --split area: the last plot's far half (default) or the whole plot")
    k.add_argument("--sfm", choices=("realistic", "ideal"), default=None,
                   help="realistic (small, standard): pose and scale error, holes and overhangs, an oblique strip "
                        "per plot; ideal: mesh.ply and cameras.xml are the exact reef and poses")
    k.add_argument("--rolling-shutter", action=argparse.BooleanOptionalAction, default=None,
                   help="render each image row by row from a moving camera (diver's swim and turn during the "
                        "readout, docs/synth.md) and write each camera's <rolling_shutter> to cameras.xml")
    k.add_argument("--readout-ms", type=float, help="rolling shutter: first-to-last-row readout time (ms, default 20)")
    k.add_argument("--markers", type=int, default=None, metavar="N",
                   help="N coded targets on the substrate along the plot edges, with their pinned projections, "
                        "references and scale bars (pairs 1-2, 3-4, ...) in cameras.xml (default 0)")
    k.add_argument("--marker-noise-px", type=float, default=None,
                   help="--markers: std of each axis of the targets' image positions (px, default 0.2)")
    k.add_argument("--no-images", dest="images", action="store_false", default=None,
                   help="write no JPEGs (annotations from the instance maps only; enough to lift and evaluate)")
    k.add_argument("--quiet", action="store_true", help="no progress bar")


def register(subparsers) -> None:
    group = subparsers.add_parser("synth", help="generate a synthetic reef survey with ground truth",
                                  description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_generate_args(group, required=False)
    sub = group.add_subparsers(dest="synth_command", metavar="SUBCOMMAND")
    gen = sub.add_parser("generate", help="write a survey folder (the default)")
    _add_generate_args(gen, required=True)
    gen.set_defaults(func=_generate)
    det = sub.add_parser("detections", help="simulate a 2D detector on a synthetic survey (COCO results)")
    det.add_argument("survey", metavar="DIR")
    det.add_argument("--profile", required=True, help="oracle, noisy, thesis-retinanet, thesis-faster-rcnn")
    det.add_argument("--seed", type=int, default=0)
    det.add_argument("--out", required=True, help="COCO results file to write")
    det.add_argument("--split", default="all", choices=("all", "train", "test"), help="images to detect on")
    det.set_defaults(func=_detections)
    evo = sub.add_parser("evolve", help="a later survey of the same plots: growth, mortality, fission, fusion, "
                                        "recruits, misregistered (truth/transitions.json)")
    evo.add_argument("survey", metavar="SURVEY")
    evo.add_argument("--years", type=float, required=True)
    evo.add_argument("--seed", type=int, default=0)
    evo.add_argument("--out", required=True)
    evo.add_argument("--shift-m", type=float, default=0.10, help="misregistration: shift (m)")
    evo.add_argument("--rotation-deg", type=float, default=2.0, help="misregistration: rotation (degrees)")
    evo.add_argument("--scale", type=float, default=0.01, help="misregistration: relative scale error")
    evo.set_defaults(func=_evolve)
    group.set_defaults(func=_generate)


def _evolve(args) -> int:
    from core.errors import InputError
    from core.synth.evolve import evolve_survey

    if args.years <= 0:
        print(f"reeflift synth evolve: --years must be positive (got {args.years})", file=sys.stderr)
        return 2
    try:
        stats = evolve_survey(args.survey, args.years, args.seed, args.out, args.shift_m, args.rotation_deg,
                              args.scale)
    except InputError as exc:
        print(f"reeflift synth evolve: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: {stats['n_colonies']} colonies, {stats['n_images']} images; transitions "
          + ", ".join(f"{k} {v}" for k, v in sorted(stats["transitions"].items())))
    return 0


def _generate(args) -> int:
    from core.synth import generate_survey, preset

    if not args.preset or not args.out:
        print("reeflift synth: --preset and --out are required (or use `synth detections`)", file=sys.stderr)
        return 2
    over = {
        "n_plots": args.n_plots, "label_accuracy": args.label_accuracy, "bleed": args.bleed,
        "pose_noise_deg": args.pose_noise_deg, "pose_noise_m": args.pose_noise_m, "coarse": args.coarse,
        "image_size": tuple(args.image_size) if args.image_size else None, "sensor_noise": args.sensor_noise,
        "split": args.split, "test_area": args.test_area, "sfm": args.sfm,
        "images": args.images, "rolling_shutter": args.rolling_shutter, "readout_ms": args.readout_ms,
        "markers": args.markers, "marker_noise_px": args.marker_noise_px,
    }
    if args.markers is not None and args.markers < 0 or args.marker_noise_px is not None and not (
            args.marker_noise_px >= 0 and args.markers):
        print(f"reeflift synth: --markers must be >= 0 and --marker-noise-px >= 0 needs --markers "
              f"(got --markers {args.markers}, --marker-noise-px {args.marker_noise_px})", file=sys.stderr)
        return 2
    if args.readout_ms is not None and not (args.readout_ms > 0 and args.rolling_shutter):
        print(f"reeflift synth: --readout-ms must be a positive time and needs --rolling-shutter "
              f"(got {args.readout_ms} ms{'' if args.rolling_shutter else ' without --rolling-shutter'})",
              file=sys.stderr)
        return 2
    cfg = preset(args.preset, **over)
    if args.colony_scale is not None:
        from dataclasses import replace

        cfg = replace(cfg, colonies_per_class=tuple(max(1, int(round(n * args.colony_scale)))
                                                    for n in cfg.colonies_per_class))
    stats = generate_survey(cfg, args.seed, args.out, progress=not args.quiet)
    t = stats.pop("timings")
    lab = stats["labels"]
    print(f"wrote {args.out}: {stats['n_faces']} facets, {stats['n_colonies']} colonies, {stats['n_images']} images "
          f"({stats['n_train']} train / {stats['n_test']} test / {stats['n_buffer']} in neither, {stats['split']} split), "
          f"{stats['n_annotations']} boxes; "
          f"colony-facet label accuracy {100 * lab['colony_accuracy']:.1f}%; "
          f"{t['total_s']:.1f} s (rendering {t['render_mpx_per_s']:.1f} Mpx/s)")
    return 0


def _detections(args) -> int:
    from core.io.coco import write_coco_results
    from core.synth.detections import simulate_detections

    dets = simulate_detections(args.survey, args.profile, args.seed, split=None if args.split == "all" else args.split)
    write_coco_results(args.out, dets)
    print(json.dumps({"profile": args.profile, "detections": len(dets), "out": args.out}))
    return 0
