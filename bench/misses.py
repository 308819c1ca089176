"""Why consensus misses at 3D IoU 0.5: every unmatched true colony and every false positive, classified from
the synthetic truth (true facets per colony), counted per cause and per detection profile.

    .venv/bin/python bench/misses.py [--root var] [--seeds 0,1,2] [--preset small] [--param NAME=VALUE ...]
                                     [--overlays docs/img] [--out OUT.json]

Tuning seeds only (`small` 0, 1, 2 and `standard` 0; held-out figures come from bench/accuracy.py): a
held-out seed is refused. Surveys missing under --root are generated (`reeflift synth`), detections with
`reeflift synth detections` (seed = the survey's seed, realistic errors) into ROOT/misses-PRESET/seedS/.
Scope as `reeflift evaluate`: the test images' detections are lifted, the true colonies annotated in them
are scored, a prediction matching an out-of-scope colony is don't-care (KITTI's rule).

Causes (a true colony T without a match; P the prediction holding most of T's facets):
- missed: no prediction holds any of T's facets;
- class error: a prediction of another class has IoU >= 0.5 with T, or P has another class;
- fused neighbours: P holds >= 30 % of another true colony too;
- fragments: >= 2 predictions of T's class each hold >= 15 % of T and P holds < 80 % of it;
- leak onto substrate / leak onto a neighbour: P's box cut to its facets on T would match (IoU >= 0.5);
  substrate or neighbour by which foreign area is larger;
- cut short: P's box grown by T's facets it lacks would match; `cut short (label)` when most of the
  lacking facets carry another label on the mesh (a segmenter's confusion patch), `cut short (out of
  view)` when most of them lie outside every lifted image's frame (the scored images see the colony's
  edge only: boxes cut by the image border), `cut short (unclaimed)` otherwise (in view, right label,
  no detection claimed them);
- leak + cut: neither alone would match.
A false positive (no match, not don't-care) takes: look-alike (< 30 % of its area on true colonies:
a substrate patch labelled as coral), class error (its main true colony has another class), duplicate /
fragment (its main true colony is matched by another prediction), or the cause of its main true colony's
miss (the same localisation error seen from the prediction's side).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from core.boxes import iou_3d
from core.evaluation.protocol import evaluation_images
from core.evaluation.truth3d import evaluate_truth3d
from core.lifting.consensus_params import consensus_params_from_dict
from core.lifting.lift import survey_cameras
from core.lifting.refine import faces_aabb
from core.pipeline import run_pipeline
from core.survey import load_survey

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench.accuracy import TUNING_SEEDS, _run, detection_sets  # noqa: E402

PROFILES = ("oracle", "thesis-retinanet")
THRESHOLD = 0.5
CAUSES = ("missed", "class error", "fused neighbours", "fragments", "leak onto substrate", "leak onto a neighbour",
          "cut short (label)", "cut short (out of view)",
          "cut short (unclaimed)", "leak + cut", "duplicate / fragment", "look-alike")


def greedy_pairs(pb: np.ndarray, ps: np.ndarray, pc: np.ndarray, tb: np.ndarray, tc: np.ndarray,
                 threshold: float) -> dict[int, int]:
    """{pred index: true index} of the truth3d matching (per class, greedy by score, IoU >= threshold).
    pb (N, 6), ps (N,), pc (N,), tb (M, 6), tc (M,)."""
    out: dict[int, int] = {}
    iou = iou_3d(pb, tb) if len(pb) and len(tb) else np.zeros((len(pb), len(tb)))
    taken = np.zeros(len(tb), dtype=bool)
    for p in np.argsort(-ps, kind="stable"):
        cand = np.where(~taken & (tc == pc[p]), iou[p], -1.0)
        if cand.size and cand.max() >= threshold:
            j = int(np.argmax(cand))
            taken[j] = True
            out[int(p)] = j
    return out


def _aabb(mesh, faces: np.ndarray) -> np.ndarray:
    return faces_aabb(mesh, faces) if len(faces) else np.full(6, np.nan)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return 0.0
    return float(iou_3d(a[None], b[None])[0, 0])


def in_some_frame(mesh, cameras, image_ids, faces: np.ndarray) -> np.ndarray:
    """(K,) bool: the facet's centroid projects into at least one of the images (occlusion ignored)."""
    pts = mesh.face_centroids[faces]
    out = np.zeros(len(faces), dtype=bool)
    for i in image_ids:
        cam = cameras[int(i)]
        out |= cam.in_image(cam.project(pts))
    return out


