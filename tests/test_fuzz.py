"""Fuzzing every wire decoder and the scenario loader with hypothesis (issue 15).

Inputs: random bytes, bit flips and truncations of valid frames, and valid frames whose numbers
are non-finite or extreme. The property: a decoder either refuses (WireError, or ScenarioError for
the loader) or returns numbers that are finite and inside the scenario's limits; no other exception,
ever. The fast suite runs FAST examples per decoder and input kind; the slow one SLOW (10,000 per
decoder at least: three input kinds each).
"""

from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import wire
from protocol.limits import WireLimits
from protocol.messages import FollowerObservation, LeaderLookahead
from protocol.scenario import ScenarioError, bundled_scenarios, load_scenario, parse_scenario
from sim_server.world import World

FAST, SLOW = 100, 4_000
SC = load_scenario("paper-tuned")
LIM = WireLimits.from_scenario(SC)
EP = wire.MavlinkEndpoint(system=1, component=wire.ONBOARD_COMPONENT)
SERVER_EP = wire.MavlinkEndpoint(system=1, component=wire.AUTOPILOT_COMPONENT)
ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e300, -1e300, 3e13, 1e-300]))
ANY_FLOAT32 = st.one_of(st.floats(width=32), st.sampled_from([3e38, -3e38, 3e13, 1e-38]))  # MAVLink's fields


def _inside(values, bound: float) -> bool:
    a = np.asarray(values, dtype=np.float64)
    return bool(np.isfinite(a).all() and (np.abs(a) <= bound).all())


# ---- what each decoder must return when it does not refuse -------------------------------------
def _sensors(buf):
    f, k, t, pos, vel, det, lp, lv, ahead = wire.read_sensors(buf, EP, limits=LIM, follower=0)
    assert f == 0 and 0 <= k <= LIM.steps and t == LIM.time_of(k)
    assert _inside(pos, LIM.position_m) and _inside(vel, LIM.speed_mps)
    assert _inside(det, LIM.position_m) and _inside(lp, LIM.position_m) and _inside(lv, LIM.speed_mps)
    if ahead is not None:
        assert ahead[0] == LIM.time_of(k + 1) and _inside(ahead[1], LIM.position_m)
        assert _inside(ahead[2], LIM.speed_mps)


def _estimate(buf):
    f, k, ex, deg, nums = wire.read_estimate(buf, limits=LIM, sender=1)
    assert f == 1 and deg == LIM.degrees[1] and ex < LIM.substeps and k <= LIM.steps
    assert _inside(nums, LIM.position_m)


def _hello(buf):
    f, heard = wire.decode_hello(buf, limits=LIM, sender=1)
    assert f == 1 and len(set(heard)) == len(heard) and all(0 <= j < LIM.followers for j in heard)


def _setpoint(buf):
    u = wire.read_setpoint(buf, SERVER_EP, follower=0, limits=LIM)
    assert _inside(u, LIM.accel_mps2) and math.hypot(*u) <= LIM.accel_mps2


def _status(buf):
    wire.check_status(buf, follower=0, step=7, limits=LIM)
    f = wire.decode_team_status([buf])
    assert _inside(f.estimate, LIM.position_m) and _inside(f.leader_average, LIM.position_m)
    assert _inside(f.command, LIM.accel_mps2) and np.isfinite(f.repulsive_velocity).all()
    for field in (f.distance_error, f.distance_funnel, f.velocity_error, f.velocity_funnel, f.consensus_ratio):
        assert not np.isinf(field).any()  # NaN is a controller's "not applicable" (a baseline has no rho_v)


# ---- valid frames, and valid frames with arbitrary numbers ------------------------------------
def _valid_sensors() -> bytes:
    return wire.encode_sensors(World(SC, 1).observe_all(ahead=True)[0], wire.MavlinkEndpoint(
        system=1, component=wire.AUTOPILOT_COMPONENT))


VALID = {
    "sensors": _valid_sensors(),
    "estimate": wire.encode_estimate(wire.estimate_message(1, 5, LIM.degrees[1], [0.1, -0.2, 0.3, 1e-3, 0.0, -1e-3])),
    "hello": wire.encode_hello(1, [0, 2]),
    "setpoint": wire.encode_setpoint(EP, follower=0, t=0.007, accel=(1.0, -2.0, 3.0)),
    "status": wire.encode_status_values(follower=0, step=7, values=[0.5] * 17, counters={"contacts": 2}),
}


def _sensors_with(x) -> bytes:
    nums, state, t = x
    rows = np.array(nums, dtype=np.float64).reshape(3, 3)
    obs = FollowerObservation(follower=0, step=3, t=t, position=np.array(state[:3]), velocity=np.array(state[3:]),
                              detections=rows[:1], leader_positions=rows[1:2], leader_velocities=rows[2:],
                              ahead=LeaderLookahead(t + LIM.dt_s, rows[1:2], rows[2:]))
    return wire.encode_sensors(obs, wire.MavlinkEndpoint(system=1, component=wire.AUTOPILOT_COMPONENT))


def _setpoint_with(u) -> bytes:
    mav = wire.MavlinkEndpoint(system=1, component=wire.ONBOARD_COMPONENT).mav
    n, e, d = wire.world_to_ned(u)
    return mav.set_position_target_local_ned_encode(7, 1, wire.AUTOPILOT_COMPONENT, wire.MAV_FRAME_LOCAL_NED,
                                                    wire.ACCEL_ONLY_TYPE_MASK, 0, 0, 0, 0, 0, 0, n, e, d, 0, 0
                                                    ).pack(mav)


