"""Precision-recall curves and Figure-3.2-like overlays (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.evaluation.protocol import project_colonies
from core.io.photo import read_reduced


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def load_matplotlib() -> None:
    """Import matplotlib (Agg backend) now: a long-lived process (the job worker) pays its second or so of
    imports once at start instead of inside its first evaluation."""
    _plt()


def pr_curve_figures(curves: dict, survey, out_dir) -> list[Path]:
    """One PNG per (detections, tau): per-class PR curves of every method. curves: (name, method, tau) -> {cid: ClassCurve}."""
    plt = _plt()
    out_dir = Path(out_dir)
    paths = []
    groups = {}
    for (name, method, tau), cur in curves.items():
        if cur is None:
            continue
        groups.setdefault((name, tau), {})[method] = cur
    cons = {k[0]: v for k, v in groups.items() if k[1] is None}
    for (name, tau), by_method in groups.items():
        if tau is None:
            continue
        by_method = dict(by_method)
        if name in cons:
            by_method.update(cons[name])
        cids = [c for c in survey.vocabulary.ids]
        fig, axes = plt.subplots(1, len(cids), figsize=(3 * len(cids), 3), squeeze=False)
        for ax, c in zip(axes[0], cids):
            for method, cur in by_method.items():
                cc = cur.get(int(c))
                if cc is None or cc.n_gt == 0 or len(cc.tp) == 0:
                    continue
                ax.plot(cc.recall, cc.precision, label=method)
            ax.set_title(survey.vocabulary.name(c), fontsize=8)
            ax.set_xlim(0, 1); ax.set_ylim(0, 1.02); ax.set_xlabel("recall", fontsize=7)
        axes[0][0].set_ylabel("precision"); axes[0][0].legend(fontsize=6)
        fig.suptitle(f"{name}, tau_merge {tau} (thesis protocol, tau_IoU 0.25)", fontsize=9)
        fig.tight_layout()
        p = out_dir / f"pr_{name}_tau{tau}.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths


# Least longest side of an overlay's background in pixels: a panel is drawn about 256 px wide (3.2 in at 80 dpi),
# so this keeps every detail the PNG can show, and a 20-megapixel photo is decoded at a fraction of its size
# (JPEG's draft mode) instead of whole and then resampled by matplotlib.
_OVERLAY_SIDE = 640


def _background(survey, image_id) -> np.ndarray:
    """(h, w, 3) uint8: the image reduced by a whole factor to a longest side of _OVERLAY_SIDE to twice that (the
    image as it is when smaller; drawn over the image's own pixel extent, so boxes stay in image pixels), or a
    grey stand-in of that size if it cannot be read."""
    info = survey.images[int(image_id)]
    if info.path is not None and Path(info.path).exists():
        try:
            return np.asarray(read_reduced(info.path, _OVERLAY_SIDE))
        except Exception:
            pass
    factor = max(1, max(info.width, info.height) // _OVERLAY_SIDE)
    h, w = max(1, -(-info.height // factor)), max(1, -(-info.width // factor))
    return np.full((h, w, 3), 40, dtype=np.uint8)


def overlay_figures(survey, detection_sets: dict, colony_sets: dict, image_ids, out_dir, n_images: int = 3,
                    tau: float = 0.6) -> list[Path]:
    """Per detection set, a grid: rows = a few test images, columns = 2D detections, then projected boxes
    of base, refine1, refine2 (at `tau`) and consensus (like the thesis's Figure 3.2)."""
    plt = _plt()
    out_dir = Path(out_dir)
    paths = []
    vocab = survey.vocabulary
    for name, dets in detection_sets.items():
        cands = [i for i in image_ids if (dets.image_ids == i).sum() > 0]
        if not cands:
            continue
        counts = np.array([(dets.image_ids == i).sum() for i in cands])
        pick = [cands[k] for k in np.argsort(-counts, kind="stable")[:n_images]]
        cols = [("2D detections", None)] + [(m, colony_sets.get((name, m, tau))) for m in ("base", "refine1", "refine2")]
        cols.append(("consensus", colony_sets.get((name, "consensus", None))))
        cols = [c for c in cols if c[0] == "2D detections" or c[1] is not None]
        fig, axes = plt.subplots(len(pick), len(cols), figsize=(3.2 * len(cols), 2.4 * len(pick)), squeeze=False)
        for r, iid in enumerate(pick):
            bg = _background(survey, iid)
            info = survey.images[int(iid)]
            for k, (title, colonies) in enumerate(cols):
                ax = axes[r][k]
                ax.imshow(bg, extent=(0, info.width, info.height, 0))  # axes in the image's own pixels
                ax.set_axis_off()
                if colonies is None:
                    d = dets.subset(dets.image_ids == iid)
                else:
                    d, _ = project_colonies(survey, colonies, [iid])
                if survey.annotations is not None:
                    for b in survey.annotations.boxes_for([iid]).boxes:
                        ax.add_patch(plt.Rectangle(b[:2], *(b[2:] - b[:2]), fill=False, ec="white", lw=0.6, ls="--"))
                for b, c in zip(d.boxes, d.class_ids):
                    col = np.array(vocab.colour(int(c))) / 255.0 if int(c) in vocab.ids else (1, 0, 0)
                    ax.add_patch(plt.Rectangle(b[:2], *(b[2:] - b[:2]), fill=False, ec=col, lw=1.0))
                if r == 0:
                    ax.set_title(title if colonies is None or title == "consensus" else f"{title} (tau {tau})", fontsize=8)
        fig.tight_layout()
        p = out_dir / f"overlay_{name}.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths
