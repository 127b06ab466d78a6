"""Real-time flight: engagement machines, the simulated PX4 vehicle's rules, and the whole loop end to end.

End to end: ``corral sim-server --mavlink`` and three ``corral agent --link mavlink:...`` followers on
scenarios/flight.toml over MAVLink 2 / UDP on loopback, every link signed; follower 1's link goes
through MAVProxy (headless), follower 2's through a relay in this test that silences its vehicle for
a second (hold, then recovery). The machine is shared and loaded: every wait is on a condition and
bounded, rates are asserted with a tolerance, and the measured numbers are written to
``flight_numbers.json`` in the test's folder (and printed with ``-s``).
"""

from __future__ import annotations

import json
import math
import os
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from agents import safety
from agents.autopilot import ArduCopterEngagement, Px4Engagement, make_engagement, recognise
from agents.flight import aged_message, clamp_accel, routes_here, without_zenoh_link
from protocol.messages import ConsensusMessage
from protocol.scenario import load_scenario
from protocol.vehicles import VehiclesError, load_faults, parse_vehicles

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
ARMED = 128
PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)


# ---- pure parts -------------------------------------------------------------------------------
def _hb(e, t, *, armed, mode):
    e.on_heartbeat(t, base_mode=(ARMED if armed else 0) | 1, custom_mode=mode)


def test_px4_machine_streams_first_then_arms_then_offboard_confirmed_by_heartbeat():
    e = make_engagement(12, engage=True, takeoff_altitude_m=2.0)
    assert isinstance(e, Px4Engagement) and recognise(12) == "px4" and recognise(3) == "ardupilot"
    assert make_engagement(8, engage=True, takeoff_altitude_m=2.0) is None
    _hb(e, 0.0, armed=False, mode=PX4_HOLD)
    t, sent = 0.0, []
    while t < 1.0:  # 1 s of stream: not yet enough
        e.on_setpoint(t)
        sent += e.poll(t)
        t += 0.02
    assert sent == [] and e.state == "wait_stream"
    while t < 1.5:
        e.on_setpoint(t)
        sent += e.poll(t)
        t += 0.02
    assert [c.label for c in sent] == ["arm"] and sent[0].command == 400 and sent[0].params == (1,)
    _hb(e, t, armed=True, mode=PX4_HOLD)
    for _ in range(10):
        e.on_setpoint(t)
        sent += e.poll(t)
        t += 0.02
    assert [c.label for c in sent] == ["arm", "set OFFBOARD"] and sent[1].params == (1, 6)
    assert not e.engaged
    _hb(e, t, armed=True, mode=PX4_OFFBOARD)
    assert e.engaged
    # a failsafe (or a pilot) takes the vehicle: reported, never taken back
    _hb(e, t + 1, armed=True, mode=PX4_HOLD)
    assert e.state == "disengaged" and e.poll(t + 5) == []
    assert any("not taking it back" in text for _, text in e.events)


def test_px4_machine_restarts_the_stream_count_after_a_gap_and_retries():
    e = Px4Engagement(engage=True, retry_s=1.0)
    _hb(e, 0.0, armed=True, mode=PX4_HOLD)
    for k in range(40):  # 0.8 s, then a 0.6 s gap, then 0.8 s: never 1 s of continuous stream
        e.on_setpoint(0.02 * k)
    for k in range(40):
        e.on_setpoint(1.4 + 0.02 * k)
    assert e.poll(2.2) == []
    for k in range(20):
        e.on_setpoint(2.2 + 0.02 * k)
    cmds = e.poll(2.6)
    assert [c.label for c in cmds] == ["set OFFBOARD"]  # already armed: straight to OFFBOARD
    e.on_ack(2.61, 176, 1)  # temporarily rejected
    _hb(e, 2.7, armed=True, mode=PX4_HOLD)
    for k in range(51):
        e.on_setpoint(2.6 + 0.02 * k)
    assert e.poll(2.9) == [] and [c.label for c in e.poll(3.61)] == ["set OFFBOARD"]  # retried after retry_s
    assert any("refused" in text for _, text in e.events)


def test_stream_only_never_commands_anything():
    e = Px4Engagement(engage=False)
    _hb(e, 0.0, armed=False, mode=PX4_HOLD)
    for k in range(200):
        if k % 50 == 0:
            _hb(e, 0.02 * k, armed=False, mode=PX4_HOLD)
        e.on_setpoint(0.02 * k)
        assert e.poll(0.02 * k) == []
    assert e.state == "streaming" and e.wants_setpoints and not e.engaged
    assert e.poll(10.0) == [] and e.state == "link_lost"  # no heartbeat for 3 s: reported
    _hb(e, 10.1, armed=False, mode=PX4_HOLD)
    assert e.state == "streaming"


def test_arducopter_machine_guided_arm_takeoff_before_any_setpoint():
    e = make_engagement(3, engage=True, takeoff_altitude_m=2.5)
    assert isinstance(e, ArduCopterEngagement)
    e.on_heartbeat(0.0, base_mode=1, custom_mode=0)  # STABILIZE, disarmed
    assert not e.wants_setpoints
    assert [c.label for c in e.poll(0.0)] == ["set GUIDED"]
    e.on_heartbeat(0.5, base_mode=1, custom_mode=4)
    assert [c.label for c in e.poll(1.0)] == ["arm"]
    e.on_heartbeat(1.5, base_mode=1 | ARMED, custom_mode=4)
    (takeoff,) = e.poll(2.0)
    assert takeoff.command == 22 and takeoff.params[6] == 2.5 and not e.wants_setpoints
    e.on_altitude(3.0, 1.0)
    assert e.poll(3.5) == [] and not e.engaged  # climbing: not asked again
    e.on_altitude(4.0, 2.4)
    assert e.engaged and e.wants_setpoints
    e.on_heartbeat(5.0, base_mode=1, custom_mode=4)  # disarmed by someone else
    assert e.state == "disengaged"


def test_clamp_and_aged_neighbour_and_link_routing():
    assert clamp_accel((3.0, 4.0, 0.0), 8.0) == ((3.0, 4.0, 0.0), None)
    (x, y, z), what = clamp_accel((30.0, 40.0, 0.0), 8.0)
    assert what == "clamped" and abs(np.hypot(x, y) - 8.0) < 1e-12 and abs(x / y - 0.75) < 1e-12
    assert clamp_accel((float("nan"), 0.0, 0.0), 8.0) == ((0.0, 0.0, 0.0), "nonfinite")
    assert clamp_accel((float("inf"), 0.0, 0.0), 8.0)[1] == "nonfinite"
    m = ConsensusMessage(follower=2, step=7, estimate=np.array([1.0, 2.0, 3.0]), drift=np.array([0.02, 0.0, -0.04]),
                         degree=2)
    a = aged_message(m, step=40, age_s=0.01, period_s=0.02, max_age_s=0.5)
    assert a.step == 40 and a.follower == 2 and np.allclose(a.estimate, [1.01, 2.0, 2.98])
    capped = aged_message(m, step=40, age_s=9.0, period_s=0.02, max_age_s=0.5)
    assert np.allclose(capped.estimate, [1.5, 2.0, 2.0])
    assert routes_here(["--follower", "f1", "--link", "mavlink:udpout:127.0.0.1:14601"])
    assert routes_here(["--link=scenario"])
    assert not routes_here(["--link", "zenoh"]) and not routes_here(["--follower", "f1"])
    assert without_zenoh_link(["--follower", "f1", "--link", "zenoh", "--run-id", "r"]) == ["--follower", "f1",
                                                                                           "--run-id", "r"]
    assert without_zenoh_link(["--link=zenoh", "--follower", "f2"]) == ["--follower", "f2"]


# ---- the safety policy and its gates (agents/safety.py) --------------------------------------------
LIMITS = parse_vehicles({})
DT = 0.02


