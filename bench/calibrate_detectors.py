"""Calibrate the thesis detector profiles (realistic errors) on the tuning survey and cache its test split.

usage: .venv/bin/python bench/calibrate_detectors.py [--survey var/small0] [--write-fixture] [--errors realistic]
Prints the per-class difficulties for core/synth/detections.py (`--errors independent`: for
bench/detector_errors.py) and the resulting AP_2D per class next to Table 3.3. The survey is `reeflift synth --preset small --seed 0` (the tuning seed; never a held-out one).
"""
from __future__ import annotations

import argparse
import gzip
import json
import sys
from dataclasses import replace
from pathlib import Path
from core.synth.detections import THESIS_AP2D, ap_table, calibrate, calibration_fixture, fixture_holder

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench.detector_errors import ERRORS, calibration_base  # noqa: E402 - needs ROOT on the path

FIXTURE = ROOT / "tests" / "data" / "detector_calibration_small0_test.json.gz"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--survey", default=str(ROOT / "var" / "small0"))
    ap.add_argument("--write-fixture", action="store_true")
    ap.add_argument("--errors", default="realistic", choices=ERRORS)
    ap.add_argument("--profiles", default=",".join(THESIS_AP2D))
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    fx = calibration_fixture(args.survey)
    if args.write_fixture:
        FIXTURE.parent.mkdir(parents=True, exist_ok=True)
        FIXTURE.write_bytes(gzip.compress(json.dumps(fx, sort_keys=True).encode(), mtime=0))
        print(f"wrote {FIXTURE} ({FIXTURE.stat().st_size} bytes, {len(fx['images'])} test images)")
    holder = fixture_holder(fx)
    base = calibration_base(args.errors)
    for name in args.profiles.split(","):
        target = THESIS_AP2D[name]
        d = calibrate(holder, target, base=base, rounds=args.rounds)
        tab = ap_table(holder, replace(base, difficulty=d), 0)
        print(name, d, flush=True)
        print("  AP_2D ", [round(tab["ap"][c], 2) for c in range(1, 8)], round(tab["map"], 2))
        print("  thesis", list(target), round(sum(target) / 7, 2), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
