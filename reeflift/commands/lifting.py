"""`reeflift run` (colonies from detections) and `reeflift evaluate` (the thesis's tables and more)."""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np


def _progress_bar(desc: str):
    from tqdm import tqdm

    bar = tqdm(total=100, desc=desc, unit="%", leave=True)
    state = {"last": 0}

    def cb(frac: float, stage: str) -> None:
        v = int(round(100 * min(max(frac, 0.0), 1.0)))
        if v > state["last"]:
            bar.update(v - state["last"])
            state["last"] = v
        bar.set_postfix_str(stage)
        if v >= 100:
            bar.close()

    return cb




def write_colonies(out: Path, survey, colonies) -> None:
    """OUT/colonies.json, .csv and .ply (facets coloured per colony; wireframe boxes for box-only colonies)."""
    from core.io.ply import write_ply
    from core.lifting.colony import colonies_to_json

    out.mkdir(parents=True, exist_ok=True)
    (out / "colonies.json").write_text(json.dumps({"colonies": colonies_to_json(colonies)}))
    keys = ["surface_area", "planar_area", "height", "max_diameter", "width", "hemi_ellipsoid_volume",
            "convex_hull_volume", "rugosity", "equivalent_diameter", "n_faces", "n_views"]
    with open(out / "colonies.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "class_id", "class_name", "score", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax",
                    "cx", "cy", "cz"] + keys)
        for c in colonies:
            m = c.measurements
            cen = m.get("centroid", list(0.5 * (c.box[:3] + c.box[3:])))
            w.writerow([c.id, c.class_id, c.class_name, f"{c.score:.5f}", *[f"{v:.6g}" for v in c.box],
                        *[f"{v:.6g}" for v in cen]] + [m.get(k, "") for k in keys])
    rng = np.random.default_rng(0)
    mesh = survey.mesh
    if any(c.face_ids is not None for c in colonies):
        verts, faces, cols, props = [], [], [], []
        off = 0
        for c in colonies:
            if c.face_ids is None or len(c.face_ids) == 0:
                continue
            sub = mesh.submesh(c.face_ids)
            colour = rng.integers(40, 256, 3)
            verts.append(sub.vertices); faces.append(sub.faces + off)
            cols.append(np.tile(colour, (len(sub.vertices), 1)))
            props.append(np.full(len(sub.faces), c.id))
            off += len(sub.vertices)
        if verts:
            write_ply(out / "colonies.ply", np.concatenate(verts), np.concatenate(faces),
                      face_properties={"colony": np.concatenate(props)}, vertex_colors=np.concatenate(cols).astype(np.uint8))
            return
    from core.evaluation.protocol import _EDGES, _corners

    if colonies:
        cor = _corners(np.array([c.box for c in colonies])).reshape(-1, 3)
        edges = np.concatenate([_EDGES + 8 * k for k in range(len(colonies))])
        colours = np.repeat(rng.integers(40, 256, (len(colonies), 3)), 8, axis=0).astype(np.uint8)
        write_ply(out / "colonies.ply", cor, np.zeros((0, 3), dtype=np.int64), vertex_colors=colours, edges=edges)


def cmd_run(args) -> int:
    from core.io.coco import read_coco_results
    from core.pipeline import run_pipeline
    from core.survey import load_survey

    survey = load_survey(args.survey)
    dets = read_coco_results(args.detections, survey.annotations)
    cb = _progress_bar(f"{args.method}")
    colonies = run_pipeline(survey, dets, args.method, args.tau_merge, overlap=args.overlap, progress=cb)
    write_colonies(Path(args.out), survey, colonies)
    print(f"{len(colonies)} colonies -> {args.out}/colonies.json, colonies.csv, colonies.ply")
    return 0


