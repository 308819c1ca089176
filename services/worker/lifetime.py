"""Processes that die with their parent (Linux PR_SET_PDEATHSIG via prctl; a no-op elsewhere)."""
from __future__ import annotations

import signal
import sys

PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGKILL) -> None:
    """Ask the kernel to send `sig` to this process when its parent dies. Async-signal-safe enough for a
    subprocess preexec_fn (ctypes only, no allocation-heavy work)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except OSError:
        pass
