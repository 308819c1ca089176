"""Training loop: survey COCO boxes -> checkpoint per epoch, resumable, reproducible from the seed.

Reproducibility and exact resume rest on three rules:
- the learning rate is a pure function of the global iteration (LambdaLR over iterations);
- at the start of epoch e the torch RNG is reseeded from (seed, e) (the RPN/ROI samplers draw from it) and
  the image order is np.random.default_rng([seed, e]); augmentation uses default_rng([seed, e, index]);
- checkpoints are written at epoch ends only, with optimizer and scheduler state.
So resuming from the checkpoint of epoch e replays epochs e+1.. exactly as an uninterrupted run would.
DataLoader worker processes (`num_workers`) change nothing: the batch sampler (main process) hands them
(epoch, index) keys, and augmentation depends on those alone.

Starting weights (`weights`, core/detection/pretrained.py): coco | imagenet | none | a file | auto (coco
when torchvision's file is in the hub cache, else none). Pretrained models fine-tune: half the scratch
learning rate, warm-up, torchvision's three trainable trunk stages (conv1 and layer1 stay frozen), an
optional fully frozen trunk for the first `freeze_backbone_epochs` epochs or for all of them.
On CUDA: automatic mixed precision (float16 autocast + GradScaler) and, with batch_size None, the batch
size that fits the GPU's free memory (`probe_batch_size`).
"""
from __future__ import annotations

import math
import multiprocessing
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Annotated, Callable

import cv2
import numpy as np
import torch
from annotated_types import Ge, Gt
from tqdm import tqdm

from core.errors import Cancelled, InputError  # noqa: F401 - Cancelled re-exported for callers
from core.params import Doc, OneOf, check_fields
from core.vocabulary import Vocabulary

from .checkpoint import (
    FORMAT, checkpoint_vocabulary, check_vocabulary, load_checkpoint, detector_device, save_checkpoint,
    vocabulary_dict,
)
from .data import AugmentConfig, DetectionDataset, EpochBatches, LabelMap, collate, collect_targets
from .models import ARCHS, NORMS, AnchorConfig, ModelSpec, backbone_layer_count, build_model
from .pretrained import (
    SOURCES, WeightsReport, frozen_bn_eps, load_pretrained, missing_file_error, read_weights_file, resolve_auto,
    torchvision_file,
)
from .surveyview import SurveyLike, split_image_ids

ProgressFn = Callable[[float, str], None]
CancelFn = Callable[[], bool]
LogFn = Callable[[str], None]

# torchvision trains its pretrained detectors with the last three trunk stages trainable.
PRETRAINED_TRAINABLE_LAYERS = 3
MAX_AUTO_BATCH = 16