def cmd_evaluate(args) -> int:
    from core.evaluation.report import run_evaluation
    from core.io.coco import read_coco_results
    from core.survey import load_survey

    from core.errors import InputError
    from core.evaluation.protocol import evaluation_images

    survey = load_survey(args.survey)
    try:
        image_ids, in_sample = evaluation_images(survey, args.in_sample)
    except InputError as exc:
        print(f"reeflift evaluate: {exc}", file=sys.stderr)
        return 2
    sets = {}
    for path in args.detections:
        name = Path(path).stem
        for suffix in (".detections", "_detections", "-detections"):
            name = name.replace(suffix, "")
        sets[name] = read_coco_results(path, survey.annotations)
    methods = tuple(args.methods.split(","))
    taus = tuple(float(t) for t in args.tau_merge.split(","))
    report = run_evaluation(survey, sets, args.out, methods=methods, taus=taus, overlap=args.overlap,
                            lift_scope=args.lift_scope, plots=not args.no_plots, progress=print,
                            fpointnet_checkpoint=args.fpointnet,
                            fpointnet_taus=tuple(float(t) for t in args.fpointnet_tau_merge.split(",")),
                            ceiling=False)
    finish_report(Path(args.out), report, survey, image_ids, in_sample)
    print(f"{len(report['rows'])} rows -> {args.out}/report.json, report.md")
    return 0


def finish_report(out: Path, report: dict, survey, image_ids, in_sample: bool) -> dict:
    """Add what run_evaluation does not write yet: `in_sample` on the report and every row, the truth
    reference row (random distinct scores, mean and sd over draws) and, when in-sample, a warning at the
    top of report.md. (To move into the evaluation entry function.)"""
    from core.evaluation.protocol import IN_SAMPLE_WARNING
    from core.evaluation.truth3d import truth_reference

    if survey.truth is not None and survey.annotations is not None:
        ref = truth_reference(survey, image_ids)
        report["rows"].append(ref)
        keys = ("map_3d", "map_3d_allpoint", "map_3d_occl", "ap3d_iou25", "ap3d_iou50")
        lines = ["", f"## Truth reference (true colonies, random distinct scores, {ref['n_draws']} draws)", "",
                 "Not a ceiling: a method that ranks better than a random order can score above it.", "",
                 "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys),
                 "| " + " | ".join(f"{ref[k]:.2f} +- {ref[k + '_sd']:.2f}" if ref[k] is not None else "-" for k in keys) + " |"]
        with open(out / "report.md", "a") as fh:
            fh.write("\n".join(lines) + "\n")
    report["in_sample"] = bool(in_sample)
    for row in report["rows"]:
        row["in_sample"] = bool(in_sample)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    if in_sample:
        md = (out / "report.md").read_text()
        (out / "report.md").write_text(f"> {IN_SAMPLE_WARNING}\n\n" + md)
    return report


def register(subparsers) -> None:
    p = subparsers.add_parser("run", help="lift 2D detections to 3D colonies")
    p.add_argument("survey")
    p.add_argument("--detections", required=True, help="COCO results file")
    p.add_argument("--method", default="consensus", choices=["base", "refine1", "refine2", "consensus"])
    p.add_argument("--tau-merge", type=float, default=0.6)
    p.add_argument("--overlap", choices=["iou", "ios"], default=None, help="merge overlap (default iou)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_run)
    e = subparsers.add_parser("evaluate", help="score every method like the thesis (Tables 3.2/3.3) and in true 3D")
    e.add_argument("survey")
    e.add_argument("--detections", action="append", required=True, help="COCO results file (repeatable)")
    e.add_argument("--out", required=True)
    e.add_argument("--methods", default="base,refine1,refine2,consensus")
    e.add_argument("--tau-merge", default="0.4,0.6,0.8")
    e.add_argument("--overlap", choices=["iou", "ios"], default=None)
    e.add_argument("--lift-scope", choices=["test", "all"], default="test",
                   help="lift only the test images' detections (thesis) or all")
    e.add_argument("--no-plots", action="store_true")
    e.add_argument("--in-sample", action="store_true",
                   help="score all images when the survey has no test split (the report is marked in-sample)")
    e.add_argument("--fpointnet", metavar="CKPT", default=None,
                   help="a Frustum PointNet checkpoint: add its rows (Table 4.2) beside the mesh-based methods")
    e.add_argument("--fpointnet-tau-merge", default="0.5", help="tau_merge for Frustum PointNet (thesis: 0.5)")
    e.set_defaults(func=cmd_evaluate)
