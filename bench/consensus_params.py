"""Consensus parameter variants on synthetic surveys: thesis-protocol mAP_3D, true-3D AP and colony counts.

usage: .venv/bin/python bench/consensus_params.py --survey DIR[,DIR...] --detections DIR[,DIR...] \
           [--variant NAME:key=value,key=value ...] [--unlabelled]
Each --detections folder holds oracle.json, thesis-retinanet.json and thesis-faster-rcnn.json for the
survey at the same position (bench/accuracy.py writes them into its --out folder). The variant "default"
(ConsensusParams()) always runs first. --unlabelled drops the mesh's facet labels.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PROFILES = ("oracle", "thesis-retinanet", "thesis-faster-rcnn")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--survey", required=True)
    ap.add_argument("--detections", required=True)
    ap.add_argument("--variant", action="append", default=[])
    ap.add_argument("--unlabelled", action="store_true")
    args = ap.parse_args(argv)
    from core.evaluation.evaluate import evaluate_survey
    from core.io.coco import read_coco_results
    from core.lifting.consensus import consensus_params_from_dict
    from core.mesh import Mesh
    from core.survey import load_survey

    variants = {"default": {}}
    for v in args.variant:
        name, _, kv = v.partition(":")
        variants[name] = dict(item.split("=", 1) for item in kv.split(",") if item)
    print("| survey | detections | variant | mAP_3D | AP3D@0.25 | AP3D@0.5 | n_pred / n_true |")
    print("|---|---|---|---|---|---|---|")
    for sdir, ddir in zip(args.survey.split(","), args.detections.split(",")):
        survey = load_survey(sdir)
        if args.unlabelled:
            m = survey.mesh
            survey.mesh = Mesh(m.vertices, m.faces, None, m.face_properties)
        for prof in PROFILES:
            dets = read_coco_results(Path(ddir) / f"{prof}.json", survey.annotations)
            for name, values in variants.items():
                params = consensus_params_from_dict(values, source=f"--variant {name}")
                with tempfile.TemporaryDirectory() as tmp:
                    r = evaluate_survey(survey, {prof: dets}, tmp, methods=("consensus",), taus=(0.6,), plots=False,
                                        reference=False, consensus_params=params)
                row = [x for x in r["rows"] if x["method"] == "consensus"][0]
                print(f"| {Path(sdir).name} | {prof} | {name} | {row['map_3d']:.2f} | {row['ap3d_iou25']:.2f} | "
                      f"{row['ap3d_iou50']:.2f} | {row['n_pred']} / {row['n_true']} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
