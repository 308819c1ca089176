"""Change-detection benchmark: transition precision / recall and registration on evolved synthetic surveys.

    .venv/bin/python bench/change.py --preset small --seeds 0 1 2 [--years 1] [--root var/change] [--out OUT]
                                     [--param NAME=VALUE ...]

For each seed S: `reeflift synth --preset P --seed S --no-images` (the images play no part: the simulated
detectors read the instance maps), `reeflift synth evolve --years Y --seed S+1` (seed 0 -> evolve seed 1,
the pair docs/change.md reports), `reeflift synth detections` with each profile (seed S) on both surveys,
`reeflift run --method consensus --tau-merge 0.8` on both (`--param`: consensus parameters, e.g. the method
before a change; such runs are cached in their own folders), and `reeflift compare`. Surveys, detections and
runs are cached under --root (delete a folder to redo it); compare always reruns. Prints precision,
recall, registration error per type and a confusion of what went wrong (report.json's `confusion` and
`false_positives`), and writes the table to OUT/change_bench.json.

The change rules (core/change) were tuned on TUNING_SEEDS (0, 1, 2); figures on other seeds (3, 4) are held out.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ("oracle", "thesis-retinanet")
TUNING_SEEDS = (0, 1, 2)   # seeds the change rules were tuned on; 3 and 4 held out
TYPES = ("born", "dead", "fission", "fusion", "grow", "same", "shrink")


def _run(cmd: list[str]) -> str:
    r = subprocess.run([sys.executable, "-m", "reeflift", *cmd], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"reeflift {' '.join(cmd)} failed: {r.stderr.strip()[-600:]}")
    return r.stdout


def _cached(path: Path, cmd: list[str], log) -> None:
    if not path.exists():
        t = time.perf_counter()
        _run(cmd)
        log(f"  {' '.join(cmd[:2])} -> {path.name} ({time.perf_counter() - t:.0f} s)")


def param_tag(params: list[str]) -> str:
    """Folder-name suffix for consensus `--param NAME=VALUE`s ("" for none): runs with other parameters
    are cached apart."""
    return "".join(f"_{p.replace('=', '-')}" for p in params)


def prepare(root: Path, preset: str, seed: int, years: float, profiles, log, params: list[str] = ()) -> dict:
    """Survey pair and runs for one seed (cached); returns {profile: (run_a, run_b)} and the folders.
    params: consensus `NAME=VALUE`s passed to `reeflift run --param`."""
    a = root / f"{preset}_s{seed}"
    b = root / f"{preset}_s{seed}_e{seed + 1}_y{years:g}"
    _cached(a / "truth" / "synth.json", ["synth", "--preset", preset, "--seed", str(seed), "--no-images", "--quiet",
                                         "--out", str(a)], log)
    _cached(b / "truth" / "transitions.json", ["synth", "evolve", str(a), "--years", f"{years:g}", "--seed",
                                               str(seed + 1), "--out", str(b)], log)
    runs = {}
    for prof in profiles:
        pair = []
        for s in (a, b):
            dets = s / f"{prof}.json"
            _cached(dets, ["synth", "detections", str(s), "--profile", prof, "--seed", str(seed), "--out", str(dets)], log)
            run = root / f"run_{s.name}_{prof}{param_tag(params)}"
            _cached(run / "colonies.json", ["run", str(s), "--detections", str(dets), "--method", "consensus",
                                            "--tau-merge", "0.8", "--out", str(run),
                                            *[x for p in params for x in ("--param", p)]], log)
            pair.append(run)
        runs[prof] = tuple(pair)
    return {"a": a, "b": b, "runs": runs}


def _fmt_counts(d: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items(), key=lambda kv: -kv[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small", choices=("tiny", "small", "standard"))
    ap.add_argument("--seeds", type=int, nargs="+", default=list(TUNING_SEEDS))
    ap.add_argument("--years", type=float, default=1.0)
    ap.add_argument("--profiles", nargs="+", default=list(PROFILES))
    ap.add_argument("--root", default=str(ROOT / "var" / "change"), help="cache of surveys and runs")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out"))
    ap.add_argument("--param", action="append", default=[], help="consensus parameter NAME=VALUE (repeatable)")
    ap.add_argument("--compare-args", default="", help="extra `reeflift compare` arguments, e.g. '--change area'")
    args = ap.parse_args(argv)
    root, out = Path(args.root), Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        tag = "tuning seed" if seed in TUNING_SEEDS else "held out"
        print(f"{args.preset} seed {seed} ({tag}), evolved {args.years:g} yr with seed {seed + 1}", flush=True)
        prep = prepare(root, args.preset, seed, args.years, args.profiles, print, args.param)
        truth = json.loads((prep["b"] / "truth" / "transitions.json").read_text())["transitions"]
        counts = {}
        for t in truth:
            counts[t["type"]] = counts.get(t["type"], 0) + 1
        print(f"  truth: {_fmt_counts(counts)}")
        for prof, (ra, rb) in prep["runs"].items():
            cmp_dir = root / f"cmp_{prep['b'].name}_{prof}{param_tag(args.param)}"
            t0 = time.perf_counter()
            _run(["compare", str(ra), str(rb), "--out", str(cmp_dir), *args.compare_args.split()])
            secs = time.perf_counter() - t0
            rep = json.loads((cmp_dir / "report.json").read_text())
            reg = json.loads((cmp_dir / "changes.json").read_text())["pairs"][0]["registration"]
            row = {"preset": args.preset, "seed": seed, "evolve_seed": seed + 1, "years": args.years, "profile": prof,
                   "tuning": seed in TUNING_SEEDS, "precision": rep["transition_precision"],
                   "recall": rep["transition_recall"], "registration_error_rms_mm": 1000 * rep["registration_error_rms_m"],
                   "misregistration_before_rms_mm": 1000 * rep["misregistration_before_rms_m"],
                   "substrate_residual_rms_mm": 1000 * reg["residual_rms"], "per_type": rep["per_type"],
                   "confusion": rep["confusion"], "false_positives": rep["false_positives"], "compare_s": secs}
            rows.append(row)
            print(f"  {prof}: precision {row['precision']:.3f} recall {row['recall']:.3f}; registration error "
                  f"{row['registration_error_rms_mm']:.2f} mm RMS ({row['misregistration_before_rms_mm']:.0f} mm "
                  f"before), substrate residual {row['substrate_residual_rms_mm']:.2f} mm; compare {secs:.0f} s")
            for ty in TYPES:
                pt = rep["per_type"].get(ty)
                if not pt:
                    continue
                wrong = {k: v for k, v in rep["confusion"].get(ty, {}).items() if k != "ok"}
                fp = rep["false_positives"].get(ty, {})
                print(f"    {ty:8s} true {pt['n_true']:3d} pred {pt['n_pred']:3d} recovered {pt['recovered']:3d}"
                      + (f" | missed as: {_fmt_counts(wrong)}" if wrong else "")
                      + (f" | extra predicted {ty} on true: {_fmt_counts(fp)}" if fp else ""))
    (out / "change_bench.json").write_text(json.dumps(rows, indent=1))
    print("\n| seed | detections | precision | recall | registration error (mm RMS) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seed']}{' (tuning)' if r['tuning'] else ''} | {r['profile']} | {r['precision']:.3f} | "
              f"{r['recall']:.3f} | {r['registration_error_rms_mm']:.2f} |")
    print(f"-> {out / 'change_bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
