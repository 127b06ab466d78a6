"""Process lifetime: a child that dies with its parent; stop signals that end a run cleanly."""

from __future__ import annotations

import ctypes
import os
import signal
import time

__all__ = ["die_with_parent", "parent_gone", "StopSignals", "Interrupted"]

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


def parent_gone(expected_parent: int, wait_s: float = 0.5) -> bool:
    """Whether the parent ``expected_parent`` died (this process was re-parented). A parent killed
    with its threads re-parents its children thread by thread, so its death signal can come first:
    wait up to ``wait_s`` for it to be gone."""
    deadline = time.monotonic() + wait_s
    while os.getppid() == expected_parent:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


class Interrupted(Exception):
    """A stop signal ended the run between two samples; the message names the signal and the time."""


class StopSignals:
    """SIGINT, SIGTERM and SIGHUP ask the run to stop, all alike (what Ctrl-C, ``timeout``, systemd,
    docker and a closed terminal send).

    The handler only notes the signal (``received``: their names, in order): the run looks at it
    between two whole samples (:meth:`raise_at`) and saves what it has. Later signals are noted too
    and change nothing, so a second Ctrl-C never interrupts the saving. A context manager; the
    previous handlers come back on exit, unless a signal came: then the process is stopping, and
    later ones are ignored until it exits (a Ctrl-C during the exit would end it with -SIGINT). Outside the main thread (where Python cannot take
    signals) it does nothing.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self):
        self.received: list[str] = []
        self._previous: dict = {}

    def _note(self, signum, frame) -> None:
        self.received.append(signal.Signals(signum).name)

    def __enter__(self) -> "StopSignals":
        try:
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._note)
        except ValueError:  # not the main thread
            pass
        return self

    def __exit__(self, *exc) -> None:
        if self.received:
            # stopping: a later signal must not end the exit with -SIGINT; ignored, not noted, because the
            # interpreter puts the default action back on its Python handlers as it finalizes
            for sig in self._previous:
                signal.signal(sig, signal.SIG_IGN)
            return
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    @property
    def first(self) -> str | None:
        return self.received[0] if self.received else None

    def raise_at(self, t: float) -> None:
        """Raise :class:`Interrupted` for the first signal, at sim time ``t`` [s]."""
        raise Interrupted(f"{self.first} received at t = {t:.6g} s: the run was stopped before its end")
