"""Prediction: one gravity-aligned 3D box per 2D detection, then the lifting stage's tau merge.

Each detection's frustum goes through the network (eval mode); the decoded box (argmax heading bin and
size cluster plus residuals) is turned from the frustum frame into the world (centre back-rotated,
heading + the frame's azimuth), and the world aabb of its 8 corners is what merging and evaluation use.
Boxes of one class from all views are merged by `core.lifting.merge.merge_boxes` with tau_merge (the
thesis used 50 %). The 3D score is the 2D detector's score, as in the official code; a merged colony
takes the best score of its members.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from core.boxes import Detections2D
from core.fpointnet.checkpoint import CheckpointMeta, load_checkpoint
from core.fpointnet.encoding import box_corners
from core.fpointnet.frustum import FrustumBuilder, frame_azimuth, from_frame, point_label_index
from core.fpointnet.model import FrustumPointNetV1, decode_boxes
from core.fpointnet.pointcloud import PointCloud, mesh_point_cloud
from core.errors import Cancelled  # noqa: F401 - raised here, re-exported for callers
from core.devices import resolve_device
from core.fpointnet.encoding import wrap_angle
from core.lifting.colony import Colony
from core.lifting.merge import DEFAULT_OVERLAP, merge_boxes

ProgressFn = Callable[[float, str], None]
CancelFn = Callable[[], bool]
METHOD_NAME = "fpointnet"


@dataclass
class FrustumBoxes:
    """Per-detection boxes. detection_index (D,) rows of the input Detections2D that got a box (a detection
    with too few points in its frustum, an unknown class or no camera gets none); image_ids, class_ids,
    scores (D,); center (D, 3), heading (D,) about +z, size (D, 3) [l, w, h]: the world obb; aabb (D, 6);
    n_points (D,) cloud points in the 2D box; fg_fraction (D,) share predicted foreground."""

    detection_index: np.ndarray
    image_ids: np.ndarray
    class_ids: np.ndarray
    scores: np.ndarray
    center: np.ndarray
    heading: np.ndarray
    size: np.ndarray
    aabb: np.ndarray
    n_points: np.ndarray
    fg_fraction: np.ndarray

    def __len__(self) -> int:
        return len(self.detection_index)


def frame_box_to_world(center: np.ndarray, heading: float, rotation: np.ndarray, origin: np.ndarray
                       ) -> tuple[np.ndarray, float]:
    """A gravity-aligned box in a frustum frame -> world centre (3,) and heading in [-pi, pi) (size is unchanged)."""
    return from_frame(np.asarray(center)[None], rotation, origin)[0], float(wrap_angle(heading + frame_azimuth(rotation)))


def obb_world_aabb(center: np.ndarray, heading: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(D, 3), (D,), (D, 3) gravity-aligned boxes -> (D, 6) aabbs of their corners."""
    cor = box_corners(np.asarray(center).reshape(-1, 3), np.asarray(heading).reshape(-1),
                      np.asarray(size).reshape(-1, 3))
    return np.concatenate([cor.min(axis=1), cor.max(axis=1)], axis=1)


def cloud_for(survey, meta: CheckpointMeta) -> PointCloud:
    ppf = tuple(meta.train_config.get("points_per_face", (8, 10)))
    return mesh_point_cloud(survey.mesh, ppf, seed=int(meta.train_config.get("seed", 0)))


