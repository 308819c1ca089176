"""Fixtures for the whole suite: the synthetic surveys that many modules read, made once (tests/synth_cache.py)."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# Before any test module loads torch (test_fpointnet imports it at its top): OpenMP threads that spin-wait make
# a shared CPU crawl (core/detection/__init__.py says why); the stack's API and worker processes inherit it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synth_cache import SynthCache  # noqa: E402


def pytest_addoption(parser):
    parser.addoption("--all-databases", action="store_true",
                     help="run every API test module on SQLite and PostgreSQL, not only those marked both_databases")


def pytest_collection_modifyitems(session, config, items):
    """Modules marked `slow` first, in their order, then the rest: with `-n 2 --dist loadfile` (`make test`) the
    longest files start at once and the short ones fill in behind them, rather than one long file ending the run."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)  # whole modules: split, their fixtures would start twice


@pytest.fixture(scope="session")
def synth_cache() -> SynthCache:
    """Cached synthetic surveys, read-only; the session fails at its end if a test wrote into one."""
    cache = SynthCache()
    yield cache
    cache.verify()


@pytest.fixture(scope="session")
def tiny_dir(synth_cache) -> Path:
    """The `tiny` synthetic survey of seed 0 (read-only: `synth_cache.copy` it to write)."""
    return synth_cache.tiny(0)
