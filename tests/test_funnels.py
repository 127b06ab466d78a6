"""Funnels, the error map T and its Jacobian against closed forms; the edge solve of eq. (2)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.consensus import EDGE_TOL, solve_edge_barrier
from agents.funnels import (
    FUNNEL,
    barrier_flow,
    barrier_flow_derivative,
    error_map,
    error_map_jacobian,
    exponential_funnel,
    funnel_decay,
    initial_funnel,
    recovered_funnel,
    transformed_distance,
)
from agents.jit import record

XI = np.linspace(-0.999, 0.999, 2001)
T, J, FLOW, DFLOW, EPS = (np.vectorize(f) for f in (error_map, error_map_jacobian, barrier_flow,
                                                      barrier_flow_derivative, transformed_distance))


def _funnel(**values):
    base = dict(rho_inf=0.01, lam=2.0, gain=1.5, offset=0.1, ratio_max=0.99, widen=False, recovery_ratio=0.9)
    return record(FUNNEL, **{**base, **values})[0]


def test_error_map_is_the_papers_log_ratio():
    closed = 0.5 * np.log((1 + XI) / (1 - XI))
    np.testing.assert_allclose(T(XI), closed, rtol=1e-12, atol=1e-15)
    assert error_map(0.0) == 0.0
    np.testing.assert_array_equal(T(-XI), -T(XI))  # odd: sign preserving
    assert error_map(1.0) == np.inf and error_map(-1.0) == -np.inf and np.isnan(error_map(1.5))


def test_jacobian_is_the_derivative_of_T():
    h = 1e-6
    x = XI[np.abs(XI) < 0.99]
    fd = (T(x + h) - T(x - h)) / (2 * h)
    np.testing.assert_allclose(J(x), fd, rtol=1e-7)
    assert (J(XI) >= 1.0).all()  # strictly positive, as the proof of Theorem 1 needs
    assert error_map_jacobian(1.0) == np.inf


def test_barrier_flow_and_its_derivative():
    x = XI[np.abs(XI) < 0.99]
    np.testing.assert_allclose(FLOW(x), J(x) * T(x), rtol=1e-14)
    h = 1e-6
    fd = (FLOW(x + h) - FLOW(x - h)) / (2 * h)
    np.testing.assert_allclose(DFLOW(x), fd, rtol=1e-6)
    assert (DFLOW(XI) > 0).all()
    assert barrier_flow(1.0) == np.inf and barrier_flow(-1.0) == -np.inf and np.isnan(barrier_flow(np.nan))


def test_exponential_funnel_closed_form():
    rho0, f = 3.1, _funnel(rho_inf=0.01, lam=2.0)
    t = np.linspace(0, 10, 101)
    rho = np.array([exponential_funnel(rho0, funnel_decay(x, f), f) for x in t])
    assert rho[0] == rho0
    np.testing.assert_allclose(rho, (rho0 - 0.01) * np.exp(-2.0 * t) + 0.01, rtol=1e-15)
    # P^{-1} P_dot > -lambda (used in the proof of Theorem 1)
    drho = -2.0 * (rho - 0.01)
    assert (drho / rho > -2.0).all()
    assert rho[-1] == pytest.approx(0.01, rel=1e-6)


def test_table1_initial_and_recovered_funnels():
    e = [0.0, 0.2, -3.0]
    f = _funnel(gain=1.5, offset=0.1)
    np.testing.assert_allclose([initial_funnel(x, f) for x in e], [0.1, 0.4, 4.6])
    assert all(abs(x) < initial_funnel(x, f) for x in e)
    np.testing.assert_allclose([recovered_funnel(x, f) for x in e], [0.1, 0.4, 4.6])
    widened = _funnel(widen=True, recovery_ratio=0.9)
    np.testing.assert_allclose([abs(x) / recovered_funnel(x, widened) for x in e[1:]], [0.9, 0.9], rtol=1e-15)


def test_transformed_distance():
    r = np.array([0.0, 0.5, 0.9, 0.999999])
    np.testing.assert_allclose(EPS(r), np.log(1 / (1 - r)), rtol=1e-9)
    assert transformed_distance(0.999999) == pytest.approx(13.8155, abs=1e-4)
    assert transformed_distance(1.0) == np.inf and np.isnan(transformed_distance(1.5))


def test_edge_barrier_solve_is_the_root_and_stays_inside():
    rng = np.random.default_rng(7)
    c = rng.uniform(-5, 5, 500)
    rho = rng.uniform(0.01, 3, 500)
    a = rng.uniform(1e-4, 50, 500)
    solve = np.vectorize(lambda *e: solve_edge_barrier(*e, EDGE_TOL), otypes=[float, float])
    x, flow = solve(c, rho, a, 0.0)
    assert (np.abs(x) < 1).all()
    np.testing.assert_array_equal(flow, FLOW(x))
    np.testing.assert_allclose(rho * x + a * FLOW(x), c, atol=1e-12 * np.maximum(1, np.abs(c)).max())
    # oddness: the two ends of an edge see opposite c and must get opposite roots, to the bit
    np.testing.assert_array_equal(solve(-c, rho, a, 0.0)[0], -x)
    # from any warm start (last step's root), the same root to the tolerance
    np.testing.assert_allclose(solve(c, rho, a, rng.uniform(-1, 1, 500))[0], x, rtol=0, atol=1e-13)