@torch.no_grad()
def predict_boxes(survey, detections: Detections2D, model: FrustumPointNetV1, meta: CheckpointMeta,
                  batch_size: int = 32, seed: int = 0, device: str | torch.device | None = None,
                  cloud: PointCloud | None = None, min_points: int = 5, progress: ProgressFn | None = None,
                  should_cancel: CancelFn | None = None) -> FrustumBoxes:
    """One world box per detection (see FrustumBoxes). Projects the cloud once per image."""
    dev = torch.device(device) if device is not None else next(model.parameters()).device
    model.eval().to(dev)
    cfg = meta.config
    cloud = cloud if cloud is not None else cloud_for(survey, meta)
    label_index = point_label_index(cloud, survey.mesh.face_labels, meta.class_ids) if meta.label_channel else None
    builder = FrustumBuilder(cloud, cfg.n_points, label_index, 1 + len(meta.class_ids) if meta.label_channel else 0)
    cindex = {int(c): k for k, c in enumerate(meta.class_ids)}
    rng = np.random.default_rng(seed)
    gen = torch.Generator(device=dev).manual_seed(seed)
    pending: list[tuple[int, object, int]] = []  # (detection row, Frustum, class index)
    rows, parts = [], []
    images = np.unique(detections.image_ids)

    def flush() -> None:
        if not pending:
            return
        pts = torch.from_numpy(np.stack([f.features for _, f, _ in pending])).to(dev)
        oh = torch.zeros(len(pending), cfg.n_classes, device=dev)
        oh[torch.arange(len(pending)), torch.tensor([k for _, _, k in pending], device=dev)] = 1.0
        out = model(pts, oh, generator=gen)
        c, h, s = decode_boxes(out, cfg.n_heading_bins, model.mean_sizes)
        c, h, s = c.double().cpu().numpy(), h.double().cpu().numpy(), s.double().cpu().numpy()
        fg = out["mask"].float().mean(dim=1).cpu().numpy()
        for j, (row, fr, _) in enumerate(pending):
            cw, hw = frame_box_to_world(c[j], float(h[j]), fr.rotation, fr.origin)
            rows.append(row)
            parts.append((cw, hw, np.maximum(s[j], 1e-4), fr.n_in_box, fg[j]))
        pending.clear()

    for n, iid in enumerate(images):
        if should_cancel is not None and should_cancel():
            raise Cancelled()
        if int(iid) not in survey.images:
            continue
        sel = np.flatnonzero((detections.image_ids == iid) & np.isin(detections.class_ids, list(cindex)))
        if not len(sel):
            continue
        cam = survey.camera(int(iid))
        proj = builder.project(cam, pad=0.05 * max(cam.width, cam.height))
        frs = builder.build(cam, proj, detections.boxes[sel], rng, min_points=min_points)
        for row, fr in zip(sel, frs):
            if fr is None:
                continue
            pending.append((int(row), fr, cindex[int(detections.class_ids[row])]))
            if len(pending) >= batch_size:
                flush()
        if progress is not None:
            progress((n + 1) / len(images), f"frustums of image {n + 1}/{len(images)}")
    flush()
    rows = np.array(rows, dtype=np.int64)
    if not len(rows):
        z = np.zeros((0, 3))
        return FrustumBoxes(rows, rows.copy(), rows.copy(), np.zeros(0), z, np.zeros(0), z.copy(), np.zeros((0, 6)),
                            rows.copy(), np.zeros(0))
    center = np.stack([p[0] for p in parts])
    heading = np.array([p[1] for p in parts])
    size = np.stack([p[2] for p in parts])
    return FrustumBoxes(rows, detections.image_ids[rows], detections.class_ids[rows], detections.scores[rows],
                        center, heading, size, obb_world_aabb(center, heading, size),
                        np.array([p[3] for p in parts], dtype=np.int64), np.array([p[4] for p in parts]))


def merge_frustum_boxes(boxes: FrustumBoxes, vocabulary, tau_merge: float = 0.5, overlap: str | None = None,
                        scale: float | None = None) -> list:
    """Colonies (core.lifting.colony.Colony, box-only: face_ids None) from per-detection boxes, merged with
    the lifting stage's merge; score = the best member's 2D score; ids by descending score."""
    merged, cls, groups = merge_boxes(boxes.aabb, boxes.class_ids, tau_merge, overlap or DEFAULT_OVERLAP, scale=scale)
    out = []
    for box, cid, g in zip(merged, cls, groups):
        try:
            name = vocabulary.name(int(cid))
        except Exception:
            name = str(int(cid))
        imgs = np.unique(boxes.image_ids[g])
        out.append(Colony(id=0, class_id=int(cid), class_name=name, score=float(boxes.scores[g].max()), box=box,
                          face_ids=None, detection_indices=boxes.detection_index[g], image_ids=imgs,
                          measurements={"n_views": int(len(imgs)), "n_frustums": int(len(g))}))
    out.sort(key=lambda c: -c.score)
    for k, c in enumerate(out):
        c.id = k
    return out


def predict_colonies(survey, detections: Detections2D, checkpoint: str | Path, tau_merge: float = 0.5,
                     overlap: str | None = None, batch_size: int = 32, seed: int = 0, device: str | None = None,
                     progress: ProgressFn | None = None, should_cancel: CancelFn | None = None) -> list:
    """Checkpoint + detections -> merged colonies (list of Colony), as `reeflift run` produces."""
    dev = resolve_device(device)
    model, meta, _ = load_checkpoint(checkpoint, dev)
    fb = predict_boxes(survey, detections, model, meta, batch_size=batch_size, seed=seed, device=dev,
                       progress=progress, should_cancel=should_cancel)
    return merge_frustum_boxes(fb, survey.vocabulary, tau_merge, overlap, scale=mesh_scale(survey))


def mesh_scale(survey) -> float:
    """The mesh's diagonal: the merge's padding scale, as the lifting pipeline uses it."""
    b = survey.mesh.bounds
    return float(np.linalg.norm(b[1] - b[0])) or 1.0
