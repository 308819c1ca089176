"""`reeflift compare RUN_A RUN_B [RUN_C ...] --out DIR`: what happened to each colony between surveys.

RUN_x is the output folder of `reeflift run` (its colonies.json records the survey folder; `--survey`
names it instead, once per run, in order). Surveys are registered by shared markers when both camera files
carry three or more with the same labels, else by ICP on the meshes (--registration). Writes DIR/changes.json (registration, transitions with areas,
track ids over all surveys), DIR/overlay_<i>_<j>.png and, when a pair has synthetic truth (the second
survey evolved from the first by `reeflift synth evolve`), DIR/report.json.
"""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import argparse
import json
import sys
from pathlib import Path


def _in_mesh_units(rows: list[dict], metres_per_unit: float | None) -> list[dict]:
    """colonies.json rows back in the mesh's units (`reeflift run` writes them in metres when the scale is known)."""
    from core.units import scale_fields

    if metres_per_unit is None:
        return rows
    inverse = 1.0 / float(metres_per_unit)
    return [{**d, "box": scale_fields({"box": d["box"]}, inverse)["box"],
             "measurements": {k: v for k, v in scale_fields(d.get("measurements", {}), inverse).items()
                              if k != "units"}} for d in rows]


def _load_run(run: Path, survey_path: str | None):
    from core.errors import InputError
    from core.lifting.colony import colonies_from_json
    from core.survey import load_survey

    path = run / "colonies.json"
    if not path.exists():
        raise InputError(path, "colonies.json", "not found: RUN must be an output folder of `reeflift run`")
    try:
        data = json.loads(path.read_text())
        colonies = colonies_from_json(_in_mesh_units(data["colonies"], data.get("metres_per_unit")))
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(path, "colonies", f"unreadable: {exc}") from exc
    root = survey_path or data.get("survey")
    if not root:
        raise InputError(path, "survey", "the run does not record its survey folder: pass --survey")
    if not Path(root).exists():
        raise InputError(path, "survey", f"survey folder {root} does not exist: pass --survey")
    return load_survey(root), colonies


def _unit(surveys) -> str:
    # synthetic surveys are built in metres; other meshes are in whatever unit their SfM chunk had
    return "m" if all((Path(s.root) / "truth" / "synth.json").exists() for s in surveys) else "mesh unit"


