"""How much review buys: a simulated expert corrects the automatic colonies of synthetic surveys.

    .venv/bin/python bench/review.py run --preset small --seeds 3 4 [--root var/review] [--out OUT]
    .venv/bin/python bench/review.py calibrate --preset small --seeds 0 1 2 [--root var/review]

Surveys: `reeflift synth --preset P --seed S --no-images` and `reeflift synth detections --profile
thesis-retinanet --seed S` under --root (cached: delete a folder to redo it); the automatic result is
`core.pipeline.run_pipeline(..., "consensus")`, the worker's default, cached as auto_consensus.json in the
survey folder (its confidence is recomputed on load, so a new calibration takes effect).

`run`: the expert reviews the automatic colonies one by one in queue order, looks up the truth and makes
the edits an expert would, with the core edit operations (core/review/ops.py):
- a colony of which under 30 % of the facets belong to any one true colony: **reject** (false positive);
- a colony holding most (>= 50 %) of the facets of two or more true colonies: **split** along the true
  boundary (`split_by_faces`, parts = its facets of each true colony, each other facet to the nearest part),
  then **reclassify** parts of the wrong class;
- a colony whose true colony has other fragments in the result (other colonies mostly of it): **merge**
  them, with the true class;
- else a wrong class: **reclassify**; else **confirm**;
- then **add** each missed true colony (no colony is mostly of it) whose true box lies within the reviewed
  colony's surroundings (its box padded by its horizontal size: what its image crops show), from that
  colony's largest true box in the images (`lift_box`, the pipeline's lifting of one detection).
A reviewed colony scores 1 (the reviewer vouches for it), the others keep their pipeline score. After every
step: AP3D@0.5 (core.evaluation.truth3d.evaluate_truth3d over all true colonies), count error and class
accuracy (share of the colonies that are mostly of one true colony that carry its class). Orders:
`confidence` (lowest first, the API's review queue), `random` (mean of 5 permutations), `largest` (surface
area). After the queue, a sweep adds the misses no review came near. The **edit distance to truth**: the edits
of each kind of the full review in confidence order, plus the colonies that still match no true colony at
3D IoU 0.5 (their outline needs a reshape). Prints the tables; writes review_bench.json and
review_curves.png to --out.

`calibrate`: fits the confidence model (core/review/confidence.py CALIBRATION) on the tuning seeds:
logistic regression of "matches a true colony of its class at 3D IoU >= 0.5" on the standardised evidence,
and prints the fit, its reliability table and the ranking AUC; with --check, only the table of the current
calibration (held-out seeds).

Tuning seeds: small 0, 1, 2 (the calibration, the expert's thresholds); 3 and 4 are held out.
"""
from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.boxes import iou_3d  # noqa: E402
from core.errors import InputError  # noqa: E402
from core.evaluation.truth3d import evaluate_truth3d, truth_boxes  # noqa: E402
from core.io.detections import ImageTable, read_detections  # noqa: E402
from core.lifting.colony import colonies_from_json, colonies_to_json  # noqa: E402
from core.lifting.lift import survey_cameras  # noqa: E402
from core.lifting.measure import estimate_up  # noqa: E402
from core.pipeline import run_pipeline  # noqa: E402
from core.review import ops  # noqa: E402
from core.review.confidence import (FEATURES, SIGNS, Z_CLIP, colony_confidence, colony_evidence,  # noqa: E402
                                    confidence_from_evidence)
from core.survey import load_survey  # noqa: E402

PROFILE = "thesis-retinanet"
TUNING_SEEDS = (0, 1, 2)
N_RANDOM = 5
REJECT_SHARE = 0.3     # under this share of its facets in any one true colony: a false positive
HOLDS = 0.5            # a colony "holds" a true colony when it has this share of the true colony's facets
FUSED_MIN_SHARE = 0.05 # ... and that true colony is at least this share of the colony
CHECKPOINTS = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0)


