"""cProfile of one pipeline stage on a survey (the figures the issue notes quote as "the profile that shows it").

    .venv/bin/python bench/profile_stages.py consensus SURVEY --detections DETS [--top 30]
    .venv/bin/python bench/profile_stages.py whole-without-truth SURVEY [--top 30]

consensus: `run_pipeline(..., "consensus", measure=True)` after a warm-up run, cumulative and own time. whole-without-truth: the
whole-survey scoring row of a survey whose truth and split are withheld (as a lab's annotated survey is scored:
the thesis protocol over every annotated image), on the consensus colonies of its annotations as oracle boxes, its first call (as in a job: the image renders are
made there).
"""
from __future__ import annotations

import argparse
import cProfile
import dataclasses
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.evaluation.evaluate import scope_of  # noqa: E402
from core.evaluation.report import evaluate_colonies  # noqa: E402
from core.io.coco import read_coco_results  # noqa: E402
from core.pipeline import run_pipeline  # noqa: E402
from core.survey import load_survey  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stage", choices=("consensus", "whole-without-truth"))
    ap.add_argument("survey")
    ap.add_argument("--detections", help="COCO results (consensus); default the annotations as oracle boxes")
    ap.add_argument("--top", type=int, default=30)
    args = ap.parse_args()
    s = load_survey(args.survey)
    if args.stage == "whole-without-truth":
        s = dataclasses.replace(s, truth=None, split={"train": [], "test": []})
    dets = read_coco_results(args.detections, s.annotations) if args.detections else s.annotations.boxes_for()
    if args.stage == "consensus":
        def stage():
            return run_pipeline(s, dets, "consensus", measure=True)
    else:
        cols = run_pipeline(s, dets, "consensus", measure=True)

        def stage():
            return evaluate_colonies(s, cols, "oracle", "consensus", None, detections=dets,
                                     extra=dict(scope_of(s, dets, "all")))
    if args.stage == "consensus":
        stage()  # warm-up: the BVH, per-mesh caches, first imports
    # (the whole-survey row is profiled on its first call, as a job makes it: its image renders are made there)
    pr = cProfile.Profile()
    t = time.perf_counter()
    pr.enable()
    stage()
    pr.disable()
    print(f"{args.stage} on {args.survey}: {time.perf_counter() - t:.2f} s under the profiler, "
          f"{len(dets):,} detections")
    st = pstats.Stats(pr)
    st.sort_stats("cumulative").print_stats(args.top)
    st.sort_stats("tottime").print_stats(args.top)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
