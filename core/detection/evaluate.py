"""2D detection scoring in the thesis's protocol: per-class AP over IoU 0.2..0.8, 11-point by default.

Matching and AP are `core.evaluation.ap`'s (`evaluate_2d` -> `class_curves_2d` -> `match_ranked`), the
code that scores the 3D protocol and calibrates the simulated detectors, so mAP_2D here and mAP_3D in
the evaluation report are computed the same way and compare (thesis Table 3.2). The convention:
detections of a class, across all evaluated images, ranked by score (ties keep input order); each takes
the *still unmatched* ground truth of its class in its image with the highest IoU, and is a true
positive when that IoU >= threshold, otherwise a false positive. (VOC's devkit instead looks only at
the highest-IoU ground truth and counts the detection as a false positive when that one is taken; the
two differ only where ground truths of one class overlap.) Classes without ground truth in the
evaluated images get no AP (left out of mAP, shown as "-").
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.boxes import Detections2D
from core.evaluation.ap import evaluate_2d
from core.evaluation.thesis import table_2d
from core.vocabulary import Vocabulary

from .data import collect_targets
from .surveyview import SurveyLike, split_image_ids

THESIS_IOUS: tuple[float, ...] = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)

# Kathirvelu, Bhandarkar & Hopkinson (2021), Tables 3.1 and 3.3 (2D rows), percent; Florida Keys data.
THESIS_2D: dict[str, dict] = {arch: table_2d(arch) for arch in ("retinanet_r50", "fasterrcnn_r50")}


@dataclass
class DetectionReport:
    """Scores in percent. ap[class_name][iou] is None where the class has no ground truth."""

    iou_thresholds: tuple[float, ...]
    method: str
    class_names: list[str]
    ap: dict[str, dict[float, float | None]]
    map: dict[float, float | None]
    n_gt: dict[str, int]
    n_det: dict[str, int]
    n_images: int
    curves: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]] = field(repr=False, default_factory=dict)
    arch: str | None = None

    def to_dict(self) -> dict:
        def r(v):
            return None if v is None else round(float(v), 2)

        ref = THESIS_2D.get(self.arch or "")
        return {
            "unit": "percent",
            "method": self.method,
            "iou_thresholds": list(self.iou_thresholds),
            "n_images": self.n_images,
            "map": {f"{t:.1f}": r(self.map[t]) for t in self.iou_thresholds},
            "ap": {c: {f"{t:.1f}": r(self.ap[c][t]) for t in self.iou_thresholds} for c in self.class_names},
            "ap50": {c: r(self.ap[c].get(0.5)) for c in self.class_names} if 0.5 in self.iou_thresholds else {},
            "n_gt": self.n_gt,
            "n_det": self.n_det,
            "arch": self.arch,
            "thesis": {k: v for k, v in THESIS_2D.items() if ref is None or k == self.arch},
        }

    def to_markdown(self) -> str:
        def f(v):
            return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"

        ious = self.iou_thresholds
        refs = THESIS_2D if self.arch not in THESIS_2D else {self.arch: THESIS_2D[self.arch]}
        lines = [f"## 2D detection: mAP by IoU threshold ({self.method} AP, {self.n_images} images)", ""]
        lines.append("| model | " + " | ".join(f"mAP{round(t * 100)}" for t in ious) + " |")
        lines.append("|---|" + "---|" * len(ious))
        lines.append(f"| this run ({self.arch or 'detections'}) | " + " | ".join(f(self.map[t]) for t in ious) + " |")
        for name, ref in refs.items():
            by = dict(zip(THESIS_IOUS, ref["map"]))
            lines.append(f"| thesis {name} | " + " | ".join(f(by.get(t)) for t in ious) + " |")
        if 0.5 in ious:
            lines += ["", "## 2D AP per class at IoU 0.5", ""]
            lines.append("| model | " + " | ".join(self.class_names) + " |")
            lines.append("|---|" + "---|" * len(self.class_names))
            lines.append("| this run | " + " | ".join(f(self.ap[c][0.5]) for c in self.class_names) + " |")
            for name, ref in refs.items():
                lines.append(f"| thesis {name} | " + " | ".join(f(ref["ap50"].get(c)) for c in self.class_names) + " |")
            lines.append("| ground truths | " + " | ".join(str(self.n_gt[c]) for c in self.class_names) + " |")
            lines.append("| detections | " + " | ".join(str(self.n_det[c]) for c in self.class_names) + " |")
        lines += ["", "Thesis figures: Kathirvelu, Bhandarkar & Hopkinson (2021), Tables 3.1 and 3.3, "
                  "on real Florida Keys images (532 train / 113 test); not the same data as this run."]
        return "\n".join(lines) + "\n"


def evaluate_detections(
    dets: Detections2D,
    truth: dict[int, tuple[np.ndarray, np.ndarray]],
    vocabulary: Vocabulary,
    image_ids: list[int] | None = None,
    iou_thresholds: tuple[float, ...] = THESIS_IOUS,
    method: str = "11point",
    arch: str | None = None,
) -> DetectionReport:
    """Score detections against truth {image_id: (boxes (M,4) xyxy, class_ids (M,))} over `image_ids`
    (default: every image in truth), with `core.evaluation.ap.evaluate_2d` at each IoU threshold.
    Detections on other images are ignored."""
    ids = sorted(truth) if image_ids is None else list(image_ids)
    pred = dets.for_images(ids)
    held = [i for i in ids if i in truth]
    gt = Detections2D(np.concatenate([np.full(len(truth[i][1]), i) for i in held] or [np.zeros(0)]),
                      np.concatenate([truth[i][1] for i in held] or [np.zeros(0)]),
                      np.concatenate([truth[i][0] for i in held] or [np.zeros((0, 4))]),
                      np.ones(sum(len(truth[i][1]) for i in held)))
    names = list(vocabulary.names)
    by_id = dict(zip((int(c) for c in vocabulary.ids), names))
    n_gt = {by_id[c]: int((gt.class_ids == c).sum()) for c in by_id}
    n_det = {by_id[c]: int((pred.class_ids == c).sum()) for c in by_id}
    ap: dict[str, dict[float, float | None]] = {n: {} for n in names}
    curves: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]] = {n: {} for n in names}
    mean: dict[float, float | None] = {}
    for t in iou_thresholds:
        r = evaluate_2d(pred, gt, list(by_id), t, method)
        mean[t] = None if math.isnan(r["map"]) else r["map"]
        for c, name in by_id.items():
            ap[name][t] = None if math.isnan(r["ap"][c]) else r["ap"][c]
            if n_gt[name]:
                curves[name][t] = (r["curves"][c].recall, r["curves"][c].precision)
    return DetectionReport(iou_thresholds=tuple(iou_thresholds), method=method, class_names=names, ap=ap, map=mean,
                           n_gt=n_gt, n_det=n_det, n_images=len(ids), curves=curves, arch=arch)


def evaluate_survey(
    survey: SurveyLike, dets: Detections2D, split: str = "test", iou_thresholds: tuple[float, ...] = THESIS_IOUS,
    method: str = "11point", arch: str | None = None,
) -> DetectionReport:
    """Score detections against the survey's COCO annotations on one split ("train", "test", "all")."""
    truth = collect_targets(survey)
    return evaluate_detections(dets, truth, survey.vocabulary, split_image_ids(survey, split), iou_thresholds,
                               method=method, arch=arch)


