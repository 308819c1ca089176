"""Synthetic surveys for the tests, generated once and kept under var/test-cache/ (ignored by git), keyed by a hash
of core's sources, so a survey made by other code is never reused. The `synth_cache` fixture (tests/conftest.py)
hands them out read-only: at the end of the session it fails if a test wrote into one (copy it first, `copy`)."""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
import time
import uuid
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("REEFLIFT_TEST_CACHE", ROOT / "var" / "test-cache"))
STALE_SECONDS = 3600  # entries of other code older than this are removed when a new one is made


def code_hash() -> str:
    """sha256 of core/**/*.py (names and contents) and the versions that decide the bytes a survey is made of."""
    import numpy
    import PIL

    h = hashlib.sha256(f"{sys.version_info[:2]} numpy {numpy.__version__} PIL {PIL.__version__}".encode())
    for p in sorted((ROOT / "core").rglob("*.py")):
        h.update(str(p.relative_to(ROOT)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def manifest(folder: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under `folder`."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


class SynthCache:
    """`tiny(seed)` and `evolved(base, years, seed)`: paths of cached surveys, to be read, never written."""

    def __init__(self, cache: Path = CACHE):
        self.cache = cache
        self.hash = code_hash()
        self.used: dict[Path, Path] = {}  # survey folder -> its manifest

    def tiny(self, seed: int = 0) -> Path:
        """The `tiny` preset's survey of `seed`, as `reeflift synth --preset tiny --seed SEED` writes it."""
        # deferred: conftest imports this module, and every pytest process would load Open3D at start
        from core.synth import generate_survey

        return self._get(f"tiny-seed{seed}", lambda out: generate_survey("tiny", seed, out, progress=False))

    def evolved(self, base: Path, years: float, seed: int) -> Path:
        """`reeflift synth evolve BASE --years YEARS --seed SEED` of a cached survey `base`."""
        # deferred: as above, Open3D only when a survey is made
        from core.synth.evolve import evolve_survey

        return self._get(f"{base.name}-evolve{years:g}y-seed{seed}", lambda out: evolve_survey(base, years, seed, out))

    def copy(self, survey: Path, dest: Path) -> Path:
        """A writable copy of a cached survey at `dest`."""
        shutil.copytree(survey, dest)
        return dest

    def verify(self) -> None:
        """Fails naming the files that a test changed, added or removed in a cached survey."""
        for folder, man in self.used.items():
            now, then = manifest(folder), json.loads(man.read_text())
            changed = sorted(k for k in now.keys() | then.keys() if now.get(k) != then.get(k))
            if changed:
                shutil.rmtree(folder.parent, ignore_errors=True)  # never hand out the changed one again
                raise AssertionError(f"a test wrote into the cached survey {folder}: {changed[:10]} (copy it first)")

    def _get(self, key: str, make: Callable[[Path], None]) -> Path:
        entry = self.cache / f"{key}-{self.hash}"
        folder, man = entry / key, entry / "manifest.json"
        if not man.exists():
            # made in a private folder and renamed whole, so a concurrent session (xdist workers) never sees half
            tmp = self.cache / f".{key}-{uuid.uuid4().hex[:8]}.tmp"
            tmp.mkdir(parents=True)
            try:
                make(tmp / key)
                (tmp / "manifest.json").write_text(json.dumps(manifest(tmp / key)))
                self._prune(key)
                try:
                    os.rename(tmp, entry)
                except OSError:  # another process made it first
                    if not man.exists():
                        raise
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        self.used[folder] = man
        return folder

    def _prune(self, key: str) -> None:
        for old in self.cache.glob(f"{key}-*"):
            other = re.fullmatch(re.escape(key) + r"-[0-9a-f]{12}", old.name) and old.name != f"{key}-{self.hash}"
            if other and time.time() - old.stat().st_mtime > STALE_SECONDS:
                shutil.rmtree(old, ignore_errors=True)
