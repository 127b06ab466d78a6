"""Cyber layer: the dynamic average consensus estimator of eq. (2), sampled.

Each follower i holds p_i^d and, for every G^f edge (i, j), the consensus funnel
rho_ij(t) (element-wise, Table 1). The sampled scheme (docs/discretization.md):

* node drift, exact: over one step of length h with the local leader average
  z_i moving linearly (z_i + zdot_i tau), -k_r (p - z) + zdot integrates to
  D_i = zdot_i h + (p_i - z_i)(exp(-k_r h) - 1);
* edge flow, implicit and antisymmetric: both ends of edge (a, b), a < b, solve
  the same scalar equation, per axis, from the same shared numbers,
      rho+ xi + 2 m h k / rho+ * J_T(xi) T(xi) = (p_a - p_b) + (D_a - D_b),
  m = max(deg a, deg b): the two-body barrier flow of eq. (2) taken implicitly
  with both drifts in; F_ab = h k / rho+ J_T(xi) T(xi) is taken from a and given
  to b. As h -> 0 this is eq. (2) as printed; when the barrier is stiff, F tends
  to 1/m of the edge's predicted gap, so the flows of the up-to-m edges sharing
  a node cannot add up past it (stability of the sampled map);
* so sum_i p_i^d moves by sum_i D_i exactly: 1^T B = 0 survives sampling and the
  average tracks (1/N) sum z_i as in Theorem 1.

The estimator runs on Python floats (a follower has at most a few edges times
three axes: numpy's per-call overhead would dominate); every element (edge,
axis) is computed from its own numbers only, so both ends of an edge obtain
the same root and flow bit for bit, whatever their degrees.
"""

from __future__ import annotations

import math

import numpy as np

from agents.funnels import initial_funnel, recovered_funnel
from protocol.messages import ConsensusMessage

__all__ = ["ConsensusEstimator", "solve_edge_barrier", "node_drift"]

_NEWTON_ITERATIONS = 40  # worst case; from last step's root Newton takes 3 (sometimes 4) iterations
_START_LIMIT = 0.999  # the warm start is clipped to [-0.999, 0.999]: atanh and 1/(1 - xi^2) stay finite there
_EDGE_TOL = 1e-14  # Newton stops at a step below this: tens of ulp of a root in (-1, 1), quadratic convergence

_exp = math.exp


def node_drift(estimate, z, zdot, h, k_r):
    """D_i: exact increment of p' = -k_r (p - z(t)) + zdot over h with z linear in t (eq. 2's node term)."""
    return zdot * h + (estimate - z) * math.expm1(-k_r * h)


def _edge_root(c: float, rho: float, a: float, x: float, tol: float,
               _atanh=math.atanh, _lim=_START_LIMIT, _iters=range(_NEWTON_ITERATIONS)) -> tuple[float, float]:
    """One element of :func:`solve_edge_barrier` on Python floats: (xi, J_T(xi) T(xi)).

    The second value is barrier_flow(xi) as ``atanh(xi) / (1 - xi^2)``; when the last Newton
    step leaves xi unchanged it is the value the iteration already computed (the same numbers).
    The defaults only bind constants locally.
    """
    lo = -1.0
    hi = 1.0
    if x > _lim:
        x = _lim
    elif x < -_lim:
        x = -_lim
    for _ in _iters:
        at = _atanh(x)
        q = 1.0 - x * x
        g = at / q
        f = rho * x + a * g - c
        if f > 0.0:
            hi = x
        else:
            lo = x
        step = f / (rho + a * (1.0 + 2.0 * x * at) / (q * q))
        xn = x - step
        if lo <= xn <= hi and -1.0 < xn < 1.0:
            if -tol <= step <= tol:
                if xn == x:
                    return x, g
                x = xn
                break
            x = xn
        else:
            x = 0.5 * (lo + hi)
            if not -1.0 < x < 1.0:
                # the bracket shrank to [1 - ulp, 1] (or its mirror): the root is at the barrier, where
                # T and J_T are infinite; numpy's arctanh returns +-inf there, so does this
                return x, math.copysign(math.inf, x)
    return x, _atanh(x) / (1.0 - x * x)


