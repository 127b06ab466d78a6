"""Leader measurement filters (Remark 2, ref. [30]) and z_i, the average of the observed leaders.

Tracking differentiator: x1' = x2, x2' = -r^2 (x1 - y) - 2 r x2: critically damped, x1 follows
the noisy samples y, x2 reconstructs their velocity. Discretised exactly for y held over one
step, so the filter adds no error of its own beyond the hold. Complementary filter:
x1' = v + r (y - x1), trusting the measured leader velocity v.

Each filter is one compiled function over one step (a follower filters a few leaders times
three axes: numpy's per-call overhead would dominate), advancing the flat state ``x1``, ``x2``
(leader-major, 3 per leader) in place, with its coefficients in one record. The filter objects
hold that state and the record; ``average`` is their compiled step followed by z_i and its rate.
"""

from __future__ import annotations

import math

import numpy as np

from agents.jit import kernel, record

__all__ = ["LeaderFilter", "TrackingDifferentiator", "ComplementaryFilter", "make_leader_filter", "leader_average",
           "tracking_differentiator", "complementary_filter", "filter_start", "mean_rows", "differentiated_average",
           "complementary_average", "DIFFERENTIATOR", "COMPLEMENTARY"]

DIFFERENTIATOR = np.dtype([*((name, "f8") for name in ("a11", "a12", "b1", "a21", "a22", "b2")),
                           ("measured", "?")], align=True)
"""The tracking differentiator's exact step, x1+ = a11 x1 + a12 x2 + b1 y, x2+ = a21 x1 + a22 x2 + b2 y, and
whether z_dot_i is the sensor's velocity (else x2's)."""

COMPLEMENTARY = np.dtype([
    ("h", "f8"),  # the step [s]
    ("decay", "f8"),  # exp(-r h)
    ("measured", "?"),  # z_dot_i is the sensor's velocity (else x2's, the same numbers)
], align=True)
"""The complementary filter's exact step."""


@kernel
def mean_rows(x) -> tuple[float, float, float]:
    """Mean over the rows of a flat (K, 3) array exactly as numpy's mean(axis=0): 0 + rows in order, / K."""
    k = x.shape[0] // 3
    if k == 0:
        return math.nan, math.nan, math.nan
    s0 = s1 = s2 = 0.0
    for r in range(0, 3 * k, 3):
        s0 += x[r]
        s1 += x[r + 1]
        s2 += x[r + 2]
    return s0 / k, s1 / k, s2 / k


@kernel
def tracking_differentiator(y, x1, x2, c) -> None:
    """Remark 2's tracking differentiator over one step with ``y`` (L, 3) [m] held, in place on the flat
    x1 [m], x2 [m/s] (3 L,); ``c`` a :data:`DIFFERENTIATOR` record."""
    for r in range(y.shape[0]):
        for m in range(3):
            e = 3 * r + m
            p = x1[e]
            q = x2[e]
            s = y[r, m]
            x1[e] = c.a11 * p + c.a12 * q + c.b1 * s
            x2[e] = c.a21 * p + c.a22 * q + c.b2 * s


@kernel
def complementary_filter(y, v, x1, x2, c) -> None:
    """The complementary filter over one step, in place: exact for y moving with v (y + v tau),
    x1+ = y + v h + (x1 - y) exp(-r h), x2+ = v; ``y`` [m], ``v`` [m/s] (L, 3); ``c`` :data:`COMPLEMENTARY`."""
    for r in range(y.shape[0]):
        for m in range(3):
            e = 3 * r + m
            s = y[r, m]
            w = v[r, m]
            x2[e] = w
            x1[e] = s + w * c.h + (x1[e] - s) * c.decay


@kernel
def _averages(x1, x2, v, measured):
    """z_i = mean of x1 and its rate: the measured velocities ``v`` (L, 3), or x2."""
    z = mean_rows(x1)
    if measured:
        return z, mean_rows(v.ravel())
    return z, mean_rows(x2)


