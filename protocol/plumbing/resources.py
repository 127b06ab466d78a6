"""Resource readings of the calling process: its peak memory, and its CPU per stage of a tick."""

from __future__ import annotations

import os
import time

__all__ = ["peak_rss_mib", "StageClock", "STAGE_CPU_ENV"]

STAGE_CPU_ENV = "CORRAL_STAGE_CPU"
"""``CORRAL_STAGE_CPU=1``: a run's processes time each stage of their tick (:class:`StageClock`)."""


def peak_rss_mib() -> float:
    """This process's own peak resident set size [MiB]: VmHWM of /proc/self/status.

    Not getrusage's ru_maxrss: Linux keeps the larger of it and the parent's at fork across exec,
    so every child of a launcher that holds 200 MiB would report at least 200 MiB.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class StageClock:
    """The calling thread's CPU (time.thread_time: waiting is not counted) per stage of its tick.

    ``mark(stage)`` charges the CPU since the previous mark to ``stage`` (one of ``stages``, in tick
    order). On only with ``CORRAL_STAGE_CPU=1`` (or ``enabled``); off, ``mark`` is a no-op and a run pays
    one empty call per mark.
    """

    def __init__(self, stages, *, enabled: bool | None = None):
        self.enabled = os.environ.get(STAGE_CPU_ENV) == "1" if enabled is None else enabled
        self.total = dict.fromkeys(stages, 0.0)
        self._last = time.thread_time()
        self.mark = self._mark if self.enabled else _no_mark

    def _mark(self, stage: str, _clock=time.thread_time) -> None:
        now = _clock()
        self.total[stage] += now - self._last
        self._last = now

    def restart(self) -> None:
        """Forget the CPU since the last mark (the time before the first step)."""
        self._last = time.thread_time()

    def per_step_us(self, steps: int) -> dict[str, float] | None:
        """Mean microseconds per step of each stage, in tick order; None when off or before a step."""
        if not self.enabled or steps <= 0:
            return None
        return {k: v / steps * 1e6 for k, v in self.total.items()}


def _no_mark(stage: str) -> None:
    pass
