"""Rows, tables and files of `reeflift evaluate` (report.json, report.md, PNGs).

`evaluate_colonies(survey, colonies, detections_name, method_name, tau, ...)` is the hook every method
producing colonies calls (Frustum PointNet rows included): it returns one row dict of report.json.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from core.boxes import Detections2D
from core.evaluation.ap import evaluate_2d
from core.evaluation.outlines import outline_errors
from core.evaluation.protocol import evaluate_protocol, project_colony_modes
from core.evaluation.thesis import THESIS_MODEL, thesis_tables
from core.evaluation.truth3d import evaluate_truth3d

THESIS_TABLES = Path(__file__).resolve().with_name("thesis_tables.json")  # read through core.evaluation.thesis
THESIS_METHOD = {"base": "3D0", "refine1": "3D1", "refine2": "3D2"}


def eval_image_ids(survey) -> list[int]:
    """Test images when the survey has a test split, else all images."""
    if survey.split.get("test"):
        return survey.image_ids("test")
    return survey.image_ids()


def _num(v):
    if v is None:
        return None
    v = float(v)
    return None if math.isnan(v) else round(v, 3)


def _by_name(survey, per: dict) -> dict:
    return {survey.vocabulary.name(int(c)): _num(v) for c, v in per.items()}


def evaluate_colonies(survey, colonies, detections_name: str, method_name: str, tau, detections: Detections2D | None = None,
                      image_ids=None, extra: dict | None = None, keep_curves: bool = False) -> dict:
    """One report row: thesis protocol (map_3d/ap_3d, 11-point, tau_IoU 0.25; also all-point and
    occlusion-aware), 2D mAP of `detections` on the same images (tau_IoU 0.5), and true 3D scores when
    survey.truth exists, with outline area / perimeter errors against the true outlines
    (core.evaluation.outlines: outline_area_error, perimeter_error, perimeter_within_25, per class). `tau` may be None for methods without merging."""
    image_ids = eval_image_ids(survey) if image_ids is None else list(image_ids)
    class_ids = list(survey.vocabulary.ids)
    row: dict = {"detections": detections_name, "method": method_name, "tau_merge": tau,
                 "n_eval_images": len(image_ids)}
    if detections is not None and survey.annotations is not None:
        gt = survey.annotations.boxes_for(image_ids)
        r2 = evaluate_2d(detections.for_images(image_ids), gt, class_ids, 0.5, "11point")
        row["map_2d"] = _num(r2["map"])
        row["ap_2d"] = _by_name(survey, r2["ap"])
    else:
        row["map_2d"] = None
    if survey.annotations is not None:
        projected = project_colony_modes(survey, colonies, image_ids, (False, True))  # boxes projected once
        p = evaluate_protocol(survey, colonies, image_ids, class_ids, 0.25, projected=projected[False][0])
        row["map_3d"], row["ap_3d"] = _num(p.map), _by_name(survey, p.ap)
        row["map_3d_allpoint"], row["ap_3d_allpoint"] = _num(p.map_all), _by_name(survey, p.ap_all)
        o = evaluate_protocol(survey, colonies, image_ids, class_ids, 0.25, occlusion_aware=True,
                              projected=projected[True][0])
        row["map_3d_occl"], row["ap_3d_occl"] = _num(o.map), _by_name(survey, o.ap)
        if keep_curves:
            row["_curves"] = p.curves
    if survey.truth is not None:
        true_ids = None
        if survey.annotations is not None:
            ids = survey.annotations.colony_ids(image_ids)
            true_ids = np.unique(ids[ids >= 0]) if (ids >= 0).any() else None
        t = evaluate_truth3d(colonies, survey.truth, class_ids, (0.25, 0.5), true_ids=true_ids)
        row["ap3d_iou25"] = _num(t["ap3d"][0.25]["map"])
        row["ap3d_iou50"] = _num(t["ap3d"][0.5]["map"])
        row["ap3d_iou25_per_class"] = _by_name(survey, t["ap3d"][0.25]["ap"])
        row["n_pred"], row["n_true"] = t["n_pred"], t["n_true"]
        row["count_error"] = _num(100 * t["count_error"])
        o = outline_errors(survey, colonies, class_ids, true_ids=true_ids)
        for k, v in o.items():
            row[k] = _by_name(survey, v) if k.endswith("_per_class") else (v if k == "n_outline_pairs" else _num(v))
    else:
        row["n_pred"] = len(colonies)
    if extra:
        row.update(extra)
    return row


def load_thesis_tables(path: Path | None = None) -> dict | None:
    """The project's copy of the thesis tables (core.evaluation.thesis), or the file at `path`."""
    if path is None:
        return thesis_tables()
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _f(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def markdown_report(rows: list[dict], thesis: dict | None, class_names: list[str], timings: dict | None = None,
                    scope: dict | None = None) -> str:
    """Tables laid out like the thesis's Tables 3.2 and 3.3, with the consensus rows and thesis numbers.
    scope: what was lifted and scored (core.evaluation.evaluate.scope_of), shown first."""
    out = ["# reeflift evaluation", ""]
    if scope is not None:
        out += [scope.get("line") or f"Scope: lift_scope {scope.get('lift_scope')}", ""]
    out += [
           "Thesis protocol: projected 3D boxes vs annotated 2D boxes on the test images, 11-point AP, "
           "tau_IoU 0.5 (2D) / 0.25 (3D). `occl`: occlusion-aware projection. True 3D: AP at 3D IoU 0.25/0.5 "
           "against the true colonies' aabbs.", ""]
    dets = list(dict.fromkeys(r["detections"] for r in rows))
    out += ["## Table 3.2 layout: mAP per tau_merge", ""]
    out.append("| detections | tau_merge | mAP_2D | mAP_3D0 | mAP_3D1 | mAP_3D2 | mAP_consensus | thesis 3D0 / 3D1 / 3D2 |")
    out.append("|---|---|---|---|---|---|---|---|")
    for d in dets:
        rs = [r for r in rows if r["detections"] == d]
        taus = sorted({r["tau_merge"] for r in rs if r["tau_merge"] is not None})
        cons = next((r for r in rs if r["method"] == "consensus"), None)
        tkey = THESIS_MODEL.get(d)
        for t in taus:
            get = lambda m: next((r for r in rs if r["method"] == m and r["tau_merge"] == t), None)
            m2 = next((r["map_2d"] for r in rs if r.get("map_2d") is not None), None)
            th = "-"
            if thesis and tkey and str(t) in thesis["table_3_2_map3d"].get(tkey, {}):
                tt = thesis["table_3_2_map3d"][tkey][str(t)]
                th = f"{tt['3D0']:.2f} / {tt['3D1']:.2f} / {tt['3D2']:.2f} (2D {thesis['table_3_2_map3d'][tkey]['map_2d']:.2f})"
            out.append(f"| {d} | {t} | {_f(m2)} | " + " | ".join(_f((get(m) or {}).get("map_3d")) for m in ("base", "refine1", "refine2"))
                       + f" | {_f(cons.get('map_3d')) if cons else '-'} | {th} |")
    out += ["", "## All rows (thesis protocol, occlusion-aware, true 3D)", ""]
    out.append("| detections | method | tau_merge | lift_scope | images lifted / scored | split | mAP_2D | mAP_3D (11pt) | mAP_3D all-pt | mAP_3D occl | AP3D@0.25 | AP3D@0.5 | n_pred | n_true | count err % |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        out.append(f"| {r['detections']} | {r['method']} | {r['tau_merge'] if r['tau_merge'] is not None else '-'} | "
                   f"{r.get('lift_scope', '-')} | {r.get('n_lifted_images', '-')} / {r.get('n_eval_images', '-')} | "
                   f"{r.get('split', '-')} | {_f(r.get('map_2d'))} | "
                   f"{_f(r.get('map_3d'))} | {_f(r.get('map_3d_allpoint'))} | {_f(r.get('map_3d_occl'))} | {_f(r.get('ap3d_iou25'))} | "
                   f"{_f(r.get('ap3d_iou50'))} | {r.get('n_pred', '-')} | {r.get('n_true', '-')} | {_f(r.get('count_error'))} |")
    out += ["", "## Table 3.3 layout: AP per class (thesis protocol)", ""]
    out.append("| detections | tau_merge | metric | " + " | ".join(class_names) + " |")
    out.append("|---|---|---|" + "---|" * len(class_names))
    for d in dets:
        rs = [r for r in rows if r["detections"] == d]
        first = next((r for r in rs if r.get("ap_2d")), None)
        if first:
            out.append(f"| {d} | N/A | AP_2D | " + " | ".join(_f(first["ap_2d"].get(n)) for n in class_names) + " |")
        tkey = THESIS_MODEL.get(d)
        if thesis and tkey:
            out.append(f"| thesis {tkey} | N/A | AP_2D | " + " | ".join(_f(v) for v in thesis["table_3_3_ap_per_class"][tkey]["AP_2D"]) + " |")
        for r in rs:
            metric = {"base": "AP_3D0", "refine1": "AP_3D1", "refine2": "AP_3D2"}.get(r["method"], f"AP_{r['method']}")
            out.append(f"| {d} | {r['tau_merge'] if r['tau_merge'] is not None else '-'} | {metric} | "
                       + " | ".join(_f(r.get("ap_3d", {}).get(n)) for n in class_names) + " |")
            if thesis and r["method"] == "fpointnet" and "table_4_2_frustum_pointnet_ap" in thesis:
                t42 = thesis["table_4_2_frustum_pointnet_ap"]
                out.append("| thesis Table 4.2 (RetinaNet proposals) | 0.5 | AP_fpointnet | "
                           + " | ".join(_f(t42.get(n)) for n in class_names) + " |")
            if thesis and tkey and r["method"] in THESIS_METHOD and str(r["tau_merge"]) in thesis["table_3_3_ap_per_class"][tkey]:
                vals = thesis["table_3_3_ap_per_class"][tkey][str(r["tau_merge"])][THESIS_METHOD[r["method"]]]
                out.append(f"| thesis {tkey} | {r['tau_merge']} | {metric} | " + " | ".join(_f(v) for v in vals) + " |")
    ref = next((r for r in rows if r["detections"] == "truth"), None)
    cons_rows = [r for r in rows if r["method"] == "consensus"]
    if cons_rows:
        out += ["", "## Consensus against its goals", "",
                "Goals (held-out seeds): with thesis-retinanet boxes mAP_3D >= 0.9 x mAP_2D, count within 10 %, "
                "AP3D@0.5 >= 55; with oracle boxes AP3D@0.5 >= 70 and occlusion-aware mAP_3D >= 0.9 x the truth "
                "reference."
                + (f" Truth reference (the true colonies with random distinct scores; not a ceiling): occl "
                   f"{_f(ref.get('map_3d_occl'))}, AP3D@0.5 {_f(ref.get('ap3d_iou50'))}." if ref else ""), "",
                "| detections | mAP_2D | mAP_3D | mAP_3D / mAP_2D | mAP_3D occl | occl / reference | AP3D@0.25 | "
                "AP3D@0.5 | count err % |",
                "|---|---|---|---|---|---|---|---|---|"]
        for r in cons_rows:
            m2, m3, occl = r.get("map_2d"), r.get("map_3d"), r.get("map_3d_occl")
            rat = f"{m3 / m2:.2f}" if m2 and m3 is not None else "-"
            rr = f"{occl / ref['map_3d_occl']:.2f}" if ref and ref.get("map_3d_occl") and occl is not None else "-"
            out.append(f"| {r['detections']} | {_f(m2)} | {_f(m3)} | {rat} | {_f(occl)} | {rr} | "
                       f"{_f(r.get('ap3d_iou25'))} | {_f(r.get('ap3d_iou50'))} | {_f(r.get('count_error'))} |")
    orows = [r for r in rows if r.get("n_outline_pairs")]
    if orows:
        out += ["", "## Outlines against the true outlines", "",
                "Colonies paired with a true colony at facet IoU >= 0.5, both outlines by the same rule "
                "(docs/lifting.md). Median relative errors (%) and the share of pairs within 25 % perimeter "
                "error; goals: perimeter <= 10, area <= 5, within 25 % >= 90.", "",
                "| detections | method | tau_merge | pairs | area err % | perimeter err % | within 25 % |",
                "|---|---|---|---|---|---|---|"]
        for r in orows:
            out.append(f"| {r['detections']} | {r['method']} | {r['tau_merge'] if r['tau_merge'] is not None else '-'} | "
                       f"{r['n_outline_pairs']} | {_f(r.get('outline_area_error'))} | {_f(r.get('perimeter_error'))} | "
                       f"{_f(r.get('perimeter_within_25'))} |")
    if timings:
        out += ["", "## Timings (s)", ""] + [f"- {k}: {v:.2f}" for k, v in timings.items()]
    if thesis is None:
        out += ["", "(no thesis tables given)"]
    return "\n".join(out) + "\n"
