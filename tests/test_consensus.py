"""The sampled estimator (2): Theorem 1's two claims, exactly where they survive sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from agents.consensus import (EDGE, ConsensusEstimator, consensus_gains, consensus_step, edge_flow, estimate_rate,
                              node_drift, solve_edge_barrier)
from agents.funnels import barrier_flow, exponential_funnel, funnel_decay, recovered_funnel
from agents.jit import records
from protocol.scenario import load_scenario
from sim_server.world import World


def _estimators(sc):
    return [
        ConsensusEstimator(follower=i, neighbors=sc.neighbors[i], cyber=sc.cyber, dt=sc.dt, numerics=sc.numerics)
        for i in range(sc.team.followers)
    ]


def _run(sc, z_of_t, zdot_of_t, steps, p0=None):
    """Drive the N estimators over G^f; returns (estimates (steps+1, N, 3), estimators)."""
    est = _estimators(sc)
    z0 = z_of_t(0.0)
    for i, e in enumerate(est):
        e.reset(z0[i] if p0 is None else p0[i])
    out = [np.array([e.estimate for e in est])]
    for k in range(steps):
        t = k * sc.dt
        z, zd = z_of_t(t), zdot_of_t(t)
        msgs = [e.message(k, z[i], zd[i]) for i, e in enumerate(est)]
        for i, e in enumerate(est):
            e.update(t, [msgs[j] for j in sc.neighbors[i]])
        out.append(np.array([e.estimate for e in est]))
    return np.array(out), est


@pytest.fixture(scope="module")
def tuned():
    return load_scenario("paper-tuned")


def test_average_tracks_mean_of_z_at_rate_kr(tuned):
    """Theorem 1, second part: d/dt mean(p^d - z) = -k_r mean(p^d - z), here exactly per sample.

    With z_i moving linearly (the case the node drift integrates exactly) and a common
    initial offset, the sampled average error must be offset * exp(-k_r t_k) to rounding.
    """
    rng = np.random.default_rng(3)
    z0 = rng.uniform(-3, 3, (5, 3))
    vel = rng.uniform(-0.5, 0.5, (5, 3))
    offset = np.array([0.7, -0.4, 0.25])
    steps = 8000
    p, _ = _run(tuned, lambda t: z0 + vel * t, lambda t: vel, steps, p0=z0 + offset)
    t = np.arange(steps + 1) * tuned.dt
    zbar = z0.mean(axis=0) + vel.mean(axis=0) * t[:, None]
    err = p.mean(axis=1) - zbar
    expected = offset * np.exp(-tuned.cyber.k_r * t)[:, None]
    np.testing.assert_allclose(err, expected, atol=1e-12)
    # the consensus part: edge errors below rho_ij chain along G^f, so per axis every estimate is within
    # rho(t) Diam(G^f) of the average (the rigorous consequence; the paper's bound halves it, see
    # docs/discretization.md). rho0 here is at most 1.5 * 6 + 0.1.
    c = tuned.cyber
    rho_end = (1.5 * 6 + 0.1 - c.rho_inf) * math.exp(-c.lambda_ * t[-1]) + c.rho_inf
    spread = np.abs(p[-1] - p[-1].mean(axis=0)).max()
    assert spread <= rho_end * tuned.diameter


@pytest.mark.slow
def test_consensus_errors_stay_inside_their_funnels_with_the_papers_leaders(tuned):
    """Theorem 1, first part, on the paper's moving leaders (noise-free): |delta_ij| < rho_ij at every sample."""
    world = World(tuned, 1)
    leaders = world.leaders
    sets = tuned.leader_sets
    z = lambda t: np.array([leaders.positions(t)[s].mean(axis=0) for s in sets])
    zd = lambda t: np.array([leaders.velocities(t)[s].mean(axis=0) for s in sets])
    p, est = _run(tuned, z, zd, 8000)
    worst = max(e.worst_ratio for e in est)
    assert worst < 1.0
    assert sum(e.breaches for e in est) == 0
    # an explicit check against rho_ij(t) rebuilt from Table 1, independent of the estimator's bookkeeping
    c = tuned.cyber
    for a, b in tuned.edges:
        d0 = np.abs(p[0, a] - p[0, b])
        rho0 = c.rho0_gain * d0 + c.rho0_offset
        t = np.arange(len(p)) * tuned.dt
        rho = (rho0 - c.rho_inf) * np.exp(-c.lambda_ * t)[:, None] + c.rho_inf
        assert (np.abs(p[:, a] - p[:, b]) < rho).all()
    # the final estimates agree to within the Theorem 1 bound of the true target
    target = z(8000 * tuned.dt).mean(axis=0)
    assert np.linalg.norm(p[-1] - target, axis=1).max() <= tuned.theorem1_bound_m


def test_edge_flows_are_antisymmetric_to_the_bit(tuned):
    """1^T B = 0 in floating point: the sum of the estimates moves by the sum of the drifts exactly."""
    rng = np.random.default_rng(11)
    est = _estimators(tuned)
    for e in est:
        e.reset(rng.uniform(-2, 2, 3))
    z = rng.uniform(-2, 2, (5, 3))
    zd = rng.uniform(-1, 1, (5, 3))
    msgs = [e.message(0, z[i], zd[i]) for i, e in enumerate(est)]
    before = np.array([e.estimate for e in est])
    drift = np.array([m.drift for m in msgs])
    flows = []
    for i, e in enumerate(est):
        e.update(0.0, [msgs[j] for j in tuned.neighbors[i]])
        flows.append(before[i] + drift[i] - e.estimate)
    # the flow on each edge, seen from both ends, must cancel exactly
    total = np.sum(flows, axis=0)
    assert np.abs(total).max() < 1e-15 * max(1.0, np.abs(before).max()) * 10