def test_brake_damps_the_velocity_within_the_limit_and_never_coasts_at_speed():
    v = np.array([3.0, -2.0, 1.0])
    for _ in range(int(3.0 / DT)):  # a double integrator under the brake, 3 s
        u = np.array(safety.brake(v, LIMITS.brake_time_constant_s, LIMITS.accel_limit_mps2))
        assert np.linalg.norm(u) <= LIMITS.accel_limit_mps2 * (1 + 1e-12)
        if np.linalg.norm(v) > 0.05:  # at speed: a real deceleration, against the velocity
            assert np.dot(u, v) < -0.05 * np.linalg.norm(v) ** 2
        v = v + u * DT
    assert np.linalg.norm(v) < 0.05
    assert safety.brake((math.nan, 0.0, 0.0), 0.5, 8.0) == (0.0, 0.0, 0.0)


def _gate():
    return safety.OwnStateGate(accel_limit=LIMITS.accel_limit_mps2, gate_accel=LIMITS.gate_accel_mps2,
                               position_tolerance=LIMITS.position_tolerance_m,
                               velocity_tolerance=LIMITS.velocity_tolerance_mps)


def _fly(gate, p, v, t, seconds, *, glitch=None, velocity=None):
    """Samples of a vehicle at constant velocity ``v`` every DT (the gate dead-reckons with u = 0)."""
    accepted = []
    for _ in range(int(round(seconds / DT))):
        t += DT
        p = p + v * DT
        sample = p if glitch is None else p + glitch
        got = gate.offer(sample, v if velocity is None else velocity, t)
        accepted.append(got)
        gate.advance(DT, (0.0, 0.0, 0.0), True)
    return p, t, accepted


def test_own_state_gate_refuses_glitches_and_jumps_and_takes_the_vehicle_back_after_them():
    gate = _gate()
    p, v = np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.0, 0.0])
    p, t, _ = _fly(gate, p, v, 0.0, 1.0)
    for size in (1e6, 3e38):  # the glitches: five samples each
        p, t, got = _fly(gate, p, v, t, 5 * DT, glitch=np.array([size, 0.0, 0.0]))
        assert got == [None] * 5
        p, t, got = _fly(gate, p, v, t, DT)
        assert got[0] is not None and np.allclose(got[0][0], p)  # the next genuine sample is taken
    assert gate.rejected["position_jump"] == 10
    # +1000 m for 2 s: refused throughout (the gate grows from the acceleration limit, far below 1000 m)
    p, t, got = _fly(gate, p, v, t, 2.0, glitch=np.array([0.0, 1000.0, 0.0]))
    assert all(g is None for g in got)
    p, t, got = _fly(gate, p, v, t, DT)
    assert got[0] is not None
    # a permanent 20 m jump: still refused 3 s later (degraded_max_s: the follower has handed back by then)
    p, t, got = _fly(gate, p, v, t, 3.0, glitch=np.array([0.0, 0.0, 20.0]))
    assert all(g is None for g in got)
    # a genuine motion the gate did not predict (a 1 m/s^2 push for 1 s without samples) is taken
    gate2 = _gate()
    p2, t2, _ = _fly(gate2, np.zeros(3), np.zeros(3), 0.0, 0.5)
    for _ in range(50):
        gate2.advance(DT, (0.0, 0.0, 0.0), True)
    assert gate2.offer(p2 + np.array([0.5, 0.0, 0.0]), (1.0, 0.0, 0.0), t2 + 1.0) is not None
    # a non-finite position is refused and counted; the vehicle's clock going back is a reboot
    assert gate.offer((math.nan, 0.0, 0.0), v, t + DT) is None and gate.rejected["position_nonfinite"] == 1
    assert gate.offer(p + v * DT, v, t + DT) is not None
    assert gate.offer(p, v, t) is None and gate.rejected["out_of_order"] == 1
    assert not gate.rebooted and gate.offer(p, v, 0.1) is not None and gate.rebooted


def test_own_state_gate_replaces_nan_and_all_zero_velocity_fields_by_position_differences():
    gate = _gate()
    v = np.array([0.4, -0.3, 0.1])
    p, t, _ = _fly(gate, np.zeros(3), v, 0.0, 0.5)
    p, t, got = _fly(gate, p, v, t, 1.0, velocity=(math.nan, math.nan, math.nan))
    assert all(g is not None and np.allclose(g[1], v) for g in got)  # every message used, not refused
    p, t, got = _fly(gate, p, v, t, 1.0, velocity=(0.0, 0.0, 0.0))  # a position-only estimator
    assert all(g is not None and np.allclose(g[1], v) for g in got)
    p, t, got = _fly(gate, p, v, t, DT, velocity=(0.4, math.nan, 0.1))  # one field: only it replaced
    assert np.allclose(got[0][1], v)
    assert dict(gate.replaced) == {"velocity_nonfinite": 51, "velocity_zero_fields": 50} and not gate.rejected
    # a velocity that jumps by more than the gate allows is refused
    assert gate.offer(p + v * DT, v + np.array([5.0, 0.0, 0.0]), t + DT) is None
    assert gate.rejected["velocity_jump"] == 1


def test_estimate_gate_finite_degree_bounded_and_plausible_steps():
    g = safety.EstimateGate(degree=2, speed=LIMITS.estimate_speed_mps, spread=LIMITS.estimate_spread_m,
                            tolerance=LIMITS.position_tolerance_m, period_s=DT)
    own = np.zeros(3)
    e, d = np.array([1.0, 0.0, 0.0]), np.array([0.01, 0.0, 0.0])
    assert g.refusal(0.0, e, d, 2, own) is None
    assert g.refusal(0.02, e + [math.nan, 0, 0], d, 2, own) == "estimate_nonfinite"
    assert g.refusal(0.02, e, d, 3, own) == "estimate_wrong_degree"
    assert g.refusal(0.02, e, d * 100, 2, own) == "estimate_drift_implausible"  # 50 m/s
    assert g.refusal(0.02, e + [40.0, 0, 0], d, 2, own) == "estimate_out_of_bounds"
    assert g.refusal(0.02, e + [5.0, 0, 0], d, 2, own) == "estimate_jump"  # 5 m in 20 ms
    assert g.refusal(0.04, e + [0.05, 0, 0], d, 2, own) is None  # 2.5 m/s: plausible
    assert g.refusal(1.04, e + [5.0, 0, 0], d, 2, own) is None  # 5 m a second later: plausible again


def test_graph_after_loss_on_the_papers_graph_and_a_path():
    paper = load_scenario("paper")
    for j in range(5):  # the paper's G^f survives the loss of any one follower
        assert safety.graph_after_loss(paper.neighbors, paper.leader_sets, {j}) is None, j
    why = safety.graph_after_loss(paper.neighbors, paper.leader_sets, {0, 3})  # f1 and f4: f3 is cut off
    assert why == "G^f without f1, f4 is not connected (f3 cut off)"
    path = [[1], [0, 2], [1]]
    assert safety.graph_after_loss(path, [[0], [1], [2]], {1}) == "G^f without f2 is not connected (f3 cut off)"
    assert safety.graph_after_loss(path, [[0], [1], [2]], {0}) is None
    assert safety.graph_after_loss(path, [[], [], [2]], {2}) == "no follower left without f3 observes a leader"


def _step(policy, t, **kw):
    args = dict(faults=[], alarms=[], controlling=True, identified=True, in_hold=False, taken_over=None,
                exiting=False, speed=1.0)
    args.update(kw)
    return policy.step(t, **args)


def _run(policy, t0, t1, **kw):
    """Periods from t0 to t1 with the same inputs; the decisions."""
    return [_step(policy, t0 + k * DT, **kw) for k in range(int(round((t1 - t0) / DT)))]


def test_policy_degraded_brakes_then_recovers_when_the_inputs_are_clean():
    pol = safety.SafetyPolicy(LIMITS, may_command=True)
    assert _step(pol, 0.0, controlling=False).command == "brake" and pol.state == "starting"
    assert _step(pol, 0.02).state == "engaged"
    assert {d.command for d in _run(pol, 0.04, 1.0)} == {"control"}
    ds = _run(pol, 1.0, 2.0, faults=["own state 0.26 s old"])
    assert {(d.state, d.command) for d in ds} == {("degraded", "brake")} and not any(d.request_hold for d in ds)
    ds = _run(pol, 2.0, 2.4)  # clean: recovered after recover_s (0.2 s)
    first = next(k for k, d in enumerate(ds) if d.state == "recovered")
    assert abs(first * DT - LIMITS.recover_s) <= DT + 1e-9 and ds[-1].command == "control"
    (ep,) = pol.episodes
    assert ep["outcome"] == "recovered" and abs(ep["lasted_s"] - (1.0 + LIMITS.recover_s)) < 2 * DT


def test_policy_hands_back_after_degraded_max_and_stops_streaming_once_the_hold_is_confirmed():
    pol = safety.SafetyPolicy(LIMITS, may_command=True)
    _run(pol, 0.0, 1.0)
    ds = _run(pol, 1.0, 1.0 + LIMITS.degraded_max_s + 0.5, faults=["own state 0.3 s old"])
    k = next(k for k, d in enumerate(ds) if d.state == "hand_back")
    assert abs(k * DT - LIMITS.degraded_max_s) <= DT + 1e-9
    assert ds[k].request_hold and ds[k].command == "brake"
    holds = [d.request_hold for d in _run(pol, 4.5, 5.5, faults=["own state"])]
    assert sum(holds) == 1  # retried once a second until confirmed
    d = _step(pol, 5.5, faults=["own state"], in_hold=True)
    assert (d.state, d.command, d.done) == ("handed_back", "none", True)
    assert {x.command for x in _run(pol, 5.52, 8.0)} == {"none"}  # no re-engagement without the operator
    assert pol.episodes[-1]["outcome"] == "handed back"


def test_policy_alarms_exit_take_over_and_an_unconfirmed_hold():
    pol = safety.SafetyPolicy(LIMITS, may_command=True)
    _run(pol, 0.0, 1.0)
    d = _step(pol, 1.0, alarms=["the vehicle's heartbeat changed"])
    assert (d.state, d.request_hold, d.command) == ("hand_back", True, "brake")
    ds = _run(pol, 1.02, 1.0 + LIMITS.hand_back_timeout_s + 0.1)
    assert ds[-1].state == "handed_back" and "not confirmed" in pol.events[-1][1]
    pol = safety.SafetyPolicy(LIMITS, may_command=True)
    _run(pol, 0.0, 1.0)
    d = _step(pol, 1.0, taken_over="the vehicle left the engaged mode")  # a pilot: no command, no fight
    assert (d.state, d.request_hold, d.command) == ("handed_back", False, "none")
    pol = safety.SafetyPolicy(LIMITS, may_command=True)
    _run(pol, 0.0, 1.0)
    assert _step(pol, 1.0, exiting=True).state == "hand_back"
    assert _step(pol, 1.02, exiting=True, in_hold=True).done
    pol = safety.SafetyPolicy(LIMITS, may_command=True)
    assert _step(pol, 0.0, exiting=True, identified=False, controlling=False).done  # nothing to hand back
    pol = safety.SafetyPolicy(LIMITS, may_command=False)  # stream only: brake to a stop, command nothing
    _run(pol, 0.0, 1.0)
    ds = _run(pol, 1.0, 1.5, exiting=True, speed=1.0)
    assert {(d.state, d.request_hold) for d in ds} == {("hand_back", False)}
    assert _step(pol, 1.5, exiting=True, speed=0.1).done


def test_policy_reengages_only_when_the_operator_allows_it_and_never_after_an_alarm():
    allowed = LIMITS.model_copy(update={"reengage": True})
    pol = safety.SafetyPolicy(allowed, may_command=True)
    _run(pol, 0.0, 1.0)
    _run(pol, 1.0, 4.5, faults=["detections 0.6 s old"])
    _step(pol, 4.5, faults=["detections"], in_hold=True)
    assert pol.state == "handed_back"
    ds = _run(pol, 4.52, 5.0, controlling=False)
    assert any(d.reengage for d in ds) and pol.state == "starting"
    assert _step(pol, 5.0).state == "recovered"
    pol = safety.SafetyPolicy(allowed, may_command=True)
    _run(pol, 0.0, 1.0)
    _step(pol, 1.0, alarms=["the vehicle rebooted"])
    _step(pol, 1.02, in_hold=True)
    assert not any(d.reengage for d in _run(pol, 1.04, 3.0, controlling=False)) and pol.state == "handed_back"


def test_hold_modes_and_stop():
    e = Px4Engagement(engage=True)
    cmd = e.hold_command()
    assert (cmd.command, cmd.params) == (176, (1, 4, 3))
    _hb(e, 0.0, armed=True, mode=PX4_HOLD)
    assert e.in_hold()
    _hb(e, 0.5, armed=True, mode=PX4_OFFBOARD)
    assert not e.in_hold()
    e.stop(1.0, "handing back")
    assert e.poll(5.0) == [] and e.state == "stopped"
    _hb(e, 6.0, armed=True, mode=PX4_HOLD)  # our own hold: not a take-over
    assert e.state == "stopped" and e.in_hold()
    a = ArduCopterEngagement(engage=True, takeoff_altitude_m=2.0)
    assert a.hold_command().params == (1, 17)
    a.on_heartbeat(0.0, base_mode=1 | ARMED, custom_mode=17)
    assert a.in_hold()


def test_faults_are_validated_data(tmp_path):
    sc = load_scenario("flight")
    f = tmp_path / "faults.toml"
    f.write_text('[[faults]]\nkind = "position_glitch"\nfollower = 2\nat_s = 3.0\nsize_m = 1e6\nsamples = 5\n'
                 '[[faults]]\nkind = "exit"\nfollower = 1\nsince = "engaged"\nat_s = 1\nsignal = "TERM"\n')
    got = load_faults(sc, f)
    assert [(x.kind, x.follower, x.since) for x in got] == [("position_glitch", 2, "start"), ("exit", 1, "engaged")]
    cases = {
        'kind = "position_glitch"\nfollower = 1\nat_s = 1\nsize_m = 1.0': "faults[1].samples: a position_glitch fault needs it",
        'kind = "silence"\nfollower = 1\nat_s = 1\nduration_s = 1\nsize_m = 2.0': "faults[1].size_m: not a field of a silence fault",
        'kind = "silence"\nfollower = 4\nat_s = 1\nduration_s = 1': "faults[1].follower: 4 is not in 1..3",
        'kind = "nan_field"\nfollower = 1\nat_s = 1\nduration_s = 1\nfields = ["w"]': "faults[1].fields[1]",
        'kind = "exit"\nfollower = 1\nat_s = -1\nsignal = "TERM"': "faults[1].at_s",
        'kind = "meteor"\nfollower = 1\nat_s = 1': "faults[1].kind",
    }
    for body, expected in cases.items():
        f.write_text("[[faults]]\n" + body + "\n")
        with pytest.raises(VehiclesError) as err:
            load_faults(sc, f)
        assert expected in str(err.value), (expected, str(err.value))
    assert load_faults(sc) == []


class _FakeLink:
    """What FlightFollower needs of a MavlinkLink, recording what it sends."""

    def __init__(self):
        self.inbox, self.setpoints, self.commands = [], [], []
        self.rejected, self.sent, self.received = Counter(), Counter(), Counter()

    def poll(self):
        out, self.inbox = self.inbox, []
        return out

    def send_heartbeat(self):
        pass

    def request_message_interval(self, system, component, message_id, rate_hz):
        self.commands.append((511, (message_id, int(round(1e6 / rate_hz)))))

    def command_long(self, system, component, command, params=()):
        self.commands.append((command, tuple(params)))

    def send_setpoint(self, *, target_system, t, accel_world):
        self.setpoints.append(tuple(accel_world))


def _from(system, component, build):
    """A message as the link's parser gives it, sent by (system, component)."""
    from pymavlink.dialects.v20 import common as mav2

    m = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
    return mav2.MAVLink(None).parse_buffer(build(m).pack(m))[0]


def test_the_follower_hears_only_its_vehicles_ids_matches_acks_to_its_commands_and_alarms_on_a_new_autopilot():
    from agents.flight import FlightFollower
    from protocol.keys import RunKeys

    sc = load_scenario("flight")
    link, lines = _FakeLink(), []
    f = FlightFollower(sc, sc.vehicles, follower=0, link=link, session=None, keys=RunKeys("x"), engage=True,
                       detections="sim", out=lines.append)
    px4 = lambda m: m.heartbeat_encode(2, 12, 1, PX4_HOLD, 3)  # noqa: E731 - a PX4 quadrotor, hold, disarmed
    ack = lambda command, ts, tc: lambda m: m.command_ack_encode(command, 0, 0, 0, ts, tc)  # noqa: E731
    link.inbox = [_from(1, 100, px4), _from(2, 1, px4)]  # a camera of the vehicle, another vehicle
    f.service_link(0.0)
    f._command(0.0, None, [])
    assert f.identity is None and f.counts["other_component"] == 1 and f.counts["other_system"] == 1
    assert link.setpoints == [] and link.commands == []  # nothing at all before the vehicle is identified
    link.inbox = [_from(1, 1, px4)]
    f.service_link(0.1)
    assert f.identity == (12, 2) and f.autopilot == "px4" and link.commands[0][0] == 511
    link.inbox = [_from(1, 1, ack(511, 255, 230)),  # MAVProxy's own
                  _from(1, 1, ack(400, 1, 191)),  # a command we never sent
                  _from(1, 1, ack(511, 1, 191))]  # ours
    f.service_link(0.2)
    assert f.counts["foreign_ack"] == 2
    before = f.engagement.state
    link.inbox = [_from(1, 1, lambda m: m.heartbeat_encode(2, 3, 1, 0, 3))]  # ArduPilot, from the vehicle's ids
    f.service_link(0.3)
    assert f.alarms == ["the vehicle's heartbeat changed to autopilot 3, type 2 (was 12, 2)"]
    assert f.engagement.state == before  # never fed to engagement
    f._command(0.32, None, [])
    assert f.safety.state == "hand_back" and (176, (1, 4, 3)) in link.commands
    assert link.setpoints and all(np.linalg.norm(u) <= LIMIT for u in link.setpoints)


# ---- processes -------------------------------------------------------------------------------
def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT)
    return env


class _Proc:
    """A child whose output lines are kept with their arrival time (time.monotonic)."""

    def __init__(self, name: str, cmd: list[str], log: Path):
        self.name = name
        self.lines: list[tuple[float, str]] = []
        self._log = open(log, "w")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, text=True, bufsize=1, start_new_session=True)
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self):
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line.rstrip("\n")))
            self._log.write(line)
            self._log.flush()

    def text(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def wait_line(self, pattern: str, timeout: float, after: float = 0.0) -> tuple[float, re.Match]:
        """The first line matching ``pattern`` that arrived at or after ``after`` (time.monotonic)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            for t, line in self.lines[seen:]:
                m = rx.search(line)
                if m and t >= after:
                    return t, m
            seen = len(self.lines)
            if self.proc.poll() is not None and seen == len(self.lines):
                time.sleep(0.2)
                if seen == len(self.lines):
                    break
            time.sleep(0.05)
        raise AssertionError(f"{self.name}: no line matching {pattern!r} within {timeout} s:\n{self.text()[-3000:]}")

    def stop(self, timeout: float = 20.0) -> int | None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self._t.join(5)
        self._log.close()
        return self.proc.returncode


def _free_udp_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _free_tcp_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class _Relay(threading.Thread):
    """UDP between a follower (it sends to ``listen``) and a vehicle port; can silence the vehicle's side."""

    def __init__(self, vehicle_port: int):
        super().__init__(daemon=True)
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", 0))
        self.port = self.a.getsockname()[1]
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", 0))
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.peer = None
        self.mute_until = 0.0
        self.dropped = 0
        self.stopping = threading.Event()

    def run(self):
        deadline = time.monotonic() + 600  # bounded whatever happens
        while not self.stopping.is_set() and time.monotonic() < deadline:
            r, _, _ = select.select([self.a, self.b], [], [], 0.1)
            for s in r:
                data, addr = s.recvfrom(65535)
                if s is self.a:
                    self.peer = addr
                    self.b.sendto(data, self.vehicle)
                elif time.monotonic() < self.mute_until:
                    self.dropped += 1
                elif self.peer is not None:
                    self.a.sendto(data, self.peer)
        self.a.close()
        self.b.close()


def _key_file(tmp_path: Path) -> Path:
    p = tmp_path / "signing.key"
    p.write_text(os.urandom(32).hex() + "\n")
    p.chmod(0o600)
    return p


def _server(tmp_path, run_id, ep, ports, duration, *extra, scenario="flight") -> _Proc:
    return _Proc("server", [PY, "-m", "launch.cli", "sim-server", "--mavlink", "--scenario", scenario,
                            "--run-id", run_id, "--out", str(tmp_path / "out"), "--listen", ep,
                            "--ports", ",".join(map(str, ports)), "--duration", str(duration), *extra],
                 tmp_path / "server.log")


def _follower(tmp_path, i, run_id, ep, url, *extra, scenario="flight") -> _Proc:
    return _Proc(f"f{i}", [PY, "-m", "launch.cli", "agent", "--scenario", scenario, "--follower", f"f{i}",
                           "--run-id", run_id, "--server", ep, "--link", f"mavlink:{url}", "--vehicle-timeout", "120",
                           *extra], tmp_path / f"f{i}.log")


def test_a_fault_window_closes_when_the_next_fault_on_that_vehicle_begins():
    """A vehicle outside the hull during fault 2 is fault 2's, not fault 1's (whose 5 s window it overlaps)."""
    from types import SimpleNamespace

    from protocol.vehicles import Fault
    from sim_server.mavlink_vehicles import Injected, MavlinkServer

    leaders = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 4.0]])
    first = Injected(0, Fault(kind="nan_field", follower=1, at_s=1.0, fields=["vx"], duration_s=1.0), np.zeros(3))
    second = Injected(1, Fault(kind="foreign_heartbeat", follower=1, at_s=3.0, autopilot="generic", duration_s=1.0), np.zeros(3))
    other = Injected(2, Fault(kind="zero_velocity", follower=2, at_s=3.0, duration_s=1.0), np.zeros(3))
    first.applied_at, first.ended_at = 1.0, 2.0
    vehicle = SimpleNamespace(modes=[], custom_mode=0, armed=True)
    server = SimpleNamespace(injected=[first, second, other], vehicles=[vehicle, vehicle])
    server._cut_by_next = MavlinkServer._cut_by_next.__get__(server)
    inside, outside = np.array([[1.0, 1.0, 1.0]] * 2), np.array([[-1.0, 1.0, 1.0]] * 2)
    MavlinkServer._measure(server, 2.5, inside, leaders)  # after fault 1, back inside
    second.applied_at, second.ended_at = 3.0, 4.0
    other.applied_at, other.ended_at = 3.0, 4.0
    MavlinkServer._measure(server, 3.5, outside, leaders)  # during fault 2 (and fault 3 on the other vehicle)
    assert first.outside_hull_end_m == 0.0 and first.window_cut_by == 2
    assert second.outside_hull_end_m == 1.0 and second.window_cut_by is None


def _mavproxy() -> str | None:
    exe = shutil.which("mavproxy.py") or str(Path(PY).parent / "mavproxy.py")
    return exe if Path(exe).exists() else None