def plot_pr_curves(report: DetectionReport, path: str | Path) -> Path:
    """One panel per class with ground truth; one curve per IoU threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    classes = [c for c in report.class_names if report.curves.get(c)]
    n = max(len(classes), 1)
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.2 * rows), squeeze=False)
    cmap = plt.get_cmap("viridis")
    for k, c in enumerate(classes):
        ax = axes[k // cols][k % cols]
        for j, t in enumerate(report.iou_thresholds):
            rec, prec = report.curves[c][t]
            ax.plot(np.concatenate([[0], rec]), np.concatenate([[1], prec]), color=cmap(j / max(len(report.iou_thresholds) - 1, 1)),
                    label=f"IoU {t:.1f}: {report.ap[c][t]:.1f}")
        ax.set_title(f"{c} (n={report.n_gt[c]})", fontsize=9)
        ax.set_xlim(0, 1.02)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.legend(fontsize=6, loc="lower left")
    for k in range(len(classes), rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.suptitle("2D precision-recall" + (f" ({report.arch})" if report.arch else ""))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(report: DetectionReport, out_dir: str | Path) -> dict[str, Path]:
    """DIR/detection_report.json, DIR/detection_report.md, DIR/pr_curves.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "detection_report.json", "markdown": out / "detection_report.md",
             "pr_curves": out / "pr_curves.png"}
    paths["json"].write_text(json.dumps(report.to_dict(), indent=2))
    paths["markdown"].write_text(report.to_markdown())
    plot_pr_curves(report, paths["pr_curves"])
    return paths
