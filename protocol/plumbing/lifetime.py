"""Process lifetime: a child that dies with its parent."""

from __future__ import annotations

import ctypes
import os
import signal

__all__ = ["die_with_parent"]

_PR_SET_PDEATHSIG = 1


def die_with_parent(expected_parent: int | None = None) -> None:
    """Linux: have the kernel SIGTERM this process when its parent dies, so a run leaves no orphans.

    If the parent is already gone (our parent pid is no longer ``expected_parent``) exit at once.
    Elsewhere this does nothing: the launcher's own cleanup still applies.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if expected_parent is not None and os.getppid() != expected_parent:
        os.kill(os.getpid(), signal.SIGTERM)