def _run(cmd: list[str]) -> None:
    r = subprocess.run([sys.executable, "-m", "reeflift", *cmd], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"reeflift {' '.join(cmd)} failed: {r.stderr.strip()[-600:]}")


def prepare(root: Path, preset: str, seed: int, log) -> Path:
    d = root / f"{preset}{seed}"
    if not (d / "truth" / "synth.json").exists():
        t = time.perf_counter()
        _run(["synth", "--preset", preset, "--seed", str(seed), "--no-images", "--quiet", "--out", str(d)])
        log(f"  synth {preset} {seed}: {time.perf_counter() - t:.0f} s")
    if not (d / "dets.json").exists():
        _run(["synth", "detections", str(d), "--profile", PROFILE, "--seed", str(seed), "--out", str(d / "dets.json")])
    return d


class Scene:
    """A survey, its detections, the automatic result and the truth lookups the expert needs."""

    def __init__(self, folder: Path):
        t = time.perf_counter()
        self.survey = s = load_survey(folder)
        self.dets = read_detections(folder / "dets.json", ImageTable.from_survey(s), s.vocabulary.ids)
        self.cameras = survey_cameras(s)
        self.up = estimate_up(s.cameras.values(), camera_set_up=getattr(s.cameras, "up", None))
        self.load_s = time.perf_counter() - t
        self.mesh = s.mesh
        cache = folder / "auto_consensus.json"
        if cache.exists():  # the automatic result is the pipeline's; its review is recomputed (calibration)
            data = json.loads(cache.read_text())
            self.auto, self.pipeline_s = colonies_from_json(data["colonies"]), data["pipeline_s"]
            t = time.perf_counter()
            for c, r in zip(self.auto, colony_confidence(self.mesh, self.auto, self.dets, self.cameras, s.caster)):
                c.review = r
            self.confidence_s = time.perf_counter() - t
        else:
            t = time.perf_counter()
            self.auto = run_pipeline(s, self.dets, "consensus")
            self.pipeline_s = time.perf_counter() - t
            self.confidence_s = None
            cache.write_text(json.dumps({"pipeline_s": self.pipeline_s, "colonies": colonies_to_json(self.auto)}))
        self.class_ids = list(s.vocabulary.ids)
        tr = s.truth
        self.face_colony = tr.face_colony
        self.true_boxes, self.true_cls = truth_boxes(tr)
        self.true_ids = np.array([int(c["id"]) for c in tr.colonies], dtype=np.int64)
        self.true_row = {int(i): k for k, i in enumerate(self.true_ids)}
        self.true_size = np.bincount(self.face_colony[self.face_colony >= 0], minlength=int(self.true_ids.max()) + 1)
        ann = s.annotations
        boxes = ann.boxes_for()
        cid = ann.colony_ids()
        area = np.prod(boxes.boxes[:, 2:] - boxes.boxes[:, :2], axis=1)
        self.true_views: dict[int, list] = {}
        for k in np.argsort(-area, kind="stable"):
            if cid[k] >= 0 and int(boxes.image_ids[k]) in self.cameras:
                self.true_views.setdefault(int(cid[k]), []).append((int(boxes.image_ids[k]), boxes.boxes[k]))

    def name(self, cid: int) -> str:
        return self.survey.vocabulary.name(int(cid))

    def overlaps(self, c) -> dict[int, int]:
        """true colony id -> number of the colony's facets in it."""
        tc = self.face_colony[c.face_ids]
        tc = tc[tc >= 0]
        u, n = np.unique(tc, return_counts=True)
        return dict(zip(u.tolist(), n.tolist()))

    def dominant(self, c) -> tuple[int, float]:
        ov = self.overlaps(c)
        if not ov:
            return -1, 0.0
        t = max(ov, key=lambda k: (ov[k], -k))
        return t, ov[t] / len(c.face_ids)

    def true_class(self, t: int) -> int:
        return int(self.true_cls[self.true_row[t]])


