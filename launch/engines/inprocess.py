"""The in-process engine: every follower's own step code (agents/driver.py), the sim server's plant, one process.

Rounding to float32 happens exactly where the MAVLink messages of the distributed runtime
would round (state in, setpoint out), so both engines give the same trajectory bit for bit.
"""

from __future__ import annotations

import time

import numpy as np

from agents.controllers import make_controller
from agents.driver import begin, fill_received, finish, sensed
from launch.analysis.metrics import Recorder, true_estimate_target
from protocol.messages import mavlink_float, merge_counters
from sim_server.world import World

__all__ = ["run_inprocess", "true_estimate_target"]


class _Board:
    """The in-process link: every follower's message of the step on one board (each follower reads
    only its G^f neighbours'), every setpoint into one (N, 3) array."""

    def __init__(self, neighbors: list[list[int]]):
        self.neighbors = neighbors
        self.msgs: list = [None] * len(neighbors)
        self.u = np.zeros((len(neighbors), 3))

    def publish_estimate(self, msg) -> None:
        self.msgs[msg.follower] = msg

    def gather_estimates(self, step: int, controller) -> None:
        fill_received(controller.received, [self.msgs[j] for j in self.neighbors[controller.i]])

    def publish_setpoint(self, step: int, t: float, u: np.ndarray, controller) -> None:
        self.u[controller.i] = u


class _Followers:
    """The per-follower step: agents/driver.py's ``begin`` for every follower, then ``finish`` for each."""

    engine = "inprocess"

    def __init__(self, scenario):
        self.controllers = [make_controller(scenario=scenario, follower=i) for i in range(scenario.team.followers)]
        self.board = _Board(scenario.neighbors)

    def step(self, world) -> tuple:
        """Step k of every follower: (observations, u (N, 3), statuses, estimates (N, 3))."""
        obs = world.observe_all()
        board = self.board
        for f, o in zip(self.controllers, obs):  # every message of the step is out before any is read
            begin(f, board, *sensed(o))
        for f, o in zip(self.controllers, obs):
            finish(f, board, o.step, o.t)
        statuses = [f.status() for f in self.controllers]
        return obs, board.u, statuses, np.array([s.estimate for s in statuses])

    def reports(self) -> list[dict]:
        return [f.report() for f in self.controllers]

    def logged(self, obs, statuses) -> tuple:
        """What a RunLogger's step takes: (observations, statuses, controllers)."""
        return obs, statuses, self.controllers


def run_inprocess(scenario, *, seed: int, progress=None, logger=None, recorder: Recorder | None = None,
                  stepper=_Followers) -> tuple[Recorder, dict, float, str | None]:
    """Run ``scenario`` to its end; returns (recorder, counters, wall seconds, error or None).

    ``logger`` (optional, e.g. protocol.recording.RunLogger) gets
    ``step(k, t, positions, leaders, observations, statuses, counters)`` every step; it only reads.
    ``recorder``: one made by the caller (with its stop signals and streamed outputs), else a plain one.
    ``stepper``: how the followers' step runs (one at a time here; launch/engines/team.py's, in one pass).

    An exception inside the loop ends the run early: what was recorded so far is
    kept and the error is returned, so the caller can save it and exit non-zero.
    """
    sc = scenario
    world = World(sc, seed)
    team = stepper(sc)
    steps = sc.steps
    rec = recorder or Recorder(sc, engine=team.engine, seed=seed, steps=steps, dt=sc.dt)
    rec.counters_source = lambda: merge_counters(team.reports())
    error = None
    t0 = time.perf_counter()
    try:
        for k in range(steps + 1):
            obs, u, statuses, estimates = team.step(world)
            u = mavlink_float(u)
            leaders = world.leader_positions_true()
            rec.record(k, world.t, world.positions, leaders, estimates=estimates, statuses=statuses, accel=u)
            if progress is not None:
                progress(k, world.t, statuses)
            if logger is not None:
                seen, said, controllers = team.logged(obs, statuses)
                logger.step(k, world.t, world.positions, leaders, seen, said, team.reports(), controllers=controllers)
            if k < steps:
                world.step_plant(u)
    except Exception as exc:  # noqa: BLE001 - the run's partial outputs must survive any failure
        error = f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t0
    return rec, merge_counters(team.reports()), wall, error
