"""launch.engines.reference: the continuous-time closed loop (corral reference), and the sampled engine against it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.funnels import barrier_flow, transformed_distance
from agents.tracking import (acceleration_command, distance_funnel_rate, reference_velocity, repulsion,
                             repulsive_velocity, tracking_gains, unit)
from launch.engines.inprocess import run_inprocess
from launch.engines.reference import ReferenceModel, fast_leaders, run_reference
from protocol.scenario import load_scenario
from sim_server.world import World

# lambda_d = lambda_v = 0.5 (consensus lambda 2 kept), leaders measured exactly: the setting in which
# the sampled engine and the continuous reference see the same leaders.
NOISE_FREE = {
    "physical.lambda_d": 0.5,
    "physical.lambda_v": 0.5,
    "sensing.leader_noise_m": 0.0,
    "sensing.leader_filter.kind": "none",
    "sensing.leader_velocity": "measured",
}
# paper-tuned as it is (its own lambda_d, lambda_v, d_r), leaders measured exactly: the in-process engine against
# the reference on the scenario it is tuned for.
TUNED_NOISE_FREE = {
    "sensing.leader_noise_m": 0.0,
    "sensing.leader_filter.kind": "none",
    "sensing.leader_velocity": "measured",
}
COUNTER_KEYS = ("consensus_breaches", "distance_breaches", "velocity_breaches", "contacts", "nonfinite_commands",
                "worst_consensus_ratio", "worst_distance_ratio", "worst_velocity_ratio")
SERIES_KEYS = ("positions", "leaders", "estimates", "target", "distance_error", "distance_funnel", "velocity_error",
               "velocity_funnel", "accel_norm", "consensus_ratio", "min_distance")


@pytest.fixture(scope="module")
def paper_2s():
    sc = load_scenario("paper").replace(**{"run.duration_s": 2.0})
    return sc, run_reference(sc, seed=1)


@pytest.fixture(scope="module")
def noise_free_sc():
    return load_scenario("paper").replace(**{"run.duration_s": 2.0, **NOISE_FREE})


@pytest.fixture(scope="module")
def noise_free_2s(noise_free_sc):
    return run_reference(noise_free_sc, seed=1)


# ---- the right-hand side is eqs. (2), (7)-(10) as the agents compute them ---------------------------
def test_rhs_matches_the_agents_formulas():
    """evaluate() at an arbitrary state equals eqs. (1), (2), (7)-(10) assembled here, follower by follower:
    the leader averages, the detection sets, eq. (2)'s coupling over G^f, as the agents' equations take them."""
    sc = load_scenario("paper").replace(**{"sensing.detection_radius_m": 2.5})  # so that eq. (8) is active
    world = World(sc, 3)
    model = ReferenceModel(sc, world)
    y0 = model.init_state()
    rng = np.random.default_rng(7)
    n = sc.team.followers
    y = y0.copy()
    y[3 * n: 6 * n] = rng.normal(0.0, 1.0, 3 * n)  # some velocity
    y[6 * n: 9 * n] += rng.uniform(-0.01, 0.01, 3 * n)  # estimates off z_i, consensus errors inside their funnels
    model.c_t0 = np.full_like(model.c_t0, 0.1)
    model.v_t0 = np.full(n, 0.05)
    t = 0.17
    model.v_rho0 = 2.0 * model.evaluate(t, y).e_v + 1.0  # e_v does not depend on rho_v: size it to fit
    ev = model.evaluate(t, y)
    assert np.abs(ev.xi).max() < 0.9 and ev.r_d.max() < 0.9 and ev.r_v.max() < 0.9  # no cap is active
    ph, cy = sc.physical, sc.cyber
    g, rep = tracking_gains(sc)[0], repulsion(sc)[0]

    p, v, pd = (y[a * 3 * n:(a + 1) * 3 * n].reshape(n, 3) for a in range(3))
    rho_d = y[9 * n:]
    lp, lv = world.leaders.positions(t), world.leaders.velocities(t)
    rho_c = (model.c_rho0 - cy.rho_inf) * np.exp(-cy.lambda_ * (t - model.c_t0)) + cy.rho_inf
    for i in range(n):
        s = sc.leader_sets[i]
        z, zdot = lp[s].mean(axis=0), lv[s].mean(axis=0)
        coupling = np.zeros(3)
        for j in sc.neighbors[i]:
            q = sc.edges.index((min(i, j), max(i, j)))
            rho = rho_c[q]
            coupling += cy.k / rho * np.vectorize(barrier_flow)((pd[i] - pd[j]) / rho)  # eq. (2), per axis
        pd_dot = -cy.k_r * (pd[i] - z) + zdot - coupling
        others = np.vstack([np.delete(p, i, axis=0), lp])
        det = others[np.linalg.norm(p[i] - others, axis=1) <= sc.sensing.detection_radius_m]
        v_col, _, _ = repulsive_velocity(p[i], det, rep)
        ud, e_d = unit(pd[i] - p[i])
        r_d = e_d / rho_d[i]
        eps_d = transformed_distance(r_d)
        v_r = np.array(reference_velocity(eps_d, r_d, rho_d[i], ud, pd_dot, v_col, g))
        rho_d_dot = distance_funnel_rate(rho_d[i], eps_d, ud, v_col, g)
        uv, e_v = unit(v_r - v[i])
        rho_v = (model.v_rho0[i] - ph.rho_v_inf) * math.exp(-ph.lambda_v * (t - model.v_t0[i])) + ph.rho_v_inf
        u = acceleration_command(transformed_distance(e_v / rho_v), uv, g)
        np.testing.assert_allclose(ev.dy[6 * n + 3 * i: 6 * n + 3 * i + 3], pd_dot, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ev.v_col[i], v_col, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ev.dy[9 * n + i], rho_d_dot, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ev.u[i], u, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ev.dy[3 * n + 3 * i: 3 * n + 3 * i + 3], u + world.disturbance.accel(t)[i],
                                   rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(ev.dy[3 * i: 3 * i + 3], v[i])
    assert np.abs(ev.v_col).max() > 0.0, "the test state must exercise eq. (8)"


def test_initial_state_is_table1():
    sc = load_scenario("paper")
    world = World(sc, 1)
    model = ReferenceModel(sc, world)
    y0 = model.init_state()
    n = sc.team.followers
    lp = world.leaders.positions(0.0)
    z0 = np.array([lp[s].mean(axis=0) for s in sc.leader_sets])
    np.testing.assert_array_equal(y0[: 3 * n].reshape(n, 3), world.positions)
    np.testing.assert_array_equal(y0[3 * n: 6 * n], 0.0)
    np.testing.assert_allclose(y0[6 * n: 9 * n].reshape(n, 3), z0, rtol=0, atol=1e-15)
    e_d0 = np.linalg.norm(z0 - world.positions, axis=1)
    np.testing.assert_allclose(y0[9 * n:], 1.5 * e_d0 + 0.1, rtol=1e-14)
    a, b = np.array(sc.edges).T
    np.testing.assert_allclose(model.c_rho0, 1.5 * np.abs(z0[a] - z0[b]) + 0.1, rtol=1e-14)
    ev = model.evaluate(0.0, y0)
    np.testing.assert_allclose(model.v_rho0, 1.5 * ev.e_v + 0.1, rtol=1e-14)
    assert np.all(ev.r_v < 1.0) and np.all(ev.r_d < 1.0) and np.all(np.abs(ev.xi) < 1.0)


def test_fast_leader_path_is_active_and_exact():
    """The RHS evaluates the leaders' spline pieces directly; it must reproduce World.leaders."""
    world = World(load_scenario("paper"), 5)
    fast = fast_leaders(world.leaders)
    assert fast is not None
    for t in (0.0, 0.123, 17.5, 39.999, 40.0, 63.2):
        p, v = fast(t)
        np.testing.assert_allclose(p, world.leaders.positions(t), rtol=0, atol=1e-12)
        np.testing.assert_allclose(v, world.leaders.velocities(t), rtol=0, atol=1e-12)