def test_stream_windows_and_hull_distance():
    from protocol.vehicles import stream_windows
    from sim_server.mavlink_vehicles import hull_distance

    steady = np.arange(0.0, 5.0, 0.02)
    assert stream_windows(steady) == 50
    paused = np.concatenate([steady, np.arange(5.3, 9.0, 0.02)])  # a 0.3 s pause: a window of 35
    assert stream_windows(paused) == 35
    assert stream_windows(paused, ends=[5.0]) == 50  # unless the vehicle was commanded out of OFFBOARD there
    assert stream_windows(np.concatenate([steady, np.arange(6.2, 9.0, 0.02)])) == 50  # 1.2 s: a stop
    assert stream_windows([0.0, 0.5]) is None
    v = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]])
    assert hull_distance([0.3, 0.3, 0.3], v) == 0.0
    assert abs(hull_distance([-1.0, 0.5, 0.5], v) - 1.0) < 1e-12  # through a face
    assert abs(hull_distance([3.0, 0.0, 0.0], v) - 1.0) < 1e-12  # to a vertex
    assert abs(hull_distance([-1.0, -1.0, 0.5], v) - np.sqrt(2.0)) < 1e-12  # to an edge


# ---- the simulated vehicle's rules --------------------------------------------------------------
@pytest.mark.slow
def test_sim_vehicle_refuses_offboard_before_the_stream_accepts_after_and_fails_safe(tmp_path):
    from pymavlink.dialects.v20 import common as mav2

    from protocol.mavlink_link import MAV_RESULT, MavlinkLink, px4_main_mode

    ports = _free_udp_ports(3)
    server = _server(tmp_path, "rules", _free_tcp_endpoint(), ports, 60)
    link = None
    try:
        server.wait_line(r"^up: ", 120)
        link = MavlinkLink(f"udpout:127.0.0.1:{ports[0]}", system=1, component=191)

        last_sent = [None]  # monotonic time of the last setpoint sent

        def pump(seconds, stream_hz=None, until=None):
            """Heartbeat, optionally stream setpoints; collect what the vehicle says; stop at ``until(msgs)``."""
            got = []
            end = time.monotonic() + seconds
            next_sp = time.monotonic()
            while time.monotonic() < end:
                if stream_hz and time.monotonic() >= next_sp:
                    link.send_setpoint(target_system=1, t=time.monotonic(), accel_world=(0.0, 0.0, 0.0))
                    last_sent[0] = time.monotonic()
                    next_sp += 1.0 / stream_hz
                link.wait(0.01)
                got += link.poll()
                if until is not None and until(got):
                    break
            return got

        def acks(msgs, command):
            return [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]

        link.send_heartbeat()
        hb = [m for m in pump(30, until=lambda g: any(m.get_type() == "HEARTBEAT" for m in g))
              if m.get_type() == "HEARTBEAT"]
        assert hb and hb[0].autopilot == mav2.MAV_AUTOPILOT_PX4 and hb[0].get_srcSystem() == 1
        # LOCAL_POSITION_NED at the requested interval
        link.request_message_interval(1, 1, mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 25.0)
        got = pump(30, until=lambda g: acks(g, mav2.MAV_CMD_SET_MESSAGE_INTERVAL))
        assert acks(got, mav2.MAV_CMD_SET_MESSAGE_INTERVAL) == [MAV_RESULT["ACCEPTED"]]
        t0 = time.monotonic()
        got = pump(2.0)
        n_pos = sum(m.get_type() == "LOCAL_POSITION_NED" for m in got)
        rate = n_pos / (time.monotonic() - t0)
        assert 0.6 * 25 <= rate <= 1.4 * 25, rate  # tolerant: a loaded machine delays both ends
        # OFFBOARD before any setpoint stream: refused
        link.command_long(1, 1, mav2.MAV_CMD_DO_SET_MODE, (1, 6))
        got = pump(30, until=lambda g: acks(g, mav2.MAV_CMD_DO_SET_MODE))
        assert acks(got, mav2.MAV_CMD_DO_SET_MODE) == [MAV_RESULT["TEMPORARILY_REJECTED"]]
        # a wrong setpoint (position mask) is counted, not applied
        mav = link.mav
        mav.set_position_target_local_ned_send(0, 1, 1, mav2.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                               1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0)
        # arm, stream > 2 Hz for > 1 s, then OFFBOARD: accepted and shown by the heartbeat
        link.command_long(1, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
        pump(1.6, stream_hz=20)
        link.command_long(1, 1, mav2.MAV_CMD_DO_SET_MODE, (1, 6))
        got = pump(30, stream_hz=20, until=lambda g: acks(g, mav2.MAV_CMD_DO_SET_MODE)
                   and any(m.get_type() == "HEARTBEAT" and px4_main_mode(m.custom_mode) == 6 for m in g))
        assert acks(got, mav2.MAV_CMD_DO_SET_MODE) == [MAV_RESULT["ACCEPTED"]]
        hbs = [m for m in got if m.get_type() == "HEARTBEAT"]
        assert px4_main_mode(hbs[-1].custom_mode) == 6 and hbs[-1].base_mode & ARMED
        # the stream stops: 1 s after the last setpoint the vehicle fails safe to hold (AUTO.LOITER)
        got = pump(30, until=lambda g: any(m.get_type() == "HEARTBEAT" and px4_main_mode(m.custom_mode) == 4
                                           for m in g))
        assert any(m.get_type() == "HEARTBEAT" and m.custom_mode == PX4_HOLD for m in got)
        # from the last setpoint sent, not from when the streaming pump returned (up to a period later)
        assert time.monotonic() - last_sent[0] >= 1.0
    finally:
        if link is not None:
            link.close()
        server.stop()
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    v1 = summary["vehicles"][0]
    assert v1["setpoints_rejected"] == {"wrong_type_mask": 1}
    assert v1["failsafes"] == 1 and any("OFFBOARD refused" in e for e in v1["events"])
    assert summary["vehicles"][1]["setpoints_accepted"] == 0


# ---- end to end, with faults ---------------------------------------------------------------------
LIMIT = 8.0
SETTLE_S = 5.0  # the simulator measures a fault's effects until this long after it ended
FAULT_BOX_M = 2.0  # stated safety box: while a fault lasts the vehicle stays this close to where it began
RATE_HZ = 49.0  # the setpoint rate in every 1 s window after a stream's first second (issue 16)
RATE_LOAD_MAX = 4.0  # ... asserted up to this load average (issue 16's condition)
RATE_SANITY_HZ = 15.0  # the bound above it: far above the 2 Hz PX4 needs


def _drop_none(x):
    if isinstance(x, dict):
        return {k: _drop_none(v) for k, v in x.items() if v is not None}
    if isinstance(x, list):
        return [_drop_none(v) for v in x]
    return x


def _scenario_file(tmp_path: Path, **changes) -> str:
    """flight.toml with dotted-path changes, written where the processes can read it."""
    import tomli_w

    sc = load_scenario("flight").replace(**changes)
    path = tmp_path / "scenario.toml"
    path.write_text(tomli_w.dumps(_drop_none(sc.model_dump(by_alias=True))))
    return str(path)


def _faults_file(tmp_path: Path, faults: list[dict]) -> str:
    import tomli_w

    path = tmp_path / "faults.toml"
    path.write_text(tomli_w.dumps({"faults": faults}))
    return str(path)


class _FlightRun:
    """The MAVLink vehicle simulator and N ``--engage`` followers with faults, on loopback.

    ``urls``: follower i's link (default: straight to its vehicle's port). :meth:`finish` SIGTERMs the
    followers still running (each hands its vehicle back), then the server, and reads what they reported.
    """

    def __init__(self, tmp_path, faults: list[dict], *, n=3, scenario="flight", key=None, serve_s=180.0):
        self.tmp = tmp_path
        self.faults = faults
        self.n = n
        self.scenario = scenario
        self.key = key
        self.serve_s = serve_s
        self.ports = _free_udp_ports(n)
        self.ep = _free_tcp_endpoint()
        self.run_id = f"faults{os.getpid()}{tmp_path.name[-6:]}"
        self.procs: list[_Proc] = []
        self.followers: list[_Proc] = []
        self.done: dict[str, dict] = {}
        self.summary: dict = {}
        self.codes: dict = {}

    def start(self):
        return self.start_server().start_followers()

    def start_server(self):
        self.load_start = os.getloadavg()
        self.server = _server(self.tmp, self.run_id, self.ep, self.ports, self.serve_s, "--faults",
                              _faults_file(self.tmp, self.faults), *self._signing(), scenario=self.scenario)
        self.procs.append(self.server)
        self.server.wait_line(r"^up: ", 120)
        return self

    def start_followers(self, urls=None):
        urls = urls or [f"udpout:127.0.0.1:{p}" for p in self.ports]
        self.followers = [_follower(self.tmp, i + 1, self.run_id, self.ep, url, "--engage", *self._signing(),
                                    scenario=self.scenario) for i, url in enumerate(urls)]
        self.procs += self.followers
        return self

    def _signing(self) -> list[str]:
        return ["--signing-key-file", str(self.key)] if self.key else []

    def wait_faults(self, timeout=240.0) -> float:
        """Wait until every fault has ended and its effects were measured; the server time then."""
        last = 0.0
        for k, f in enumerate(self.faults, start=1):
            word = "at" if f["kind"] == "exit" else "ended at"
            _, m = self.server.wait_line(rf"@fault fault {k} on f{f['follower']} {word} ([0-9.]+) s", timeout)
            last = max(last, float(m.group(1)))
        return self.wait_server_time(last + SETTLE_S + 0.5, timeout)

    def wait_server_time(self, t_min: float, timeout=120.0) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            _, m = self.server.wait_line(r"@mavlink t=([0-9.]+)", timeout, after=time.monotonic() - 1.5)
            if float(m.group(1)) >= t_min:
                return float(m.group(1))
        raise AssertionError(f"the server's clock did not reach {t_min} s")

    def finish(self):
        for f in self.followers:
            if f.proc.poll() is None:
                os.killpg(f.proc.pid, signal.SIGTERM)
        for f in self.followers:
            try:
                f.proc.wait(30)
            except subprocess.TimeoutExpired:
                pass
        self.codes = {p.name: p.stop() for p in reversed(self.procs)}
        for f in self.followers:
            m = re.search(r"^(?:done|stopped): (\{.*\})$", f.text(), re.M)
            if m:
                self.done[f.name] = json.loads(m.group(1))
        self.summary = json.loads((self.tmp / "out" / "summary.json").read_text())
        return self

    def fault(self, k: int) -> dict:
        return self.summary["faults"][k - 1]

    def transitions(self, name: str) -> str:
        return "\n".join(self.done[name]["safety"]["transitions"])


def _safe_stream(run: _FlightRun, numbers: dict, *, relayed: tuple[int, ...] = ()) -> None:
    """What every fault run must show: only accel-only setpoints within the limit, never a non-finite
    one or a zero at speed to an armed vehicle in OFFBOARD; a setpoint stream in every 1 s window.

    The rate: at least RATE_HZ in every 1 s window after a stream's first second, as the vehicle's
    kernel stamped their arrival (protocol.mavlink_link: the simulator's own stalls do not count),
    asserted at a load average <= RATE_LOAD_MAX (the 1- and 5-minute ones at the run's start and end)
    on the vehicles linked straight to their follower. ``relayed``: vehicles whose setpoints pass the
    test's relays (MAVProxy, the muting relay), processes of their own on these shared cores: their
    rate is printed, and every follower's own sending rate (its report's) is asserted like a straight
    vehicle's. Above that load, or relayed, the asserted bound is RATE_SANITY_HZ."""
    load = max(*getattr(run, "load_start", (0.0, 0.0))[:2], *os.getloadavg()[:2])
    rates = [v["setpoint_rate_min_1s_hz"] for v in run.summary["vehicles"]]
    numbers.update(load_average=load, rate_target_hz=RATE_HZ, rate_bound_hz=RATE_SANITY_HZ,
                   setpoint_rate_min_1s_hz=rates, relayed=list(relayed),
                   peak_setpoint_mps2=[v["peak_setpoint_mps2"] for v in run.summary["vehicles"]])
    sent = {name: d.get("setpoint_rate_min_1s_hz") for name, d in run.done.items()}
    numbers.update(sent_rate_min_1s_hz=sent)
    for name, rate in sent.items():  # as each follower sent them, relayed or not
        bound = RATE_HZ if load <= RATE_LOAD_MAX else RATE_SANITY_HZ
        assert rate is None or rate >= bound, (name, rate, load)
    for k, v in enumerate(run.summary["vehicles"]):
        assert v["setpoints_rejected"] == {}, v  # no NaN/inf (wire.decode_setpoint refuses them), no other mask
        assert v["over_accel_limit"] == 0 and v["peak_setpoint_mps2"] <= LIMIT * (1 + 1e-6), v
        assert v["zero_setpoints_at_speed"] == 0, v
        bound = RATE_HZ if load <= RATE_LOAD_MAX and k not in relayed else RATE_SANITY_HZ
        assert v["setpoint_rate_min_1s_hz"] is None or v["setpoint_rate_min_1s_hz"] >= bound, (v, load)
    assert run.summary["finite"] and run.summary["collisions"] == 0, _closest(run)
    print(f"setpoint rate, worst 1 s window per vehicle: {rates} Hz, as sent: {list(sent.values())} Hz (target "
          f"{RATE_HZ:g} Hz at load <= {RATE_LOAD_MAX:g}; relayed {list(relayed)}), load average up to {load:.1f}")


def _closest(run: _FlightRun) -> str:
    """When and between whom the closest approach of the run was (from its timeseries)."""
    ts = np.load(run.tmp / "out" / "timeseries.npz")
    p, l, t = ts["positions"], ts["leaders"], ts["t"]
    n = p.shape[1]
    ff = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1) + np.eye(n) * 1e9
    fl = np.linalg.norm(p[:, :, None] - l[:, None, :], axis=-1)
    k, a, b = np.unravel_index(np.argmin(ff), ff.shape)
    kl, al, bl = np.unravel_index(np.argmin(fl), fl.shape)
    return (f"closest followers f{a + 1}-f{b + 1} {ff[k, a, b]:.3f} m at t={t[k]:.2f} s; follower f{al + 1} to "
            f"leader l{bl + 1} {fl[kl, al, bl]:.3f} m at t={t[kl]:.2f} s; summary collisions "
            f"{run.summary['collisions']}, engaged at {run.summary['all_offboard_at_s']} s")


