"""Colony outlines and the evaluation's shared work, timed (docs/lifting.md, "Colony outlines").

    python bench/outline.py outlines SURVEY [--lifted]   # per-outline time: new rule vs the old shapely union
    python bench/outline.py evaluation SURVEY            # CPU time of the truth reference and one report row
    python bench/outline.py errors SURVEY [SURVEY ...]    # outline errors: true facet sets, oracle-box colonies

`outlines`: every true colony's facet set (truth/face_colony.npy), and with --lifted also the consensus
colonies lifted from oracle boxes, outlined by `core.lifting.outline.colony_outline` (the rule) and by
`facet_union` (the shapely union of the projected facets that colony_outline was before), measured in the
same run; prints ms per outline of each, the ratio, and the area / perimeter of the rule against the union.

`evaluation`: on the survey's test images, the consensus colonies of its oracle boxes (lift_scope test, as
a job), then CPU seconds of `truth_reference` (20 draws) and of `evaluate_colonies` (thesis protocol,
occlusion-aware, true 3D, outlines); writes their rows to --rows (JSON) so that two versions can be
compared for identical results.

`errors`: pooled over the surveys given, (1) the rule on every true colony's facets against the exact union
of those facets (what the rule itself changes: area, and perimeter where the union has slivers), and (2) the
report's outline errors (core.evaluation.outlines, the same code as report.json) of the consensus colonies
lifted from every image's oracle boxes, overall and per class.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.evaluation.outlines import PAIR_IOU, outline_pairs, survey_up  # noqa: E402
from core.evaluation.projection import face_render  # noqa: E402
from core.evaluation.protocol import evaluation_images  # noqa: E402
from core.evaluation.report import evaluate_colonies  # noqa: E402
from core.evaluation.truth3d import truth_reference  # noqa: E402
from core.lifting.outline import colony_outline, facet_union, ground_coordinates  # noqa: E402
from core.pipeline import run_pipeline  # noqa: E402
from core.survey import load_survey  # noqa: E402
from core.synth.detections import simulate_detections  # noqa: E402


def _oracle_consensus(survey, image_ids=None):
    dets = simulate_detections(survey, "oracle", seed=0)
    if image_ids is not None:
        dets = dets.for_images(image_ids)
    return dets, run_pipeline(survey, dets, "consensus", measure=False, scope_image_ids=image_ids)


def bench_outlines(survey, lifted: bool, repeat: int) -> None:
    up = survey_up(survey)
    fc = np.asarray(survey.truth.face_colony)
    sets = {"true": [np.flatnonzero(fc == rec["id"]) for rec in survey.truth.colonies]}
    if lifted:
        sets["lifted (oracle, consensus)"] = [c.face_ids for c in _oracle_consensus(survey)[1]
                                              if c.face_ids is not None and len(c.face_ids)]
    survey.mesh.triangles  # noqa: B018  (built once, outside the timings)
    for name, faces in sets.items():
        t_new = t_old = 0.0
        area, per = [], []
        for f in faces:
            for _ in range(repeat):
                t0 = time.perf_counter()
                new = colony_outline(survey.mesh, f, up, survey.metres_per_unit)
                t1 = time.perf_counter()
                old = facet_union(ground_coordinates(survey.mesh.triangles[f], up))
                t2 = time.perf_counter()
                t_new += t1 - t0
                t_old += t2 - t1
            if old.area > 0 and new.area > 0:
                area.append(new.area / old.area - 1)
                per.append(new.length / old.length - 1)
        n = len(faces) * repeat
        print(f"{name}: {len(faces)} colonies x {repeat}: rule {1e3 * t_new / n:.2f} ms/outline, "
              f"shapely union {1e3 * t_old / n:.2f} ms/outline ({t_old / max(t_new, 1e-12):.1f}x); "
              f"rule / union - 1: area median {100 * np.median(area):+.2f} %, "
              f"perimeter median {100 * np.median(per):+.1f} % (min {100 * np.min(per):+.1f}, "
              f"max {100 * np.max(per):+.1f})")


def bench_evaluation(survey, rows_path: Path | None) -> None:
    image_ids, _ = evaluation_images(survey)
    dets, cols = _oracle_consensus(survey, image_ids)
    for i in image_ids:  # the renders a job already made while lifting
        face_render(survey, i)
    t0 = time.process_time()
    ref = truth_reference(survey, image_ids)
    t1 = time.process_time()
    row = evaluate_colonies(survey, cols, "oracle", "consensus", None, detections=dets, image_ids=image_ids)
    t2 = time.process_time()
    print(f"{len(image_ids)} test images, {len(cols)} colonies: truth_reference {t1 - t0:.2f} CPU s, "
          f"evaluate_colonies {t2 - t1:.2f} CPU s")
    if rows_path is not None:
        rows_path.write_text(json.dumps({"reference": ref, "row": row}, indent=1, sort_keys=True))


def bench_errors(surveys: list) -> None:
    true_rows, pairs = [], []
    for survey in surveys:
        up = survey_up(survey)
        fc = np.asarray(survey.truth.face_colony)
        for rec in survey.truth.colonies:
            f = np.flatnonzero(fc == rec["id"])
            new = colony_outline(survey.mesh, f, up, survey.metres_per_unit)
            old = facet_union(ground_coordinates(survey.mesh.triangles[f], up))
            if old.area > 0:
                true_rows.append((int(rec["class_id"]), new.area / old.area - 1, new.length / old.length - 1))
        for c in _oracle_consensus(survey)[1]:
            got = outline_pairs(survey, [c], up=up)
            if got:  # the same pair measured by the old outline (the facets' union) on both sides
                tf = np.flatnonzero(fc == got[0]["true_id"])
                got[0]["union_perimeter"] = facet_union(ground_coordinates(survey.mesh.triangles[c.face_ids], up)).length
                got[0]["true_union_perimeter"] = facet_union(ground_coordinates(survey.mesh.triangles[tf], up)).length
            pairs += got
    names = surveys[0].vocabulary.name
    print("(1) true facet sets: the rule against the exact union of the facets (median of |rule / union - 1|)")
    for cid in sorted({r[0] for r in true_rows}):
        a = np.array([abs(r[1]) for r in true_rows if r[0] == cid])
        p = np.array([r[2] for r in true_rows if r[0] == cid])
        print(f"  {names(cid):24s} n={len(a):3d} area {100 * np.median(a):5.2f} % (max {100 * a.max():5.1f}), "
              f"perimeter change median {100 * np.median(p):+6.1f} %")
    print(f"(2) oracle-box consensus colonies paired with a true colony (facet IoU >= {PAIR_IOU}), both outlines "
          "by the rule: median |error| and share within 25 % perimeter error")
    groups = [("all", pairs)] + [(names(c), [p for p in pairs if p["class_id"] == c])
                                 for c in sorted({p["class_id"] for p in pairs})]
    for name, ps in groups:
        a = np.array([abs(p["area"] / p["true_area"] - 1) for p in ps])
        q = np.array([abs(p["perimeter"] / p["true_perimeter"] - 1) for p in ps])
        u = np.array([abs(p["union_perimeter"] / p["true_union_perimeter"] - 1) for p in ps])
        print(f"  {name:24s} n={len(ps):3d} area {100 * np.median(a):5.1f} %  perimeter {100 * np.median(q):5.1f} %  "
              f"within 25 % {100 * np.mean(q <= 0.25):5.1f} %  | facet union: perimeter {100 * np.median(u):5.1f} %, "
              f"within 25 % {100 * np.mean(u <= 0.25):5.1f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("outlines", "evaluation", "errors"))
    ap.add_argument("survey", nargs="+")
    ap.add_argument("--lifted", action="store_true", help="also the oracle-box consensus colonies")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--rows", type=Path, default=None, help="evaluation: write the rows here (JSON)")
    args = ap.parse_args()
    if args.what == "errors":
        bench_errors([load_survey(s) for s in args.survey])
        return
    survey = load_survey(args.survey[0])
    if args.what == "outlines":
        bench_outlines(survey, args.lifted, args.repeat)
    else:
        bench_evaluation(survey, args.rows)


if __name__ == "__main__":
    main()
