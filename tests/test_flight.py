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


def _server(tmp_path, run_id, ep, ports, duration, *extra) -> _Proc:
    return _Proc("server", [PY, "-m", "launch.cli", "sim-server", "--mavlink", "--scenario", "flight",
                            "--run-id", run_id, "--out", str(tmp_path / "out"), "--listen", ep,
                            "--ports", ",".join(map(str, ports)), "--duration", str(duration), *extra],
                 tmp_path / "server.log")


def _follower(tmp_path, i, run_id, ep, url, *extra) -> _Proc:
    return _Proc(f"f{i}", [PY, "-m", "launch.cli", "agent", "--scenario", "flight", "--follower", f"f{i}",
                           "--run-id", run_id, "--server", ep, "--link", f"mavlink:{url}", "--vehicle-timeout", "120",
                           *extra], tmp_path / f"f{i}.log")


def _mavproxy() -> str | None:
    exe = shutil.which("mavproxy.py") or str(Path(PY).parent / "mavproxy.py")
    return exe if Path(exe).exists() else None


# ---- the simulated vehicle's rules --------------------------------------------------------------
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


# ---- end to end -------------------------------------------------------------------------------------
def test_three_followers_over_signed_mavlink_reach_containment_one_through_mavproxy(tmp_path):
    mavproxy = _mavproxy()
    if mavproxy is None:
        pytest.skip("mavproxy.py is not installed (pip package mavproxy)")
    key = _key_file(tmp_path)
    ports = _free_udp_ports(4)
    vehicle_ports, proxy_port = ports[:3], ports[3]
    ep = _free_tcp_endpoint()
    run_id = f"flight{os.getpid()}"
    serve_s = 55.0
    procs: list[_Proc] = []
    relay = _Relay(vehicle_ports[1])
    relay.start()
    try:
        server = _server(tmp_path, run_id, ep, vehicle_ports, serve_s, "--signing-key-file", str(key))
        procs.append(server)
        server.wait_line(r"^up: ", 120)
        (tmp_path / "mavproxy").mkdir()
        procs.append(_Proc("mavproxy", [mavproxy, f"--master=udpout:127.0.0.1:{vehicle_ports[0]}",
                                        f"--out=udpin:127.0.0.1:{proxy_port}", "--daemon", "--non-interactive",
                                        "--nowait", "--streamrate=-1", "--default-modules=",
                                        f"--state-basedir={tmp_path / 'mavproxy'}"], tmp_path / "mavproxy.log"))
        urls = [f"udpout:127.0.0.1:{proxy_port}", f"udpout:127.0.0.1:{relay.port}",
                f"udpout:127.0.0.1:{vehicle_ports[2]}"]
        followers = [_follower(tmp_path, i + 1, run_id, ep, url, "--engage", "--signing-key-file", str(key))
                     for i, url in enumerate(urls)]
        procs += followers
        for f in followers:
            f.wait_line(r"controller started", 150)
        # follower 2's vehicle goes silent for 1 s, a while after it started: hold, then recovery
        f2 = followers[1]
        time.sleep(6.0)
        mute_at = time.monotonic()
        relay.mute_until = mute_at + 1.0
        t_hold, _ = f2.wait_line(r"hold \(zero acceleration\): own state", 30, after=mute_at)
        t_back, _ = f2.wait_line(r"resumed after", 30, after=t_hold)
        assert server.proc.wait(serve_s + 120) == 0, server.text()[-3000:]
    finally:
        relay.stopping.set()
        codes = {p.name: p.stop() for p in reversed(procs)}
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    done = {}
    for f in followers:
        _, m = f.wait_line(r"^(done|stopped): (\{.*\})$", 5)
        done[f.name] = json.loads(m.group(2))
    n_assert = dict(codes)
    assert all(codes[f.name] == 0 for f in followers), (n_assert, [f.text()[-2000:] for f in followers])
    sc_rate = summary["control_rate_hz"]
    numbers = {
        "setpoint_rate_hz": [v["setpoint_rate_hz"] for v in summary["vehicles"]],
        "setpoints_fewest_in_1s": [v["setpoints_fewest_in_1s"] for v in summary["vehicles"]],
        "setpoint_max_gap_s": [v["setpoint_max_gap_s"] for v in summary["vehicles"]],
        "all_engaged_at_s": summary["all_offboard_at_s"],
        "contained_from_s": summary["contained_from_s"],
        "contained_after_engaged_s": summary["contained_after_engaged_s"],
        "min_distance_m": summary["min_distance_m"],
        "collisions": summary["collisions"],
        "peak_accel_mps2": summary["peak_accel_mps2"],
        "hold_reaction_s": t_hold - mute_at,
        "hold_to_resume_s": t_back - t_hold,
        "relay_dropped": relay.dropped,
        "signing_rejected": [v["signing_rejected"] for v in summary["vehicles"]],
        "follower_overruns": [d["overruns"] for d in done.values()],
        "follower_clamped": [d["counts"].get("clamped", 0) for d in done.values()],
    }
    (tmp_path / "flight_numbers.json").write_text(json.dumps(numbers, indent=2))
    print("flight numbers:", json.dumps(numbers))
    # the vehicles saw only accel-only LOCAL_NED setpoints, at the configured rate (within 10 %)
    for v in summary["vehicles"]:
        assert v["setpoints_rejected"] == {}, v
        assert not set(v["other_messages"]) & {"SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET"}
        assert v["setpoint_rate_hz"] >= 0.9 * sc_rate, v
        assert v["failsafes"] == 0 and v["offboard_since_s"] is not None, v
        assert v["over_accel_limit"] == 0
    # signing: followers 2 and 3 sent only genuine frames; MAVProxy's own unsigned ones were refused
    assert summary["vehicles"][1]["signing_rejected"] == {} and summary["vehicles"][2]["signing_rejected"] == {}
    assert summary["vehicles"][0]["signing_rejected"].get("unsigned", 0) > 0
    # containment, no collision, finite, within the acceleration limit
    assert summary["status"] == "ok" and summary["finite"]
    assert summary["contained_from_s"] is not None, summary
    assert summary["collisions"] == 0 and summary["min_distance_m"] > 2 * 0.25
    assert summary["peak_accel_mps2"] <= 8.0 * (1 + 1e-6)  # the clamp, read back from float32 fields
    # the silenced vehicle: hold within the staleness limit (0.25 s, + scheduling slack), then back
    assert relay.dropped > 0 and numbers["hold_reaction_s"] < 0.25 + 1.0
    assert done["f2"]["holds"] >= 1
    for f in followers:
        d = done[f.name]
        assert d["autopilot"] == "px4" and d["engagement"] in ("engaged", "link_lost"), d
        assert d["controller"]["nonfinite_commands"] == 0
        # PX4's order: the stream first (wait_stream), then arm, then OFFBOARD, confirmed from the heartbeat
        text = f.text()
        steps = [text.index(s) for s in ("px4: wait_heartbeat -> wait_stream", "request: arm",
                                          "request: set OFFBOARD", "px4: offboard -> engaged", "controller started")]
        assert steps == sorted(steps), text[-3000:]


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