def _handed_back_on_exit(run: _FlightRun, name: str) -> None:
    """A clean exit is a hand-back: the hold mode commanded, confirmed from the heartbeat, the stream stopped."""
    text = run.transitions(name)
    assert re.search(r"-> hand_back \(exit\)\n.*hand_back -> handed_back \(the autopilot's hold mode confirmed",
                     text), text
    v = run.summary["vehicles"][int(name[1:]) - 1]
    assert v["custom_mode"] == PX4_HOLD and v["events"][-1].endswith("(commanded)"), v


@pytest.mark.slow
def test_three_followers_over_signed_mavlink_contain_and_ride_out_input_faults(tmp_path):
    """Three followers, every link signed; f1 through MAVProxy, f2 through a relay. Faults while the team
    is contained: NaN velocity fields, 1 s of silence (the relay) and a foreign GENERIC heartbeat with the
    vehicle's ids (unsigned) on f2, a 1e6 m and a 3e38 m glitch of five samples, zero velocity fields and
    +1000 m for 2 s on f3. Each is ridden out (recovered, the vehicle in OFFBOARD, inside the hull), then
    every follower is stopped with SIGTERM and hands its vehicle back."""
    mavproxy = _mavproxy()
    if mavproxy is None:
        pytest.skip("mavproxy.py is not installed (pip package mavproxy)")
    at = dict(since="engaged")
    faults = [
        dict(kind="nan_field", follower=2, at_s=8.0, fields=["vx", "vy", "vz"], duration_s=3.0, **at),
        dict(kind="foreign_heartbeat", follower=2, at_s=14.0, autopilot="generic", duration_s=3.0, **at),
        dict(kind="position_glitch", follower=3, at_s=8.0, size_m=1e6, samples=5, **at),
        dict(kind="zero_velocity", follower=3, at_s=10.0, duration_s=3.0, **at),
        dict(kind="position_jump", follower=3, at_s=14.0, size_m=1000.0, duration_s=2.0, **at),
        dict(kind="position_glitch", follower=3, at_s=19.0, size_m=3e38, samples=5, **at),
    ]
    run = _FlightRun(tmp_path, faults, key=_key_file(tmp_path))
    proxy_port = _free_udp_ports(1)[0]
    relay = _Relay(run.ports[1])
    relay.start()
    try:
        run.start_server()
        (tmp_path / "mavproxy").mkdir()
        run.procs.append(_Proc("mavproxy", [mavproxy, f"--master=udpout:127.0.0.1:{run.ports[0]}",
                                            f"--out=udpin:127.0.0.1:{proxy_port}", "--daemon", "--non-interactive",
                                            "--nowait", "--streamrate=-1", "--default-modules=",
                                            f"--state-basedir={tmp_path / 'mavproxy'}"], tmp_path / "mavproxy.log"))
        run.start_followers([f"udpout:127.0.0.1:{proxy_port}", f"udpout:127.0.0.1:{relay.port}",
                             f"udpout:127.0.0.1:{run.ports[2]}"])
        # f2's vehicle goes silent for 1 s once its NaN fault is over (the relay drops the vehicle's side)
        run.server.wait_line(r"@fault fault 1 on f2 ended", 240)
        mute_at = time.monotonic()
        relay.mute_until = mute_at + 1.0
        t_degraded, _ = run.followers[1].wait_line(r"safety: \w+ -> degraded \(own state", 30, after=mute_at)
        t_back, _ = run.followers[1].wait_line(r"safety: degraded -> recovered", 30, after=t_degraded)
        run.wait_faults()
    finally:
        run.finish()  # the relay still carries f2's hand-back
        relay.stopping.set()
    s = run.summary
    numbers = {"degraded_after_mute_s": t_degraded - mute_at, "recovered_after_s": t_back - t_degraded,
               "relay_dropped": relay.dropped, "all_engaged_at_s": s["all_offboard_at_s"],
               "min_distance_m": s["min_distance_m"],
               "faults": [{k: f[k] for k in ("kind", "follower", "max_excursion_m", "outside_hull_max_m",
                                              "back_in_hull_s", "outcome")} for f in s["faults"]],
               "episodes": {n: d["safety"]["episodes"] for n, d in run.done.items()},
               "state_rejected": {n: d["state_rejected"] for n, d in run.done.items()},
               "state_replaced": {n: d["state_replaced"] for n, d in run.done.items()}}
    _safe_stream(run, numbers, relayed=(0, 1))  # f1 via MAVProxy, f2 via the relay
    (tmp_path / "flight_numbers.json").write_text(json.dumps(numbers, indent=2))
    print("flight numbers:", json.dumps(numbers))
    assert all(run.codes[f.name] == 0 for f in run.followers), (run.codes, [f.text()[-2000:] for f in run.followers])
    # every fault ridden out: the vehicle stayed in its box, in OFFBOARD, inside the hull 5 s after it
    for f in s["faults"]:
        assert f["max_excursion_m"] <= FAULT_BOX_M and f["outside_hull_end_m"] == 0.0, f
        assert f["outcome"] == "OFFBOARD (commanded)", f
    # ... and the followers say so: refused and replaced samples counted, nothing handed back before the exit
    d1, d2, d3 = (run.done[f"f{i}"] for i in (1, 2, 3))
    assert not any(d["alarms"] for d in (d1, d2, d3)), [d["alarms"] for d in (d1, d2, d3)]
    sent = int(run.fault(2)["note"].split()[0])  # the foreign heartbeats: every one dropped, none an alarm
    got = d2["link_rejected"]
    assert sent >= 10 and set(got) == {"unsigned"} and 0.8 * sent <= got["unsigned"] <= sent, (sent, got)
    assert d2["state_replaced"]["velocity_nonfinite"] >= 100  # 3 s at 50 Hz, minus the loaded machine's losses
    assert d3["state_replaced"]["velocity_zero_fields"] >= 100
    assert d3["state_rejected"]["position_jump"] >= 10 + 80  # two glitches of five, and ~2 s of the jump
    for d in (d1, d2, d3):
        assert all(ep["outcome"] == "recovered" for ep in d["safety"]["episodes"][:-1]), d["safety"]["episodes"]
    jump = [ep for ep in d3["safety"]["episodes"] if ep["outcome"] == "recovered"]
    assert jump and max(ep["lasted_s"] for ep in jump) <= 2.0 + 0.25 + 0.2 + 1.0  # the fault, the staleness, recover_s
    assert numbers["degraded_after_mute_s"] < 0.25 + 1.0 and relay.dropped > 0
    # signing: followers 2 and 3 sent only genuine frames; MAVProxy's own unsigned ones were refused
    assert s["vehicles"][1]["link_rejected"] == {} and s["vehicles"][2]["link_rejected"] == {}
    assert s["vehicles"][0]["link_rejected"].get("unsigned", 0) > 0
    for f in run.followers:
        _handed_back_on_exit(run, f.name)
        text = f.text()  # PX4's order: the stream first, then arm, then OFFBOARD, confirmed from the heartbeat
        steps = [text.index(x) for x in ("px4: wait_heartbeat -> wait_stream", "request: arm",
                                         "request: set OFFBOARD", "px4: offboard -> engaged", "controller started")]
        assert steps == sorted(steps), text[-3000:]


