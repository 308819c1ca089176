"""`reeflift export`: colonies in formats other tools read.

    reeflift export taglab RUN [RUN ...] --out project.zip [--changes DIR/changes.json] [--date YYYY-MM-DD ...]
    reeflift export ply RUN [RUN ...] --out mesh.ply [--changes DIR/changes.json]
    reeflift export geotiff RUN --out DIR [--res-mm 5] [--metres-per-unit S] [--no-images]

RUN is an output folder of `reeflift run`; several runs (oldest first) need the changes.json that
`reeflift compare` wrote for them (registrations, transitions, track ids). `export ply` takes any of the
compared runs (one PLY of that survey with its track ids; several runs: OUT_0.ply, OUT_1.ply, ...).
"""
from __future__ import annotations
# Deferred imports: a command imports what it runs inside its function, so `reeflift --help` and every
# other command start without loading torch, Open3D and the services.

import argparse
import datetime
import json
import sys
from pathlib import Path


def _fail(msg: str) -> int:
    print(f"reeflift export: {msg}", file=sys.stderr)
    return 2


def _synthetic_date(root: Path) -> str | None:
    """Synthetic surveys: 2025-01-01 plus the years evolved since the first survey."""
    from core.synth.lineage import parent_folder

    years, here = 0.0, root
    for _ in range(100):
        meta = here / "truth" / "synth.json"
        if not meta.exists():
            return None
        m = json.loads(meta.read_text())
        if "evolved_from" not in m:
            return (datetime.date(2025, 1, 1) + datetime.timedelta(days=round(365.25 * years))).isoformat()
        years += float(m.get("years", 0.0))
        here = parent_folder(here)
    return None


def _load(args, subset: bool = False):
    """The runs, their (survey, colonies), the changes.json and, per run, its index among the changes' runs.

    `subset`: the runs may be any of the compared runs (a mesh PLY of one survey of a comparison); otherwise they
    must be exactly the compared runs, in order (a TagLab project of the whole comparison)."""
    from reeflift.commands.compare import _load_run

    runs = [Path(r) for r in args.runs]
    loaded = [_load_run(r, None) for r in runs]
    changes, index = None, list(range(len(runs)))
    if args.changes:
        changes = json.loads(Path(args.changes).read_text())
        compared = [Path(r).resolve() for r in changes["runs"]]
        given = [r.resolve() for r in runs]
        if subset and all(r in compared for r in given):
            index = [compared.index(r) for r in given]
        elif compared != given:
            which = "are not among" if subset else "are not"
            raise ValueError(f"{args.changes}: the runs given ({', '.join(args.runs)}) {which} the compared runs "
                             f"({', '.join(changes['runs'])})")
    return runs, loaded, changes, index


def cmd_taglab(args) -> int:
    import numpy as np

    from core.errors import InputError
    from core.exchange.export import taglab_export

    try:
        runs, loaded, changes, _ = _load(args)
    except (InputError, ValueError, KeyError) as exc:
        return _fail(str(exc))
    if len(runs) > 1 and changes is None:
        return _fail("several runs need --changes (the changes.json `reeflift compare` wrote for them)")
    if args.res <= 0 or args.metres_per_unit <= 0:
        return _fail("--res and --metres-per-unit must be positive")
    dates = list(args.date or [])
    if dates and len(dates) != len(runs):
        return _fail(f"--date given {len(dates)} times for {len(runs)} runs")
    if not dates:
        dates = [_synthetic_date(Path(s.root)) for s, _ in loaded]
        if None in dates:
            return _fail("give --date YYYY-MM-DD for each run (TagLab needs the acquisition dates)")
    for d in dates:
        try:
            datetime.date.fromisoformat(d)
        except ValueError:
            return _fail(f"--date {d!r} is not YYYY-MM-DD")
    pairs = changes["pairs"] if changes else []
    summary = taglab_export(args.out, [s for s, _ in loaded], [c for _, c in loaded], dates,
                            [Path(s.root).name for s, _ in loaded],
                            [np.array(p["registration"]["transform"]) for p in pairs],
                            [p["transitions"] for p in pairs], res=args.res, metres_per_unit=args.metres_per_unit,
                            images=not args.no_images)
    print(f"{args.out}: {summary['maps']} maps {summary['width']}x{summary['height']} px at "
          f"{summary['mm_per_px']:.3g} mm/px, {summary['regions']} regions, {summary['rows']} correspondences"
          + (f"; {len(summary['notes'])} notes in reeflift_export.json" if summary["notes"] else ""))
    return 0