@kernel
def filter_start(y, v, x1, x2, measured):
    """A filter's state from its first samples, in place on the flat x1, x2 (3 L,): x1 = y (L, 3) [m],
    x2 = v (L, 3) [m/s], or 0 if v is empty (the sensor sends none); returns (z_i, z_dot_i) as _averages."""
    for r in range(y.shape[0]):
        for m in range(3):
            x1[3 * r + m] = y[r, m]
            x2[3 * r + m] = v[r, m] if v.shape[0] else 0.0
    return _averages(x1, x2, v, measured)


@kernel
def differentiated_average(y, v, x1, x2, gains):
    tracking_differentiator(y, x1, x2, gains[0])
    return _averages(x1, x2, v, gains[0].measured)


@kernel
def complementary_average(y, v, x1, x2, gains):
    complementary_filter(y, v, x1, x2, gains[0])
    return _averages(x1, x2, v, gains[0].measured)


class LeaderFilter:
    """A filter's flat state x1, x2 (3 L,) and its coefficients ``gains`` (a one-record array)."""

    x1: np.ndarray | None = None
    x2: np.ndarray | None = None

    def reset(self, y, v) -> tuple:
        """Start from the samples y (L, 3) [m] and velocities v (L, 3) [m/s], or zero velocities if v is
        empty (the sensor sends none); returns (z_i, z_dot_i) as :meth:`average` does."""
        y = np.asarray(y, dtype=np.float64).reshape(-1, 3)
        self.x1, self.x2 = np.empty(y.size), np.empty(y.size)
        return filter_start(y, np.asarray(v, dtype=np.float64).reshape(-1, 3), self.x1, self.x2,
                            self.gains["measured"][0])

    def average(self, y, v) -> tuple:
        """One step with y, v (L, 3) held; returns (z_i, z_dot_i), 3-tuples [m], [m/s]."""
        return self._step_average(y, v, self.x1, self.x2, self.gains)


class TrackingDifferentiator(LeaderFilter):
    """Filters (L, 3) leader positions; z_dot_i is its x2 unless ``measured`` (the sensor's velocities)."""

    _step_average = staticmethod(differentiated_average)

    def __init__(self, *, bandwidth: float, dt: float, measured: bool):
        from scipy.linalg import expm  # here, not at import: scipy is ~13 MiB of every follower process's RSS

        r = bandwidth
        a = np.array([[0.0, 1.0, 0.0], [-r * r, -2.0 * r, r * r], [0.0, 0.0, 0.0]])
        phi = expm(a * dt)
        (a11, a12, b1), (a21, a22, b2) = phi[0].tolist(), phi[1].tolist()
        self.gains = record(DIFFERENTIATOR, a11=a11, a12=a12, b1=b1, a21=a21, a22=a22, b2=b2, measured=measured)


class ComplementaryFilter(LeaderFilter):
    """x1' = v + r (y - x1): trusts the measured leader velocity v, corrects drift from y.

    Exact over one step for y moving with v, so a leader in steady motion is tracked with no lag,
    unlike a pure low-pass.
    """

    _step_average = staticmethod(complementary_average)

    def __init__(self, *, bandwidth: float, dt: float, measured: bool):
        self.gains = record(COMPLEMENTARY, h=dt, decay=math.exp(-bandwidth * dt), measured=measured)


def make_leader_filter(sensing, dt: float):
    """The filter the scenario's ``sensing.leader_filter`` names (its velocity source
    ``sensing.leader_velocity``), or None for raw samples."""
    spec = sensing.leader_filter
    measured = sensing.leader_velocity == "measured"
    if spec.kind == "tracking_differentiator":
        return TrackingDifferentiator(bandwidth=spec.bandwidth_radps, dt=dt, measured=measured)
    if spec.kind == "complementary":
        return ComplementaryFilter(bandwidth=spec.bandwidth_radps, dt=dt, measured=measured)
    return None


def leader_average(filt, step: int, lp: np.ndarray, lv: np.ndarray):
    """(z_i, z_dot_i) from the observed leaders of step k, (L, 3) each: their mean, or ``filt``'s (started at 0)."""
    if filt is None:
        return mean_rows(lp.ravel()), mean_rows(lv.ravel())
    return filt.reset(lp, lv) if step == 0 else filt.average(lp, lv)