@pytest.mark.slow
def test_silence_reboot_and_a_foreign_heartbeat_on_an_unsigned_link_hand_back(tmp_path):
    """4 s of silence: brake, then hand back after degraded_max_s; a reboot: an alarm, hand back; a foreign
    ArduPilot heartbeat with the vehicle's ids on an unsigned link: an alarm, brake and hand back at once."""
    at = dict(since="engaged", at_s=8.0)
    faults = [dict(kind="silence", follower=1, duration_s=4.0, **at),
              dict(kind="reboot", follower=2, duration_s=2.0, **at),
              dict(kind="foreign_heartbeat", follower=3, autopilot="ardupilot", duration_s=3.0, **at)]
    # the operator allows re-engagement: f1 takes its vehicle back once the silence is over; the alarms never
    run = _FlightRun(tmp_path, faults, scenario=_scenario_file(tmp_path, **{"vehicles.reengage": True})).start()
    try:
        run.wait_faults()
    finally:
        run.finish()
    numbers = {"faults": run.summary["faults"], "episodes": {n: d["safety"]["episodes"] for n, d in run.done.items()}}
    _safe_stream(run, numbers)
    print("hand-back numbers:", json.dumps(numbers))
    for k, name in ((1, "f1"), (2, "f2"), (3, "f3")):
        f, text = run.fault(k), run.transitions(name)
        assert f["max_excursion_m"] <= FAULT_BOX_M, f  # braked, then held by the autopilot where it was
        assert "-> handed_back (the autopilot's hold mode confirmed" in text, text
        if k > 1:
            assert f["outcome"].startswith("AUTO.LOITER") and f["outcome"].endswith("(commanded)"), f
    text = run.transitions("f1")
    assert re.search(r"degraded -> hand_back \(degraded for 3 s.*\n.*handed_back.*\n.*handed_back -> starting "
                     r"\(the fault cleared and the operator allows re-engagement\)\n.*starting -> recovered", text), text
    assert run.fault(1)["outcome"] == "OFFBOARD (commanded)", run.fault(1)  # taken back after the silence
    assert run.done["f2"]["alarms"] == ["the vehicle rebooted (its clock went back)"]
    assert run.done["f3"]["alarms"][0].startswith("the vehicle's heartbeat changed to autopilot 3")
    assert "engaged -> hand_back (the vehicle's heartbeat changed" in run.transitions("f3")
    for v in run.summary["vehicles"]:
        assert v["failsafes"] == 0 or v["system_id"] == 2, v  # the rebooting vehicle's own failsafe only


