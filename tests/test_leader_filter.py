"""The leader filters (Remark 2) against their ODEs, and z_i, the average of the observed leaders."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from agents.leader_filter import (ComplementaryFilter, TrackingDifferentiator, complementary_filter,
                                  make_leader_filter, mean_rows, tracking_differentiator)
from protocol.scenario import load_scenario

R, H = 20.0, 1e-3  # bandwidth [rad/s], step [s]


def test_the_differentiator_step_is_its_ode_over_one_held_sample():
    """x1' = x2, x2' = -r^2 (x1 - y) - 2 r x2 with y held: the step is the ODE's exact solution."""
    f = TrackingDifferentiator(bandwidth=R, dt=H, measured=False)
    rng = np.random.default_rng(2)
    for _ in range(20):
        x1, x2, y = rng.normal(0.0, 1.0, 3), rng.normal(0.0, 1.0, 3), rng.normal(0.0, 1.0, (1, 3))
        a, b = x1.copy(), x2.copy()
        tracking_differentiator(y, a, b, f.gains[0])
        for m in range(3):
            ode = lambda t, x: [x[1], -R * R * (x[0] - y[0, m]) - 2.0 * R * x[1]]  # noqa: E731
            exact = solve_ivp(ode, (0.0, H), [x1[m], x2[m]], rtol=1e-12, atol=1e-14).y[:, -1]
            np.testing.assert_allclose([a[m], b[m]], exact, rtol=1e-9, atol=1e-12)


def test_the_differentiator_settles_on_a_step_without_overshoot_and_recovers_a_ramps_slope():
    f = TrackingDifferentiator(bandwidth=R, dt=H, measured=False)
    f.reset(np.zeros((1, 3)), np.zeros((0, 3)))  # no measured velocity: x2 starts at 0
    assert not f.x2.any()
    target = np.array([[1.0, -2.0, 0.5]])
    for _ in range(2000):
        f.average(target, np.zeros((0, 3)))
        assert np.all(np.abs(f.x1) <= np.abs(target[0]) * (1 + 1e-12))  # critically damped: never past the target
    np.testing.assert_allclose(f.x1, target[0], atol=1e-12)
    slope = np.array([0.3, -0.1, 0.2])
    for k in range(3000):
        z, zdot = f.average(target + slope * k * H, np.zeros((0, 3)))
    np.testing.assert_allclose(zdot, slope, rtol=1e-4)  # the hold costs (r h)^2 / 12 = 3.3e-5 of it
    # steady lag of a critically damped tracker on a ramp: 2 v / r, plus half a hold
    lag = target[0] + slope * 2999 * H - np.array(z)
    np.testing.assert_allclose(lag, slope * (2.0 / R + H / 2.0), rtol=2e-2)


def test_the_complementary_filter_tracks_a_steady_leader_with_no_lag_and_forgets_its_start():
    f = ComplementaryFilter(bandwidth=R, dt=H, measured=True)
    v = np.array([[0.4, -0.2, 0.1], [0.4, -0.2, 0.1]])
    y0 = np.array([[1.0, 2.0, 3.0], [-1.0, 0.0, 1.0]])
    f.reset(y0 + 0.5, v)  # half a metre off
    for k in range(1, 400):
        z, zdot = f.average(y0 + v * (k - 1) * H, v)  # the sample of t_{k-1}, moving with v over the step
        err = np.array(z) - (y0 + v * k * H).mean(axis=0)
        np.testing.assert_allclose(err, 0.5 * math.exp(-R * k * H), rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(zdot, mean_rows(v.ravel()))  # measured: z_dot is the sensor's mean


def test_the_filter_objects_run_the_named_steps():
    rng = np.random.default_rng(5)
    y, v = rng.normal(0.0, 1.0, (3, 3)), rng.normal(0.0, 1.0, (3, 3))
    for f, step in ((TrackingDifferentiator(bandwidth=R, dt=H, measured=False), tracking_differentiator),
                    (ComplementaryFilter(bandwidth=R, dt=H, measured=False), complementary_filter)):
        f.reset(y, v)
        x1, x2 = f.x1.copy(), f.x2.copy()
        z, zdot = f.average(y + 0.1, v)
        if step is complementary_filter:
            step(y + 0.1, v, x1, x2, f.gains[0])
        else:
            step(y + 0.1, x1, x2, f.gains[0])
        np.testing.assert_array_equal(f.x1, x1)
        assert z == mean_rows(x1) and zdot == mean_rows(x2)


def test_mean_rows_is_numpys_mean_to_the_bit():
    rng = np.random.default_rng(9)
    for k in (1, 2, 3, 4, 7):
        x = rng.normal(0.0, 10.0, (k, 3))
        np.testing.assert_array_equal(mean_rows(x.ravel()), x.mean(axis=0))
    assert all(math.isnan(c) for c in mean_rows(np.zeros(0)))


@pytest.mark.parametrize("kind, cls", [("none", type(None)), ("tracking_differentiator", TrackingDifferentiator),
                                       ("complementary", ComplementaryFilter)])
def test_the_scenario_chooses_the_filter(kind, cls):
    sc = load_scenario("paper-tuned").replace(**{"sensing.leader_filter.kind": kind})
    f = make_leader_filter(sc.sensing, sc.dt)
    assert type(f) is cls
    if f is not None:
        assert f.gains["measured"][0] == (sc.sensing.leader_velocity == "measured")