@dataclass
class TrainConfig:
    """How to train. `lr=None` picks 0.01 x batch/16 for SGD (the linear scaling rule) and 1e-4 for AdamW
    from scratch, half that when fine-tuning pretrained weights.

    weights: "coco" | "imagenet" | "none" | a file path | "auto" (resolved by train_detector; the
    checkpoint stores the resolved value). norm None: "frozen" (torchvision's layout) for pretrained
    weights, "group" from scratch. batch_size None: the largest that fits on CUDA (4 on the CPU).
    num_workers None: DataLoader worker processes, 0 on the CPU (they would compete with the training
    threads), min(4, CPUs - 1) on CUDA. amp None: on for CUDA.
    """

    arch: Annotated[str, OneOf(ARCHS, "architecture")] = "retinanet_r50"
    epochs: Annotated[int, Ge(1)] = 12
    batch_size: Annotated[int | None, Ge(1)] = 4
    lr: Annotated[float | None, Gt(0), Doc("learning rate (None: see the class's docstring)")] = None
    optimizer: Annotated[str, OneOf(("sgd", "adamw"), "optimizer")] = "sgd"
    momentum: float = 0.9
    weight_decay: float = 1e-4
    schedule: Annotated[str, OneOf(("cosine", "step"), "schedule")] = "cosine"
    warmup_iters: Annotated[int, Ge(0), Doc("capped at a third of all iterations for short runs")] = 200
    warmup_factor: float = 0.001
    step_milestones: Annotated[tuple[float, ...], Doc("fractions of all iterations, for 'step'")] = (0.67, 0.89)
    step_gamma: float = 0.1
    min_lr_factor: Annotated[float, Doc("cosine floor, as a fraction of lr")] = 0.01
    grad_clip: float = 10.0
    min_size: Annotated[int, Ge(1), Doc("pixels")] = 800
    max_size: Annotated[int, Ge(1), Doc("pixels")] = 1333
    norm: Annotated[str | None, OneOf(NORMS, "normalisation")] = None
    weights: str = "auto"
    trainable_backbone_layers: Annotated[int | None, Ge(0), Doc(
        "torchvision's meaning, at most the arch's stage count; None: 3 pretrained, all from scratch")] = None
    freeze_backbone: Annotated[bool, Doc(
        "the whole trunk frozen for the entire run (FPN and heads train)")] = False
    freeze_backbone_epochs: Annotated[int, Ge(0), Doc(
        "the whole trunk frozen for the first N epochs, then as above")] = 0
    amp: bool | None = None
    num_workers: Annotated[int | None, Ge(0)] = None
    anchors: AnchorConfig | None = None
    model_extra: dict = field(default_factory=dict)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    seed: int = 0
    split: str = "train"
    max_iterations: Annotated[int | None, Doc(
        "cut the schedule short (benches with a time budget); None = all epochs")] = None
    # > 1 for runs of one-batch epochs, where writing ~340 MB (fasterrcnn_r18 with AdamW state) each batch
    # would dominate
    checkpoint_every: Annotated[int, Ge(1), Doc(
        "epochs between checkpoints (the last one is always written)")] = 1

    @property
    def pretrained(self) -> bool:
        return self.weights not in ("none", "auto")

    def resolved_lr(self) -> float:
        if self.lr is not None:
            return float(self.lr)
        scale = 0.5 if self.pretrained else 1.0  # fine-tuning: do not wash out the pretrained features
        return scale * (0.01 * (self.batch_size or 4) / 16 if self.optimizer == "sgd" else 1e-4)

    def resolved_trainable_layers(self) -> int | None:
        if self.freeze_backbone:
            return 0
        if self.trainable_backbone_layers is not None:
            return int(self.trainable_backbone_layers)
        return PRETRAINED_TRAINABLE_LAYERS if self.norm == "frozen" else None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["anchors"] = self.anchors.to_dict() if self.anchors else None
        d["step_milestones"] = list(self.step_milestones)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        kw["anchors"] = AnchorConfig.from_dict(d["anchors"]) if d.get("anchors") else None
        kw["augment"] = AugmentConfig(**d.get("augment", {}))
        kw["step_milestones"] = tuple(d.get("step_milestones", (0.67, 0.89)))
        return cls(**kw)

    def validate(self) -> None:
        """The fields' own constraints (their annotations, core/params.py), then the rules between fields;
        InputError("arguments", field, problem)."""
        check_fields(self, "arguments")
        if self.weights in ("coco", "imagenet") and self.norm not in (None, "frozen"):
            raise InputError("arguments", "norm", f"{self.weights} weights need torchvision's 'frozen' layout, "
                             f"not {self.norm!r}")
        if self.weights == "none" and self.norm == "frozen":
            raise InputError("arguments", "norm", "'frozen' normalisation cannot train from scratch: use "
                             "'group' or 'batch', or pretrained weights")
        n_layers = backbone_layer_count(self.arch)
        if self.trainable_backbone_layers is not None and not int(self.trainable_backbone_layers) <= n_layers:
            raise InputError("arguments", "trainable_backbone_layers", f"0..{n_layers} for {self.arch}, not "
                             f"{self.trainable_backbone_layers}")


@dataclass
class TrainResult:
    checkpoint: Path
    epochs_done: int
    iterations_done: int
    history: list[dict]
    seconds: float
    model: torch.nn.Module | None = None  # the trained module (train mode), same weights as the checkpoint
    weights: WeightsReport | None = None
    batch_size: int = 0
    device: str = "cpu"
    amp: bool = False


