"""Detector checkpoints: one torch.save'd dict that holds everything `predict` and `resume` need.

Layout (all plain Python / tensors, so `torch.load(weights_only=True)` reads it):
    format: "reeflift-detector", version: 1
    spec: ModelSpec.to_dict()  (arch, num_classes, min_size, max_size, anchors, norm, extra)
    vocabulary: {"ids": [...], "names": [...]}  (model label k+1 is class ids[k])
    model: state_dict
    train: {"config", "epochs_done", "iterations_done", "total_iterations", "seed", "history",
            "optimizer", "scheduler", "scaler", "survey", "n_train_images", "finished",
            "images": [file names of the training images],
            "weights": pretrained.WeightsReport.to_dict() (source coco|imagenet|none|path, file, sha256, ...)}
    created, torch_version
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch
from torch import nn

from core.devices import resolve_device
from core.errors import InputError
from core.vocabulary import Vocabulary

from .data import LabelMap
from .models import ModelSpec, build_model
from core.io.torchfile import read_torch_file

FORMAT = "reeflift-detector"
VERSION = 1


@dataclass
class Detector:
    """A loaded detector: the module (eval mode, on `device`), its spec and vocabulary, the raw checkpoint."""

    model: nn.Module
    spec: ModelSpec
    vocabulary: Vocabulary
    label_map: LabelMap
    checkpoint: dict
    path: Path | None = None

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device


def vocabulary_dict(vocabulary: Vocabulary) -> dict:
    return {"ids": [int(i) for i in vocabulary.ids], "names": [str(n) for n in vocabulary.names]}


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write atomically (temp file + rename): an interrupted save never leaves a truncated checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = dict(state)
    state.setdefault("format", FORMAT)
    state.setdefault("version", VERSION)
    state["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    state["torch_version"] = str(torch.__version__)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict (tensors on the CPU). InputError naming the file when it is missing, truncated,
    corrupt, or not a reeflift detector checkpoint."""
    state = read_torch_file(path, "checkpoint")
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise InputError(path, "format", f"not a reeflift detector checkpoint (expected format {FORMAT!r})")
    if int(state.get("version", 0)) > VERSION:
        raise InputError(path, "version", f"checkpoint version {state['version']} is newer than this reeflift ({VERSION})")
    for key in ("spec", "vocabulary", "model"):
        if key not in state:
            raise InputError(path, key, "checkpoint lacks this entry")
    return state


def checkpoint_vocabulary(state: dict, path: str | Path = "checkpoint") -> Vocabulary:
    try:
        v = state["vocabulary"]
        return Vocabulary(ids=tuple(int(i) for i in v["ids"]), names=tuple(str(n) for n in v["names"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, "vocabulary", f"unreadable class vocabulary: {exc}") from exc


def check_vocabulary(trained: Vocabulary, survey: Vocabulary, path: str | Path) -> None:
    """InputError when the checkpoint's classes (ids and names, in order) differ from the survey's."""
    a = list(zip(trained.ids, trained.names))
    b = list(zip(survey.ids, survey.names))
    if a == b:
        return
    only_ckpt = [f"{i}:{n}" for i, n in a if (i, n) not in b]
    only_survey = [f"{i}:{n}" for i, n in b if (i, n) not in a]
    detail = []
    if only_ckpt:
        detail.append(f"only in the checkpoint: {', '.join(only_ckpt)}")
    if only_survey:
        detail.append(f"only in the survey: {', '.join(only_survey)}")
    if not detail:
        detail.append("same classes in a different order")
    raise InputError(
        path, "vocabulary",
        "the detector was trained on a different class vocabulary than the survey's (" + "; ".join(detail) + ")",
    )


def load_detector(
    path: str | Path, device: str | torch.device | None = None, vocabulary: Vocabulary | None = None
) -> Detector:
    """Rebuild the model from a checkpoint file alone. With `vocabulary`, check it matches (InputError)."""
    path = Path(path)
    state = load_checkpoint(path)
    return detector_from_state(state, device=device, vocabulary=vocabulary, path=path)


def detector_from_state(
    state: dict, device: str | torch.device | None = None, vocabulary: Vocabulary | None = None,
    path: Path | None = None,
) -> Detector:
    where = path or "checkpoint"
    try:
        spec = ModelSpec.from_dict(state["spec"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(where, "spec", f"unreadable model description: {exc}") from exc
    voc = checkpoint_vocabulary(state, where)
    if vocabulary is not None:
        check_vocabulary(voc, vocabulary, where)
    if spec.num_classes != len(voc):
        raise InputError(where, "spec", f"{spec.num_classes} model classes but {len(voc)} vocabulary classes")
    try:
        model = build_model(spec)
        model.load_state_dict(state["model"])
    except (RuntimeError, ValueError) as exc:
        raise InputError(where, "model", f"weights do not fit architecture {spec.arch}: {exc}") from exc
    model.to(detector_device(device)).eval()
    return Detector(model=model, spec=spec, vocabulary=voc, label_map=LabelMap(voc), checkpoint=state, path=path)


def detector_device(device: str | torch.device | None) -> torch.device:
    """core.devices.resolve_device; an automatic choice of the CPU also gives torch every core (its default
    is the physical-core count)."""
    dev = resolve_device(device)
    if (device is None or str(device) == "auto") and dev.type == "cpu":
        torch.set_num_threads(os.cpu_count() or 1)
    return dev


def training_images(state: dict) -> list[str] | None:
    """File names of the images the checkpoint's model trained on; None for checkpoints older than the record."""
    images = state.get("train", {}).get("images")
    return None if images is None else [str(n) for n in images]


def describe(state: dict) -> dict[str, Any]:
    """A short summary for logs, the API and `reeflift detector info`: arch, layout, weights origin,
    vocabulary, input size, epochs, last loss, training images."""
    train = state.get("train", {})
    hist = train.get("history", [])
    voc = state["vocabulary"]
    return {
        "arch": state["spec"]["arch"],
        "norm": state["spec"].get("norm", "group"),
        "weights": train.get("weights"),
        "classes": list(voc["names"]),
        "vocabulary": [{"id": int(i), "name": str(n)} for i, n in zip(voc["ids"], voc["names"])],
        "min_size": state["spec"]["min_size"],
        "max_size": state["spec"]["max_size"],
        "epochs_done": train.get("epochs_done"),
        "epochs": train.get("config", {}).get("epochs"),
        "last_loss": hist[-1]["loss"] if hist else None,
        "finished": train.get("finished"),
        "survey": train.get("survey"),
        "n_train_images": train.get("n_train_images"),
        "training_images": training_images(state),
    }