def classify(mesh, truth, colonies, in_scope: np.ndarray, in_frame=None, threshold: float = THRESHOLD) -> dict:
    """{"true": [{id, cause, ...}], "false": [{pred, cause, ...}], "n_true", "n_pred"} for one run.

    colonies: list[Colony] with facets; in_scope: (T,) bool over truth.colonies (annotated in the scored images);
    in_frame(faces (K,)) -> (K,) bool: the facets some lifted image frames (None: all of them).
    """
    fc = np.asarray(truth.face_colony, dtype=np.int64)
    tcol = truth.colonies
    tb = np.array([c["aabb"] for c in tcol], dtype=np.float64).reshape(-1, 6)
    tc = np.array([int(c["class_id"]) for c in tcol], dtype=np.int64)
    tid = np.array([int(c["id"]) for c in tcol], dtype=np.int64)
    row_of = {int(t): k for k, t in enumerate(tid)}
    true_faces = [np.flatnonzero(fc == t) for t in tid]
    area = mesh.face_areas
    labels = mesh.face_labels
    pb = np.array([c.box for c in colonies], dtype=np.float64).reshape(-1, 6)
    ps = np.array([c.score for c in colonies], dtype=np.float64)
    pc = np.array([c.class_id for c in colonies], dtype=np.int64)
    pf = [np.zeros(0, np.int64) if c.face_ids is None else c.face_ids for c in colonies]
    scope = np.flatnonzero(in_scope)
    pairs = {p: int(scope[j]) for p, j in greedy_pairs(pb, ps, pc, tb[scope], tc[scope], threshold).items()}
    out_pairs = greedy_pairs(pb, ps, pc, tb[~in_scope], tc[~in_scope], threshold)  # don't-care candidates
    matched_true = set(pairs.values())
    # per prediction: facet counts and areas on each true colony
    owner = [fc[f] for f in pf]

    def held(p: int, k: int) -> np.ndarray:
        return pf[p][owner[p] == tid[k]]

    miss_cause: dict[int, dict] = {}
    for k in scope:
        if k in matched_true:
            continue
        tf = true_faces[k]
        holding = [(p, len(held(p, k))) for p in range(len(colonies)) if np.any(owner[p] == tid[k])]
        rec = {"id": int(tid[k]), "class_id": int(tc[k]), "n_faces": int(len(tf)),
               "planar_area": float(tcol[k].get("planar_area", 0.0)), "pred": None, "best_iou": 0.0}
        iou_any = [(_iou(pb[p], tb[k]), p) for p, _ in holding]
        rec["best_iou"] = max([v for v, _ in iou_any], default=0.0)
        if not holding:
            rec["cause"] = "missed"
            miss_cause[int(k)] = rec
            continue
        p = max(holding, key=lambda h: (h[1], -h[0]))[0]
        rec["pred"] = int(p)
        rec["cover"] = float(len(held(p, k)) / max(len(tf), 1))
        foreign = pf[p][owner[p] != tid[k]]
        fo = fc[foreign]
        sub_area = float(area[foreign[fo < 0]].sum())
        nb_area = float(area[foreign[fo >= 0]].sum())
        rec["foreign_substrate_area"], rec["foreign_neighbour_area"] = sub_area, nb_area
        others, cnt = np.unique(fo[fo >= 0], return_counts=True)
        fused = any(c >= 0.3 * len(true_faces[row_of[int(o)]]) for o, c in zip(others, cnt) if int(o) in row_of)
        n_frag = sum(1 for q, h in holding if pc[q] == tc[k] and h >= 0.15 * len(tf))
        trimmed = _iou(_aabb(mesh, held(p, k)), tb[k])
        grown = _iou(_aabb(mesh, np.union1d(pf[p], tf)), tb[k])
        if any(v >= threshold and pc[q] != tc[k] for v, q in iou_any) or pc[p] != tc[k]:
            cause = "class error"
        elif fused:
            cause = "fused neighbours"
        elif n_frag >= 2 and rec["cover"] < 0.8:
            cause = "fragments"
        elif trimmed >= threshold:
            cause = "leak onto substrate" if sub_area >= nb_area else "leak onto a neighbour"
        elif grown >= threshold:
            lack = np.setdiff1d(tf, pf[p])
            wrong = float(np.mean(labels[lack] != tc[k])) if labels is not None and len(lack) else 0.0
            framed = float(np.mean(in_frame(lack))) if in_frame is not None and len(lack) else 1.0
            rec["lacking_wrong_label"], rec["lacking_in_frame"] = wrong, framed
            if wrong > 0.5:
                cause = "cut short (label)"
            elif framed < 0.5:
                cause = "cut short (out of view)"
            else:
                cause = "cut short (unclaimed)"
        else:
            cause = "leak + cut"
        rec["cause"], rec["iou_trimmed"], rec["iou_grown"] = cause, trimmed, grown
        miss_cause[int(k)] = rec
    false = []
    for p in range(len(colonies)):
        if p in pairs or p in out_pairs:
            continue
        rec = {"pred": int(p), "class_id": int(pc[p]), "score": float(ps[p]), "n_faces": int(len(pf[p]))}
        a = area[pf[p]]
        on = owner[p] >= 0
        if a.sum() <= 0 or a[on].sum() < 0.3 * a.sum():
            rec["cause"] = "look-alike"
        else:
            ids, w = np.unique(owner[p][on], return_counts=True)
            main = row_of[int(ids[np.argmax(w)])]
            rec["true_id"] = int(tid[main])
            if tc[main] != pc[p]:
                rec["cause"] = "class error"
            elif main in matched_true:
                rec["cause"] = "duplicate / fragment"
            elif main in miss_cause:
                rec["cause"] = miss_cause[main]["cause"]
            else:  # an out-of-scope colony it does not match
                rec["cause"] = "duplicate / fragment" if not in_scope[main] else "leak + cut"
        false.append(rec)
    return {"true": list(miss_cause.values()), "false": false, "n_true": int(len(scope)), "n_pred": len(colonies),
            "n_matched": len(matched_true), "n_dont_care": len(out_pairs)}


