"""The follower's physical layer: eqs. (7)-(10) by hand, and the compiled step pinned to them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from agents.driver import sensed
from agents.follower import PHYSICAL, PHYSICAL_STATE, Follower, physical_step
from agents.funnels import exponential_funnel, funnel_decay, initial_funnel, recovered_funnel, transformed_distance
from agents.jit import records
from agents.tracking import (acceleration_command, distance_funnel_rate, distance_funnel_step, end_of_hold_command,
                             reference_velocity, repulsion, repulsive_velocity, tracking_gains, unit)
from protocol.messages import FollowerObservation
from protocol.scenario import load_scenario


@pytest.fixture(scope="module")
def tuned():
    return load_scenario("paper-tuned")


def _gains(sc, **fields):
    """The scenario's TRACKING record with ``fields`` replaced ("distance__lam" for a nested one)."""
    a = tracking_gains(sc)
    for name, value in fields.items():
        *outer, inner = name.split("__")
        (a[outer[0]] if outer else a)[inner] = value
    return a


def test_repulsive_velocity_eq8_by_hand(tuned):
    sc = tuned.replace(**{"team.radius_m": 0.2, "sensing.detection_radius_m": 0.8,
                          "numerics.repulsion_gap_floor_m": 1e-6})
    rep = repulsion(sc)[0]
    p = np.zeros(3)
    v, gap, contacts = repulsive_velocity(p, np.array([[0.6, 0.0, 0.0], [0.0, -0.5, 0.0]]), rep)
    k1 = 1 / (0.6 - 0.4) - 1 / (0.8 - 0.4)
    k2 = 1 / (0.5 - 0.4) - 1 / (0.8 - 0.4)
    np.testing.assert_allclose(v, [-0.6 * k1, 0.5 * k2, 0.0], rtol=1e-14)
    assert gap == pytest.approx(0.1) and contacts == 0
    # at d_r the term vanishes; at contact it is finite and counted
    v, _, _ = repulsive_velocity(p, np.array([[0.8, 0.0, 0.0]]), rep)
    assert np.abs(v).max() < 1e-12
    v, gap, contacts = repulsive_velocity(p, np.array([[0.3, 0.0, 0.0]]), rep)
    assert contacts == 1 and np.isfinite(v).all() and gap < 0
    assert repulsive_velocity(p, np.zeros((0, 3)), rep) == ((0.0, 0.0, 0.0), math.inf, 0)


def test_reference_velocity_funnel_rate_and_command_by_hand(tuned):
    g = _gains(tuned, k_d=4.0, eta=1.0, gamma=2.0, k_v=4.0, distance__lam=2.0, distance__rho_inf=0.01)[0]
    ud = np.array([1.0, 0.0, 0.0])
    vcol = np.array([-0.5, 0.2, 0.0])
    eps = math.log(1 / (1 - 0.5))
    vr = reference_velocity(eps, 0.5, 2.0, ud, np.array([0.1, 0.2, 0.3]), vcol, g)
    np.testing.assert_allclose(vr, [4 * eps + 2 * 1.99 * 0.5 + 0.1 - 0.5, 0.2 + 0.2, 0.3], rtol=1e-14)
    # eq. (9): relaxation only when tracking and avoidance conflict (e_d^T v_col < 0)
    assert distance_funnel_rate(2.0, eps, ud, vcol, g) == pytest.approx(-2 * 1.99 + 2 * eps * 0.5)
    assert distance_funnel_rate(2.0, eps, ud, -vcol, g) == pytest.approx(-2 * 1.99)
    np.testing.assert_allclose(acceleration_command(2.0, np.array([0.0, 0.6, 0.8]), g), [0, 4.8, 6.4])


def test_distance_funnel_step_integrates_eq9_over_one_period(tuned):
    """rho(t + h) of rho' = -lambda_d (rho - rho_inf) + relaxation (held): the ODE's solution, and eq. (9) as h -> 0."""
    ud, vcol, eps, rho = np.array([0.6, 0.8, 0.0]), np.array([-1.0, -0.5, 0.2]), 1.3, 0.7
    for h in (1e-3, 2e-2, 0.5):
        g = _gains(tuned.replace(**{"run.control_rate_hz": 1.0 / h, "run.record_rate_hz": 1.0 / h,
                                    "validation.accept": ["control_rate_below_minimum", "sampled_consensus_gap"]}))[0]  # math
        rate = lambda t, r: [distance_funnel_rate(r[0], eps, ud, vcol, g)]  # noqa: E731
        exact = solve_ivp(rate, (0.0, h), [rho], rtol=1e-12, atol=1e-14).y[0, -1]
        assert distance_funnel_step(rho, eps, ud, vcol, g) == pytest.approx(exact, rel=1e-10)
        assert distance_funnel_step(rho, eps, -ud, vcol, g) < distance_funnel_step(rho, eps, ud, vcol, g)
    g = _gains(tuned.replace(**{"run.control_rate_hz": 1e5}))[0]
    slope = (distance_funnel_step(rho, eps, ud, vcol, g) - rho) / 1e-5
    assert slope == pytest.approx(distance_funnel_rate(rho, eps, ud, vcol, g), rel=1e-4)