ARBITRARY = {
    "sensors": st.tuples(st.lists(ANY_FLOAT, min_size=9, max_size=9), st.lists(ANY_FLOAT32, min_size=6, max_size=6),
                         st.sampled_from([3 * LIM.dt_s, 0.0, -5.0, 1e9])).map(_sensors_with),
    "estimate": st.tuples(st.integers(0, 2 ** 32 - 1), st.integers(0, 2 ** 16 - 1),
                          st.lists(ANY_FLOAT, min_size=6, max_size=6)).map(
        lambda x: wire.encode_estimate(wire.estimate_message(1, x[0], x[1], x[2]))),
    "hello": st.lists(st.integers(0, 2 ** 16 - 1), max_size=40).map(lambda heard: wire.encode_hello(1, heard)),
    "setpoint": st.lists(ANY_FLOAT32, min_size=3, max_size=3).map(_setpoint_with),
    "status": st.lists(ANY_FLOAT, min_size=17, max_size=17).map(
        lambda v: wire.encode_status_values(follower=0, step=7, values=v, counters={})),
}
CHECK = {"sensors": _sensors, "estimate": _estimate, "hello": _hello, "setpoint": _setpoint, "status": _status}


def _mutations(valid: bytes):
    """Bit flips and truncations of a valid frame (and both at once)."""
    flips = st.lists(st.tuples(st.integers(0, len(valid) - 1), st.integers(0, 7)), min_size=1, max_size=4)

    def flip(spec):
        b = bytearray(valid)
        for i, bit in spec:
            b[i] ^= 1 << bit
        return bytes(b)

    return st.one_of(flips.map(flip), st.integers(0, len(valid) - 1).map(lambda n: valid[:n]),
                     st.tuples(flips, st.integers(0, len(valid))).map(lambda x: flip(x[0])[:x[1]]))


INPUTS = {
    "random bytes": lambda kind: st.binary(max_size=2 * len(VALID[kind]) + 16),
    "flipped or truncated": lambda kind: _mutations(VALID[kind]),
    "arbitrary numbers": lambda kind: ARBITRARY[kind],
}


def _fuzz(kind: str, inputs: str, examples: int) -> None:
    check = CHECK[kind]
    refused = []

    @settings(max_examples=examples, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(INPUTS[inputs](kind))
    def prop(buf):
        try:
            check(buf)
        except wire.WireError as err:
            refused.append(err.reason)

    prop()
    if inputs != "arbitrary numbers" or kind != "hello":
        assert refused, f"{kind}, {inputs}: nothing was refused: the inputs do not reach the checks"


def test_the_valid_frames_pass_their_checks():
    for kind, buf in VALID.items():
        CHECK[kind](buf)


@pytest.mark.parametrize("inputs", list(INPUTS))
@pytest.mark.parametrize("kind", list(CHECK))
def test_every_decoder_refuses_or_returns_possible_numbers(kind, inputs):
    _fuzz(kind, inputs, FAST)


@pytest.mark.slow
@pytest.mark.parametrize("inputs", list(INPUTS))
@pytest.mark.parametrize("kind", list(CHECK))
def test_every_decoder_refuses_or_returns_possible_numbers_at_length(kind, inputs):
    """3 input kinds x 4,000 = 12,000 generated inputs per decoder."""
    _fuzz(kind, inputs, SLOW)


# ---- the scenario loader ------------------------------------------------------------------------
BASE = tomllib.loads(bundled_scenarios()["paper-tuned"].read_text())
LEAVES = [(sec, key) for sec, body in BASE.items() if isinstance(body, dict) for key in body
          if not isinstance(body[key], dict)]
JSONISH = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-10 ** 12, 10 ** 12), ANY_FLOAT, st.text(max_size=8)),
                       lambda inner: st.one_of(st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=6), inner,
                                                                                             max_size=4)), max_leaves=12)


def _loader(examples: int) -> None:
    outcomes = {"refused": 0, "accepted": 0}

    @settings(max_examples=examples, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(st.lists(st.tuples(st.sampled_from(LEAVES), JSONISH), min_size=1, max_size=3))
    def prop(changes):
        data = copy.deepcopy(BASE)
        for (sec, key), value in changes:
            data[sec][key] = value
        try:
            sc = parse_scenario(data)
        except ScenarioError:
            outcomes["refused"] += 1
            return
        outcomes["accepted"] += 1
        assert sc.steps >= 1 and math.isfinite(sc.dt) and sc.dt > 0
        WireLimits.from_scenario(sc)  # a scenario that loads has finite limits
        assert math.isfinite(WireLimits.from_scenario(sc).position_m)

    prop()
    assert outcomes["refused"] > 0


def test_the_scenario_loader_refuses_or_accepts_valid_data_only():
    _loader(FAST)


@pytest.mark.slow
def test_the_scenario_loader_refuses_or_accepts_valid_data_only_at_length():
    _loader(10_000)


def test_the_scenario_loader_refuses_any_text_that_is_not_a_scenario(tmp_path):
    @settings(max_examples=FAST, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(st.text(max_size=200))
    def prop(text):
        p = tmp_path / "s.toml"
        p.write_text(text)
        with pytest.raises(ScenarioError):
            load_scenario(p)

    prop()
