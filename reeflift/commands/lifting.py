"""`reeflift run` (colonies from detections) and `reeflift evaluate` (the thesis's tables and more)."""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import csv
import json
from pathlib import Path

import numpy as np

from reeflift.survey_args import add_survey_options, survey_inputs


def _progress_bar(desc: str):
    from tqdm import tqdm

    state = {"last": 0, "bar": None}

    def cb(frac: float, stage: str) -> None:
        # made on the first report, so input refused before any work prints only the error line
        bar = state["bar"] = state["bar"] or tqdm(total=100, desc=desc, unit="%", leave=True)
        v = int(round(100 * min(max(frac, 0.0), 1.0)))
        if v > state["last"]:
            bar.update(v - state["last"])
            state["last"] = v
        bar.set_postfix_str(stage)
        if v >= 100:
            bar.close()

    return cb




def colonies_in_units(colonies, metres_per_unit: float | None) -> list[dict]:
    """colonies_to_json with the box and every measurement in output units (core/units.py), and `units`."""
    from core.lifting.colony import colonies_to_json
    from core.units import scale_fields, units_name

    out = []
    for d in colonies_to_json(colonies):
        d["box"] = scale_fields({"box": d["box"]}, metres_per_unit)["box"]
        d["measurements"] = {k: v for k, v in scale_fields(d["measurements"], metres_per_unit).items() if k != "units"}
        d["units"] = units_name(metres_per_unit)
        out.append(d)
    return out


def write_colonies(out: Path, survey, colonies, metres_per_unit: float | None = None) -> None:
    """OUT/colonies.json, .csv and .ply (facets coloured per colony; wireframe boxes for box-only colonies).

    colonies.json and .csv carry every figure in metres when `metres_per_unit` (default: the survey's) is
    known, in model units otherwise, and say which (`units`); colonies.ply stays in the mesh's own frame
    so that it overlays the input mesh."""
    from core.io.ply import write_ply
    from core.units import units_name

    scale = metres_per_unit if metres_per_unit is not None else getattr(survey, "metres_per_unit", None)
    units = units_name(scale)
    out.mkdir(parents=True, exist_ok=True)
    rows = colonies_in_units(colonies, scale)
    # the survey's folder is recorded so that `reeflift compare` can find the mesh behind the colonies
    (out / "colonies.json").write_text(json.dumps({"survey": str(Path(survey.root).resolve()), "units": units,
                                                   "metres_per_unit": scale, "colonies": rows}))
    keys = ["surface_area", "planar_area", "outline_area", "perimeter", "height", "max_diameter", "width",
            "hemi_ellipsoid_volume",
            "convex_hull_volume", "rugosity", "equivalent_diameter", "n_faces", "n_views"]
    with open(out / "colonies.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "class_id", "class_name", "score", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax",
                    "cx", "cy", "cz"] + keys + ["units"])
        for d in rows:
            m, box = d["measurements"], d["box"]
            cen = m.get("centroid", [0.5 * (box[i] + box[i + 3]) for i in range(3)])
            w.writerow([d["id"], d["class_id"], d["class_name"], f"{d['score']:.5f}", *[f"{v:.6g}" for v in box],
                        *[f"{v:.6g}" for v in cen]] + [m.get(k, "") for k in keys] + [units])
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
    from core.boxes import AABB_EDGES, aabb_corners

    if colonies:
        cor = aabb_corners(np.array([c.box for c in colonies])).reshape(-1, 3)
        edges = np.concatenate([AABB_EDGES + 8 * k for k in range(len(colonies))])
        colours = np.repeat(rng.integers(40, 256, (len(colonies), 3)), 8, axis=0).astype(np.uint8)
        write_ply(out / "colonies.ply", cor, np.zeros((0, 3), dtype=np.int64), vertex_colors=colours, edges=edges)


def read_survey_detections(path, survey):
    """A detection file checked against the survey (core/io/detections.py), in canonical order: InputError
    (exit 2) naming the file, the entry and the field for unknown images or classes, boxes outside the image,
    bad scores."""
    from core.io.detections import ImageTable, read_detections
    from core.lifting.canonical import canonical_detections

    dets = read_detections(path, ImageTable.from_survey(survey), survey.vocabulary.ids)
    # in the canonical order the worker reads stored sets in: colonies.json (detection_indices included) is
    # the same for any order of the file's entries
    return canonical_detections(dets, {i: im.file_name for i, im in survey.images.items()})[0]