class Review:
    """The live result under review: colonies by id, reviewed ids, the edits made."""

    def __init__(self, scene: Scene, reshape: bool = False):
        self.sc = scene
        self.reshape = reshape
        self.live = {c.id: copy.copy(c) for c in scene.auto}  # edits replace attributes, never arrays
        self.tried: set[int] = set()  # true colonies an add was tried for
        self.next_id = max(self.live, default=-1) + 1
        self.reviewed: set[int] = set()
        self.edits: dict[str, int] = {k: 0 for k in ("confirm", "reject", "reclassify", "merge", "split", "add",
                                                      "reshape")}
        self.failed_adds = 0

    def _new(self, c) -> int:
        c.id = self.next_id
        self.next_id += 1
        self.live[c.id] = c
        self.reviewed.add(c.id)
        return c.id

    def _reclassify(self, c, cls: int) -> None:
        c.class_id, c.class_name = cls, self.sc.name(cls)
        self.edits["reclassify"] += 1

    def _outline(self, c, t: int):
        """With `reshape`: a colony that misses its true colony t at 3D IoU 0.5 gets t's facets
        (`ops.reshape`), as a reviewer picking facets in 3D would fix its outline."""
        sc = self.sc
        if not self.reshape or iou_3d(c.box[None], sc.true_boxes[sc.true_row[t]][None])[0, 0] >= 0.5:
            return c
        want = np.flatnonzero(sc.face_colony == t)
        try:
            r = ops.reshape(sc.mesh, c, sc.up, add_faces=np.setdiff1d(want, c.face_ids),
                            remove_faces=np.setdiff1d(c.face_ids, want))
        except InputError:  # already the true facets: its mesh box is what it is
            return c
        r.class_id, r.class_name, r.score = c.class_id, c.class_name, c.score
        self.live[r.id] = r
        self.edits["reshape"] += 1
        return r

    def covered(self) -> set[int]:
        out = set()
        for c in self.live.values():
            t, share = self.sc.dominant(c)
            if share >= REJECT_SHARE:
                out.add(t)
        return out

    def review(self, cid: int) -> None:
        """The expert's edits on colony `cid` (nothing when an earlier edit retired it)."""
        sc = self.sc
        c = self.live.get(cid)
        if c is None or cid in self.reviewed:
            return
        region = c.box.copy()
        ov = sc.overlaps(c)
        n = len(c.face_ids)
        t, share = sc.dominant(c)
        held = [k for k, v in ov.items() if v >= HOLDS * sc.true_size[k] and v >= FUSED_MIN_SHARE * n]
        if share < REJECT_SHARE:
            del self.live[cid]
            self.edits["reject"] += 1
        elif len(held) >= 2:
            self._split(c, held)
        else:
            frags = [o for o in self.live.values() if o.id != cid and sc.dominant(o)[0] == t
                     and sc.dominant(o)[1] >= REJECT_SHARE]
            cls = sc.true_class(t)
            if frags:
                m = ops.merge(sc.mesh, [c, *frags], sc.up, class_id=cls, class_name=sc.name(cls))
                for o in (c, *frags):
                    del self.live[o.id]
                m.score = 1.0
                self._new(m)
                self.edits["merge"] += 1
                region = self._outline(m, t).box.copy()
            else:
                if c.class_id != cls:
                    self._reclassify(c, cls)
                else:
                    self.edits["confirm"] += 1
                c.score = 1.0
                self.reviewed.add(cid)
                region = self._outline(c, t).box.copy()
        self._add_near(region)

    def _split(self, c, held: list[int]) -> None:
        from scipy.spatial import cKDTree

        sc = self.sc
        faces = c.face_ids
        tc = sc.face_colony[faces]
        owner = np.full(len(faces), -1)
        for k, t in enumerate(held):
            owner[tc == t] = k
        rest = owner < 0
        if rest.any():  # every other facet goes to the nearest part: the cut divides the whole colony
            cen = sc.mesh.face_centroids[faces]
            _, nn = cKDTree(cen[~rest]).query(cen[rest])
            owner[rest] = owner[~rest][nn]
        parts = ops.split_by_faces(sc.mesh, c, [faces[owner == k] for k in range(len(held))], sc.up)
        del self.live[c.id]
        self.edits["split"] += 1
        for p, t in zip(parts, held):
            cls = sc.true_class(t)
            if p.class_id != cls:
                self._reclassify(p, cls)
            p.score = 1.0
            self._new(p)
            self._outline(p, t)

    def add(self, t: int) -> bool:
        sc = self.sc
        cls = sc.true_class(t)
        for iid, box in sc.true_views.get(t, [])[:3]:
            try:
                c = ops.lift_box(sc.mesh, sc.survey.caster, sc.cameras[iid], box, cls, sc.name(cls), sc.up,
                                 image_id=iid)
            except InputError:
                continue
            self._new(c)
            self.edits["add"] += 1
            self._outline(c, t)
            return True
        self.failed_adds += 1
        return False

    def _add_near(self, box: np.ndarray) -> None:
        sc = self.sc
        pad = np.r_[box[3:5] - box[0:2], 0.0].max()
        lo, hi = box[:3] - pad, box[3:] + pad
        lo[2], hi[2] = -np.inf, np.inf
        covered = self.covered()
        for k, t in enumerate(sc.true_ids.tolist()):
            tb = sc.true_boxes[k]
            if t in covered or t in self.tried:
                continue
            if np.all(tb[:3] <= hi) and np.all(tb[3:] >= lo):
                self.tried.add(t)
                self.add(t)

    def sweep(self) -> None:
        covered = self.covered()
        for t in self.sc.true_ids.tolist():
            if t not in covered and t not in self.tried:
                self.tried.add(t)
                self.add(t)

    def metrics(self) -> dict:
        sc = self.sc
        cols = list(self.live.values())
        ev = evaluate_truth3d(cols, sc.survey.truth, sc.class_ids, (0.5,))
        right = n = 0
        for c in cols:
            t, share = sc.dominant(c)
            if share >= REJECT_SHARE:
                n += 1
                right += int(c.class_id == sc.true_class(t))
        return {"ap50": ev["ap3d"][0.5]["map"], "count_error": 100 * ev["count_error"],
                "class_accuracy": 100 * right / max(n, 1), "n": len(cols)}


