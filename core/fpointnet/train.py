"""Training Frustum PointNet v1 from a survey with truth.

Each annotated 2D box whose `colony_id` names a true colony is one training frustum: its points are the
cloud points projected into the (jittered) box, a point is foreground when its facet belongs to that
colony (truth/face_colony.npy), and the box target is the colony's gravity-aligned obb in the frustum
frame. The 2D box is re-jittered every epoch (centre +-10 %, width and height x U(0.9, 1.1)), so the
cloud is projected once per image and the candidate points of every box (its jitter envelope) are kept.

Reproducibility: the cloud comes from `seed`; epoch e draws its jitter, flips and resampling from
`default_rng([seed, e])` and seeds torch with (seed, e), so a resumed run repeats the epochs an
uninterrupted run would have done.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from core.errors import InputError
from core.devices import resolve_device
from core.fpointnet.checkpoint import CheckpointMeta, load_checkpoint, save_checkpoint
from core.fpointnet.encoding import angle_to_class, size_to_class, wrap_angle
from core.fpointnet.frustum import (FRAME_DEFINITION, FrustumBuilder, frame_azimuth, frustum_poses,
                                    jitter_boxes, jitter_envelope, point_label_index, project_cloud, resample,
                                    to_frame)
from core.fpointnet.losses import BoxTargets, frustum_pointnet_loss
from core.fpointnet.model import FrustumPointNetV1, ModelConfig, bn_momentum
from core.fpointnet.pointcloud import PointCloud, mesh_point_cloud

ProgressFn = Callable[[float, str], None]
CancelFn = Callable[[], bool]


@dataclass
class TrainConfig:
    epochs: int = 50
    batch_size: int = 32
    lr: float = 1e-3
    lr_step_epochs: int = 20  # halve the learning rate every this many epochs
    lr_gamma: float = 0.5
    seed: int = 0
    n_points: int = 1024
    n_object_points: int = 512
    n_heading_bins: int = 12
    width: float = 1.0  # network width multiplier (1.0: the original layer sizes)
    points_per_face: tuple[int, int] = (8, 10)
    label_channel: bool = False  # append the facet's predicted-label one-hot to xyz (the thesis used xyz)
    jitter_shift: float = 0.1
    jitter_scale: tuple[float, float] = (0.9, 1.1)
    random_flip: bool = True  # mirror y -> -y in the frustum frame (the original's flip), heading -> -heading
    depth_shift: float = 0.05  # std of a vertical shift as a fraction of the centre distance, clipped at +-4 std
    min_points: int = 16  # frustums with fewer points in the box are skipped
    split: str = "train"  # images to train on ("all": every image; a missing split is an error)
    max_seconds: float | None = None  # wall-clock budget; training stops after the batch that passes it
    threads: int = 2
    device: str | None = None  # None: CUDA when available

    def to_dict(self) -> dict:
        d = asdict(self)
        d["points_per_face"] = list(self.points_per_face)
        d["jitter_scale"] = list(self.jitter_scale)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        for k in ("points_per_face", "jitter_scale"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


@dataclass
class FrustumSource:
    """One annotated box: image, class index, colony, its candidate points and its true obb (world)."""

    image_id: int
    box: np.ndarray  # (4,) xyxy px
    class_index: int  # position in the vocabulary
    colony_id: int
    cand_index: np.ndarray  # (M,) int64 cloud points in the box's jitter envelope
    cand_uv: np.ndarray  # (M, 2) float32 their pixels
    center: np.ndarray  # (3,) obb centre, world
    heading: float  # obb heading about +z, world
    size: np.ndarray  # (3,) l, w, h


@dataclass
class TrainingSet:
    cloud: PointCloud
    point_colony: np.ndarray  # (P,) int64 true colony of every point (-1 substrate)
    label_index: np.ndarray | None  # (P,) label channel per point, when label_channel
    sources: list[FrustumSource]
    class_ids: list[int]
    class_names: list[str]
    mean_sizes: np.ndarray  # (K, 3)
    skipped: dict = field(default_factory=dict)
    image_names: list[str] = field(default_factory=list)  # file names of the images the sources come from


@dataclass
class Batch:
    points: torch.Tensor  # (B, N, C)
    one_hot: torch.Tensor  # (B, K)
    targets: BoxTargets


@dataclass
class TrainResult:
    checkpoint: Path
    epochs_done: int
    samples_seen: int
    frustums_per_second: float  # optimisation steps only (forward, loss, backward, Adam)
    frustums_per_second_total: float  # including frustum extraction and augmentation
    seconds: float
    history: list[dict]
    stopped: str  # "done", "budget" or "cancelled"
    n_train_frustums: int


def class_mean_sizes(truth, class_ids: list[int], colony_ids: set[int] | None = None) -> np.ndarray:
    """(K, 3) mean obb size [l, w, h] per class over the training colonies; a class without any falls
    back to all its true colonies, then to the mean over all colonies."""
    cols = truth.colonies
    sizes = np.array([c["obb"]["size"] for c in cols], dtype=np.float64).reshape(-1, 3)
    cls = np.array([int(c["class_id"]) for c in cols], dtype=np.int64)
    ids = np.array([int(c["id"]) for c in cols], dtype=np.int64)
    used = np.isin(ids, list(colony_ids)) if colony_ids else np.ones(len(ids), dtype=bool)
    overall = sizes.mean(axis=0) if len(sizes) else np.ones(3)
    out = np.empty((len(class_ids), 3))
    for k, c in enumerate(class_ids):
        m = (cls == c) & used
        if not m.any():
            m = cls == c
        out[k] = sizes[m].mean(axis=0) if m.any() else overall
    return np.maximum(out, 1e-3)


def prepare_training_set(survey, cfg: TrainConfig, class_ids: list[int] | None = None,
                         mean_sizes: np.ndarray | None = None, progress: ProgressFn | None = None,
                         should_cancel: CancelFn | None = None) -> TrainingSet:
    """Sample the cloud and collect every annotated box of a true colony with its candidate points."""
    if survey.truth is None:
        raise InputError(survey.root, "truth", "training Frustum PointNet needs truth/ (face_colony.npy, colonies.json)")
    if survey.annotations is None:
        raise InputError(survey.root, "annotations.json", "training needs annotated 2D boxes with colony_id")
    vocab = survey.vocabulary
    class_ids = list(class_ids or vocab.ids)
    class_names = [vocab.name(c) for c in class_ids]
    cindex = {c: k for k, c in enumerate(class_ids)}
    truth = survey.truth
    colonies = truth.colony_by_id()
    cloud = mesh_point_cloud(survey.mesh, cfg.points_per_face, seed=cfg.seed)
    point_colony = cloud.face_values(truth.face_colony, fill=-1)
    label_index = point_label_index(cloud, survey.mesh.face_labels, class_ids) if cfg.label_channel else None
    if cfg.split != "all" and not survey.split.get(cfg.split):
        raise InputError(survey.root / "split.json", cfg.split,
                         f"no '{cfg.split}' split: upload a split, or train on every image with split 'all' "
                         "(evaluation on this survey is then in-sample)")
    image_ids = set(survey.image_ids(cfg.split))
    by_image: dict[int, list[dict]] = {}
    skipped = {"no_colony": 0, "unknown_class": 0, "no_camera": 0}
    for a in survey.annotations.annotations:
        iid = int(a["image_id"])
        if iid not in image_ids:
            continue
        if iid not in survey.images:
            skipped["no_camera"] += 1
            continue
        cid = int(a.get("colony_id", -1))
        if cid not in colonies:
            skipped["no_colony"] += 1
            continue
        if int(a["category_id"]) not in cindex:
            skipped["unknown_class"] += 1
            continue
        by_image.setdefault(iid, []).append(a)
    sources: list[FrustumSource] = []
    items = sorted(by_image.items())
    for n, (iid, anns) in enumerate(items):
        if should_cancel is not None and should_cancel():
            break
        cam = survey.camera(iid)
        boxes = np.array([[b[0], b[1], b[0] + b[2], b[1] + b[3]] for b in (a["bbox"] for a in anns)], dtype=np.float64)
        env = np.stack([jitter_envelope(b, cfg.jitter_shift, cfg.jitter_scale[1]) for b in boxes])
        pad = float(max(0.0, -env[:, :2].min(), (env[:, 2] - cam.width).max(), (env[:, 3] - cam.height).max()))
        proj = project_cloud(cam, cloud.points, pad=pad)
        for a, b, e in zip(anns, boxes, env):
            m = proj.inside(e)
            col = colonies[int(a["colony_id"])]
            obb = col["obb"]
            sources.append(FrustumSource(
                image_id=iid, box=b, class_index=cindex[int(a["category_id"])], colony_id=int(a["colony_id"]),
                cand_index=proj.index[m], cand_uv=proj.uv[m].astype(np.float32),
                center=np.asarray(obb["center"], dtype=np.float64), heading=float(obb["heading"]),
                size=np.asarray(obb["size"], dtype=np.float64)))
        if progress is not None:
            progress((n + 1) / max(len(items), 1), f"projecting the cloud into training image {n + 1}/{len(items)}")
    if mean_sizes is None:
        mean_sizes = class_mean_sizes(truth, class_ids, {s.colony_id for s in sources})
    names = sorted({survey.images[s.image_id].file_name for s in sources})
    return TrainingSet(cloud, point_colony, label_index, sources, class_ids, class_names,
                       np.asarray(mean_sizes, dtype=np.float64), skipped, names)


def canonical_heading(h: np.ndarray) -> np.ndarray:
    """Box headings folded into [-pi/2, pi/2): a box turned by pi is the same box, so the heading-bin
    target is made unique (the corner loss's flip handles the rest)."""
    return wrap_angle(2.0 * np.asarray(h, dtype=np.float64)) / 2.0


def sample_frustums(ts: TrainingSet, order: np.ndarray, survey, cfg: TrainConfig, rng: np.random.Generator,
                    augment: bool = True) -> list[tuple[np.ndarray, np.ndarray, dict]]:
    """Frustums of the sources `order`: [(features (N, C) f32, seg (N,) i64, target dict)], skipping boxes
    with fewer than cfg.min_points points. Targets: center (3,), heading (rad, frame), size (3,), class_index."""
    builder = FrustumBuilder(ts.cloud, cfg.n_points, ts.label_index, 1 + len(ts.class_ids) if cfg.label_channel else 0)
    out = []
    for k in order:
        s = ts.sources[int(k)]
        box = jitter_boxes(s.box[None], rng, cfg.jitter_shift, cfg.jitter_scale)[0] if augment else s.box
        uv = s.cand_uv
        inside = (uv[:, 0] >= box[0]) & (uv[:, 0] <= box[2]) & (uv[:, 1] >= box[1]) & (uv[:, 1] <= box[3])
        if augment and inside.sum() < cfg.min_points:  # a jitter that lost the object: use the true box
            box = s.box
            inside = (uv[:, 0] >= box[0]) & (uv[:, 0] <= box[2]) & (uv[:, 1] >= box[1]) & (uv[:, 1] <= box[3])
        idx = s.cand_index[inside]
        if len(idx) < cfg.min_points:
            continue
        cam = survey.camera(s.image_id)
        rots, origins = frustum_poses(cam, 0.5 * (box[None, :2] + box[None, 2:]))
        rot, origin = rots[0], origins[0]
        chosen = idx[resample(len(idx), cfg.n_points, rng)]
        feats = builder.features(chosen, rot, origin)
        seg = (ts.point_colony[chosen] == s.colony_id).astype(np.int64)
        center = to_frame(s.center[None], rot, origin)[0]
        heading = s.heading - frame_azimuth(rot)
        if augment and cfg.random_flip and rng.random() < 0.5:
            feats[:, 1] *= -1.0
            center[1] *= -1.0
            heading = -heading
        if augment and cfg.depth_shift > 0:
            # A vertical shift of the whole frustum (the original shifts along its depth axis, which is
            # vertical here); the official code's clip made its shift a constant 0.8 x distance.
            dz = float(np.linalg.norm(center)) * float(np.clip(rng.normal(0.0, cfg.depth_shift),
                                                                -4 * cfg.depth_shift, 4 * cfg.depth_shift))
            feats[:, 2] += dz
            center[2] += dz
        out.append((feats, seg, {"center": center, "heading": float(canonical_heading(heading)),
                                 "size": s.size, "class_index": s.class_index}))
    return out


def collate(samples: list[tuple[np.ndarray, np.ndarray, dict]], n_classes: int, mean_sizes: np.ndarray,
            n_heading_bins: int, device: torch.device) -> Batch:
    feats = torch.from_numpy(np.stack([s[0] for s in samples]))
    seg = torch.from_numpy(np.stack([s[1] for s in samples]))
    cls = np.array([s[2]["class_index"] for s in samples], dtype=np.int64)
    center = np.stack([s[2]["center"] for s in samples])
    hc, hr = angle_to_class(np.array([s[2]["heading"] for s in samples]), n_heading_bins)
    sc, sr = size_to_class(np.stack([s[2]["size"] for s in samples]), cls, mean_sizes)
    one_hot = torch.zeros(len(samples), n_classes)
    one_hot[torch.arange(len(samples)), torch.from_numpy(cls)] = 1.0
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    t = BoxTargets(seg, f32(center), torch.from_numpy(hc), f32(hr), torch.from_numpy(sc), f32(sr))
    return Batch(feats.to(device), one_hot.to(device), t.to(device))


def train_step(model: FrustumPointNetV1, opt: torch.optim.Optimizer, batch: Batch, n_heading_bins: int
               ) -> dict[str, float]:
    """One optimisation step; returns the loss terms and the segmentation accuracy as floats."""
    model.train()
    out = model(batch.points, batch.one_hot)
    loss, terms = frustum_pointnet_loss(out, batch.targets, model.mean_sizes, n_heading_bins)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    res = {k: float(v.detach()) for k, v in terms.items()}
    res["seg_acc"] = float((out["mask"] == (batch.targets.seg > 0)).float().mean())
    return res


def train(survey, out: str | Path, cfg: TrainConfig = TrainConfig(), resume: bool = False,
          progress: ProgressFn | None = None, should_cancel: CancelFn | None = None,
          show_bar: bool = True) -> TrainResult:
    """Train (or resume training of) Frustum PointNet v1 on `survey`, writing the checkpoint `out` after
    every epoch and when stopped by the budget or by should_cancel()."""
    from tqdm import tqdm

    out = Path(out)
    prog = progress or (lambda f, m: None)
    cancel = should_cancel or (lambda: False)
    torch.set_num_threads(max(1, int(cfg.threads)))
    device = resolve_device(cfg.device)
    state = None
    start_epoch, samples_seen, history = 0, 0, []
    mean_sizes = None
    class_ids = None
    prior_images: set[str] = set()
    if resume and out.exists():
        _, meta0, state = load_checkpoint(out)
        saved = TrainConfig.from_dict(meta0.train_config)
        # The data-shaping options must match the checkpoint; epochs, budget, lr and device may change.
        for k in ("n_points", "n_object_points", "n_heading_bins", "width", "label_channel", "seed", "points_per_face"):
            setattr(cfg, k, getattr(saved, k))
        start_epoch, samples_seen, history = meta0.epoch, meta0.samples_seen, meta0.history
        mean_sizes, class_ids = meta0.mean_sizes, meta0.class_ids
        prior_images = set(meta0.train_images or [])
    t_prep = time.perf_counter()
    ts = prepare_training_set(survey, cfg, class_ids, mean_sizes, lambda f, m: prog(0.05 * f, m), cancel)
    if cancel():  # cancelled while projecting: nothing new to save
        return TrainResult(checkpoint=out, epochs_done=start_epoch, samples_seen=samples_seen, frustums_per_second=0.0,
                           frustums_per_second_total=0.0, seconds=time.perf_counter() - t_prep, history=history,
                           stopped="cancelled", n_train_frustums=len(ts.sources))
    if not ts.sources:
        raise InputError(survey.root, "annotations.json", "no annotated box names a true colony in the training images")
    k = len(ts.class_ids)
    n_channels = 3 + (1 + k if cfg.label_channel else 0)
    mcfg = ModelConfig(n_classes=k, n_channels=n_channels, n_heading_bins=cfg.n_heading_bins,
                       n_points=cfg.n_points, n_object_points=cfg.n_object_points, width=cfg.width)
    torch.manual_seed(cfg.seed)
    model = FrustumPointNetV1(mcfg, ts.mean_sizes).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, cfg.lr_step_epochs), gamma=cfg.lr_gamma)
    if state is not None:
        model.load_state_dict(state["model"])
        if state.get("optimizer"):
            opt.load_state_dict(state["optimizer"])
            for g in opt.param_groups:  # a new --lr applies from the resumed epoch on
                g["initial_lr"] = cfg.lr
        if state.get("scheduler"):
            sched.load_state_dict(state["scheduler"])
    prep_s = time.perf_counter() - t_prep

    def meta(epoch: int) -> CheckpointMeta:
        return CheckpointMeta(config=mcfg, class_ids=ts.class_ids, class_names=ts.class_names,
                              mean_sizes=ts.mean_sizes, frame=dict(FRAME_DEFINITION), label_channel=cfg.label_channel,
                              epoch=epoch, samples_seen=samples_seen, train_config=cfg.to_dict(), history=history,
                              train_images=sorted(prior_images | set(ts.image_names)))

    t0 = time.perf_counter()
    train_s, loop_s, trained = 0.0, 0.0, 0
    stopped = "done"
    epoch = start_epoch
    n_batches = math.ceil(len(ts.sources) / cfg.batch_size)
    total_batches = max(1, (cfg.epochs - start_epoch) * n_batches)
    done_batches = 0
    while epoch < cfg.epochs and stopped == "done":
        rng = np.random.default_rng([cfg.seed, epoch])
        torch.manual_seed(cfg.seed * 100_003 + epoch)
        order = rng.permutation(len(ts.sources))
        sums: dict[str, float] = {}
        n_seen, step_s = 0, 0.0
        tl = time.perf_counter()
        bar = tqdm(range(n_batches), desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not show_bar, leave=False)
        for b in bar:
            sel = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
            samples = sample_frustums(ts, sel, survey, cfg, rng)
            done_batches += 1
            if len(samples) < 2:  # BatchNorm needs two samples
                continue
            tb = time.perf_counter()
            model.set_bn_momentum(bn_momentum(samples_seen))
            batch = collate(samples, k, ts.mean_sizes, cfg.n_heading_bins, device)
            terms = train_step(model, opt, batch, cfg.n_heading_bins)
            step_s += time.perf_counter() - tb
            trained += len(samples)
            samples_seen += len(samples)
            n_seen += len(samples)
            for key, v in terms.items():
                sums[key] = sums.get(key, 0.0) + v * len(samples)
            bar.set_postfix(loss=f"{terms['total']:.2f}", seg=f"{terms['seg_acc']:.2f}")
            frac = done_batches / total_batches
            if cfg.max_seconds:  # under a budget the clock is the better measure of progress
                frac = max(frac, (time.perf_counter() - t0 + prep_s) / cfg.max_seconds)
            prog(0.05 + 0.95 * min(frac, 1.0),
                 f"epoch {epoch + 1}/{cfg.epochs} batch {b + 1}/{n_batches} loss {terms['total']:.3f}")
            if cancel():
                stopped = "cancelled"
                break
            if cfg.max_seconds is not None and time.perf_counter() - t0 + prep_s > cfg.max_seconds:
                stopped = "budget"
                break
        bar.close()
        epoch_s = time.perf_counter() - tl
        loop_s += epoch_s
        train_s += step_s
        complete = stopped == "done"
        if complete:
            sched.step()
            epoch += 1
        if n_seen:
            history.append({"epoch": epoch if complete else epoch + 1, "complete": complete, "frustums": n_seen,
                            "lr": opt.param_groups[0]["lr"], "seconds": epoch_s, "step_seconds": step_s,
                            **{key: v / n_seen for key, v in sums.items()}})
        save_checkpoint(out, model, meta(epoch), opt, sched)
    if not history or epoch == start_epoch and stopped == "done":
        save_checkpoint(out, model, meta(epoch), opt, sched)
    prog(1.0, f"training {stopped}")
    return TrainResult(checkpoint=out, epochs_done=epoch, samples_seen=samples_seen,
                       frustums_per_second=trained / train_s if train_s > 0 else 0.0,
                       frustums_per_second_total=trained / loop_s if loop_s > 0 else 0.0,
                       seconds=time.perf_counter() - t0 + prep_s, history=history, stopped=stopped,
                       n_train_frustums=len(ts.sources))


def train_fpointnet(survey, out: str | Path, progress: ProgressFn | None = None,
                    should_cancel: CancelFn | None = None, resume: bool = False, show_bar: bool = False,
                    **config) -> TrainResult:
    """The job worker's entry point: `train` with TrainConfig fields as keyword arguments (a job's
    params["config"]); unknown fields raise InputError. No progress bar by default."""
    unknown = sorted(set(config) - set(TrainConfig.__dataclass_fields__))
    if unknown:
        raise InputError("config", ", ".join(unknown),
                         f"unknown Frustum PointNet training option(s); known: {', '.join(TrainConfig.__dataclass_fields__)}")
    try:
        cfg = TrainConfig.from_dict(config)
    except (TypeError, ValueError) as exc:
        raise InputError("config", "fpointnet", f"invalid training options: {exc}") from exc
    return train(survey, out, cfg, resume=resume, progress=progress, should_cancel=should_cancel, show_bar=show_bar)