def test_end_of_hold_command_solves_eq10_at_the_end_of_the_step(tuned):
    """u = k_v eps(e+/rho+) e+/|e+| with e+ = w - h u: the root, always inside the funnel, parallel to w."""
    rng = np.random.default_rng(3)
    g = _gains(tuned, k_v=10.0, h=1e-3, h_k_v=1e-2)[0]
    k_v, h = 10.0, 1e-3
    for _ in range(300):
        w = rng.normal(0.0, 1.0, 3) * rng.uniform(0.0, 5.0)
        rho = rng.uniform(0.05, 10.0)
        u, eps = end_of_hold_command(w, rho, rng.uniform(0.0, 20.0), g)
        e_next = w - h * np.array(u)
        assert 0.0 <= eps <= np.linalg.norm(w) / (h * k_v) + 1e-12
        # eq. (10) holds at the end of the hold: |e+| / rho+ = 1 - exp(-eps) < 1, u along e+
        assert np.linalg.norm(e_next) == pytest.approx(rho * -math.expm1(-eps), rel=1e-9, abs=1e-12)
        assert np.linalg.norm(e_next) <= rho * (1.0 + 1e-12)  # < rho exactly; 1 - exp(-eps) rounds to 1 past eps ~ 37
        np.testing.assert_allclose(u, k_v * eps * w / np.linalg.norm(w), rtol=1e-12, atol=1e-12)
    # far past the funnel (|w| = 3 rho) the command closes the excess within the step, finitely
    u, eps = end_of_hold_command(np.array([0.3, 0.0, 0.0]), 0.1, 0.0, g)
    assert np.isfinite(u).all() and 0.2 / h * 0.99 < np.linalg.norm(u) < 0.3 / h
    # no error, no command
    assert end_of_hold_command(np.zeros(3), 0.1, 0.0, g) == ((0.0, 0.0, 0.0), 0.0)


def test_end_of_hold_command_tends_to_eq10_as_the_step_shrinks(tuned):
    e, rho = np.array([0.3, -0.4, 0.0]), 1.0  # e/rho = 0.5
    g = _gains(tuned, k_v=10.0)[0]
    explicit = np.array(acceleration_command(transformed_distance(0.5), e / 0.5, g))
    gaps = [np.linalg.norm(end_of_hold_command(e, rho, 0.0, _gains(tuned, k_v=10.0, h_k_v=10.0 * h)[0])[0] - explicit)
            for h in (1e-2, 1e-3, 1e-4)]
    # first order in h: the relative gap is about h k_v / (rho (1 - e/rho)) = 0.2% at h = 1e-4
    assert gaps[0] > gaps[1] > gaps[2] and gaps[2] < 3e-3 * np.linalg.norm(explicit)
    assert gaps[1] / gaps[2] == pytest.approx(10.0, rel=0.05)


def _step_by_the_equations(step, t, pd, pn, pos, vel, det, s, g):
    """physical_step written out with the named equations, each called on its own (s: a dict of the state)."""
    h = g["h"]
    rate = (pn - pd) / h
    unit_d, e_d = unit(pd - pos)
    v_col, _, contacts = repulsive_velocity(pos, det, g["repulsion"])
    predict = step != 0 and not contacts
    s["contacts"] += contacts
    if step == 0:
        s["rho_d"] = initial_funnel(e_d, g["distance"])
    rho_d = s["rho_d"]
    r_d = e_d / rho_d
    s["peak_d"] = max(s["peak_d"], r_d)
    if r_d >= g["distance"]["ratio_max"]:
        s["distance_breaches"] += 1
        rho_d = s["rho_d"] = recovered_funnel(e_d, g["distance"])
        r_d = e_d / rho_d
        predict = False
    eps_d = transformed_distance(r_d)
    v_r = np.array(reference_velocity(eps_d, r_d, rho_d, unit_d, rate, v_col, g))
    w = v_r - vel
    e_v = unit(w)[1]
    if step == 0:
        s["rho_v0"], s["t_v0"] = initial_funnel(e_v, g["velocity"]), t
    rho_v = exponential_funnel(s["rho_v0"], funnel_decay(t - s["t_v0"], g["velocity"]), g["velocity"])
    s["peak_v"] = max(s["peak_v"], e_v / rho_v)
    if e_v / rho_v >= g["velocity"]["ratio_max"]:
        s["velocity_breaches"] += 1
        rho_v = s["rho_v0"] = recovered_funnel(e_v, g["velocity"])
        s["t_v0"] = t
    if predict:
        w = w + (v_r - s["v_r"])
    s["v_r"] = v_r
    rho_next = exponential_funnel(s["rho_v0"], funnel_decay(t + h - s["t_v0"], g["velocity"]), g["velocity"])
    u, s["eps_v"] = end_of_hold_command(w, rho_next, s["eps_v"], g)
    if not np.isfinite(u).all():
        s["nonfinite_commands"] += 1
        u, s["eps_v"] = (0.0, 0.0, 0.0), 0.0
    s["rho_d"] = distance_funnel_step(rho_d, eps_d, unit_d, v_col, g)
    return [*u, e_d, rho_d, e_v, rho_v, *v_col]


