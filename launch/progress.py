"""The terminal progress line: sim time, real-time factor, worst funnel ratios so far.

Engines report samples; the distributed sim server prints them as ``@progress``
lines on its stdout (protocol.wire.format_progress) and the launcher draws them.
"""

from __future__ import annotations

import sys
import time

from protocol.messages import TeamStatus

__all__ = ["ProgressBar", "StatusProgress"]


class ProgressBar:
    """One stderr line, redrawn in place; silent with ``quiet`` or when stderr is not a terminal."""

    def __init__(self, total_s: float, quiet: bool, stream=None):
        self.stream = stream or sys.stderr
        self.quiet = quiet or not self.stream.isatty()
        self.total = total_s
        self.drawn = False

    def update(self, t: float, rtf: float, worst_d: float, worst_v: float) -> None:
        if self.quiet:
            return
        self.stream.write(f"\r  t = {t:6.2f} / {self.total:.2f} s   RTF {rtf:5.2f}   "
                          f"worst e_d/rho_d {worst_d:.3f}   worst e_v/rho_v {worst_v:.3f}  ")
        self.stream.flush()
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()


class StatusProgress:
    """Engine callback ``(k, t, statuses)``: tracks the worst ratios and reports a few times per sim second."""

    def __init__(self, sc, sink):
        self.every = max(1, int(sc.run.control_rate_hz // 4))
        self.sink = sink  # called as sink(t, rtf, worst_d, worst_v)
        self.worst_d = self.worst_v = 0.0
        self.t0 = time.perf_counter()

    def __call__(self, k, t, statuses) -> None:
        """``statuses``: the followers' FollowerStatus in id order, or one TeamStatus."""
        if isinstance(statuses, TeamStatus):
            ratios_d = (statuses.distance_error / statuses.distance_funnel).tolist()
            ratios_v = (statuses.velocity_error / statuses.velocity_funnel).tolist()
        else:
            ratios_d = [s.distance_error / s.distance_funnel for s in statuses]
            ratios_v = [s.velocity_error / s.velocity_funnel for s in statuses]
        for rd in ratios_d:
            if rd > self.worst_d:
                self.worst_d = rd
        for rv in ratios_v:
            if rv > self.worst_v:
                self.worst_v = rv
        if k % self.every == 0:
            wall = time.perf_counter() - self.t0
            self.sink(t, t / wall if wall > 0 else 0.0, self.worst_d, self.worst_v)