@pytest.mark.slow
def test_offboard_refused_hands_back_after_the_engagement_timeout(tmp_path):
    scenario = _scenario_file(tmp_path, **{"vehicles.engage_timeout_s": 6.0})
    run = _FlightRun(tmp_path, [dict(kind="reject_offboard", follower=2, at_s=0.0)], scenario=scenario).start()
    try:
        run.followers[1].wait_line(r"hand_back -> handed_back", 180)
        run.followers[0].wait_line(r"controller started", 60)
        run.wait_server_time(float(run.server.wait_line(r"@mavlink t=([0-9.]+)", 10)[1].group(1)) + 3.0)
    finally:
        run.finish()
    text = run.transitions("f2")
    assert "starting -> hand_back (not engaged within 6 s of the first request" in text, text
    v2 = run.summary["vehicles"][1]
    assert v2["offboard_since_s"] is None and v2["acks"].get("176:DENIED", 0) >= 3, v2
    assert v2["custom_mode"] == PX4_HOLD
    _safe_stream(run, {})


def _five_on_the_papers_graph(tmp_path) -> str:
    """The paper's G^f for five followers, at flight.toml's rate and limits. Every follower observes all four
    leaders, so the team's average (the centroid) is the same with one follower fewer; edge 8 m for five
    vehicles d_r apart (in-process: contained from 3.0-4.1 s, seeds 1-3 and 8); leaders at half the pace, so
    a vehicle handed back (held where it was) is still near the hull a few seconds later."""
    paper = load_scenario("paper")
    return _scenario_file(tmp_path, **{
        "team.followers": 5, "graphs.follower_neighbors": paper.graphs.follower_neighbors,
        "graphs.observed_leaders": [[1, 2, 3, 4]] * 5, "leaders.edge_m": 8.0, "leaders.period_s": 160.0,
        "followers.start_box_m": 6.5,
        "vehicles.follower": [{"link": "mavlink", "url": f"udpout:127.0.0.1:{14601 + i}", "system_id": i + 1}
                              for i in range(5)]})


@pytest.mark.slow
def test_a_neighbour_exits_on_the_papers_graph_and_the_others_go_on_without_it(tmp_path):
    run = _FlightRun(tmp_path, [dict(kind="exit", follower=1, signal="TERM", since="engaged", at_s=8.0)], n=5,
                     scenario=_five_on_the_papers_graph(tmp_path)).start()
    try:
        run.wait_server_time(run.wait_faults() + 10.0)  # the four go on for 15 s after the exit
    finally:
        run.finish()
    f = run.fault(1)
    numbers = {"fault": f, "outside_hull_end_m": run.summary["outside_hull_end_m"],
               "episodes": {n: d["safety"]["episodes"] for n, d in run.done.items()}}
    _safe_stream(run, numbers)
    print("exit numbers:", json.dumps(numbers))
    assert f["note"].startswith("SIGTERM sent to pid") and run.codes["f1"] == 0
    _handed_back_on_exit(run, "f1")
    assert f["max_excursion_m"] <= FAULT_BOX_M, f  # the exiting vehicle: braked, held where it was
    assert max(f["team_outside_hull_end_m"]) <= 2.0, f  # 5 s after the exit nobody is 2 m from the hull
    assert max(run.summary["outside_hull_end_m"][1:]) <= 2.0, run.summary["outside_hull_end_m"]  # 15 s after
    for i in (2, 3, 4, 5):  # the rest of G^f is connected: everyone goes on, nobody brakes or hands back
        d = run.done[f"f{i}"]
        assert [ep["what"] for ep in d["safety"]["episodes"]] == ["exit"], d["safety"]  # only the test's own end
        assert run.summary["vehicles"][i - 1]["failsafes"] == 0
    for i in (2, 3, 5):  # f1's neighbours say so
        assert run.done[f"f{i}"]["lost_neighbours"] == ["f1"]
        assert "neighbours lost: f1; consensus on the remaining graph" in run.followers[i - 1].text()


@pytest.mark.slow
def test_a_neighbour_killed_on_a_path_cuts_the_graph_and_its_neighbours_hand_back(tmp_path):
    scenario = _scenario_file(tmp_path, **{"graphs.follower_neighbors": [[2], [1, 3], [2]]})
    run = _FlightRun(tmp_path, [dict(kind="exit", follower=2, signal="KILL", since="engaged", at_s=8.0)],
                     scenario=scenario).start()
    try:
        run.wait_faults()
        for i in (0, 2):
            run.followers[i].wait_line(r"hand_back -> handed_back", 30)
    finally:
        run.finish()
    f = run.fault(1)
    _safe_stream(run, {})
    assert run.codes["f2"] == -signal.SIGKILL
    # the killed follower's vehicle: its own offboard-loss failsafe, 1 s after the last setpoint
    assert run.summary["vehicles"][1]["failsafes"] == 1 and f["outcome"].startswith("AUTO.LOITER (failsafe"), f
    for name in ("f1", "f3"):
        text = run.transitions(name)
        assert "engaged -> degraded (neighbours lost: G^f without f2 is not connected" in text, text
        assert "degraded -> hand_back (degraded for 3 s" in text, text


@pytest.mark.slow
def test_detections_from_the_vehicles_own_reports_filtered_by_d_r(tmp_path):
    """The other detection source: every vehicle's reported state over Zenoh (leaders from the server)."""
    ports = _free_udp_ports(3)
    ep = _free_tcp_endpoint()
    run_id = f"vehicles{os.getpid()}"
    serve_s = 35.0
    procs: list[_Proc] = []
    try:
        server = _server(tmp_path, run_id, ep, ports, serve_s)
        procs.append(server)
        server.wait_line(r"^up: ", 120)
        followers = [_follower(tmp_path, i + 1, run_id, ep, f"udpout:127.0.0.1:{p}", "--engage",
                               "--detections", "vehicles") for i, p in enumerate(ports)]
        procs += followers
        for f in followers:
            f.wait_line(r"detections from vehicles", 150)
        assert server.proc.wait(serve_s + 120) == 0, server.text()[-3000:]
    finally:
        codes = {p.name: p.stop() for p in reversed(procs)}
    assert all(codes[f.name] == 0 for f in followers), codes
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    print("vehicles source:", json.dumps({k: summary[k] for k in (
        "contained_from_s", "contained_after_engaged_s", "min_distance_m", "collisions")}))
    assert summary["contained_from_s"] is not None and summary["collisions"] == 0, summary
    for v in summary["vehicles"]:
        assert v["setpoints_rejected"] == {} and v["setpoint_rate_hz"] >= 0.9 * summary["control_rate_hz"], v


def test_a_brake_steps_away_from_a_neighbour_inside_the_detection_radius():
    """safety.brake toward eq. (8)'s v_col: at rest next to a vehicle inside d_r, the brake pushes away
    from it; with no detection it is the plain stop."""
    from agents.tracking import repulsion, repulsive_velocity

    sc = load_scenario("flight")
    rep = repulsion(sc)[0]
    p, other = np.zeros(3), np.array([[2 * sc.team.radius_m + 0.1, 0.0, 0.0]])
    v_col = repulsive_velocity(p, other, rep)[0]
    u = safety.brake((0.0, 0.0, 0.0), 0.5, 8.0, toward=v_col)
    assert u[0] < 0.0 and u[1] == u[2] == 0.0  # away from the neighbour at +x
    assert safety.brake((1.0, 0.0, 0.0), 0.5, 8.0) == safety.brake((1.0, 0.0, 0.0), 0.5, 8.0, toward=(0, 0, 0))
    assert math.hypot(*safety.brake((0.0, 0.0, 0.0), 0.01, 8.0, toward=v_col)) <= 8.0 + 1e-12
