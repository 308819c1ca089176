"""Which synthetic survey an evolved one came from.

An evolved survey's truth/synth.json records its parent twice: `evolved_from`, the parent's folder relative to
the evolved survey's own (a path written by an earlier version is absolute), and `evolved_from_sha256`, the
sha256 of the parent's truth/synth.json. The fingerprint is the identity: a pair copied or moved elsewhere (a
cache, another machine) is still recognised as parent and child, which a path alone does not survive.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

META = Path("truth") / "synth.json"


def fingerprint(root: str | Path) -> str | None:
    """sha256 (hex) of `root`'s truth/synth.json, or None when it has none."""
    path = Path(root) / META
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def parent_record(parent: str | Path, child: str | Path) -> dict:
    """The `evolved_from` fields for `child`'s truth/synth.json, `child` being written from `parent`."""
    where = Path(os.path.relpath(Path(parent).resolve(), Path(child).resolve())).as_posix()
    return {"evolved_from": where, "evolved_from_sha256": fingerprint(parent)}


def parent_folder(root: str | Path) -> Path | None:
    """The folder `root` was evolved from as recorded (it may no longer exist), or None for a first survey."""
    path = Path(root) / META
    if not path.is_file():
        return None
    where = json.loads(path.read_text()).get("evolved_from")
    return None if where is None else (Path(root) / where)


def is_parent(parent: str | Path, child: str | Path) -> bool:
    """Whether `child` was evolved from `parent`: by the fingerprint when `child` records one, else (older
    surveys) by the recorded path."""
    path = Path(child) / META
    if not path.is_file():
        return False
    meta = json.loads(path.read_text())
    if meta.get("evolved_from_sha256"):
        return meta["evolved_from_sha256"] == fingerprint(parent)
    where = parent_folder(child)
    return where is not None and where.resolve() == Path(parent).resolve()
