"""Training loop: survey COCO boxes -> checkpoint per epoch, resumable, reproducible from the seed.

Reproducibility and exact resume rest on three rules:
- the learning rate is a pure function of the global iteration (LambdaLR over iterations);
- at the start of epoch e the torch RNG is reseeded from (seed, e) (the RPN/ROI samplers draw from it) and
  the image order is np.random.default_rng([seed, e]); augmentation uses default_rng([seed, e, index]);
- checkpoints are written at epoch ends only, with optimizer and scheduler state.
So resuming from the checkpoint of epoch e replays epochs e+1.. exactly as an uninterrupted run would.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from core.errors import Cancelled, InputError  # noqa: F401 - Cancelled re-exported for callers

from .checkpoint import (
    checkpoint_vocabulary, check_vocabulary, load_checkpoint, resolve_device, save_checkpoint, vocabulary_dict,
)
from .data import AugmentConfig, DetectionDataset, LabelMap, collate, collect_targets
from .models import ARCHS, AnchorConfig, ModelSpec, build_model
from .surveyview import SurveyLike, split_image_ids

ProgressFn = Callable[[float, str], None]
CancelFn = Callable[[], bool]


@dataclass
class TrainConfig:
    """How to train. `lr=None` picks 0.01 x batch/16 for SGD (the linear scaling rule) and 1e-4 for AdamW."""

    arch: str = "retinanet_r50"
    epochs: int = 12
    batch_size: int = 4
    lr: float | None = None
    optimizer: str = "sgd"  # "sgd" | "adamw"
    momentum: float = 0.9
    weight_decay: float = 1e-4
    schedule: str = "cosine"  # "cosine" | "step"
    warmup_iters: int = 200  # capped at a third of all iterations for short runs
    warmup_factor: float = 0.001
    step_milestones: tuple[float, ...] = (0.67, 0.89)  # fractions of all iterations, for "step"
    step_gamma: float = 0.1
    min_lr_factor: float = 0.01  # cosine floor, as a fraction of lr
    grad_clip: float = 10.0
    min_size: int = 800
    max_size: int = 1333
    norm: str = "group"
    anchors: AnchorConfig | None = None
    model_extra: dict = field(default_factory=dict)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    seed: int = 0
    split: str = "train"
    max_iterations: int | None = None  # cut the schedule short (benches with a time budget); None = all epochs
    checkpoint_every: int = 1  # epochs between checkpoints (the last one is always written): > 1 for runs of
    # one-batch epochs, where writing ~340 MB (fasterrcnn_r18 with AdamW state) each batch would dominate

    def resolved_lr(self) -> float:
        if self.lr is not None:
            return float(self.lr)
        return 0.01 * self.batch_size / 16 if self.optimizer == "sgd" else 1e-4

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
        if self.arch not in ARCHS:
            raise InputError("arguments", "arch", f"unknown architecture {self.arch!r}; choose one of {', '.join(ARCHS)}")
        for name in ("epochs", "batch_size", "min_size", "max_size", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise InputError("arguments", name, f"must be at least 1, not {getattr(self, name)}")
        if self.optimizer not in ("sgd", "adamw"):
            raise InputError("arguments", "optimizer", f"'sgd' or 'adamw', not {self.optimizer!r}")
        if self.schedule not in ("cosine", "step"):
            raise InputError("arguments", "schedule", f"'cosine' or 'step', not {self.schedule!r}")
        if not self.resolved_lr() > 0:
            raise InputError("arguments", "lr", "learning rate must be positive")


@dataclass
class TrainResult:
    checkpoint: Path
    epochs_done: int
    iterations_done: int
    history: list[dict]
    seconds: float
    model: torch.nn.Module | None = None  # the trained module (train mode), same weights as the checkpoint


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
) -> TrainResult:
    """Train on the survey's `config.split` images; write `out` after every `config.checkpoint_every`-th epoch
    (default: every epoch) and the last.

    resume: a checkpoint from an earlier run: its stored config replaces `config` entirely (so the
    schedule is the one that was planned), and training continues after its last completed epoch.
    time_budget_s: stop after the first epoch that ends past this many seconds (for benches).
    progress(fraction, message) is called after every batch; should_cancel() is checked before every
    batch and raises `Cancelled`.
    """
    t_start = time.perf_counter()
    out = Path(out)
    state = None
    if resume is not None:
        state = load_checkpoint(resume)
        check_vocabulary(checkpoint_vocabulary(state, resume), survey.vocabulary, resume)
        try:
            config = TrainConfig.from_dict(state["train"]["config"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(resume, "train.config", f"checkpoint has no resumable training state: {exc}") from exc
    config.validate()
    dev = resolve_device(device)

    targets = collect_targets(survey)
    image_ids = split_image_ids(survey, config.split)
    label_map = LabelMap(survey.vocabulary)
    dataset = DetectionDataset(survey, image_ids, targets, label_map, config.min_size, config.max_size,
                               augment=config.augment, seed=config.seed)
    n = len(dataset)
    iters_per_epoch = math.ceil(n / config.batch_size)
    total = iters_per_epoch * config.epochs
    if config.max_iterations is not None:
        # The whole schedule (warmup, cosine) is planned over the shortened run, not cut off mid-way.
        total = max(1, min(total, int(config.max_iterations)))
    epochs = math.ceil(total / iters_per_epoch)

    spec = ModelSpec(arch=config.arch, num_classes=len(survey.vocabulary), min_size=config.min_size,
                     max_size=config.max_size, anchors=config.anchors, norm=config.norm, extra=dict(config.model_extra))
    torch.manual_seed(config.seed)
    model = build_model(spec).to(dev)
    optimizer = make_optimizer(model, config)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda it: lr_factor(it, total, config))
    history: list[dict] = []
    start_epoch = 0
    if state is not None:
        tr = state["train"]
        try:
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(tr["optimizer"])
            scheduler.load_state_dict(tr["scheduler"])
        except (KeyError, RuntimeError, ValueError) as exc:
            raise InputError(resume, "train", f"cannot restore the training state: {exc}") from exc
        if int(tr.get("total_iterations", total)) != total:
            raise InputError(resume, "train", f"the checkpoint planned {tr['total_iterations']} iterations; this "
                             f"survey's split gives {total}: resume on the survey it was trained on")
        start_epoch = int(tr["epochs_done"])
        history = list(tr.get("history", []))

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
                "survey": str(survey.root),
                "n_train_images": n,
                "finished": finished,
            },
        }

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
            order = np.random.default_rng([config.seed, epoch]).permutation(n)
            sums: dict[str, float] = {}
            n_batches = min(iters_per_epoch, total - epoch * iters_per_epoch)
            for b in range(n_batches):
                if should_cancel is not None and should_cancel():
                    raise Cancelled(f"training cancelled in epoch {epoch + 1}; {out} holds epoch {saved_epoch}")
                images, tgts, _ = collate([dataset[int(i)] for i in order[b * config.batch_size:(b + 1) * config.batch_size]])
                images = [im.to(dev) for im in images]
                tgts = [{k: v.to(dev) for k, v in t.items()} for t in tgts]
                losses = model(images, tgts)
                loss = sum(losses.values())
                if not torch.isfinite(loss):
                    raise FloatingPointError(
                        f"loss became {loss.item()} at epoch {epoch + 1}, batch {b + 1}: lower the learning rate "
                        f"(now {scheduler.get_last_lr()[0]:.3g})")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if config.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                optimizer.step()
                lr_now = scheduler.get_last_lr()[0]
                scheduler.step()
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
                done_iters += 1
                bar.update(1)
                bar.set_postfix(epoch=f"{epoch + 1}/{epochs}", loss=f"{float(loss.detach()):.3f}", lr=f"{lr_now:.2g}")
                if progress is not None:
                    progress(done_iters / total, f"epoch {epoch + 1}/{epochs} batch {b + 1}/{n_batches} "
                             f"loss {float(loss.detach()):.3f}")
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
    return TrainResult(checkpoint=out, epochs_done=len(history) and history[-1]["epoch"],
                       iterations_done=done_iters, history=history, seconds=time.perf_counter() - t_start,
                       model=model)
