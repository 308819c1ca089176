"""One handler per job kind: each module here registers its function with `@handles("kind")`
(services/worker/kind_handlers.py). Importing the package imports every module of it, so a new kind's handler
module is found without a list of kinds or modules to extend; tests/test_jobkinds.py checks that every declared
kind has exactly one handler."""
from __future__ import annotations

import importlib
import pkgutil

from services.worker.kind_handlers import HANDLERS

# imported by walking the package (not one import line per module): a new handler module needs no edit here
for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")

__all__ = ["HANDLERS"]
