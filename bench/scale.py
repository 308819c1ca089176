"""Time and peak memory of each stage against the survey's size, and the fitted growth exponent per stage.

usage: .venv/bin/python bench/scale.py --root DIR [--sizes tiny small standard large]
           [--survey NAME=PATH ...] [--seed 5] [--keep] [--pair A B] [--ref standard] [--json OUT]
           [--png docs/img/scale-large.png]

A size is a preset (`tiny`, `small`, `standard`, `large`) or `PRESET-xK`: K times the preset's plots side by side
(`reeflift synth --plots`). Missing surveys are generated under --root with `--no-images` (the lift needs
none when detections are simulated); --survey NAME=PATH reuses a folder instead. Detections: simulated
`thesis-retinanet` (core.synth.detections, seed 0), cached under --root.

Each size runs in a fresh subprocess, after one untimed pass over the first (smallest) size that imports
the lazily loaded modules, so ru_maxrss is that size's own high-water mark over the imports. Stages:
validate (the upload checks of services/store/validation.py on mesh, cameras, annotations, detections),
load (load_survey + the raycaster's BVH), lift (consensus's facet claims: the rays), associate (the rest of
consensus), measure (measurements, outlines, review confidence), store (the colonies' database rows,
services/store/colony_rows.py, without the database round trip) and evaluate (the whole-survey scoring
row of core/evaluation/report.py). Times: process CPU seconds (`time.process_time`, what the shared
machine's load changes least; Open3D's ray casts count every thread) and wall seconds, a table each; the
plot shows CPU seconds. Memory per stage: how far the process's peak RSS rose during it.
The exponent b of t = a * n^b is a least-squares line through (log n, log t) over the sizes. The
"per Mfacet vs REF" row: each stage's seconds per million facets on the largest size over the same on
--ref (the issue's goal on `large`: at most 1.2x `standard`'s). Memory: the peak RSS after validation (what
an upload's API process holds at most, the imports of the whole pipeline included) and over all stages (a
worker that runs the job).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from core.evaluation.report import evaluate_colonies
from core.io.coco import read_coco, read_coco_results, write_coco_results
from core.pipeline import run_pipeline
from core.survey import load_survey
from core.synth.detections import simulate_detections
from services.store.colony_rows import colony_row

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STAGES = ("validate", "load", "lift", "associate", "measure", "store", "evaluate")
# consensus's progress stage names -> this benchmark's stage (the interval a name opens is charged to it)
_PIPELINE_STAGE = {"lift": "lift", "claims": "lift", "associate": "associate", "facets": "associate",
                   "view consensus": "associate", "consensus done": "associate", "measure": "measure"}
PRESET_PLOTS = {"tiny": 1, "small": 1, "standard": 3, "large": 6}


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _survey_dir(root: Path, name: str, given: dict[str, Path], seed: int) -> Path:
    if name in given:
        return given[name]
    d = root / name
    if (d / "mesh.ply").exists():
        return d
    preset, _, k = name.partition("-x")
    if preset not in PRESET_PLOTS:
        raise SystemExit(f"size {name!r}: expected PRESET or PRESET-xK with PRESET one of {', '.join(PRESET_PLOTS)}")
    cmd = [sys.executable, "-m", "reeflift", "synth", "--preset", preset, "--seed", str(seed), "--no-images",
           "--quiet", "--out", str(d)]
    if k:
        cmd += ["--plots", str(PRESET_PLOTS[preset] * int(k))]
    print("generating:", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True)
    return d


def measure_one(survey_dir: Path, dets_path: Path) -> dict:
    """Stage timings (s) and peak-RSS rises (MiB) of one survey, in this process."""
    from services.store.validation import (validate_annotations, validate_cameras, validate_detections,
                                           validate_mesh)

    if not dets_path.exists():
        write_coco_results(dets_path, simulate_detections(survey_dir, "thesis-retinanet", 0))
    sec: dict[str, float] = {s: 0.0 for s in STAGES}
    cpu: dict[str, float] = {s: 0.0 for s in STAGES}
    mib: dict[str, float] = {s: 0.0 for s in STAGES}
    start_rss = _rss_mib()
    mark = [time.perf_counter(), _rss_mib(), time.process_time()]

    def close(stage: str) -> None:
        now, rss, c = time.perf_counter(), _rss_mib(), time.process_time()
        sec[stage] += now - mark[0]
        mib[stage] += rss - mark[1]
        cpu[stage] += c - mark[2]
        mark[0], mark[1], mark[2] = now, rss, c

    ann = survey_dir / "annotations.json"
    names = [im["file_name"] for im in read_coco(ann).images]  # the images an upload would carry
    mark[0], mark[1], mark[2] = time.perf_counter(), _rss_mib(), time.process_time()
    mesh_meta, _ = validate_mesh(survey_dir / "mesh.ply", "mesh.ply")
    validate_cameras(survey_dir / "cameras.xml", "cameras.xml", names)
    validate_annotations(ann, "annotations.json", names)
    det_meta, _, _ = validate_detections(dets_path, dets_path.name, ann, names)
    close("validate")
    rss_validate = _rss_mib()
    s = load_survey(survey_dir)
    s.caster.cast([[0, 0, 0]], [[0, 0, 1]])  # the BVH is built lazily: charge it to loading
    dets = read_coco_results(dets_path, s.annotations)
    close("load")
    current = ["lift"]

    def prog(f: float, stage: str) -> None:
        close(current[0])
        current[0] = _PIPELINE_STAGE.get(stage, current[0])

    cols = run_pipeline(s, dets, "consensus", measure=True, progress=prog)
    close(current[0])
    rows = [colony_row(c, survey_id=1, site_id=1, job_id=1, method="consensus") for c in cols]
    close("store")
    evaluate_colonies(s, cols, "thesis-retinanet", "consensus", None, detections=dets)
    close("evaluate")
    return {"survey": str(survey_dir), "n_faces": int(mesh_meta["n_faces"]),
            "n_detections": int(det_meta["n_detections"]), "n_images": len(s.images), "n_colonies": len(cols),
            "n_rows": len(rows), "seconds": {k: round(v, 3) for k, v in sec.items()},
            "cpu_seconds": {k: round(v, 3) for k, v in cpu.items()},
            "peak_rise_mib": {k: round(v, 1) for k, v in mib.items()},
            "peak_rss_mib": round(_rss_mib(), 1), "rss_before_mib": round(start_rss, 1),
            "peak_rss_validate_mib": round(rss_validate, 1)}


def fit_exponent(n, t) -> float | None:
    """b of t = a * n^b (least squares in log-log); None with fewer than two sizes or a zero time."""
    n, t = np.asarray(n, float), np.asarray(t, float)
    if len(n) < 2 or (t <= 0).any():
        return None
    return float(np.polyfit(np.log(n), np.log(t), 1)[0])


def table(results: list[dict], pair: tuple[str, str] | None = None, ref: str | None = "standard",
          clock: str = "cpu") -> str:
    """Markdown table of `clock` "cpu" (process CPU seconds) or "wall" seconds; `pair`: two size names whose
    own exponent gets a row (default: the last two); `ref`: the size the largest's time per million facets
    is compared with (a row when both ran)."""
    key = "cpu_seconds" if clock == "cpu" else "seconds"
    results = [dict(r, seconds=r[key]) for r in results]
    unit = "CPU s" if clock == "cpu" else "s"
    head = "| size | facets | detections | colonies | " + " | ".join(f"{s} ({unit})" for s in STAGES) + \
           f" | total ({unit}) | peak RSS (MiB) | load avg (1 min) |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        tot = sum(r["seconds"].values())
        lines.append(f"| {r['name']} | {r['n_faces']:,} | {r['n_detections']:,} | {r['n_colonies']} | "
                     + " | ".join(f"{r['seconds'][s]:.2f}" for s in STAGES)
                     + f" | {tot:.2f} | {r['peak_rss_mib']:.0f} | {r['load'][0]:.1f}-{r['load'][1]:.1f} |")
    for key, label in (("n_faces", "facets"), ("n_detections", "detections")):
        n = [r[key] for r in results]
        exps = [fit_exponent(n, [r["seconds"][s] for r in results]) for s in STAGES]
        exps.append(fit_exponent(n, [sum(r["seconds"].values()) for r in results]))
        lines.append(f"| exponent vs {label} | | | | " + " | ".join("-" if e is None else f"{e:.2f}" for e in exps)
                     + " | | |")
    by_name = {r["name"]: r for r in results}
    two = [by_name[p] for p in pair if p in by_name] if pair else results[-2:]
    if len(results) > 2 and len(two) == 2:  # e.g. one preset at 1x and 3x its plots: the same density
        n = [r["n_faces"] for r in two]
        exps = [fit_exponent(n, [r["seconds"][s] for r in two]) for s in STAGES]
        exps.append(fit_exponent(n, [sum(r["seconds"].values()) for r in two]))
        lines.append(f"| exponent vs facets, {two[0]['name']} to {two[1]['name']} | | | | "
                     + " | ".join("-" if e is None else f"{e:.2f}" for e in exps) + " | | |")
    last = results[-1]
    if ref in by_name and by_name[ref] is not last:
        base = by_name[ref]
        per = [(last["seconds"][st] / last["n_faces"]) / (base["seconds"][st] / base["n_faces"])
               if base["seconds"][st] > 0 else None for st in STAGES]
        per.append((sum(last["seconds"].values()) / last["n_faces"]) / (sum(base["seconds"].values()) / base["n_faces"]))
        lines.append(f"| per Mfacet, {last['name']} / {ref} (goal <= 1.2) | | | | "
                     + " | ".join("-" if e is None else f"{e:.2f}" for e in per) + " | | |")
    rise = "| peak rise (MiB), largest | | | | " + " | ".join(f"{results[-1]['peak_rise_mib'][s]:.0f}" for s in STAGES)
    return "\n".join(lines + [rise + " | | | |"])


def plot(results: list[dict], path: Path, key: str = "cpu_seconds") -> None:
    import matplotlib
    import matplotlib.ticker
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.array([r["n_faces"] for r in results], float)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for s in STAGES:
        t = np.array([r[key][s] for r in results])
        e = fit_exponent(n, t)
        ax.loglog(n, np.maximum(t, 1e-3), "o-", label=f"{s} (n^{e:.2f})" if e is not None else s)
    ref = n / n[0] * max(sum(results[0][key].values()), 1e-3)
    ax.loglog(n, ref, "k:", label="linear (from the first size's total)")
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # minor labels overlap on a log axis
    ax.set_xlabel("mesh facets")
    ax.set_ylabel("stage time (CPU s)" if key == "cpu_seconds" else "stage time (s)")
    ax.set_title("reeflift stage time against survey size (consensus, simulated thesis-retinanet)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True, help="folder for generated surveys and detections")
    ap.add_argument("--sizes", nargs="+", default=["tiny", "small", "standard", "large"])
    ap.add_argument("--survey", action="append", default=[], help="NAME=PATH: use this survey folder for a size")
    ap.add_argument("--seed", type=int, default=5, help="generator seed of surveys made here")
    ap.add_argument("--keep", action="store_true",
                    help="reuse a size's measurement from an earlier run (ROOT/NAME-scale.json; the table keeps "
                         "that run's load average)")
    ap.add_argument("--pair", nargs=2, metavar=("A", "B"), help="two sizes whose own exponent gets a row "
                    "(default: the last two)")
    ap.add_argument("--ref", default="standard", help="size the largest's time per million facets is compared with")
    ap.add_argument("--json")
    ap.add_argument("--png")
    ap.add_argument("--one", nargs=2, metavar=("SURVEY", "DETECTIONS"), help=argparse.SUPPRESS)
    ap.add_argument("--warmup", nargs=2, metavar=("SURVEY", "DETECTIONS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        if args.warmup:  # load the lazily imported modules (Open3D, shapely, the evaluation) outside the timings
            measure_one(Path(args.warmup[0]), Path(args.warmup[1]))
        print(json.dumps(measure_one(Path(args.one[0]), Path(args.one[1]))))
        return 0
    root = Path(args.root)
    root.mkdir(parents=True, exist_ok=True)
    given = {}
    for item in args.survey:
        name, sep, path = item.partition("=")
        if not sep:
            raise SystemExit(f"--survey {item!r}: expected NAME=PATH")
        given[name] = Path(path)
    results = []
    first = args.sizes[0]  # the warm-up pass is always over the smallest size, also when it was --keep'd
    warm = ["--warmup", str(_survey_dir(root, first, given, args.seed)), str(root / f"{first}-dets-thesis-retinanet.json")]
    for name in args.sizes:
        cached = root / f"{name}-scale.json"
        if args.keep and cached.exists():
            results.append(json.loads(cached.read_text()))
            continue
        d = _survey_dir(root, name, given, args.seed)
        dets = root / f"{name}-dets-thesis-retinanet.json"
        load0 = os.getloadavg()[0]
        out = subprocess.run([sys.executable, __file__, "--root", str(root), "--one", str(d), str(dets)] + warm,
                             cwd=ROOT, capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"{name}: {out.stderr.strip()[-800:]}")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        r["name"], r["load"] = name, (load0, os.getloadavg()[0])
        cached.write_text(json.dumps(r))
        results.append(r)
        print(f"{name}: {r['n_faces']:,} facets, {r['n_detections']:,} detections, "
              f"{sum(r['seconds'].values()):.1f} s, peak RSS {r['peak_rss_mib']:.0f} MiB", flush=True)
    print(f"\n{os.cpu_count()} cores; load average (1 min) before-after each size in the last column\n")
    print(table(results, args.pair, args.ref, "cpu"))
    print("\nwall clock:\n")
    print(table(results, args.pair, args.ref, "wall"))
    last = results[-1]
    print(f"\n{last['name']}: peak RSS {last.get('peak_rss_validate_mib', float('nan')):.0f} MiB after validation (API), "
          f"{last['peak_rss_mib']:.0f} MiB over the job (worker); goal 6144 MiB each")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.png:
        plot(results, Path(args.png))
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
