"""Cyber layer: the dynamic average consensus estimator of eq. (2), sampled.

Each follower i holds p_i^d and, for every G^f edge (i, j), the consensus funnel
rho_ij(t) (element-wise, Table 1). The sampled scheme (docs/discretization.md):

* node drift, exact: over one step of length h with the local leader average
  z_i moving linearly (z_i + zdot_i tau), -k_r (p - z) + zdot integrates to
  D_i = zdot_i h + (p_i - z_i)(exp(-k_r h) - 1);
* edge flow, implicit and antisymmetric: both ends of edge (a, b), a < b, solve
  the same scalar equation, per axis, from the same shared numbers,
      rho+ xi + 2 h k / rho+ * J_T(xi) T(xi) = (p_a - p_b) + (D_a - D_b),
  i.e. the two-body barrier flow of eq. (2) taken implicitly with both drifts in;
  F_ab = w_ab h k / rho+ J_T(xi) T(xi) is taken from a and given to b, with
  w_ab = 1 / max(deg a, deg b) so that the flows of the edges sharing a node
  cannot add up past the edge's own correction (stability of the sampled map);
* so sum_i p_i^d moves by sum_i D_i exactly: 1^T B = 0 survives sampling and the
  average tracks (1/N) sum z_i as in Theorem 1.
"""

from __future__ import annotations

import math

import numpy as np

from agents.funnels import barrier_flow, initial_funnel, recovered_funnel
from protocol.messages import ConsensusMessage

__all__ = ["ConsensusEstimator", "solve_edge_barrier", "node_drift"]

_NEWTON_ITERATIONS = 40  # worst case; converged elements stop changing after a few


def node_drift(estimate, z, zdot, h, k_r):
    """D_i: exact increment of p' = -k_r (p - z(t)) + zdot over h with z linear in t (eq. 2's node term)."""
    return zdot * h + (estimate - z) * math.expm1(-k_r * h)


def solve_edge_barrier(c, rho, a, xi0, *, tol=1e-14):
    """Solve rho xi + a J_T(xi) T(xi) = c for xi in (-1, 1), element-wise.

    The left side is odd and strictly increasing, so the root is unique. Newton
    from ``xi0`` (last step's root: the roots move little per step), falling back
    to bisection of the bracket whenever a Newton step would leave it. Stops when
    every Newton step is below ``tol``; the count of iterations depends only on
    the numbers, so the result is reproducible.
    """
    lo = np.full_like(c, -1.0)
    hi = np.full_like(c, 1.0)
    x = np.clip(xi0, -0.999, 0.999)
    for _ in range(_NEWTON_ITERATIONS):
        at = np.arctanh(x)
        q = 1.0 - x * x
        f = rho * x + a * (at / q) - c
        pos = f > 0.0
        hi = np.where(pos, x, hi)
        lo = np.where(pos, lo, x)
        step = f / (rho + a * (1.0 + 2.0 * x * at) / (q * q))
        xn = x - step
        inside = (xn >= lo) & (xn <= hi) & (np.abs(xn) < 1.0)
        if inside.all():
            x = xn
            if np.abs(step).max() <= tol:
                break
        else:
            x = np.where(inside, xn, 0.5 * (lo + hi))
    return x


class ConsensusEstimator:
    """Follower i's estimator (2) with its consensus funnels rho_ij.

    Parameters are keyword-only: ``follower`` (0-based id), ``neighbors`` (sorted
    0-based ids), ``cyber`` and ``numerics`` (scenario sections), ``dt`` (one
    exchange period [s]).
    """

    def __init__(self, *, follower: int, neighbors: list[int], cyber, dt: float, numerics):
        self.follower = follower
        self.neighbors = list(neighbors)
        self.k = cyber.k
        self.k_r = cyber.k_r
        self.lam = cyber.lambda_
        self.rho_inf = cyber.rho_inf
        self.rho0_gain = cyber.rho0_gain
        self.rho0_offset = cyber.rho0_offset
        self.dt = dt
        self.ratio_max = numerics.funnel_ratio_max
        self.recovery = (numerics.breach_recovery, numerics.recovery_ratio)
        d = len(self.neighbors)
        # +1 where this follower is the lower id of the edge (it gives the flow), -1 otherwise
        self.orientation = np.array([1.0 if follower < j else -1.0 for j in self.neighbors])[:, None]
        self.estimate = np.zeros(3)
        self.drift = np.zeros(3)
        self.rho0 = np.zeros((d, 3))
        self.t0 = np.zeros((d, 3))
        self.xi = np.zeros((d, 3))
        self.initialised = False
        self.breaches = 0
        self.worst_ratio = 0.0
        """max |xi_ij| seen at a sample so far (after the first)."""
        self.last_ratio = np.zeros((d, 3))

    def reset(self, estimate) -> None:
        """p_i^d(0); the funnels are sized at the first exchange, from the neighbours' p_j^d(0)."""
        self.estimate = np.array(estimate, dtype=float)
        self.initialised = False

    def funnel(self, t):
        """rho_ij(t), shape (deg, 3)."""
        return (self.rho0 - self.rho_inf) * np.exp(-self.lam * (t - self.t0)) + self.rho_inf

    def message(self, step: int, z, zdot, h: float | None = None) -> ConsensusMessage:
        """Compute this step's drift D_i and the message for the G^f neighbours."""
        self.drift = node_drift(self.estimate, z, zdot, self.dt if h is None else h, self.k_r)
        return ConsensusMessage(
            follower=self.follower, step=step, estimate=self.estimate, drift=self.drift, degree=len(self.neighbors)
        )

    def update(self, t: float, received: list[ConsensusMessage]) -> np.ndarray:
        """Advance p_i^d from t to t + dt given the neighbours' messages of this exchange (eq. 2)."""
        d = len(self.neighbors)
        if d == 0:
            self.estimate = self.estimate + self.drift
            return self.estimate
        p_nb = np.empty((d, 3))
        d_nb = np.empty((d, 3))
        deg_nb = np.empty((d, 1))
        for row, msg in enumerate(received):
            p_nb[row] = msg.estimate
            d_nb[row] = msg.drift
            deg_nb[row] = msg.degree
        o = self.orientation
        # canonical orientation: delta = p_low - p_high, computed alike at both ends
        delta = o * (self.estimate - p_nb)
        drift_gap = o * (self.drift - d_nb)
        if not self.initialised:
            self.rho0 = initial_funnel(delta, self.rho0_gain, self.rho0_offset)
            self.t0[:] = t
            self.initialised = True
        else:
            ratio = np.abs(delta) / self.funnel(t)
            self.last_ratio = ratio
            self.worst_ratio = max(self.worst_ratio, float(ratio.max()))
            breached = ratio >= self.ratio_max
            if breached.any():
                # re-initialise the breached element's funnel from the current error, as Table 1 does at t = 0
                self.breaches += int(breached.sum())
                self.rho0 = np.where(breached, recovered_funnel(delta, self.rho0_gain, self.rho0_offset, *self.recovery), self.rho0)
                self.t0 = np.where(breached, t, self.t0)
        rho_next = self.funnel(t + self.dt)
        a = 2.0 * self.dt * self.k / rho_next
        self.xi = solve_edge_barrier(delta + drift_gap, rho_next, a, self.xi)
        weight = 1.0 / np.maximum(deg_nb, float(d))
        flow = weight * (self.dt * self.k) / rho_next * barrier_flow(self.xi)
        self.estimate = self.estimate + self.drift - (o * flow).sum(axis=0)
        return self.estimate