def _param_options(items: list[str], method: str | None):
    """ConsensusParams from repeated `--param NAME=VALUE` (None when there are none). `method`: the one
    method lifted (run), or None when consensus is one of several (evaluate)."""
    from core.errors import InputError
    from core.lifting.consensus_params import ConsensusParams
    from core.params import params_from_assignments

    if not items:
        return None
    if method not in (None, "consensus"):
        names = ", ".join(item.partition("=")[0] for item in items)
        raise InputError("--param", names, f"consensus parameters do not apply to --method {method}")
    return params_from_assignments(ConsensusParams, items, "--param", "consensus parameter")


def cmd_run(args) -> int:
    from core.io.detections import require_liftable
    from core.pipeline import run_pipeline
    from core.survey import load_survey

    params = _param_options(args.param or [], args.method)
    survey = load_survey(args.survey, metres_per_unit=args.metres_per_unit, **survey_inputs(args))
    dets = read_survey_detections(args.detections, survey)
    n = require_liftable(dets, survey, args.detections)
    if n < len(dets):
        print(f"warning: {len(dets) - n} of {len(dets)} detections are on images without an aligned camera "
              "and are not lifted")
    cb = _progress_bar(f"{args.method}")
    colonies = run_pipeline(survey, dets, args.method, args.tau_merge, overlap=args.overlap, progress=cb,
                            consensus_params=params)
    write_colonies(Path(args.out), survey, colonies)
    print(f"{len(colonies)} colonies -> {Path(args.out) / 'colonies.json'}, colonies.csv, colonies.ply")
    print(_scale_line(survey))
    return 0


def _scale_line(survey) -> str:
    from core.units import unknown_scale_warning

    if survey.metres_per_unit is None:
        return "warning: " + unknown_scale_warning(str(survey.root)) + " (reeflift run --metres-per-unit X)"
    return f"units: m ({survey.metres_per_unit:g} m per mesh unit)"


def _metres_per_unit(text: str) -> float:
    import argparse

    from core.units import check_metres_per_unit

    try:
        return check_metres_per_unit(text, "--metres-per-unit")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None



def cmd_evaluate(args) -> int:
    from core.evaluation.evaluate import evaluate_survey
    from core.survey import load_survey

    survey = load_survey(args.survey, **survey_inputs(args))
    sets = {}
    for path in args.detections:
        name = Path(path).stem
        for suffix in (".detections", "_detections", "-detections"):
            name = name.replace(suffix, "")
        sets[name] = read_survey_detections(path, survey)
    methods = tuple(args.methods.split(","))
    if args.param and "consensus" not in methods:
        from core.errors import InputError

        raise InputError("--param", ", ".join(args.param), "consensus parameters need consensus in --methods")
    consensus = _param_options(args.param or [], None)
    taus = tuple(float(t) for t in args.tau_merge.split(","))
    report = evaluate_survey(survey, sets, args.out, methods=methods, taus=taus, overlap=args.overlap,
                            lift_scope=args.lift_scope, plots=not args.no_plots, progress=print,
                            consensus_params=consensus,
                            fpointnet_checkpoint=args.fpointnet,
                            fpointnet_taus=tuple(float(t) for t in args.fpointnet_tau_merge.split(",")),
                            in_sample=args.in_sample)
    print(report["scope"]["line"])
    if report["in_sample"]:
        print("warning: in-sample: no test split, every image was scored (the report says in_sample: true)")
    print(f"{len(report['rows'])} rows -> {Path(args.out) / 'report.json'}, report.md")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("run", help="lift 2D detections to 3D colonies")
    p.add_argument("survey")
    add_survey_options(p)
    p.add_argument("--detections", required=True,
                   help="COCO results file; entries name images by file_name/image_name or image_id "
                        "(docs/interfaces.md)")
    p.add_argument("--method", default="consensus", choices=["base", "refine1", "refine2", "consensus"])
    p.add_argument("--tau-merge", type=float, default=0.6)
    p.add_argument("--overlap", choices=["iou", "ios"], default=None, help="merge overlap (default iou)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="a consensus parameter (repeatable), e.g. --param min_view_ratio=0.25; see docs/lifting.md")
    p.add_argument("--out", required=True)
    p.add_argument("--metres-per-unit", type=_metres_per_unit, default=None, metavar="S",
                   help="metres per mesh unit (overrides the camera file's scale); without either, colony "
                        "figures are in model units and say units \"model\"")
    p.set_defaults(func=cmd_run)
    e = subparsers.add_parser("evaluate", help="score every method like the thesis (Tables 3.2/3.3) and in true 3D")
    e.add_argument("survey")
    add_survey_options(e)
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
    e.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="a consensus parameter (repeatable), as for `reeflift run`; see docs/lifting.md")
    e.set_defaults(func=cmd_evaluate)
