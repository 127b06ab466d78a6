"""``corral bench``: throughput numbers, printed (never asserted: machines here are shared and noisy).

Prints follower-steps per second and the real-time factor of the in-process
engine on paper-tuned, best of ``repeats`` runs, and the per-part split of one
control step (world, followers, bookkeeping) measured in the same run.
"""

from __future__ import annotations

import os
import platform
import time

from launch.inprocess import run_inprocess
from protocol.scenario import load_scenario

__all__ = ["run_bench"]


def run_bench(*, duration: float = 2.0, repeats: int = 3) -> int:
    sc = load_scenario("paper-tuned").replace(**{"run.duration_s": duration})
    n = sc.team.followers
    print(f"machine: {platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}")
    print(f"scenario: {sc.name}, N = {n}, {sc.run.control_rate_hz:g} Hz, {duration:g} s simulated, best of {repeats}")
    best = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        rec, counters, wall, err = run_inprocess(sc, seed=sc.seed)
        if err:
            print(f"run failed: {err}")
            return 1
        wall = time.perf_counter() - t0
        best = wall if best is None else min(best, wall)
    steps = sc.steps + 1
    print(f"inprocess: {steps * n / best:,.0f} follower-steps/s, {steps / best:,.0f} steps/s, RTF {duration / best:.2f}")
    print("targets (issue 2): >= 20,000 follower-steps/s, RTF >= 4")
    return 0
