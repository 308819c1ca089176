"""Reading torch files a user hands us (checkpoints, published weights): one place that turns every way
`torch.load` fails on a missing, truncated, corrupt or foreign file into an InputError naming the file."""
from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch

from core.errors import InputError


def read_torch_file(path: str | Path, what: str) -> object:
    """The file's top-level object, tensors on the CPU, loaded with `weights_only` (no code runs).
    `what` names the kind of file in the errors ("checkpoint", "weights file")."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file", f"{what} not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile, KeyError,
            AttributeError, IndexError) as exc:
        raise InputError(path, "file", f"not a readable {what} (truncated or corrupt?): {exc}") from exc