def simulate(scene: Scene, order: list[int], reshape: bool = False, sweep: bool = True) -> dict:
    r = Review(scene, reshape)
    curve = [r.metrics()]
    for cid in order:
        r.review(cid)
        curve.append(r.metrics())
    swept = None
    if sweep:
        r.sweep()
        swept = r.metrics()
    residual = 0
    for c in r.live.values():
        best = 0.0
        same = scene.true_cls == c.class_id
        if same.any():
            best = float(iou_3d(c.box[None], scene.true_boxes[same]).max())
        residual += int(best < 0.5)
    return {"curve": curve, "swept": swept, "edits": dict(r.edits), "failed_adds": r.failed_adds,
            "unmatched": residual}


def orders(scene: Scene, seed: int) -> dict[str, list[list[int]]]:
    cols = scene.auto
    conf = sorted(cols, key=lambda c: ((c.review or {}).get("confidence", 1.0), c.id))
    big = sorted(cols, key=lambda c: (-c.measurements.get("surface_area", 0.0), c.id))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 28]))
    ids = [c.id for c in cols]
    return {"confidence": [[c.id for c in conf]], "random": [list(rng.permutation(ids)) for _ in range(N_RANDOM)],
            "largest": [[c.id for c in big]]}


def _at(curve: list[dict], share: float, key: str) -> float:
    k = int(np.floor(share * (len(curve) - 1) + 1e-9))
    return curve[k][key]