def test_a_breach_is_recovered_counted_and_finite(tuned):
    """A jump in one follower's leader average (a sensor glitch) breaks its edges' funnels: no NaN, counted."""
    steps = 3000

    def z(t):
        base = np.tile([0.0, 0.0, 0.0], (5, 1)) + np.arange(5)[:, None] * 0.3
        if t >= 2.0:
            base[2] += 50.0  # a 50 m jump: no funnel of width ~0.01 can hold it
        return base

    p, est = _run(tuned, z, lambda t: np.zeros((5, 3)), steps)
    assert np.isfinite(p).all()
    breaches = sum(e.breaches for e in est)
    assert breaches > 0
    # both ends of every breached edge re-initialise alike: their funnels agree to the bit
    for a, b in tuned.edges:
        ea, eb = est[a], est[b]
        ra = ea.funnel(steps * tuned.dt)[ea.neighbors.index(b)]
        rb = eb.funnel(steps * tuned.dt)[eb.neighbors.index(a)]
        np.testing.assert_array_equal(ra, rb)


def test_the_node_drift_is_the_exact_increment_of_the_node_term(tuned):
    """D_i = p(t + h) - p(t) for p' = -k_r (p - z(t)) + zdot with z linear: eq. (2) without its edges."""
    rng = np.random.default_rng(4)
    k_r = tuned.cyber.k_r
    for h in (1e-3, 0.1, 1.0):
        p, z, zdot = rng.normal(0.0, 1.0, (3, 3))
        exact = solve_ivp(lambda t, x: -k_r * (x - (z + zdot * t)) + zdot, (0.0, h), p, rtol=1e-12, atol=1e-14).y[:, -1]
        np.testing.assert_allclose(node_drift(p, z, zdot, h, math.expm1(-k_r * h)), exact - p, rtol=1e-9, atol=1e-13)


def test_eq2_as_printed_by_hand():
    assert edge_flow(0.5, 2.0, 4.0) == pytest.approx(4.0 / 2.0 * math.atanh(0.5) / 0.75, rel=1e-15)
    rate = estimate_rate(np.array([1.0, 0.0, -1.0]), np.array([0.5, 0.5, 0.5]), np.array([0.1, 0.2, 0.3]),
                         np.array([0.01, 0.02, 0.03]), 2.0)
    np.testing.assert_allclose(rate, [-2.0 * 0.5 + 0.1 - 0.01, -2.0 * -0.5 + 0.2 - 0.02, -2.0 * -1.5 + 0.3 - 0.03])


def test_the_compiled_exchange_is_the_named_equations(tuned):
    """consensus_step on random states (breaches included) gives, to the bit, the sampled eq. (2) written out with
    the funnels, the edge solve and J_T T called one by one."""
    rng = np.random.default_rng(21)
    sc = tuned.replace(**{"numerics.consensus_recovery": "widen"})
    gains = consensus_gains(sc.cyber, sc.numerics, sc.dt)
    g = gains[0]
    f = g["funnel"]
    breaches = 0
    for _ in range(200):
        d = int(rng.integers(1, 4))
        t = rng.uniform(0.5, 3.0)
        p, dr = rng.normal(0.0, 1.0, 3), rng.normal(0.0, 1e-3, 3)
        nb_p, nb_d = p + rng.normal(0.0, 0.05, (d, 3)), rng.normal(0.0, 1e-3, (d, 3))
        nb_deg, orient = rng.integers(1, 4, d).astype(float), rng.choice([-1.0, 1.0], d)
        edges = records(EDGE, 3 * d)
        edges["sign"] = np.repeat(orient, 3)
        edges["rho0"], edges["t0"] = rng.uniform(0.02, 0.5, 3 * d), rng.uniform(0.0, t, 3 * d)
        edges["xi"] = rng.uniform(-0.9, 0.9, 3 * d)
        want_edges = edges.copy()
        flows, new_breaches, ratios = np.zeros(3), 0, []
        for r in range(d):
            for m in range(3):
                e = want_edges[3 * r + m]
                delta = orient[r] * (p[m] - nb_p[r, m])
                ratio = abs(delta) / exponential_funnel(e["rho0"], funnel_decay(t - e["t0"], f), f)
                e["ratio"] = ratio
                ratios.append(ratio)
                if ratio >= f["ratio_max"]:
                    new_breaches += 1
                    e["rho0"], e["t0"] = recovered_funnel(delta, f), t
                rho = exponential_funnel(e["rho0"], funnel_decay(t + g["h"] - e["t0"], f), f)
                c = delta + orient[r] * (dr[m] - nb_d[r, m])
                e["xi"], flow = solve_edge_barrier(c, rho, max(nb_deg[r], float(d)) * g["edge_barrier"] / rho, e["xi"],
                                                   g["tol"])
                assert flow == barrier_flow(e["xi"])
                flows[m] += orient[r] * (g["flow_gain"] / rho * flow)
        got = consensus_step(t, p, dr, nb_p, nb_d, nb_deg, edges, True, gains)
        assert got == (*(p + dr - flows), new_breaches, max(ratios))
        np.testing.assert_array_equal(edges, want_edges)
        breaches += new_breaches
    assert breaches > 0