def lr_factor(it: int, total: int, cfg: TrainConfig) -> float:
    """Multiplier of the base LR at global iteration `it` (0-based) of `total`: linear warmup, then cosine/step."""
    warm = min(cfg.warmup_iters, max(total // 3, 1))
    if it < warm:
        a = it / warm
        base = cfg.warmup_factor * (1 - a) + a
    else:
        base = 1.0
    if cfg.schedule == "cosine":
        t = min(max(it - warm, 0) / max(total - warm, 1), 1.0)
        decay = cfg.min_lr_factor + (1 - cfg.min_lr_factor) * 0.5 * (1 + math.cos(math.pi * t))
    else:
        decay = cfg.step_gamma ** sum(it >= m * total for m in cfg.step_milestones)
    return base * decay


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    # No weight decay on norm and bias parameters: standard for detectors trained from scratch.
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.resolved_lr(), momentum=cfg.momentum)
    return torch.optim.AdamW(groups, lr=cfg.resolved_lr())


def _epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


def resolve_weights(config: TrainConfig, vocabulary: Vocabulary, log: LogFn | None = None) -> tuple[TrainConfig, dict]:
    """`config` with weights, arch, norm and model knobs made concrete for its weights source, and how to
    load them: {"source": coco|imagenet|none|path, "path": Path | None, "reset_class_head": bool}.

    auto -> coco when torchvision's file is in the hub cache, else none (one line to `log` either way).
    A reeflift checkpoint as the source brings its own arch (must equal config.arch), layout and anchors;
    its class head is kept only when its vocabulary is the survey's.
    """
    cfg = TrainConfig.from_dict(config.to_dict())
    if cfg.arch not in ARCHS:
        cfg.validate()
    if cfg.weights == "auto":
        cfg.weights, line = resolve_auto(cfg.arch)
        if log is not None:
            log(line)
    plan: dict = {"source": cfg.weights, "path": None, "reset_class_head": True}
    if cfg.weights in SOURCES:
        if cfg.pretrained:
            cached = torchvision_file(cfg.weights, cfg.arch)
            if cached is None:
                raise InputError("arguments", "weights", f"torchvision publishes no {cfg.weights} weights for "
                                 f"{cfg.arch}; use imagenet, none or a file")
            if not cached.is_file():  # said now, before any image is read
                raise missing_file_error(cached, cfg.weights, cfg.arch)
            cfg.norm = cfg.norm or "frozen"
            eps = frozen_bn_eps(cfg.weights, cfg.arch)
            if eps is not None:
                cfg.model_extra = {**cfg.model_extra, "frozen_bn_eps": eps}
        else:
            cfg.norm = cfg.norm or "group"
        return cfg, plan
    path = Path(cfg.weights)
    obj = read_weights_file(path)
    plan.update(source="path", path=path)
    if obj.get("format") == FORMAT:  # a reeflift detector checkpoint
        try:
            spec = ModelSpec.from_dict(obj["spec"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(path, "spec", f"unreadable model description: {exc}") from exc
        if spec.arch != cfg.arch:
            raise InputError(path, "spec.arch", f"the checkpoint is a {spec.arch}, not the {cfg.arch} asked for: "
                             f"pass --arch {spec.arch}")
        cfg.norm = spec.norm
        cfg.anchors = cfg.anchors or spec.anchors
        cfg.model_extra = {**spec.extra, **cfg.model_extra}
        theirs = checkpoint_vocabulary(obj, path)
        same = list(zip(theirs.ids, theirs.names)) == list(zip(vocabulary.ids, vocabulary.names))
        plan["reset_class_head"] = not same
    else:  # a torchvision state dict: torchvision's layout
        cfg.norm = cfg.norm or "frozen"
        eps = frozen_bn_eps("path", cfg.arch, path)
        if eps is not None:
            cfg.model_extra = {**cfg.model_extra, "frozen_bn_eps": eps}
    cfg.weights = str(path.resolve())
    return cfg, plan


def fit_batch_size(peak_one: int, peak_two: int, budget: int, cap: int) -> int:
    """The largest batch whose memory fits `budget` bytes, from the peak memory (bytes above the model's
    own) of one training step at batch 1 and at batch 2: linear in the batch, clamped to 1..cap."""
    per_image = max(int(peak_two) - int(peak_one), 1)
    fixed = max(int(peak_one) - per_image, 0)
    return int(min(max((int(budget) - fixed) // per_image, 1), max(int(cap), 1)))


def probe_batch_size(model: torch.nn.Module, dataset: DetectionDataset, optimizer_name: str,
                     device: torch.device, amp: bool, cap: int = MAX_AUTO_BATCH) -> int:
    """CUDA only: time two training steps' memory (batch 1 and 2, on the largest images) and pick the
    batch that fills 85 % of the free GPU memory, less the optimizer's state; one step at that size
    confirms it (x 3/4 on out-of-memory). The model's weights and statistics are restored afterwards."""
    saved = {k: v.detach().clone() for k, v in model.state_dict().items()}
    largest = sorted(range(len(dataset)), key=lambda i: -dataset._size_bytes(dataset.image_ids[i]))

    def peak(b: int) -> int:
        model.zero_grad(set_to_none=True)
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        images, tgts, _ = collate([dataset[(0, largest[i % len(largest)])] for i in range(b)])
        images = [im.to(device) for im in images]
        tgts = [{k: v.to(device) for k, v in t.items()} for t in tgts]
        with torch.autocast(device_type="cuda", dtype=torch.float16, enabled=amp):
            loss = sum(model(images, tgts).values())
        loss.backward()
        del loss, images, tgts
        model.zero_grad(set_to_none=True)
        return torch.cuda.max_memory_allocated(device) - base

    try:
        p1 = peak(1)
        try:
            p2 = peak(2)
        except torch.cuda.OutOfMemoryError:
            return 1
        free, _ = torch.cuda.mem_get_info(device)
        n_params = sum(p.numel() * p.element_size() for p in model.parameters() if p.requires_grad)
        state = n_params * (2 if optimizer_name == "adamw" else 1)
        b = fit_batch_size(p1, p2, int(0.85 * free) - state, min(cap, len(dataset)))
        while b > 2:
            try:
                peak(b)
                break
            except torch.cuda.OutOfMemoryError:
                b = max(2, b * 3 // 4)
        return b
    finally:
        model.zero_grad(set_to_none=True)
        model.load_state_dict(saved)
        torch.cuda.empty_cache()


def _auto_workers(device: torch.device) -> int:
    # a daemonic process (a Celery prefork child) may not start processes of its own: load in-process there
    if device.type != "cuda" or multiprocessing.current_process().daemon:
        return 0
    return max(0, min(4, (os.cpu_count() or 1) - 1))


def _starting_config(survey: SurveyLike, config: TrainConfig, resume: str | Path | None,
                     log: LogFn | None) -> tuple[TrainConfig, dict | None, dict | None]:
    """The config a run trains with, the checkpoint state it resumes (None for a new run) and, for a new run,
    the plan for its starting weights (`resolve_weights`). A resumed run takes its checkpoint's own config, so
    the schedule is the one that was planned."""
    if resume is None:
        config, plan = resolve_weights(config, survey.vocabulary, log)
        return config, None, plan
    state = load_checkpoint(resume)
    check_vocabulary(checkpoint_vocabulary(state, resume), survey.vocabulary, resume)
    try:
        config = TrainConfig.from_dict(state["train"]["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(resume, "train.config", f"checkpoint has no resumable training state: {exc}") from exc
    if config.norm is None:  # checkpoints from before the layouts were named
        config.norm = str(state["spec"].get("norm", "group"))
    if config.weights == "auto":
        config.weights = str((state["train"].get("weights") or {}).get("source", "none"))
    return config, state, None


def plan_schedule(n_images: int, config: TrainConfig) -> tuple[int, int, int]:
    """(iterations per epoch, total iterations, epochs) for `n_images` training images at `config.batch_size`."""
    iters_per_epoch = math.ceil(n_images / config.batch_size)
    total = iters_per_epoch * config.epochs
    if config.max_iterations is not None:
        # The whole schedule (warmup, cosine) is planned over the shortened run, not cut off mid-way.
        total = max(1, min(total, int(config.max_iterations)))
    return iters_per_epoch, total, math.ceil(total / iters_per_epoch)


def _restore_training(state: dict, resume: str | Path, total: int, model: torch.nn.Module,
                      optimizer: torch.optim.Optimizer, scheduler, scaler) -> tuple[int, list[dict]]:
    """Load a checkpoint's model and optimiser state; returns (epochs done, loss history)."""
    tr = state["train"]
    try:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(tr["optimizer"])
        scheduler.load_state_dict(tr["scheduler"])
        if tr.get("scaler"):
            scaler.load_state_dict(tr["scaler"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise InputError(resume, "train", f"cannot restore the training state: {exc}") from exc
    if int(tr.get("total_iterations", total)) != total:
        raise InputError(resume, "train", f"the checkpoint planned {tr['total_iterations']} iterations; this "
                         f"survey's split gives {total}: resume on the survey it was trained on")
    return int(tr["epochs_done"]), list(tr.get("history", []))


def _optimisation_step(model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler, scaler, images: list,
                       targets: list[dict], dev: torch.device, use_amp: bool, grad_clip: float,
                       where: str) -> tuple[dict, torch.Tensor, float]:
    """One batch: forward, loss, backward, step. Returns (loss components, total loss, the learning rate used)."""
    images = [im.to(dev, non_blocking=True) for im in images]
    targets = [{k: v.to(dev) for k, v in t.items()} for t in targets]
    with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=use_amp):
        losses = model(images, targets)
    loss = sum(losses.values())
    if not torch.isfinite(loss):
        raise FloatingPointError(f"loss became {loss.item()} at {where}: lower the learning rate "
                                 f"(now {scheduler.get_last_lr()[0]:.3g})")
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    if grad_clip > 0:
        scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    scaler.step(optimizer)
    scaler.update()
    lr_now = scheduler.get_last_lr()[0]
    scheduler.step()
    return losses, loss, lr_now


def train_detector(
    survey: SurveyLike,
    config: TrainConfig,
    out: str | Path,
    resume: str | Path | None = None,
    device: str | torch.device | None = None,
    progress: ProgressFn | None = None,
    should_cancel: CancelFn | None = None,
    show_progress_bar: bool = True,
    time_budget_s: float | None = None,
    log: LogFn | None = None,
) -> TrainResult:
    """Train on the survey's `config.split` images; write `out` after every `config.checkpoint_every`-th epoch
    (default: every epoch) and the last.

    resume: a checkpoint from an earlier run: its stored config replaces `config` entirely (so the
    schedule is the one that was planned), and training continues after its last completed epoch.
    device: None / "auto" (CUDA when present), "cpu", "cuda".
    time_budget_s: stop after the first epoch that ends past this many seconds (for benches).
    progress(fraction, message) is called after every batch; should_cancel() is checked before every
    batch and raises `Cancelled`; log(line) gets the decisions made (weights, batch size, device).
    """
    t_start = time.perf_counter()
    out = Path(out)
    config, state, plan = _starting_config(survey, config, resume, log)
    config.validate()
    dev = detector_device(device)
    use_amp = dev.type == "cuda" and config.amp is not False
    if config.amp and dev.type != "cuda" and log is not None:
        log("amp: off (mixed precision needs CUDA)")
    workers = _auto_workers(dev) if config.num_workers is None else int(config.num_workers)

    targets = collect_targets(survey)
    image_ids = split_image_ids(survey, config.split)
    label_map = LabelMap(survey.vocabulary)
    dataset = DetectionDataset(survey, image_ids, targets, label_map, config.min_size, config.max_size,
                               augment=config.augment, seed=config.seed, cache_bytes=(2 << 30) // max(workers, 1))
    n = len(dataset)

    spec = ModelSpec(arch=config.arch, num_classes=len(survey.vocabulary), min_size=config.min_size,
                     max_size=config.max_size, anchors=config.anchors, norm=config.norm, extra=dict(config.model_extra))
    torch.manual_seed(config.seed)
    model = build_model(spec, trainable_backbone_layers=config.resolved_trainable_layers())
    if state is not None:
        weights = WeightsReport.from_dict(state["train"].get("weights"))
    elif plan["source"] == "none":
        weights = WeightsReport(source="none")
    else:
        weights = load_pretrained(model, config.arch, plan["source"], plan["path"], plan["reset_class_head"])
        if log is not None:
            log(weights.summary())
    model.to(dev)
    if config.batch_size is None:
        config.batch_size = probe_batch_size(model, dataset, config.optimizer, dev, use_amp) if dev.type == "cuda" else 4
        if log is not None:
            log(f"batch size: {config.batch_size} images" + (" (fits the GPU's free memory)" if dev.type == "cuda" else ""))
    iters_per_epoch, total, epochs = plan_schedule(n, config)

    optimizer = make_optimizer(model, config)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda it: lr_factor(it, total, config))
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    # Trunk parameters that train (after torchvision's trainable-layer freeze): frozen entirely for the
    # first freeze_backbone_epochs epochs. They stay in the optimizer, so resume restores their state.
    trunk_trainable = [p for p in model.backbone.body.parameters() if p.requires_grad]
    history: list[dict] = []
    start_epoch = 0
    if state is not None:
        start_epoch, history = _restore_training(state, resume, total, model, optimizer, scheduler, scaler)
    image_names = [str(survey.images[i].file_name) for i in image_ids]

    def checkpoint_state(epochs_done: int, finished: bool) -> dict:
        return {
            "spec": spec.to_dict(),
            "vocabulary": vocabulary_dict(survey.vocabulary),
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "train": {
                "config": config.to_dict(),
                "epochs_done": epochs_done,
                "iterations_done": min(epochs_done * iters_per_epoch, total),
                "total_iterations": total,
                "seed": config.seed,
                "history": history,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "scaler": scaler.state_dict() if use_amp else {},
                "survey": str(survey.root),
                "n_train_images": n,
                "images": image_names,
                "weights": weights.to_dict(),
                "finished": finished,
            },
        }

    sampler = EpochBatches(n, config.batch_size, config.seed)
    if workers > 0:
        # Thread pools do not survive fork: a worker that reconfigures one waits forever on a lock a parent
        # thread held (seen in the full test suite). torch's worker loop already runs each worker on one
        # thread; OpenCV gets 0 threads (inline) before the workers fork, in parent and workers alike.
        cv2.setNumThreads(0)
    loader = torch.utils.data.DataLoader(
        dataset, batch_sampler=sampler, collate_fn=collate, num_workers=workers, persistent_workers=workers > 0,
        pin_memory=dev.type == "cuda")
    if log is not None and state is None:
        log(f"device: {dev}{' with mixed precision' if use_amp else ''}; {workers} data-loading worker processes")
    model.train()
    done_iters = start_epoch * iters_per_epoch
    saved_epoch = start_epoch
    bar = tqdm(total=total, initial=done_iters, desc=f"train {config.arch}", unit="it",
               disable=not show_progress_bar, dynamic_ncols=True)
    try:
        for epoch in range(start_epoch, epochs):
            t_epoch = time.perf_counter()
            torch.manual_seed(_epoch_seed(config.seed, epoch))
            dataset.set_epoch(epoch)
            for p in trunk_trainable:
                p.requires_grad_(epoch >= config.freeze_backbone_epochs)
            sums: dict[str, float] = {}
            n_batches = min(iters_per_epoch, total - epoch * iters_per_epoch)
            sampler.set_epoch(epoch, n_batches)
            batches = iter(loader)
            for b in range(n_batches):
                if should_cancel is not None and should_cancel():
                    raise Cancelled(f"training cancelled in epoch {epoch + 1}; {out} holds epoch {saved_epoch}")
                images, tgts, _ = next(batches)
                losses, loss, lr_now = _optimisation_step(model, optimizer, scheduler, scaler, images, tgts, dev,
                                                          use_amp, config.grad_clip, f"epoch {epoch + 1}, batch {b + 1}")
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
                done_iters += 1
                bar.update(1)
                bar.set_postfix(epoch=f"{epoch + 1}/{epochs}", loss=f"{float(loss.detach()):.3f}", lr=f"{lr_now:.2g}")
                if progress is not None:
                    progress(done_iters / total, f"epoch {epoch + 1}/{epochs} batch {b + 1}/{n_batches} "
                             f"loss {float(loss.detach()):.3f}")
            del batches
            means = {k: v / n_batches for k, v in sums.items()}
            history.append({"epoch": epoch + 1, "loss": means.pop("loss"), "components": means,
                            "lr": scheduler.get_last_lr()[0], "seconds": time.perf_counter() - t_epoch})
            finished = epoch + 1 == epochs
            if finished or (epoch + 1) % config.checkpoint_every == 0:
                save_checkpoint(out, checkpoint_state(epoch + 1, finished))
                saved_epoch = epoch + 1
            if time_budget_s is not None and time.perf_counter() - t_start > time_budget_s and not finished:
                if saved_epoch != epoch + 1:
                    save_checkpoint(out, checkpoint_state(epoch + 1, finished))
                break
    finally:
        bar.close()
        del loader  # persistent workers end here, not at interpreter exit
    for p in trunk_trainable:
        p.requires_grad_(True)
    return TrainResult(checkpoint=out, epochs_done=len(history) and history[-1]["epoch"],
                       iterations_done=done_iters, history=history, seconds=time.perf_counter() - t_start,
                       model=model, weights=weights, batch_size=int(config.batch_size), device=str(dev), amp=use_amp)
