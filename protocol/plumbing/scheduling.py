"""How a lockstep process asks the kernel to schedule it (``corral run --scheduling``)."""

from __future__ import annotations

import os

__all__ = ["SCHEDULING", "batch_scheduling", "pin_to_one_cpu", "normal_scheduling", "schedule_follower",
           "schedule_server_threads", "restore_serving_thread"]

SCHEDULING = ("pinned", "batch", "normal")
"""How the lockstep processes ask the kernel to schedule them (``corral run --scheduling``).

``batch``: each follower process, and the sim server's Zenoh threads, run under SCHED_BATCH;
the sim server's main thread, the serial section of every step, stays SCHED_OTHER. A thread
woken under SCHED_BATCH does not preempt the running one, so a put that wakes its receiver no
longer costs the sender an involuntary context switch: measured, 0.5-1.2 -> 0.02-0.16
involuntary switches per step per main thread, 270 -> 220 us of CPU per follower step, RTF
+9-13 % at N = 5, 1 kHz (docs/performance.md).
``pinned`` (the default): ``batch``, and each follower process held to one CPU of those it may
use, follower i on the (i mod C)-th of C: its Zenoh thread wakes its main thread on the same CPU,
with the caches they share warm, and no process migrates. Measured: RTF +13 % over ``batch``.
``normal``: the kernel's defaults. Nothing but timing changes; no privilege is needed."""


def batch_scheduling() -> bool:
    """SCHED_BATCH for the calling thread and every thread it starts from now on (Zenoh's, once
    ``zenoh.open`` runs after this). False where the platform has no such policy or refuses it (a
    sandbox's syscall filter): only timing depends on it, so the run goes on."""
    if not hasattr(os, "SCHED_BATCH"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except OSError:
        return False
    return True


def pin_to_one_cpu(index: int) -> int:
    """Hold this process (its threads, and every thread started from now on) to the (index mod C)-th
    of the C CPUs it may use (sorted); returns that CPU (-1 where the platform cannot or refuses)."""
    if not hasattr(os, "sched_setaffinity"):
        return -1
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[index % len(cpus)]
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]  # those started at import (BLAS's) too
    except OSError:
        threads = [0]
    for tid in threads:
        try:
            os.sched_setaffinity(tid, {cpu})
        except ProcessLookupError:
            pass  # a thread that ended meanwhile
        except OSError:
            return -1  # refused (a sandbox): only timing depends on it
    return cpu


def normal_scheduling() -> None:
    """SCHED_OTHER for the calling thread only (threads it started keep theirs)."""
    if hasattr(os, "SCHED_OTHER"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass  # it was batch_scheduling that changed it, so it is allowed; nothing to undo otherwise


_BATCHED = ("batch", "pinned")


def schedule_follower(mode: str, index: int) -> list[str]:
    """SCHEDULING ``mode`` for follower ``index``'s process, before ``zenoh.open`` (whose threads
    inherit it); returns what the platform refused (the run goes on: only timing depends on it)."""
    refused = []
    if mode in _BATCHED and not batch_scheduling():
        refused.append("SCHED_BATCH")
    if mode == "pinned" and pin_to_one_cpu(index) < 0:
        refused.append("CPU affinity")
    return refused


def schedule_server_threads(mode: str) -> list[str]:
    """SCHEDULING ``mode`` for the sim server's threads started from now on (call it before
    ``zenoh.open``, then :func:`restore_serving_thread` after); returns what was refused."""
    return ["SCHED_BATCH"] if mode in _BATCHED and not batch_scheduling() else []


def restore_serving_thread(mode: str, refused: list[str]) -> None:
    """The sim server's serving thread back to SCHED_OTHER after :func:`schedule_server_threads`: it runs
    each step's serial section, and is not to wait behind the threads it wakes."""
    if mode in _BATCHED and not refused:
        normal_scheduling()