def _reviews_to(curve: list[dict], target: float) -> int | None:
    for k, m in enumerate(curve):
        if m["ap50"] >= target - 1e-9:
            return k
    return None


def bench_seed(scene: Scene, seed: int, log, reshape: bool = False) -> dict:
    out = {"n_colonies": len(scene.auto), "n_true": int(len(scene.true_ids)), "pipeline_s": scene.pipeline_s,
           "orders": {}}
    for name, perms in orders(scene, seed).items():
        t = time.perf_counter()
        runs = [simulate(scene, p, reshape) for p in perms]
        keys = ("ap50", "count_error", "class_accuracy", "n")
        mean_curve = [{k: float(np.mean([r["curve"][i][k] for r in runs])) for k in keys}
                      for i in range(len(runs[0]["curve"]))]
        swept = {k: float(np.mean([r["swept"][k] for r in runs])) for k in keys}
        out["orders"][name] = {"curve": mean_curve, "swept": swept, "runs": runs}
        log(f"  {name}: {len(perms)} run(s) in {time.perf_counter() - t:.0f} s")
    # edit distance: the full review in confidence order with outline fixes, then the sweep
    full = out["orders"]["confidence"]["runs"][0] if reshape else simulate(scene, orders(scene, seed)["confidence"][0], True)
    out["edit_distance"] = {**full["edits"], "failed_adds": full["failed_adds"], "still_unmatched": full["unmatched"]}
    out["unmatched_after_review"] = out["orders"]["confidence"]["runs"][0]["unmatched"]
    a0 = out["orders"]["confidence"]["curve"][0]["ap50"]
    a1 = out["orders"]["confidence"]["curve"][-1]["ap50"]
    half = a0 + 0.5 * (a1 - a0)
    out["half_gain"] = {"target_ap50": half}
    for name, o in out["orders"].items():
        if name == "random":
            ks = [_reviews_to(r["curve"], half) for r in o["runs"]]
            out["half_gain"][name] = None if any(k is None for k in ks) else float(np.mean(ks))
        else:
            out["half_gain"][name] = _reviews_to(o["curve"], half)
    return out


def print_seed(label: str, res: dict) -> None:
    n = res["n_colonies"]
    print(f"\n## {label}: {n} automatic colonies, {res['n_true']} true; pipeline {res['pipeline_s']:.0f} s")
    head = "| order | " + " | ".join(f"{int(100 * s)} %" for s in CHECKPOINTS) + " | + sweep |"
    for key, title in (("ap50", "AP3D@0.5"), ("count_error", "count error %"), ("class_accuracy", "class accuracy %")):
        print(f"\n{title} after reviewing a share of the colonies\n")
        print(head)
        print("|" + "---|" * (len(CHECKPOINTS) + 2))
        for name, o in res["orders"].items():
            vals = " | ".join(f"{_at(o['curve'], s, key):.1f}" for s in CHECKPOINTS)
            print(f"| {name}{' (mean of 5)' if name == 'random' else ''} | {vals} | {o['swept'][key]:.1f} |")
    hg = res["half_gain"]
    print(f"\nreviews to reach half the gain (AP3D@0.5 {hg['target_ap50']:.1f}): "
          + ", ".join(f"{k} {v if v is not None else 'never'}" for k, v in hg.items() if k != "target_ap50"))
    ed = res["edit_distance"]
    print("edit distance to truth (full review with outline fixes, then the sweep): "
          + ", ".join(f"{k} {v}" for k, v in ed.items()))
    print(f"colonies matching no true colony of their class at 3D IoU 0.5 after the full review in confidence "
          f"order: {res['unmatched_after_review']}")


