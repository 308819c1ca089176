"""Evaluation reports on synthetic surveys for the oracle and the simulated thesis detectors.

One survey (as before):
    .venv/bin/python bench/accuracy.py --survey DIR [--out OUT]
Held-out seeds (mean +- sd over surveys never used for tuning):
    .venv/bin/python bench/accuracy.py --preset standard --seeds 3 [--root var] [--out OUT]

Method parameters are frozen in code (core.lifting defaults); `--param NAME=VALUE` (repeatable) overrides a
consensus parameter, only to measure a before / after in one run (e.g. the defaults of an earlier version).
The tuning seeds are TUNING_SEEDS[preset] (consensus parameters were chosen on `standard` seed 0 and, from
issue 24 on, `small` seeds 0-2; the detector profiles calibrated on `small` seed 0): --seeds N uses the N
seeds after the preset's last tuning seed, and a tuning seed is refused. Surveys missing under --root are
generated with `reeflift synth`; detections are simulated as `reeflift synth detections` does (seed = the
survey's seed), with `--errors independent` from bench/detector_errors.py's profiles. A survey without a test
split is refused (reeflift evaluate's rule).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from core.evaluation.evaluate import evaluate_survey
from core.io.coco import read_coco_results, write_coco_results
from core.lifting.consensus_params import consensus_params_from_dict
from core.survey import load_survey
from core.synth.detections import simulate_detections

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench.detector_errors import ERRORS, profile  # noqa: E402 - needs ROOT on the path

PROFILES = ("oracle", "thesis-retinanet", "thesis-faster-rcnn")
TUNING_SEED = 0  # of `standard`
TUNING_SEEDS = {"standard": (0,), "small": (0, 1, 2), "tiny": (0,)}
# the figures the held-out table reports per row (percent, except counts)
KEYS = ("map_2d", "map_3d", "map_3d_occl", "ap3d_iou25", "ap3d_iou50", "count_error", "n_pred", "n_true",
        "outline_area_error", "perimeter_error", "perimeter_within_25")


def _run(cmd: list[str]) -> None:
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {r.stderr.strip()[-400:]}")


def detection_sets(survey, survey_dir: Path, out: Path, seed: int, errors: str, profiles=PROFILES) -> dict:
    sets = {}
    for prof in profiles:
        f = out / f"{prof}.json"
        if not f.exists():
            write_coco_results(f, simulate_detections(survey_dir, profile(prof, errors), seed))
        sets[prof] = read_coco_results(f, survey.annotations)
    return sets


def evaluate_one(survey_dir: Path, out: Path, seed: int, errors: str, taus, methods, plots: bool,
                 consensus_params=None, profiles=PROFILES) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    survey = load_survey(survey_dir)
    sets = detection_sets(survey, survey_dir, out, seed, errors, profiles)
    return evaluate_survey(survey, sets, out, methods=methods, taus=taus, plots=plots, progress=print,
                           consensus_params=consensus_params)


def _key(row: dict) -> tuple:
    return row["detections"], row["method"], row["tau_merge"]


def summarize(reports: dict[int, dict]) -> list[dict]:
    """Rows (detections, method, tau) with mean and sd over seeds of every KEYS figure."""
    by: dict[tuple, list[dict]] = {}
    for rep in reports.values():
        for r in rep["rows"]:
            by.setdefault(_key(r), []).append(r)
    out = []
    for k, rows in by.items():
        s = {"detections": k[0], "method": k[1], "tau_merge": k[2], "n_seeds": len(rows)}
        for key in KEYS:
            v = np.array([r[key] for r in rows if r.get(key) is not None], dtype=np.float64)
            s[key] = float(v.mean()) if len(v) else None
            s[f"{key}_sd"] = float(v.std(ddof=1)) if len(v) > 1 else (0.0 if len(v) else None)
        out.append(s)
    return out


def _pm(r: dict, key: str, nd: int = 1) -> str:
    if r.get(key) is None:
        return "-"
    return f"{r[key]:.{nd}f} +- {r[key + '_sd']:.{nd}f}"


def summary_markdown(summary: list[dict], seeds: list[int], preset: str, errors: str, params: dict | None = None) -> str:
    tuning = ", ".join(map(str, TUNING_SEEDS[preset]))
    over = f", consensus parameters {params}" if params else ""
    lines = [f"Held-out seeds {', '.join(map(str, seeds))} of `{preset}` (tuning seeds {tuning} not among them), "
             f"detector errors `{errors}`{over}; mean +- sd over seeds.", "",
             "| detections | method | tau | mAP_2D | mAP_3D | mAP_3D occl | AP3D@0.25 | AP3D@0.5 | count err % | n_pred / n_true "
             "| area err % (median) | perimeter err % (median) | perimeter within 25 % (% of pairs) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary:
        tau = "-" if r["tau_merge"] is None else r["tau_merge"]
        lines.append(f"| {r['detections']} | {r['method']} | {tau} | {_pm(r, 'map_2d')} | {_pm(r, 'map_3d')} | "
                     f"{_pm(r, 'map_3d_occl')} | {_pm(r, 'ap3d_iou25')} | {_pm(r, 'ap3d_iou50')} | {_pm(r, 'count_error')} | "
                     f"{r['n_pred']:.0f} / {r['n_true']:.0f} | {_pm(r, 'outline_area_error')} | {_pm(r, 'perimeter_error')} | "
                     f"{_pm(r, 'perimeter_within_25')} |")
    return "\n".join(lines) + "\n"


PER_SEED = (("ap3d_iou50", "AP3D@0.5"), ("ap3d_iou25", "AP3D@0.25"), ("map_3d", "mAP_3D"), ("count_error", "count err %"),
            ("outline_area_error", "area err %"), ("perimeter_within_25", "perimeter within 25 %"))


def per_seed_markdown(reports: dict[int, dict]) -> str:
    """One row per (detections, method, tau) and figure, one column per seed: how far one survey is from the mean."""
    seeds = sorted(reports)
    rows: dict[tuple, dict[int, dict]] = {}
    for s in seeds:
        for r in reports[s]["rows"]:
            rows.setdefault(_key(r), {})[s] = r
    lines = ["| detections | method | figure | " + " | ".join(f"seed {s}" for s in seeds) + " |",
             "|---|---|---|" + "---|" * len(seeds)]
    for (det, method, _), by_seed in rows.items():
        for key, name in PER_SEED:
            vals = [by_seed.get(s, {}).get(key) for s in seeds]
            if all(v is None for v in vals):
                continue
            lines.append(f"| {det} | {method} | {name} | " + " | ".join("-" if v is None else f"{v:.1f}" for v in vals) + " |")
    return "Per seed:\n\n" + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--survey", default=None, help="one survey folder (the single-survey report)")
    ap.add_argument("--preset", default="standard", choices=("tiny", "small", "standard"))
    ap.add_argument("--seeds", type=int, default=None, help="held-out seeds 1..N (never the tuning seed)")
    ap.add_argument("--seed-list", default=None, help="explicit held-out seeds, comma-separated")
    ap.add_argument("--root", default=str(ROOT / "var"), help="where surveys PRESET{seed} live or are generated")
    ap.add_argument("--out", default=None)
    ap.add_argument("--seed", type=int, default=0, help="detection seed of --survey")
    ap.add_argument("--errors", default="realistic", choices=ERRORS,
                    help="detector errors: core's realistic ones, or per-image ones only (bench/detector_errors.py)")
    ap.add_argument("--taus", default="0.4,0.6,0.8")
    ap.add_argument("--methods", default="base,refine1,refine2,consensus")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--reuse", action="store_true", help="use a seed's existing report.json (seeds run in parallel)")
    ap.add_argument("--param", action="append", default=[], help="override a consensus parameter NAME=VALUE")
    ap.add_argument("--profiles", default=",".join(PROFILES), help="detection profiles, comma-separated")
    args = ap.parse_args(argv)

    params = dict(p.split("=", 1) for p in args.param)
    cparams = consensus_params_from_dict(params, "--param") if params else None
    profiles = tuple(args.profiles.split(","))
    taus = tuple(float(t) for t in args.taus.split(","))
    methods = tuple(args.methods.split(","))
    if args.survey:
        survey_dir = Path(args.survey)
        out = Path(args.out or f"{survey_dir}-report")
        evaluate_one(survey_dir, out, args.seed, args.errors, taus, methods, not args.no_plots, cparams, profiles)
        print((out / "report.md").read_text())
        return 0
    first = max(TUNING_SEEDS[args.preset]) + 1
    seeds = [int(s) for s in args.seed_list.split(",")] if args.seed_list else \
        list(range(first, first + (args.seeds or 3)))
    tuned = sorted(set(seeds) & set(TUNING_SEEDS[args.preset]))
    if tuned:
        print(f"seeds {tuned} are tuning seeds of `{args.preset}`: held-out figures must not use them", file=sys.stderr)
        return 2
    root = Path(args.root)
    out = Path(args.out or root / f"heldout-{args.preset}")
    reports = {}
    for s in seeds:
        survey_dir = root / f"{args.preset}{s}"
        if not (survey_dir / "annotations.json").exists():
            _run([sys.executable, "-m", "reeflift", "synth", "--preset", args.preset, "--seed", str(s), "--out",
                  str(survey_dir), "--quiet"])
        done = out / f"seed{s}" / "report.json"
        if args.reuse and done.exists():
            reports[s] = json.loads(done.read_text())
            continue
        reports[s] = evaluate_one(survey_dir, out / f"seed{s}", s, args.errors, taus, methods, not args.no_plots,
                                  cparams, profiles)
    summary = summarize(reports)
    md = summary_markdown(summary, seeds, args.preset, args.errors, params) + "\n" + per_seed_markdown(reports)
    (out / "summary.json").write_text(json.dumps({"preset": args.preset, "seeds": seeds,
                                                  "tuning_seeds": list(TUNING_SEEDS[args.preset]),
                                                  "errors": args.errors, "consensus_params": params,
                                                  "rows": summary}, indent=1))
    (out / "summary.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