def test_the_compiled_step_is_the_named_equations(tuned):
    """On random inputs (first steps, breaches, contacts, a NaN estimate), physical_step gives, to the bit, the
    numbers of eqs. (7)-(10) called one by one: the kernel and the paper's equations cannot drift apart."""
    rng = np.random.default_rng(14)
    g = tracking_gains(tuned.replace(**{"sensing.detection_radius_m": 1.5}))[0]
    seen = {"breach": 0, "contact": 0, "nonfinite": 0, "first": 0}
    for case in range(400):
        step = int(rng.integers(0, 3))
        t = rng.uniform(0.0, 5.0)
        pos, vel = rng.normal(0.0, 2.0, 3), rng.normal(0.0, 1.0, 3)
        pd = pos + rng.normal(0.0, 1.0, 3) * rng.choice([1e-3, 1.0, 5.0])
        pn = pd + rng.normal(0.0, 1e-3, 3)
        if case % 50 == 7:
            pd[1] = np.nan
        det = pos + rng.normal(0.0, 0.5, (int(rng.integers(0, 4)), 3))
        layer = records(PHYSICAL)
        layer["gains"] = g
        s0 = layer[0]["state"]
        s0["rho_d"], s0["rho_v0"] = rng.uniform(0.05, 3.0, 2)
        s0["t_v0"], s0["eps_v"] = rng.uniform(0.0, t), rng.uniform(0.0, 5.0)
        s0["v_r"], s0["peak_d"], s0["peak_v"] = rng.normal(0.0, 1.0, 3), rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0)
        expected = {name: (s0[name].copy() if name == "v_r" else s0[name].item()) for name in PHYSICAL_STATE.names}
        want = _step_by_the_equations(step, t, pd, pn, pos, vel, det, expected, g)
        out = np.zeros(10)
        physical_step(step, t, pd, pn, pos, vel, det, layer, out)
        np.testing.assert_array_equal(out, want)
        for name in PHYSICAL_STATE.names:
            np.testing.assert_array_equal(layer[0]["state"][name], expected[name], err_msg=name)
        seen["breach"] += expected["distance_breaches"] + expected["velocity_breaches"] > 0
        seen["contact"] += expected["contacts"] > 0
        seen["nonfinite"] += expected["nonfinite_commands"] > 0
        seen["first"] += step == 0
    assert min(seen.values()) >= 5, seen  # every branch of the step was taken


def _observation(sc, step, position):
    return FollowerObservation(follower=0, step=step, t=step * sc.dt, position=np.asarray(position, dtype=np.float64),
                               velocity=np.zeros(3), detections=np.zeros((0, 3)), leader_positions=np.ones((1, 3)),
                               leader_velocities=np.zeros((1, 3)))


def test_a_non_finite_observation_is_refused_counted_and_the_last_good_one_kept(tuned):
    with pytest.raises(ValueError, match="first observation is not finite"):
        Follower(scenario=tuned, follower=0).sense(*sensed(_observation(tuned, 0, [np.nan, 0.0, 0.0]))[:5])
    commands = []
    for second in ([np.inf, 0.0, 0.0], [1.0, 2.0, 3.0]):
        f = Follower(scenario=tuned, follower=0)
        for k, position in enumerate(([1.0, 2.0, 3.0], second)):
            step, t, pos, vel, det, lp, lv = sensed(_observation(tuned, k, position))
            f.sense(step, t, pos, vel, det)
            f.prepare(step, t, lp, lv)
            u = f.command().copy()
        commands.append(u)
        assert f.report()["rejected_observations"] == (1 if np.isinf(second[0]) else 0)
    np.testing.assert_array_equal(commands[0], commands[1])  # the refused sample changed nothing
