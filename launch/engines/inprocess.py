"""The in-process engine: every follower's own step code, the sim server's plant, one process.

Each follower sees only what it would see in the distributed runtime: its
observation from the world and its G^f neighbours' messages of the same step.
Rounding to float32 happens exactly where the MAVLink messages of the
distributed runtime would round (state in, setpoint out), so both engines give
the same trajectory bit for bit.
"""

from __future__ import annotations

import time

import numpy as np

from agents.controllers import make_controller
from launch.analysis.metrics import Recorder, _estimate_target, true_estimate_target
from protocol.messages import mavlink_float, merge_counters
from sim_server.world import World

__all__ = ["run_inprocess", "true_estimate_target"]


def run_inprocess(scenario, *, seed: int, progress=None, logger=None,
                  recorder: Recorder | None = None) -> tuple[Recorder, dict, float, str | None]:
    """Run ``scenario`` to its end; returns (recorder, counters, wall seconds, error or None).

    ``logger`` (optional, e.g. protocol.recording.RunLogger) gets
    ``step(k, t, positions, leaders, observations, statuses, counters)`` every step; it only reads.
    ``recorder``: one made by the caller (with its stop signals and streamed outputs), else a plain one.

    An exception inside the loop ends the run early: what was recorded so far is
    kept and the error is returned, so the caller can save it and exit non-zero.
    """
    sc = scenario
    world = World(sc, seed)
    n = sc.team.followers
    followers = [make_controller(scenario=sc, follower=i) for i in range(n)]
    neighbors = sc.neighbors
    leader_sets = sc.leader_sets
    steps = sc.steps
    rec = recorder or Recorder(sc, engine="inprocess", seed=seed, steps=steps, dt=sc.dt)
    rec.counters_source = lambda: merge_counters(f.report() for f in followers)
    error = None
    t0 = time.perf_counter()
    u = np.zeros((n, 3))
    # (follower, its neighbours' ids) in id order: each follower gets only its neighbours' messages
    wiring = [(f, neighbors[i]) for i, f in enumerate(followers)]
    try:
        for k in range(steps + 1):
            obs = world.observe_all()
            msgs = [f.begin(o) for f, o in zip(followers, obs)]
            while msgs[0] is not None:
                msgs = [f.exchange([msgs[j] for j in nb]) for f, nb in wiring]
            results = [f.command() for f in followers]
            statuses = [r[1] for r in results]
            u = mavlink_float(np.array([r[0] for r in results]))
            leaders = world.leader_positions_true()
            rec.record(
                k, world.t, world.positions, leaders,
                estimates=np.array([s.estimate for s in statuses]),
                target=_estimate_target(leader_sets, leaders.tolist()), statuses=statuses, accel=u,
            )
            if progress is not None:
                progress(k, world.t, statuses)
            if logger is not None:
                logger.step(k, world.t, world.positions, leaders, obs, statuses, [f.report() for f in followers])
            if k < steps:
                world.step_plant(u)
    except Exception as exc:  # noqa: BLE001 - the run's partial outputs must survive any failure
        error = f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t0
    return rec, merge_counters(f.report() for f in followers), wall, error