def test_the_funnel_records_read_the_scenario():
    model = ReferenceModel(load_scenario("paper"), World(load_scenario("paper"), 1))
    assert {k: bool(f["widen"]) for k, f in model.funnels.items()} == {"consensus": False, "distance": False,
                                                                       "velocity": False}
    sc = load_scenario("paper").replace(**{"numerics.velocity_recovery": "widen", "numerics.recovery_ratio": 0.99})
    f = ReferenceModel(sc, World(sc, 1)).funnels["velocity"]
    assert bool(f["widen"]) and f["recovery_ratio"] == 0.99 and f["rho_inf"] == sc.physical.rho_v_inf


# ---- whole runs -------------------------------------------------------------------------------------
@pytest.mark.slow
def test_paper_2s_is_finite_and_the_average_estimate_tracks(paper_2s):
    """Table 1 as printed, 2 s: finite everywhere, and Theorem 1's second part.

    (1/N) sum_i p_i^d - (1/N) sum_i z_i obeys x' = -k_r x (1^T B = 0) and starts at 0, so it stays 0
    up to the integration error (measured 3e-10 m at rtol 1e-8; asserted < 1e-6 m).
    """
    sc, (rec, counters, wall, error) = paper_2s
    assert error is None
    assert rec.samples == sc.steps + 1
    summary = rec.summary(wall_s=wall, counters=counters)
    assert summary["finite"] and summary["engine"] == "reference"
    assert summary["duration_s"] == pytest.approx(2.0)
    for key in COUNTER_KEYS:
        assert key in counters
    ts = rec.timeseries()
    assert len(ts["t"]) == sc.steps // rec.record_every + 1
    for key in SERIES_KEYS:
        assert np.isfinite(ts[key]).all(), key
    avg_err = np.abs(ts["estimates"].mean(axis=1) - ts["target"]).max()
    assert avg_err < 1e-6
    # after every breach the funnels are recovered: at every recorded sample the errors are inside
    assert np.all(ts["distance_error"] < ts["distance_funnel"])
    assert np.all(ts["velocity_error"] < ts["velocity_funnel"])
    for key in ("worst_consensus_ratio", "worst_distance_ratio", "worst_velocity_ratio"):
        assert 0.0 < counters[key] <= sc.numerics.funnel_ratio_max