def figure(results: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = (("ap50", "AP3D@0.5"), ("count_error", "count error (%)"), ("class_accuracy", "class accuracy (%)"))
    fig, axes = plt.subplots(len(results), 3, figsize=(13, 3.6 * len(results)), squeeze=False)
    for row, (label, res) in enumerate(results.items()):
        for col, (key, title) in enumerate(keys):
            ax = axes[row][col]
            for name, o in res["orders"].items():
                y = [m[key] for m in o["curve"]]
                x = 100 * np.arange(len(y)) / max(len(y) - 1, 1)
                ax.plot(x, y, label=name + (" (mean of 5)" if name == "random" else ""))
            if key == "ap50":
                ax.axhline(80, color="grey", lw=0.8, ls="--")
            if key == "count_error":
                ax.axhline(2, color="grey", lw=0.8, ls="--")
                ax.axhline(-2, color="grey", lw=0.8, ls="--")
            ax.axvline(25, color="grey", lw=0.8, ls=":")
            ax.set_xlabel("colonies reviewed (%)")
            ax.set_title(f"{label}: {title}")
            ax.grid(alpha=0.3)
        axes[row][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def cmd_run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    results = {}
    for seed in args.seeds:
        folder = prepare(Path(args.root), args.preset, seed, log)
        scene = Scene(folder)
        log(f"{args.preset} {seed}: {len(scene.auto)} colonies (pipeline {scene.pipeline_s:.0f} s)")
        res = bench_seed(scene, seed, log, args.reshape)
        results[f"{args.preset} {seed}"] = res
        print_seed(f"{args.preset} seed {seed}", res)
    slim = {k: {**v, "orders": {n: {kk: vv for kk, vv in o.items() if kk != "runs"} for n, o in v["orders"].items()}}
            for k, v in results.items()}
    (out / "review_bench.json").write_text(json.dumps(slim, indent=1))
    figure(results, out / "review_curves.png")
    print(f"\nwrote {out / 'review_bench.json'} and {out / 'review_curves.png'}")
    return 0


def _labels(scene: Scene) -> np.ndarray:
    """(M,) bool: the automatic colony matches a true colony of its class at 3D IoU >= 0.5."""
    y = np.zeros(len(scene.auto), dtype=bool)
    for k, c in enumerate(scene.auto):
        same = scene.true_cls == c.class_id
        if same.any():
            y[k] = iou_3d(c.box[None], scene.true_boxes[same]).max() >= 0.5
    return y


def _fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1.0, signs=None, iters: int = 50) -> tuple[np.ndarray, float]:
    """Ridge-penalised logistic regression by Newton's method: weights (F,), bias. signs (F,): a weight of
    the wrong sign is pinned at 0 and the rest refitted, until every weight keeps its sign."""
    n, f = x.shape
    free = np.ones(f, dtype=bool)
    signs = np.zeros(f) if signs is None else np.asarray(signs, dtype=np.float64)
    while True:
        cols = np.flatnonzero(free)
        a = np.c_[x[:, cols], np.ones(n)]
        w = np.zeros(len(cols) + 1)
        pen = np.r_[np.full(len(cols), l2), 0.0]
        for _ in range(iters):
            p = 1.0 / (1.0 + np.exp(-(a @ w)))
            g = a.T @ (p - y) + pen * w
            h = (a * (p * (1 - p))[:, None]).T @ a + np.diag(pen)
            step = np.linalg.solve(h, g)
            w -= step
            if np.abs(step).max() < 1e-8:
                break
        wrong = cols[(w[:-1] * signs[cols]) < 0]
        if wrong.size == 0:
            out = np.zeros(f)
            out[cols] = w[:-1]
            return out, float(w[-1])
        free[wrong] = False


def auc(score: np.ndarray, y: np.ndarray) -> float:
    """Probability that a matching colony scores above a non-matching one (ties count half)."""
    pos, neg = score[y], score[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    d = pos[:, None] - neg[None, :]
    return float(((d > 0).sum() + 0.5 * (d == 0).sum()) / d.size)


def reliability(p: np.ndarray, y: np.ndarray, edges=(0.0, 0.2, 0.4, 0.6, 0.8, 1.0)) -> list[dict]:
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (p >= lo) & ((p < hi) if hi < 1.0 else (p <= hi))
        rows.append({"bin": f"{lo:.1f}-{hi:.1f}", "n": int(m.sum()),
                     "mean_confidence": float(p[m].mean()) if m.any() else None,
                     "share_matching": float(y[m].mean()) if m.any() else None})
    return rows


def cmd_calibrate(args) -> int:
    from core.review.confidence import CALIBRATION

    log = lambda s: print(s, file=sys.stderr, flush=True)
    xs, ys, per_seed = [], [], {}
    for seed in args.seeds:
        scene = Scene(prepare(Path(args.root), args.preset, seed, log))
        t = time.perf_counter()
        ev, _ = colony_evidence(scene.mesh, scene.auto, scene.dets, scene.cameras, scene.survey.caster)
        conf_s = time.perf_counter() - t
        y = _labels(scene)
        xs.append(ev)
        ys.append(y)
        per_seed[seed] = (ev, y)
        log(f"{args.preset} {seed}: {len(y)} colonies, {int(y.sum())} match; pipeline {scene.pipeline_s:.1f} s, "
            f"evidence {conf_s:.2f} s")
    x, y = np.concatenate(xs), np.concatenate(ys)
    if args.check:
        cal = CALIBRATION
    else:
        mean, std = x.mean(axis=0), x.std(axis=0)
        std = np.maximum(std, 0.05)  # a feature that hardly varies here is not standardised to a spike
        z = np.clip((x - mean) / std, -Z_CLIP, Z_CLIP)
        w, b = _fit_logistic(z, y.astype(np.float64), l2=args.l2, signs=SIGNS)
        cal = {"mean": [round(float(v), 4) for v in mean], "std": [round(float(v), 4) for v in std],
               "weights": [round(float(v), 4) for v in w], "bias": round(b, 4)}
        print("CALIBRATION = " + json.dumps(cal))
        print("features: " + ", ".join(f"{f} {wv:+.2f}" for f, wv in zip(FEATURES, cal["weights"])))
    p = confidence_from_evidence(x, cal)
    print(f"\n{len(y)} colonies ({int(y.sum())} match a true colony at 3D IoU 0.5); AUC {auc(p, y):.3f}; "
          + "; ".join(f"seed {s} AUC {auc(confidence_from_evidence(e, cal), yy):.3f}" for s, (e, yy) in per_seed.items()))
    print("\n| confidence | colonies | mean confidence | share matching |\n|---|---|---|---|")
    for r in reliability(p, y):
        mc = "-" if r["mean_confidence"] is None else f"{r['mean_confidence']:.2f}"
        sm = "-" if r["share_matching"] is None else f"{r['share_matching']:.2f}"
        print(f"| {r['bin']} | {r['n']} | {mc} | {sm} |")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("run", "calibrate"):
        p = sub.add_parser(name)
        p.add_argument("--preset", default="small")
        p.add_argument("--seeds", type=int, nargs="+", default=[3, 4] if name == "run" else list(TUNING_SEEDS))
        p.add_argument("--root", default=str(ROOT / "var" / "review"))
        if name == "run":
            p.add_argument("--out", default=str(ROOT / "var" / "review" / "out"))
            p.add_argument("--reshape", action="store_true",
                           help="the expert also fixes outlines that miss their true colony at 3D IoU 0.5")
        else:
            p.add_argument("--check", action="store_true", help="the current calibration's table only")
            p.add_argument("--l2", type=float, default=1.0)
    args = ap.parse_args(argv)
    return cmd_run(args) if args.cmd == "run" else cmd_calibrate(args)


if __name__ == "__main__":
    raise SystemExit(main())
