"""agents/lockstep.py: a follower process's period in one compiled call is agents/driver.py's tick, byte for byte."""

from __future__ import annotations

import numpy as np
import pytest

from agents import lockstep
from agents.driver import begin, finish
from agents.follower import Follower
from agents.jit import kernel
from protocol import wire, wire_kernels
from protocol.limits import WireLimits
from protocol.scenario import load_scenario
from sim_server.world import World


class _WireLink:
    """The driver's link over the wire's bytes: estimates by (sender, step), the answer of the step."""

    def __init__(self, i: int, codec: wire.FollowerCodec, estimates: dict, neighbors: list):
        self.i, self.codec, self.estimates, self.neighbors = i, codec, estimates, neighbors
        self.answer = None

    def publish_estimate(self, msg) -> None:
        self.estimates[(self.i, msg.step)] = wire.encode_estimate(msg, 0)

    def gather_estimates(self, step: int, controller) -> None:
        for r, j in enumerate(self.neighbors):
            assert self.codec.accept_estimate(self.estimates[(j, step)], j, step, controller.received, r)

    def publish_setpoint(self, step: int, t: float, u, controller) -> None:
        self.answer = (self.codec.encode_setpoint(t, u),
                       wire.encode_status_values(follower=self.i, step=step, values=controller.status_values(),
                                                 counters=controller.report()))


def _state(f: Follower) -> bytes:
    """Every record of a follower's state, as bytes."""
    e = f.estimator
    return b"".join(a.tobytes() for a in (f._tick, e.state, e._edges, f._layer, f._sensed, f._out, f._x1, f._x2,
                                          *f.received))


@pytest.mark.parametrize("name", ["paper-tuned", "paper"])
def test_the_lockstep_period_is_the_drivers_tick_byte_for_byte(name):
    """Two teams of the same scenario, one advanced by the driver (its link reading and writing the wire with
    protocol.wire's codecs), one by lockstep_period from the same SENSORS and its neighbours' ESTIMATE bytes
    (step 0 by the driver, as agents/runtime.py does): every setpoint, status and estimate equal byte for byte,
    and every record of every follower equal after every step; a corrupted SENSORS or ESTIMATE, or a period
    whose message was not sent ahead, is left to the Python path with the state untouched."""
    sc = load_scenario(name, duration_s=0.4)
    n, lim = sc.team.followers, WireLimits.from_scenario(sc)
    world = World(sc, sc.seed)
    server = wire.MavlinkEndpoint(system=wire.vehicle_system_id(0), component=wire.AUTOPILOT_COMPONENT)
    ref = [Follower(scenario=sc, follower=i) for i in range(n)]
    fast = [Follower(scenario=sc, follower=i) for i in range(n)]
    eps = [wire.MavlinkEndpoint(system=wire.vehicle_system_id(i), component=wire.ONBOARD_COMPONENT) for i in range(n)]
    kernels = {name: kernel(getattr(wire_kernels, name)) for name in wire_kernels.KERNELS}
    codecs = [wire.FollowerCodec(kernels, limits=lim, follower=i, endpoint=eps[i]) for i in range(n)]
    ref_est, fast_est = {}, {}
    links = [_WireLink(i, codecs[i], ref_est, sc.neighbors[i]) for i in range(n)]
    fast_links = [_WireLink(i, codecs[i], fast_est, sc.neighbors[i]) for i in range(n)]
    periods = [lockstep.LockstepPeriod(fast[i], lim, i, eps[i]) for i in range(n)]
    refusals_tried = 0
    for k in range(sc.steps + 1):
        sensors = wire.encode_sensors_team(world.observe_team(ahead=k < sc.steps), server)
        fields = [codecs[i].read_sensors(sensors[i], k) for i in range(n)]
        for i in range(n):
            _, _, t, pos, vel, det, lp, lv, _ = fields[i]
            begin(ref[i], links[i], k, t, pos, vel, det, lp, lv)
        u = np.empty((n, 3))
        for i in range(n):
            ahead = fields[i][8] if k < sc.steps else None
            u[i] = finish(ref[i], links[i], k, fields[i][2], ahead)
        for i in range(n if k == 0 else 0):  # the messages of step 0 do not go out ahead: the driver's path
            _, _, t, pos, vel, det, lp, lv, _ = fields[i]
            assert periods[i].period(sensors[i], k, b"")[0] == lockstep.NOT_PREPARED
            begin(fast[i], fast_links[i], k, t, pos, vel, det, lp, lv)
        for i in range(n):
            _, _, t, pos, vel, det, lp, lv, ahead = fields[i]
            if k == 0:
                finish(fast[i], fast_links[i], k, t, ahead)
                setpoint, status = fast_links[i].answer
                estimate = fast_est[(i, 1)]
            else:
                estimates = b"".join(fast_est[(j, k)] for j in sc.neighbors[i])
                if k % 37 == 1 and estimates:  # refused here, untouched: the Python path decides
                    before = _state(fast[i])
                    assert periods[i].period(sensors[i][:-3], k, estimates)[0] == lockstep.NOT_SENSORS
                    assert periods[i].period(sensors[i], k + 1, estimates)[0] == lockstep.NOT_SENSORS  # a replay
                    assert _state(fast[i]) == before
                    bad = bytearray(estimates)
                    bad[6] ^= 1  # the first estimate's step
                    assert periods[i].period(sensors[i], k, bytes(bad))[0] == lockstep.NOT_ESTIMATES
                    assert periods[i].period(sensors[i], k, estimates[:-1])[0] == lockstep.NOT_ESTIMATES
                    assert _state(fast[i]) == before
                    refusals_tried += 1
                outcome, a, b, c = periods[i].period(sensors[i], k, estimates)
                assert outcome == lockstep.DONE
                frame = periods[i].frame
                setpoint, status = frame[:a].tobytes(), frame[a:b].tobytes()
                estimate = frame[b:c].tobytes() if c > b else None
                if estimate is not None:
                    fast_est[(i, k + 1)] = estimate
            assert (setpoint, status) == links[i].answer, (k, i)
            assert estimate == ref_est.get((i, k + 1)), (k, i)
            assert _state(fast[i]) == _state(ref[i]), (k, i)
        if k < sc.steps:
            world.step_plant(u)
    assert refusals_tried >= 3
