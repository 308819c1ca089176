"""Synthetic surveys for the tests, generated once and kept under var/test-cache/ (ignored by git), keyed by a hash
of core's sources, so a survey made by other code is never reused. The `synth_cache` fixture (tests/conftest.py)
hands them out read-only: at the end of the session it fails if a test wrote into one (copy it first, `copy`).
Other costly products (a trained detector) are kept the same way by `made`, keyed by `content_hash` of what
decides their bytes: the core modules they run (`core_closure`), library versions, their inputs."""
from __future__ import annotations

import ast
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


def core_closure(*modules: str) -> list[Path]:
    """The source files of core's modules that `modules` (dotted names) import, directly or not, deferred imports
    and the packages' __init__ included."""
    seen: set[Path] = set()
    todo = list(modules)
    while todo:
        name = todo.pop()
        path = _core_file(name)
        if path is None or path in seen:
            continue
        seen.add(path)
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        todo += [name.rsplit(".", k)[0] for k in range(1, name.count(".") + 1)]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                todo += [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: package.count(".") + 2 - node.level]
                    base = ".".join(parts + ([node.module] if node.module else []))
                todo += [base] + [f"{base}.{a.name}" for a in node.names]
    return sorted(seen)


def _core_file(name: str) -> Path | None:
    if name.split(".")[0] != "core":
        return None
    p = ROOT.joinpath(*name.split("."))
    return next((f for f in (p.with_suffix(".py"), p / "__init__.py") if f.is_file()), None)


def content_hash(files: list[Path], *texts: str) -> str:
    """sha256 of the files (names and contents) and texts (versions, settings, input manifests)."""
    h = hashlib.sha256()
    for p in files:
        h.update(str(p.relative_to(ROOT)).encode() + b"\0" + p.read_bytes() + b"\0")
    for t in texts:
        h.update(t.encode() + b"\0")
    return h.hexdigest()[:12]


def manifest(folder: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under `folder`."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


class SynthCache:
    """`tiny(seed)`, `survey(name, cfg, seed)` and `evolved(base, years, seed)`: paths of cached surveys, to be
    read, never written."""

    def __init__(self, cache: Path = CACHE):
        self.cache = cache
        self.hash = code_hash()
        self.used: dict[Path, Path] = {}  # survey folder -> its manifest

    def tiny(self, seed: int = 0) -> Path:
        """The `tiny` preset's survey of `seed`, as `reeflift synth --preset tiny --seed SEED` writes it."""
        # deferred: conftest imports this module, and every pytest process would load Open3D at start
        from core.synth import generate_survey

        return self._get(f"tiny-seed{seed}", lambda out: generate_survey("tiny", seed, out, progress=False))

    def survey(self, name: str, cfg, seed: int) -> Path:
        """`generate_survey(cfg, seed)` of a config that is no bare preset (`preset("tiny", rolling_shutter=True)`),
        in a folder called `name`; keyed by the config as well as the code."""
        # deferred: as above, Open3D only when a survey is made
        from core.synth import generate_survey

        digest = content_hash([], self.hash, json.dumps(cfg.to_dict(), sort_keys=True))
        return self._get(f"{name}-seed{seed}", lambda out: generate_survey(cfg, seed, out, progress=False), digest)

    def evolved(self, base: Path, years: float, seed: int) -> Path:
        """`reeflift synth evolve BASE --years YEARS --seed SEED` of a cached survey `base`."""
        # deferred: as above, Open3D only when a survey is made
        from core.synth.evolve import evolve_survey

        # keyed by the base's cache entry (its name ends in the base's digest) as well as the code
        digest = content_hash([], self.hash, base.parent.name)
        return self._get(f"{base.name}-evolve{years:g}y-seed{seed}", lambda out: evolve_survey(base, years, seed, out),
                         digest)

    def made(self, key: str, digest: str, make: Callable[[Path], None]) -> Path:
        """The folder `make(folder)` writes, made once for `digest` (`content_hash` of what decides its bytes) and
        handed out read-only as the surveys are."""
        return self._get(key, make, digest)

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

    def _get(self, key: str, make: Callable[[Path], None], digest: str | None = None) -> Path:
        digest = digest or self.hash
        entry = self.cache / f"{key}-{digest}"
        folder, man = entry / key, entry / "manifest.json"
        if not man.exists():
            # made in a private folder and renamed whole, so a concurrent session (xdist workers) never sees half
            tmp = self.cache / f".{key}-{uuid.uuid4().hex[:8]}.tmp"
            tmp.mkdir(parents=True)
            try:
                make(tmp / key)
                (tmp / "manifest.json").write_text(json.dumps(manifest(tmp / key)))
                self._prune(key, digest)
                try:
                    os.rename(tmp, entry)
                except OSError:  # another process made it first
                    if not man.exists():
                        raise
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        self.used[folder] = man
        return folder

    def _prune(self, key: str, digest: str) -> None:
        for old in self.cache.glob(f"{key}-*"):
            other = re.fullmatch(re.escape(key) + r"-[0-9a-f]{12}", old.name) and old.name != f"{key}-{digest}"
            if other and time.time() - old.stat().st_mtime > STALE_SECONDS:
                shutil.rmtree(old, ignore_errors=True)