@pytest.mark.slow
def test_consensus_funnel_holds_without_noise(noise_free_sc, noise_free_2s):
    """lambda_d = lambda_v = 0.5, no noise: the consensus funnels of eq. (2) hold (measured worst |xi| 0.717)."""
    rec, counters, wall, error = noise_free_2s
    assert error is None
    assert counters["consensus_breaches"] == 0
    assert counters["worst_consensus_ratio"] < 1.0
    assert np.nanmax(rec.timeseries()["consensus_ratio"]) < 1.0
    avg_err = np.abs(rec.timeseries()["estimates"].mean(axis=1) - rec.timeseries()["target"]).max()
    assert avg_err < 1e-6


@pytest.mark.slow
def test_breach_events_are_located_and_recovered(noise_free_sc, noise_free_2s):
    """The same run breaches the velocity funnel (first at t = 1.2 ms, where eq. (2)'s stiff edges move
    p_dot^d at ~1.5e3 m/s^2); every breach is located on the limit, recovered and counted once."""
    rec, counters, wall, error = noise_free_2s
    rmax = noise_free_sc.numerics.funnel_ratio_max
    assert counters["velocity_breaches"] >= 1
    assert counters["restarts"] >= counters["velocity_breaches"]  # several funnels may go at one event
    assert counters["worst_velocity_ratio"] == pytest.approx(rmax, abs=1e-9)
    ts = rec.timeseries()
    assert np.all(ts["velocity_error"] < ts["velocity_funnel"])
    assert np.all(ts["distance_error"] < ts["distance_funnel"])


