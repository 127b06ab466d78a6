"""The follower driver (agents/driver.py): one period of every controller kind, the same numbers however it is driven.

* the in-process engine (the driver over a list) against the controllers driven by hand through their step
  surface (sense, prepare, exchange, command), step by step: every status number and the trajectory digest;
* the lockstep look-ahead (the processes engine's path: step k + 1's message prepared right after step k's
  setpoint, from the leaders' sample sent ahead) against preparing it when step k + 1's sensors arrive.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.controllers import KINDS, make_controller
from agents.driver import begin, fill_received, finish
from launch.analysis.metrics import Recorder
from launch.engines.inprocess import run_inprocess
from protocol.messages import mavlink_float
from protocol.scenario import load_scenario
from sim_server.world import World

SEED = 1
DURATION = 0.3  # 301 steps: long enough for the baselines' funnels and the proposed one's recoveries to act

CASES = {kind: {"controller.kind": kind} for kind in KINDS} | {"proposed_gamma0": {"physical.gamma": 0.0}}


@pytest.fixture(scope="module", params=sorted(CASES))
def scenario(request):
    return load_scenario("paper-tuned").replace(**{"run.duration_s": DURATION, **CASES[request.param]})


def _by_hand(sc):
    """The closed loop with each controller's step surface called by hand: statuses (steps, N, 17), digest."""
    world = World(sc, SEED)
    n = sc.team.followers
    ctrls = [make_controller(scenario=sc, follower=i) for i in range(n)]
    rec = Recorder(sc, engine="inprocess", seed=SEED, steps=sc.steps, dt=sc.dt)
    statuses = []
    for k in range(sc.steps + 1):
        obs = world.observe_all()
        msgs = []
        for c, o in zip(ctrls, obs):
            c.sense(k, o.t, o.position, o.velocity, o.detections)
            msgs.append(c.prepare(k, o.t, o.leader_positions, o.leader_velocities))
        u = np.zeros((n, 3))
        for i, (c, nb) in enumerate(zip(ctrls, sc.neighbors)):
            fill_received(c.received, [msgs[j] for j in nb])
            c.exchange()
            u[i] = c.command()
            assert c.status_values() == pytest.approx(c.status().values(), nan_ok=True, rel=0, abs=0)
        statuses.append([c.status().values() for c in ctrls])
        rec.record(k, world.t, world.positions, world.leader_positions_true())
        if k < sc.steps:
            world.step_plant(mavlink_float(u))
    return np.array(statuses), rec.digest


def test_inprocess_engine_gives_the_numbers_of_the_controllers_driven_by_hand(scenario):
    seen = []
    rec, _, _, error = run_inprocess(scenario, seed=SEED, progress=lambda k, t, st: seen.append([s.values() for s in st]))
    assert error is None
    statuses, digest = _by_hand(scenario)
    assert len(seen) == scenario.steps + 1
    np.testing.assert_array_equal(np.array(seen), statuses)  # every status number, every step (NaN = NaN)
    assert rec.digest == digest


class _LockstepLink:
    """A lockstep transport in one process: messages kept by (step, sender), as the per-key channels keep them."""

    def __init__(self, i, neighbors, posted, u):
        self.i, self.neighbors, self.posted, self.u = i, neighbors, posted, u
        self.sensed = -1  # the step whose sensors arrived last
        self.published = []  # (sensed, step of the message) at each publish

    def publish_estimate(self, msg):
        assert msg.follower == self.i and (msg.step, self.i) not in self.posted  # one message per step
        self.posted[msg.step, self.i] = msg
        self.published.append((self.sensed, msg.step))

    def gather_estimates(self, step, controller):
        fill_received(controller.received, [self.posted[step, j] for j in self.neighbors])

    def publish_setpoint(self, step, t, u, controller):
        self.u[self.i] = u


def _lockstep(sc, *, ahead: bool):
    """The driver (agents/driver.py) over :class:`_LockstepLink`, with or without the look-ahead:
    (statuses, digest, follower 0's publish order)."""
    world = World(sc, SEED)
    n = sc.team.followers
    posted, u = {}, np.zeros((n, 3))
    links = [_LockstepLink(i, sc.neighbors[i], posted, u) for i in range(n)]
    ctrls = [make_controller(scenario=sc, follower=i) for i in range(n)]
    rec = Recorder(sc, engine="processes", seed=SEED, steps=sc.steps, dt=sc.dt)
    statuses = []
    for k in range(sc.steps + 1):
        team = world.observe_team(ahead=ahead and k < sc.steps)
        obs = [team.observation(i) for i in range(n)]
        for c, o, link in zip(ctrls, obs, links):
            link.sensed = k
            begin(c, link, k, o.t, o.position, o.velocity, o.detections, o.leader_positions, o.leader_velocities)
        for c, o, link in zip(ctrls, obs, links):
            a = o.ahead
            finish(c, link, k, o.t, None if a is None else (a.t, a.leader_positions, a.leader_velocities))
        statuses.append([c.status().values() for c in ctrls])
        rec.record(k, world.t, world.positions, world.leader_positions_true())
        if k < sc.steps:
            world.step_plant(mavlink_float(u))
    return np.array(statuses), rec.digest, links[0].published


def test_the_lookahead_prepares_the_same_messages_one_hop_earlier(scenario):
    plain, digest, order = _lockstep(scenario, ahead=False)
    early, digest_early, order_early = _lockstep(scenario, ahead=True)
    np.testing.assert_array_equal(early, plain)
    assert digest_early == digest == run_inprocess(scenario, seed=SEED)[0].digest
    steps = range(scenario.steps + 1)
    assert order == [(k, k) for k in steps]  # without the look-ahead: when the step's sensors arrive
    # with it, a controller whose message needs only the leaders sends step k's with step k - 1's sensors
    ahead = make_controller(scenario=scenario, follower=0).cyber_ahead
    assert ahead == (scenario.controller.kind == "proposed")
    assert order_early == [(max(k - 1, 0) if ahead else k, k) for k in steps]
