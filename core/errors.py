"""The one exception type for bad user input, naming the file, the element and the problem."""
from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad input: `source` (file name or resource), `element` (field, XML element, line) and `problem`."""

    def __init__(self, source: str | Path, element: str, problem: str):
        self.source = str(source)
        self.element = element
        self.problem = problem
        super().__init__(f"{self.source}: {element}: {problem}")

    def to_dict(self) -> dict:
        return {"file": self.source, "element": self.element, "problem": self.problem}


class ExpansionLimit(InputError):
    """An archive (a `.psz`, a zip inside it) would expand past the bytes its reader may write: the API's
    413, where other bad input is a 422."""


class Cancelled(RuntimeError):
    """The caller's `should_cancel()` returned True: work stopped between batches (nothing half-written).

    The one cancellation exception of the project: core stages (pipeline, consensus, detector training and
    prediction, Frustum PointNet) raise it and the worker's job context raises a subclass."""