def cmd_compare(args) -> int:
    from core.change.compare import compare_colonies, truth_report
    from core.change.overlay import plot_overlay
    from core.change.tracks import assign_tracks
    from core.errors import InputError
    from core.lifting.measure import estimate_up
    from core.lifting.outline import colony_outline, outline_to_json

    runs = [Path(r) for r in args.runs]
    if len(runs) < 2:
        print("reeflift compare: give at least two runs", file=sys.stderr)
        return 2
    if args.survey and len(args.survey) != len(runs):
        print(f"reeflift compare: --survey given {len(args.survey)} times for {len(runs)} runs", file=sys.stderr)
        return 2
    if args.threshold <= 1.0:
        print(f"reeflift compare: --threshold must exceed 1 (got {args.threshold})", file=sys.stderr)
        return 2
    try:
        loaded = [_load_run(r, args.survey[k] if args.survey else None) for k, r in enumerate(runs)]
    except InputError as exc:
        print(f"reeflift compare: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    unit = _unit([s for s, _ in loaded])
    pairs, reports, links = [], [], []
    for k in range(len(loaded) - 1):
        (sa, ca), (sb, cb) = loaded[k], loaded[k + 1]
        try:
            res = compare_colonies(sa, ca, sb, cb, threshold=args.threshold, tol=args.tol, method=args.change,
                                   registration_method=args.registration, refine=args.refine,
                                   rejoin=args.rejoin)
        except InputError as exc:
            print(f"reeflift compare: {exc}", file=sys.stderr)
            return 2
        reg = res["registration"]
        links.append(res["links"])
        up = estimate_up(sa.cameras.values(), camera_set_up=getattr(sa.cameras, "up", None))
        oa = {c.id: colony_outline(sa.mesh, c.face_ids, up) for c in ca}
        ob = {c.id: colony_outline(res["mesh_b"], c.face_ids, up) for c in cb}
        png = out / f"overlay_{k}_{k + 1}.png"
        plot_overlay(png, oa, ob, res["transitions"], unit, title=f"{runs[k].name} -> {runs[k + 1].name}")
        counts = {}
        for t in res["transitions"]:
            counts[t["type"]] = counts.get(t["type"], 0) + 1
        pairs.append({
            "from": str(runs[k]), "to": str(runs[k + 1]), "survey_from": str(sa.root), "survey_to": str(sb.root),
            "registration": {**reg.to_json(), "unit": unit,
                             "note": "transform maps the second survey's frame onto the first's; residuals are "
                                     "distances of the second survey's substrate to the first's surface; "
                                     "markers' residuals are distances of the second survey's markers, moved, "
                                     "to the first's"},
            "counts": counts,
            "transitions": [{k2: v for k2, v in t.items() if not k2.startswith("_")} for t in res["transitions"]],
            "outlines_from": {str(c): outline_to_json(p) for c, p in oa.items()},
            "outlines_to": {str(c): outline_to_json(p) for c, p in ob.items()},
        })
        rep = truth_report(sa, ca, sb, cb, res)
        if rep is not None:
            reports.append({"from": str(runs[k]), "to": str(runs[k + 1]), "registration_method": reg.method,
                            "registration_note": reg.note, **rep})
        length = (lambda v: f"{1000 * v:.2f} mm") if unit == "m" else (lambda v: f"{v:.5f} {unit}")
        by = reg.method + (f", marker residual {length(reg.markers.rms)} RMS" if reg.markers is not None else "")
        print(f"{runs[k].name} -> {runs[k + 1].name}: registration ({by}) residual {length(reg.residual_rms)} RMS; "
              + ", ".join(f"{n} {t}" for t, n in sorted(counts.items()))
              + (f"; transition precision {rep['transition_precision']:.3f} recall {rep['transition_recall']:.3f}"
                 f" (registration error {1000 * rep['registration_error_rms_m']:.2f} mm RMS)" if rep else ""))
    tracks = assign_tracks([[c.id for c in cols] for _, cols in loaded], links)
    doc = {"units": {"length": unit, "area": f"{unit}^2 (3D surface area of the facets)"},
           "change_method": args.change, "threshold": args.threshold, "match_tolerance": args.tol, "runs": [str(r) for r in runs],
           "pairs": pairs, "tracks": [{"run": str(r), "track_of_colony": {str(c): t for c, t in m.items()}}
                                      for r, m in zip(runs, tracks)]}
    (out / "changes.json").write_text(json.dumps(doc, indent=1))
    if reports:
        top = dict(reports[0]) if len(reports) == 1 else {}
        (out / "report.json").write_text(json.dumps({**top, "pairs": reports}, indent=1))
    print(f"-> {out / 'changes.json'}" + (", report.json" if reports else "") + ", overlay PNGs")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("compare", help="colony changes between surveys (runs of `reeflift run`)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN", help="output folders of `reeflift run`, oldest first")
    p.add_argument("--out", required=True)
    p.add_argument("--survey", action="append", default=None,
                   help="survey folder of each run, in order (default: the one the run recorded)")
    p.add_argument("--threshold", type=float, default=1.05,
                   help="with --change area: area ratio above which a colony grew (below 1/threshold: shrank); "
                        "TagLab's 1.05")
    p.add_argument("--change", choices=("surface", "area"), default="surface",
                   help="same/grow/shrink from the registered surfaces and labels (default) or from the "
                        "facet sets' area ratio against --threshold (docs/change.md)")
    p.add_argument("--no-rejoin", dest="rejoin", action="store_false",
                   help="keep colonies the links left born or dead as they are, even where the other survey "
                        "still holds their surface (docs/change.md, Rejoin)")
    p.add_argument("--tol", type=float, default=0.03,
                   help="distance (mesh units) within which two colonies' surfaces count as overlapping")
    p.add_argument("--registration", choices=("auto", "icp", "markers"), default="auto",
                   help="register each later survey onto the earlier by ICP on the meshes, or by the markers both "
                        "camera files carry (same labels, >= 3 triangulated in both); auto (default): markers "
                        "when shared, else ICP")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="with markers: refine their similarity by ICP on the meshes (default; --no-refine keeps "
                        "the markers' similarity as is)")
    p.set_defaults(func=cmd_compare)