def top_view(mesh, truth, colonies, rec: dict, px: int = 360) -> np.ndarray:
    """(px, px, 3) uint8 BGR image of one miss: the mesh from above around the true colony (grey relief, coral-labelled facets
    tinted), the true outline in green, the predictions holding its facets in red (the main one thick)."""
    import cv2

    fc = np.asarray(truth.face_colony, dtype=np.int64)
    tf = np.flatnonzero(fc == rec["id"])
    cen = mesh.face_centroids
    lo, hi = cen[tf, :2].min(axis=0), cen[tf, :2].max(axis=0)
    pad = 0.6 * float((hi - lo).max()) + 0.05
    lo, hi = lo - pad, hi + pad
    res = float((hi - lo).max()) / px
    near = np.flatnonzero(np.all((cen[:, :2] >= lo) & (cen[:, :2] <= hi), axis=1))
    tri = mesh.vertices[mesh.faces[near]]
    pts = np.round((tri[:, :, :2] - lo) / res * 8).astype(np.int32)
    pts[:, :, 1] = px * 8 - pts[:, :, 1]  # north up
    img = np.zeros((px, px, 3), np.uint8)
    z = cen[near, 2]
    shade = (60 + 140 * (z - z.min()) / max(float(np.ptp(z)), 1e-9)).astype(int)
    lab = mesh.face_labels[near] if mesh.face_labels is not None else np.zeros(len(near), np.int64)
    for t, s, l in zip(pts, shade, lab):
        col = (int(s), int(s), int(s)) if l <= 0 else (int(s * 0.6), int(s * 0.8), int(min(255, s * 1.3)))
        cv2.fillConvexPoly(img, t, col, shift=3)

    def outline(faces: np.ndarray, colour, width: int) -> None:
        m = np.zeros((px, px), np.uint8)
        sel = np.isin(near, faces)
        for t in pts[sel]:
            cv2.fillConvexPoly(m, t, 1, shift=3)
        cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, cs, -1, colour, width)

    outline(tf, (0, 220, 0), 2)
    for c in colonies:
        if c.face_ids is not None and np.isin(c.face_ids, tf).any():
            outline(c.face_ids, (40, 40, 255), 3 if rec.get("pred") == colonies.index(c) else 1)
    text = f"{rec['cause']}  IoU {rec['best_iou']:.2f}  {res * px:.2f} m wide"
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def run_seed(root: Path, preset: str, seed: int, params: dict) -> tuple[object, dict]:
    """(survey, {profile: (colonies, classification)}) for one tuning seed."""
    survey_dir = root / f"{preset}{seed}"
    if not (survey_dir / "annotations.json").exists():
        _run([sys.executable, "-m", "reeflift", "synth", "--preset", preset, "--seed", str(seed), "--out",
              str(survey_dir), "--quiet"])
    survey = load_survey(survey_dir)
    out = root / f"misses-{preset}" / f"seed{seed}"
    out.mkdir(parents=True, exist_ok=True)
    for prof in PROFILES:  # detections made elsewhere for this seed are reused
        src = root / f"det{seed}-{prof}.json"
        if src.exists() and not (out / f"{prof}.json").exists():
            shutil.copy(src, out / f"{prof}.json")
    sets = detection_sets(survey, survey_dir, out, seed, "realistic", PROFILES)
    image_ids, _ = evaluation_images(survey)
    ids = survey.annotations.colony_ids(image_ids)
    scope_ids = set(np.unique(ids[ids >= 0]).tolist())
    in_scope = np.array([int(c["id"]) in scope_ids for c in survey.truth.colonies], dtype=bool)
    cp = consensus_params_from_dict(params, "--param")
    res = {}
    for prof in PROFILES:
        dets = sets[prof].for_images(image_ids)
        cols = run_pipeline(survey, dets, "consensus", scope_image_ids=image_ids, measure=False, consensus_params=cp)
        cams = survey_cameras(survey)
        frame = lambda f: in_some_frame(survey.mesh, cams, image_ids, f)  # noqa: E731
        cl = classify(survey.mesh, survey.truth, cols, in_scope, frame)
        t = evaluate_truth3d(cols, survey.truth, list(survey.vocabulary.ids), (0.25, 0.5), true_ids=scope_ids)
        cl["ap3d_iou50"], cl["ap3d_iou25"] = t["ap3d"][0.5]["map"], t["ap3d"][0.25]["map"]
        res[prof] = (cols, cl)
    return survey, res


