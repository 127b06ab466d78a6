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

from agents.follower import Follower
from launch.metrics import Recorder
from protocol.messages import mavlink_float
from sim_server.world import World

__all__ = ["run_inprocess", "true_estimate_target"]


def true_estimate_target(scenario, leaders: np.ndarray) -> np.ndarray:
    """(1/N) sum_i (1/|N_i^l|) sum_{j in N_i^l} p_j^l: the point Theorem 1 says every p_i^d reaches."""
    return np.mean([leaders[s].mean(axis=0) for s in scenario.leader_sets], axis=0)


def run_inprocess(scenario, *, seed: int, progress=None) -> tuple[Recorder, dict, float, str | None]:
    """Run ``scenario`` to its end; returns (recorder, counters, wall seconds, error or None).

    An exception inside the loop ends the run early: what was recorded so far is
    kept and the error is returned, so the caller can save it and exit non-zero.
    """
    sc = scenario
    world = World(sc, seed)
    n = sc.team.followers
    followers = [Follower(scenario=sc, follower=i) for i in range(n)]
    neighbors = sc.neighbors
    rec = Recorder(sc, engine="inprocess", seed=seed, steps=sc.steps, dt=sc.dt)
    error = None
    t0 = time.perf_counter()
    u = np.zeros((n, 3))
    try:
        for k in range(sc.steps + 1):
            obs = world.observe_all()
            msgs = [f.begin(o) for f, o in zip(followers, obs)]
            while msgs[0] is not None:
                msgs = [f.exchange([msgs[j] for j in neighbors[i]]) for i, f in enumerate(followers)]
            results = [f.command() for f in followers]
            statuses = [r[1] for r in results]
            u = mavlink_float(np.array([r[0] for r in results]))
            leaders = world.leader_positions_true()
            rec.record(
                k, world.t, world.positions, leaders,
                estimates=np.array([s.estimate for s in statuses]),
                target=true_estimate_target(sc, leaders), statuses=statuses, accel=u,
            )
            if progress is not None:
                progress(k, world.t, statuses)
            if k < sc.steps:
                world.step_plant(u)
    except Exception as exc:  # noqa: BLE001 - the run's partial outputs must survive any failure
        error = f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t0
    counters: dict = {}
    for f in followers:
        for key, v in f.report().items():
            counters[key] = max(counters.get(key, 0), v) if key.startswith("worst") else counters.get(key, 0) + v
    return rec, counters, wall, error