def cmd_ply(args) -> int:
    from core.errors import InputError
    from core.exchange.export import write_mesh_ply

    try:
        runs, loaded, changes, index = _load(args, subset=True)
    except (InputError, ValueError, KeyError) as exc:
        return _fail(str(exc))
    if len(runs) != 1 and not args.changes:
        return _fail("give one run (or several with --changes: one PLY each, OUT used as a prefix)")
    for k, (survey, colonies) in enumerate(loaded):
        track = None
        if changes:
            track = {int(c): int(t) for c, t in changes["tracks"][index[k]]["track_of_colony"].items()}
        out = Path(args.out) if len(loaded) == 1 else Path(f"{Path(args.out).with_suffix('')}_{k}.ply")
        write_mesh_ply(out, survey.mesh, colonies, track)
        print(f"{out}: {survey.mesh.n_faces} faces with label, colony_id, track_id")
    return 0


def cmd_geotiff(args) -> int:
    from core.errors import InputError
    from core.exchange.geotiff import survey_maps, write_survey_geotiffs

    try:
        runs, loaded, _, _ = _load(args)
    except (InputError, ValueError, KeyError) as exc:
        return _fail(str(exc))
    if len(runs) != 1:
        return _fail("give one run: its survey's maps are written")
    if args.res_mm <= 0 or (args.metres_per_unit is not None and args.metres_per_unit <= 0):
        return _fail("--res-mm and --metres-per-unit must be positive")
    survey, colonies = loaded[0]
    mpu = args.metres_per_unit if args.metres_per_unit is not None else survey.metres_per_unit
    georeferenced = getattr(survey.cameras, "georeference", None) is not None
    if mpu is None and not georeferenced:
        return _fail("the survey's scale is unknown (metres_per_unit): give --metres-per-unit S, so that "
                     "--res-mm means millimetres")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    maps = survey_maps(survey, colonies, args.res_mm / 1000.0, mpu, images=not args.no_images)
    paths = write_survey_geotiffs(out, maps, extra_tags={"REEFLIFT_RUN": Path(args.runs[0]).resolve()})
    print(f"{out}: ortho.tif, dem.tif, colonies.tif, {maps.grid.width}x{maps.grid.height} px at {args.res_mm:g} mm; "
          f"{maps.frame.description}")
    return 0 if all(p.exists() for p in paths.values()) else 1


def register(subparsers) -> None:
    group = subparsers.add_parser("export", help="colonies as a TagLab project, a mesh PLY with per-face ids, GeoTIFFs",
                                  description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = group.add_subparsers(dest="export_command", metavar="FORMAT", required=True)
    t = sub.add_parser("taglab", help="TagLab project zip: orthographic PNG per survey, regions, correspondences")
    t.add_argument("runs", nargs="+", metavar="RUN")
    t.add_argument("--out", required=True, help="zip to write")
    t.add_argument("--changes", help="changes.json of `reeflift compare` over these runs")
    t.add_argument("--date", action="append", help="acquisition date YYYY-MM-DD of each run, in order")
    t.add_argument("--res", type=float, default=0.005, help="ortho pixel size in mesh units (default 0.005)")
    t.add_argument("--metres-per-unit", type=float, default=1.0,
                   help="metres per mesh unit, for map_px_to_mm_factor (default 1: a metric mesh)")
    t.add_argument("--no-images", action="store_true", help="label-coloured ortho instead of survey colours")
    t.set_defaults(func=cmd_taglab)
    p = sub.add_parser("ply", help="the survey mesh with per-face label, colony_id, track_id")
    p.add_argument("runs", nargs="+", metavar="RUN")
    p.add_argument("--out", required=True)
    p.add_argument("--changes", help="changes.json of `reeflift compare` (for track ids)")
    p.set_defaults(func=cmd_ply)
    g = sub.add_parser("geotiff", help="orthomosaic, DEM and colony-id GeoTIFFs (the survey's CRS, else a local frame)")
    g.add_argument("runs", nargs=1, metavar="RUN")
    g.add_argument("--out", required=True, help="folder to write ortho.tif, dem.tif, colonies.tif into")
    g.add_argument("--res-mm", type=float, default=5.0, help="ground size of a pixel, millimetres (default 5)")
    g.add_argument("--metres-per-unit", type=float, default=None,
                   help="metres per mesh unit (default: the survey's own scale)")
    g.add_argument("--no-images", action="store_true", help="label-coloured ortho instead of survey colours")
    g.set_defaults(func=cmd_geotiff, changes=None)
