"""The worker's handler of each job kind. A handler module registers its function against a kind declared in
services/jobkinds.py with `@handles("kind")`; importing services.worker.handlers imports every handler module.
(The declaration cannot name its handler: the store and the API import services.jobkinds, and must not import
the worker.) handler(ctx, job, params, scratch) runs the job and writes its results through
services.worker.results.finish_job (or returns "fanout" when chunk tasks will finish it)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from services.jobkinds import job_kind

Handler = Callable[[Any, Any, Any, Path], Any]
HANDLERS: dict[str, Handler] = {}


def handles(kind: str) -> Callable[[Handler], Handler]:
    """Register the decorated function as the handler of `kind` (LookupError: an undeclared kind, or one that
    has a handler already)."""
    job_kind(kind)

    def register(fn: Handler) -> Handler:
        other = HANDLERS.setdefault(kind, fn)
        if other is not fn:
            raise LookupError(f"job kind {kind!r} has two handlers: {other.__module__}.{other.__qualname__} "
                              f"and {fn.__module__}.{fn.__qualname__}")
        return fn
    return register