@pytest.mark.slow
def test_inprocess_engine_against_the_reference():
    """The sampled engine (1 kHz, one consensus exchange per step) against the continuous-time loop, eq. (2) as printed.

    paper-tuned without leader noise or filter, 2 s, seed 1. Measured: estimates agree to 0.016 m
    (the sampled edge solve where h k / rho^2 is large on the tightest edges), follower positions to
    0.090 m, reached at t = 0.47 s and not exceeded afterwards: in the first 50 ms the continuous
    law breaches the velocity funnel (78 breaches, each widened) where the sampled end-of-hold step of
    eq. (10) (docs/discretization.md) stays inside it (0 breaches), so the two part by a few cm and then
    converge to the same cluster. Tolerances are 3x the measured gaps: 0.27 m positions, 0.05 m estimates.
    """
    sc = load_scenario("paper-tuned").replace(**{"run.duration_s": 2.0, **TUNED_NOISE_FREE})
    ip, ip_counters, _, ip_error = run_inprocess(sc, seed=1)
    ref, ref_counters, _, ref_error = run_reference(sc, seed=1)
    assert ip_error is None and ref_error is None
    a, b = ip.timeseries(), ref.timeseries()
    np.testing.assert_array_equal(a["t"], b["t"])
    pos_gap = np.linalg.norm(a["positions"] - b["positions"], axis=2).max()
    est_gap = np.linalg.norm(a["estimates"] - b["estimates"], axis=2).max()
    assert pos_gap < 0.27, pos_gap
    assert est_gap < 0.05, est_gap
    assert ip_counters["consensus_breaches"] == ref_counters["consensus_breaches"] == 0
    assert ip_counters["distance_breaches"] == ref_counters["distance_breaches"] == 0


@pytest.mark.slow
def test_reference_on_paper_tuned_meets_the_guarantees():
    """Issue 2's guarantees for ``corral reference`` on paper-tuned, seed 1, 20 s (measured: contained from
    1.44 s, min distance 0.504 m, estimate error tail 1e-4 m, 78 velocity breaches, all in the first 50 ms)."""
    sc = load_scenario("paper-tuned")
    rec, counters, wall, error = run_reference(sc, seed=1)
    s = rec.summary(wall_s=wall, counters=counters, error=error)
    assert error is None and s["finite"]
    assert s["collisions"] == 0 and s["min_distance_m"] > 2 * sc.team.radius_m
    assert s["contained_from_s"] is not None and s["contained_from_s"] <= 10.0
    assert s["estimate_error_tail_m"] <= s["theorem1_bound_m"]
    assert s["consensus_breaches"] == 0 and s["distance_breaches"] == 0


# ---- bounded, never hangs ---------------------------------------------------------------------------
def test_evaluation_budget_stops_the_run():
    sc = load_scenario("paper").replace(**{"run.duration_s": 2.0})
    rec, counters, wall, error = run_reference(sc, seed=1, max_rhs_evaluations=300)
    assert counters["rhs_evaluations"] <= 300 + 50  # stopped at the budget (one solver step may overrun it)
    assert error is not None and "right-hand-side evaluations" in error
    assert rec.samples >= 1 and rec.finite  # the partial recording (at least t = 0) is kept


def test_restart_budget_stops_the_run(noise_free_sc):
    rec, counters, wall, error = run_reference(noise_free_sc, seed=1, max_restarts=0)
    assert error is not None and "restarts" in error
    assert counters["velocity_breaches"] == 1
    assert rec.samples >= 1


@pytest.mark.slow
def test_widen_recovery_runs():
    """velocity_recovery = "widen": rho_v^0 = e_v / recovery_ratio at each breach; the run completes."""
    sc = load_scenario("paper").replace(**{"run.duration_s": 0.2, **NOISE_FREE,
                                           "numerics.velocity_recovery": "widen"})
    rec, counters, wall, error = run_reference(sc, seed=1)
    assert error is None
    assert counters["velocity_breaches"] >= 1  # measured 93, all in the first 50 ms
    ts = rec.timeseries()
    assert np.all(ts["velocity_error"] < ts["velocity_funnel"])