def table_markdown(counts: dict, totals: dict) -> str:
    head = "| cause | " + " | ".join(f"{p}: missed true / false pos." for p in PROFILES) + " |"
    lines = [head, "|---|" + "---|" * len(PROFILES)]
    for cause in CAUSES:
        cells = [f"{counts[p]['true'].get(cause, 0)} / {counts[p]['false'].get(cause, 0)}" for p in PROFILES]
        lines.append(f"| {cause} | " + " | ".join(cells) + " |")
    cells = [f"{sum(counts[p]['true'].values())} / {sum(counts[p]['false'].values())}" for p in PROFILES]
    lines.append("| **all** | " + " | ".join(cells) + " |")
    cells = [f"{totals[p]['matched']} of {totals[p]['true']} true matched, {totals[p]['pred']} predicted"
             for p in PROFILES]
    lines.append("| matched | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=str(ROOT / "var"))
    ap.add_argument("--preset", default="small", choices=tuple(TUNING_SEEDS))
    ap.add_argument("--seeds", default=None, help="tuning seeds, comma-separated (default: all of the preset's)")
    ap.add_argument("--param", action="append", default=[], help="consensus parameter NAME=VALUE (repeatable)")
    ap.add_argument("--overlays", default=None, help="folder for a PNG per profile of its 3 largest misses")
    ap.add_argument("--tag", default="", help="name part of the overlay PNGs (misses-TAG-PROFILE.png)")
    ap.add_argument("--out", default=None, help="JSON with every classified miss")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else list(TUNING_SEEDS[args.preset])
    bad = [s for s in seeds if s not in TUNING_SEEDS[args.preset]]
    if bad:
        print(f"seeds {bad} are held out for `{args.preset}` (tuning seeds {TUNING_SEEDS[args.preset]}): "
              f"score them with bench/accuracy.py", file=sys.stderr)
        return 2
    params = dict(p.split("=", 1) for p in args.param)
    counts = {p: {"true": {}, "false": {}} for p in PROFILES}
    totals = {p: {"true": 0, "matched": 0, "pred": 0} for p in PROFILES}
    worst = {p: [] for p in PROFILES}
    dump = {}
    root = Path(args.root)
    for s in seeds:
        survey, res = run_seed(root, args.preset, s, params)
        for prof, (cols, cl) in res.items():
            for side in ("true", "false"):
                for r in cl[side]:
                    counts[prof][side][r["cause"]] = counts[prof][side].get(r["cause"], 0) + 1
            totals[prof]["true"] += cl["n_true"]
            totals[prof]["matched"] += cl["n_matched"]
            totals[prof]["pred"] += cl["n_pred"]
            dump[f"{args.preset}{s} {prof}"] = cl
            worst[prof] += [(r["planar_area"], s, r, survey, cols) for r in cl["true"]]
            print(f"{args.preset}{s} {prof}: AP3D@0.5 {cl['ap3d_iou50']:.1f} %, @0.25 {cl['ap3d_iou25']:.1f} %, "
                  f"{cl['n_matched']}/{cl['n_true']} matched, "
                  f"{len(cl['false'])} false positives: "
                  + ", ".join(f"{r['id']}:{r['cause']}" for r in cl["true"]), flush=True)
    md = table_markdown(counts, totals)
    print(md)
    if args.overlays:
        import cv2

        Path(args.overlays).mkdir(parents=True, exist_ok=True)
        for prof in PROFILES:
            panels = [top_view(survey.mesh, survey.truth, cols, r)
                      for _, s, r, survey, cols in sorted(worst[prof], key=lambda w: -w[0])[:3]]
            if panels:
                name = "-".join(x for x in ("misses", args.tag, prof) if x)
                cv2.imwrite(str(Path(args.overlays) / f"{name}.png"), np.hstack(panels))
    if args.out:
        Path(args.out).write_text(json.dumps({"seeds": seeds, "preset": args.preset, "params": params,
                                              "counts": counts, "totals": totals, "runs": dump}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