def solve_edge_barrier(c, rho, a, xi0, *, tol=_EDGE_TOL):
    """Solve rho xi + a J_T(xi) T(xi) = c for xi in (-1, 1), element-wise.

    The left side is odd and strictly increasing, so the root is unique. Newton
    from ``xi0`` (last step's root: the roots move little per step), falling back
    to bisection of the bracket whenever a Newton step would leave it. Each
    element stops when its own Newton step is below ``tol``, so its root depends
    only on its own four numbers (not on the other elements solved with it) and
    is reproducible. Arguments broadcast; returns an array of their shape.
    """
    c, rho, a, xi0 = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (c, rho, a, xi0)))
    tol = float(tol)
    out = [_edge_root(*e, tol)[0] for e in zip(c.ravel().tolist(), rho.ravel().tolist(),
                                            a.ravel().tolist(), xi0.ravel().tolist())]
    return np.array(out, dtype=np.float64).reshape(c.shape)


class ConsensusEstimator:
    """Follower i's estimator (2) with its consensus funnels rho_ij.

    Parameters are keyword-only: ``follower`` (0-based id), ``neighbors`` (sorted
    0-based ids), ``cyber`` and ``numerics`` (scenario sections), ``dt`` (one
    exchange period [s]).

    State is kept in Python floats, edge-major (element e = 3 * row + axis);
    ``estimate``, ``drift``, ``rho0``, ``t0``, ``xi``, ``last_ratio`` and
    ``orientation`` read it out as numpy arrays ((3,) or (deg, 3)).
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
        self.recovery = (numerics.consensus_recovery, numerics.recovery_ratio)
        d = len(self.neighbors)
        # +1 where this follower is the lower id of the edge (it gives the flow), -1 otherwise
        self._orient = [1.0 if follower < j else -1.0 for j in self.neighbors]
        self._p = [0.0, 0.0, 0.0]
        self._drift = [0.0, 0.0, 0.0]
        self._rho0 = [0.0] * (3 * d)
        self._t0 = [0.0] * (3 * d)
        self._xi = [0.0] * (3 * d)
        self._ratio = [0.0] * (3 * d)
        self.last_ratio_max = 0.0
        """max of ``last_ratio`` (0 before the first sample, or with no edges)."""
        self.initialised = False
        self.breaches = 0
        self.worst_ratio = 0.0
        """max |xi_ij| seen at a sample so far (after the first)."""
        # step constants of update(), in the order the formulas of eq. (2) use them
        self._a_num = 2.0 * dt * self.k  # a = m * (2 h k) / rho+
        self._flow_num = dt * self.k  # F = (h k) / rho+ * J_T T
        self._drift_decay = math.expm1(-self.k_r * dt)
        self._tol = _EDGE_TOL

    # -- numpy views of the state ----------------------------------------------------
    def _rows(self, flat):
        return np.array(flat, dtype=np.float64).reshape(len(self.neighbors), 3)

    @property
    def estimate(self) -> np.ndarray:
        """p_i^d, (3,) [m; world]."""
        return np.array(self._p, dtype=np.float64)

    @estimate.setter
    def estimate(self, value) -> None:
        self._p = np.asarray(value, dtype=np.float64).reshape(3).tolist()

    @property
    def drift(self) -> np.ndarray:
        """D_i of the current exchange, (3,) [m]."""
        return np.array(self._drift, dtype=np.float64)

    @property
    def orientation(self) -> np.ndarray:
        """(deg, 1): +1 where this follower is the edge's lower id, -1 otherwise."""
        return np.array(self._orient, dtype=np.float64).reshape(-1, 1)

    @property
    def rho0(self) -> np.ndarray:
        return self._rows(self._rho0)

    @property
    def t0(self) -> np.ndarray:
        return self._rows(self._t0)

    @property
    def xi(self) -> np.ndarray:
        """Last roots xi_ij, (deg, 3)."""
        return self._rows(self._xi)

    @property
    def last_ratio(self) -> np.ndarray:
        """|p_i^d - p_j^d| / rho_ij at the last sample, (deg, 3)."""
        return self._rows(self._ratio)

    # -- estimator -------------------------------------------------------------------
    def reset(self, estimate) -> None:
        """p_i^d(0); the funnels are sized at the first exchange, from the neighbours' p_j^d(0)."""
        self._p = np.asarray(estimate, dtype=np.float64).reshape(3).tolist()
        self.initialised = False

    def funnel(self, t):
        """rho_ij(t), shape (deg, 3)."""
        rho_inf, nl = self.rho_inf, -self.lam
        return self._rows([(r0 - rho_inf) * _exp(nl * (t - t0)) + rho_inf for r0, t0 in zip(self._rho0, self._t0)])

    def message(self, step: int, z, zdot, h: float | None = None) -> ConsensusMessage:
        """Compute this step's drift D_i and the message for the G^f neighbours."""
        z = np.asarray(z, dtype=np.float64).reshape(3).tolist()
        zdot = np.asarray(zdot, dtype=np.float64).reshape(3).tolist()
        return self._message(step, z, zdot, h)

    def _message(self, step: int, z: list, zdot: list, h: float | None = None) -> ConsensusMessage:
        """:meth:`message` with z, zdot as 3-lists of floats."""
        if h is None:
            h, em1 = self.dt, self._drift_decay
        else:
            em1 = math.expm1(-self.k_r * h)
        p = self._p
        # node_drift per axis, with its exp factor taken once
        self._drift = drift = [zdot[0] * h + (p[0] - z[0]) * em1,
                               zdot[1] * h + (p[1] - z[1]) * em1,
                               zdot[2] * h + (p[2] - z[2]) * em1]
        return ConsensusMessage(
            follower=self.follower, step=step, estimate=np.array(p, dtype=np.float64),
            drift=np.array(drift, dtype=np.float64), degree=len(self.neighbors),
        )

    def update(self, t: float, received: list[ConsensusMessage]) -> np.ndarray:
        """Advance p_i^d from t to t + dt given the neighbours' messages of this exchange (eq. 2)."""
        self._update(t, received)
        return self.estimate

    def _update(self, t: float, received: list[ConsensusMessage], _exp=math.exp, _root=_edge_root) -> None:
        """:meth:`update` without building the returned array (the defaults only bind functions locally)."""
        p, dr = self._p, self._drift
        if not self._orient:
            self._p = [p[0] + dr[0], p[1] + dr[1], p[2] + dr[2]]
            return
        rho_inf, nl = self.rho_inf, -self.lam
        rho0, t0s, xis, ratios = self._rho0, self._t0, self._xi, self._ratio
        t_next = t + self.dt
        a_num, flow_num, tol = self._a_num, self._flow_num, self._tol
        fd = float(len(self._orient))
        init = self.initialised
        ratio_max = self.ratio_max
        rmax = -math.inf
        nan_ratio = False
        # exp(-lam (t - t0)) per distinct t0 (all elements share t0 until a breach)
        t0_now = t0_next = e_now = e_next = math.nan
        # sum over edges of the signed flows, from 0 as numpy's sum(axis=0)
        sums = [0.0, 0.0, 0.0]
        e = 0
        for msg, o in zip(received, self._orient):
            pn = msg.estimate.tolist()
            dn = msg.drift.tolist()
            deg_nb = float(msg.degree)
            m_ab = deg_nb if deg_nb > fd else fd  # max(deg a, deg b)
            for m in (0, 1, 2):
                # canonical orientation: delta = p_low - p_high, computed alike at both ends
                delta = o * (p[m] - pn[m])
                if init:
                    r0 = rho0[e]
                    t0 = t0s[e]
                    if t0 != t0_now:
                        t0_now = t0
                        e_now = _exp(nl * (t - t0))
                    ratio = abs(delta) / ((r0 - rho_inf) * e_now + rho_inf)
                    ratios[e] = ratio
                    if ratio > rmax:
                        rmax = ratio
                    elif ratio != ratio:
                        nan_ratio = True
                    if ratio >= ratio_max:
                        # re-initialise the breached element's funnel from the current error, as Table 1 does at t = 0
                        self.breaches += 1
                        rho0[e] = r0 = recovered_funnel(delta, self.rho0_gain, self.rho0_offset, *self.recovery)
                        t0s[e] = t0 = t
                else:
                    rho0[e] = r0 = initial_funnel(delta, self.rho0_gain, self.rho0_offset)
                    t0s[e] = t0 = t
                if t0 != t0_next:
                    t0_next = t0
                    e_next = _exp(nl * (t_next - t0))
                rho_next = (r0 - rho_inf) * e_next + rho_inf
                xis[e], bf = _root(delta + o * (dr[m] - dn[m]), rho_next, m_ab * a_num / rho_next, xis[e], tol)
                sums[m] += o * (flow_num / rho_next * bf)
                e += 1
        if init:
            if nan_ratio:
                rmax = math.nan  # numpy's max propagates NaN
            self.worst_ratio = max(self.worst_ratio, rmax)
            self.last_ratio_max = rmax
        self.initialised = True
        self._p = [p[0] + dr[0] - sums[0], p[1] + dr[1] - sums[1], p[2] + dr[2] - sums[2]]
