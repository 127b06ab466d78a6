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

The estimator's exchange is one compiled kernel over a few scalars per element (a
follower has at most a few edges times three axes: numpy's per-call overhead would
dominate); every element (edge, axis) is computed from its own numbers only, so both
ends of an edge obtain the same root and flow bit for bit, whatever their degrees.
"""

from __future__ import annotations

import math

import numpy as np

from agents._jit import kernel
from agents.funnels import initial_width, recovered_width
from protocol.messages import ConsensusMessage

__all__ = ["ConsensusEstimator", "solve_edge_barrier", "node_drift"]

_NEWTON_ITERATIONS = 40  # worst case; from last step's root Newton takes 3 (sometimes 4) iterations
_START_LIMIT = 0.999  # the warm start is clipped to [-0.999, 0.999]: atanh and 1/(1 - xi^2) stay finite there
_EDGE_TOL = 1e-14  # Newton stops at a step below this: tens of ulp of a root in (-1, 1), quadratic convergence

_exp = math.exp


def node_drift(estimate, z, zdot, h, k_r):
    """D_i: exact increment of p' = -k_r (p - z(t)) + zdot over h with z linear in t (eq. 2's node term)."""
    return zdot * h + (estimate - z) * math.expm1(-k_r * h)


@kernel
def _edge_root(c: float, rho: float, a: float, x: float, tol: float) -> tuple[float, float]:
    """One element of :func:`solve_edge_barrier`: (xi, J_T(xi) T(xi)).

    The second value is barrier_flow(xi) as ``atanh(xi) / (1 - xi^2)``; when the last Newton
    step leaves xi unchanged it is the value the iteration already computed (the same numbers).
    """
    lo = -1.0
    hi = 1.0
    if x > _START_LIMIT:
        x = _START_LIMIT
    elif x < -_START_LIMIT:
        x = -_START_LIMIT
    for _ in range(_NEWTON_ITERATIONS):
        at = math.atanh(x)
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
    return x, math.atanh(x) / (1.0 - x * x)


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


@kernel
def _consensus_update(t, p, dr, nb_estimate, nb_drift, nb_degree, orient, edges, initialised, prm):
    """Eq. (2) over one exchange for follower i: returns (p0, p1, p2, new breaches, max ratio).

    ``edges`` (4, 3 deg) holds rho0, t0, xi and the last ratio per element e = 3 row + axis, and
    is updated in place; ``nb_*`` are the neighbours' estimates and drifts (deg, 3) and degrees
    (deg,); ``orient`` (deg,) is +1 where this follower is the edge's lower id. ``prm`` is
    :attr:`ConsensusEstimator._prm`. The max ratio is NaN if a ratio was NaN (numpy's max), -inf
    before the funnels are sized.
    """
    rho_inf = prm[0]
    nl = -prm[1]
    t_next = t + prm[2]
    a_num = prm[3]
    flow_num = prm[4]
    tol = prm[5]
    ratio_max = prm[6]
    gain = prm[7]
    offset = prm[8]
    widen = prm[9] != 0.0
    widen_ratio = prm[10]
    fd = float(orient.shape[0])
    rmax = -math.inf
    nan_ratio = False
    breaches = 0
    # exp(-lam (t - t0)) per distinct t0 (all elements share t0 until a breach)
    t0_now = t0_next = e_now = e_next = math.nan
    # sum over edges of the signed flows, from 0 as numpy's sum(axis=0)
    s0 = s1 = s2 = 0.0
    for r in range(orient.shape[0]):
        o = orient[r]
        deg_nb = nb_degree[r]
        m_ab = deg_nb if deg_nb > fd else fd  # max(deg a, deg b)
        for m in range(3):
            e = 3 * r + m
            # canonical orientation: delta = p_low - p_high, computed alike at both ends
            delta = o * (p[m] - nb_estimate[r, m])
            if initialised:
                r0 = edges[0, e]
                t0 = edges[1, e]
                if t0 != t0_now:
                    t0_now = t0
                    e_now = math.exp(nl * (t - t0))
                ratio = abs(delta) / ((r0 - rho_inf) * e_now + rho_inf)
                edges[3, e] = ratio
                if ratio > rmax:
                    rmax = ratio
                elif ratio != ratio:
                    nan_ratio = True
                if ratio >= ratio_max:
                    # re-initialise the breached element's funnel from the current error, as Table 1 does at t = 0
                    breaches += 1
                    r0 = recovered_width(delta, gain, offset, widen, widen_ratio)
                    edges[0, e] = r0
                    edges[1, e] = t0 = t
            else:
                edges[0, e] = r0 = initial_width(delta, gain, offset)  # Table 1's rho(0)
                edges[1, e] = t0 = t
            if t0 != t0_next:
                t0_next = t0
                e_next = math.exp(nl * (t_next - t0))
            rho_next = (r0 - rho_inf) * e_next + rho_inf
            xi, bf = _edge_root(delta + o * (dr[m] - nb_drift[r, m]), rho_next, m_ab * a_num / rho_next,
                                edges[2, e], tol)
            edges[2, e] = xi
            flow = o * (flow_num / rho_next * bf)
            if m == 0:
                s0 += flow
            elif m == 1:
                s1 += flow
            else:
                s2 += flow
    if nan_ratio:
        rmax = math.nan
    return p[0] + dr[0] - s0, p[1] + dr[1] - s1, p[2] + dr[2] - s2, breaches, rmax


class ConsensusEstimator:
    """Follower i's estimator (2) with its consensus funnels rho_ij.

    Parameters are keyword-only: ``follower`` (0-based id), ``neighbors`` (sorted
    0-based ids), ``cyber`` and ``numerics`` (scenario sections), ``dt`` (one
    exchange period [s]).

    State is kept in float64 arrays, edge-major (element e = 3 * row + axis) and updated by
    the compiled :func:`_consensus_update`; ``estimate``, ``drift``, ``rho0``, ``t0``, ``xi``,
    ``last_ratio`` and ``orientation`` read it out as copies ((3,) or (deg, 3)).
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
        self._orient = np.array([1.0 if follower < j else -1.0 for j in self.neighbors], dtype=np.float64)
        self._p = np.zeros(3)  # replaced on update, never written in place (the follower keeps p(t_k))
        self._drift = np.zeros(3)
        self._edges = np.zeros((4, 3 * d))  # rho0, t0, xi, last ratio
        self.last_ratio_max = 0.0
        """max of ``last_ratio`` (0 before the first sample, or with no edges)."""
        self.initialised = False
        self.breaches = 0
        self.worst_ratio = 0.0
        """max |xi_ij| seen at a sample so far (after the first)."""
        self._drift_decay = math.expm1(-self.k_r * dt)
        # the constants of eq. (2)'s exchange, in the order _consensus_update reads them:
        # a = m (2 h k) / rho+ and F = (h k) / rho+ J_T T
        self._prm = np.array([self.rho_inf, self.lam, dt, 2.0 * dt * self.k, dt * self.k, _EDGE_TOL,
                              self.ratio_max, self.rho0_gain, self.rho0_offset,
                              1.0 if self.recovery[0] == "widen" else 0.0, self.recovery[1]], dtype=np.float64)
        self._nb_estimate = np.zeros((d, 3))
        self._nb_drift = np.zeros((d, 3))
        self._nb_degree = np.zeros(d)
        self.received = (self._nb_estimate, self._nb_drift, self._nb_degree)
        """Where an exchange's neighbour messages go, row r for ``neighbors[r]``: estimates (deg, 3),
        drifts (deg, 3), degrees (deg,); :meth:`update` fills them from ConsensusMessage objects."""

    # -- copies of the state ------------------------------------------------------------
    def _rows(self, flat):
        return np.array(flat, dtype=np.float64).reshape(len(self.neighbors), 3)

    @property
    def estimate(self) -> np.ndarray:
        """p_i^d, (3,) [m; world]."""
        return self._p.copy()

    @estimate.setter
    def estimate(self, value) -> None:
        self._p = np.array(value, dtype=np.float64).reshape(3)

    @property
    def drift(self) -> np.ndarray:
        """D_i of the current exchange, (3,) [m]."""
        return self._drift.copy()

    @property
    def orientation(self) -> np.ndarray:
        """(deg, 1): +1 where this follower is the edge's lower id, -1 otherwise."""
        return self._orient.reshape(-1, 1).copy()

    @property
    def rho0(self) -> np.ndarray:
        return self._rows(self._edges[0])

    @property
    def t0(self) -> np.ndarray:
        return self._rows(self._edges[1])

    @property
    def xi(self) -> np.ndarray:
        """Last roots xi_ij, (deg, 3)."""
        return self._rows(self._edges[2])

    @property
    def last_ratio(self) -> np.ndarray:
        """|p_i^d - p_j^d| / rho_ij at the last sample, (deg, 3)."""
        return self._rows(self._edges[3])

    # -- estimator -------------------------------------------------------------------
    def reset(self, estimate) -> None:
        """p_i^d(0); the funnels are sized at the first exchange, from the neighbours' p_j^d(0)."""
        self._p = np.array(estimate, dtype=np.float64).reshape(3)
        self.initialised = False

    def funnel(self, t):
        """rho_ij(t), shape (deg, 3)."""
        rho_inf, nl = self.rho_inf, -self.lam
        return self._rows([(r0 - rho_inf) * _exp(nl * (t - t0)) + rho_inf
                           for r0, t0 in zip(self._edges[0].tolist(), self._edges[1].tolist())])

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
        p0, p1, p2 = self._p.tolist()
        # node_drift per axis, with its exp factor taken once
        self._drift = drift = np.array([zdot[0] * h + (p0 - z[0]) * em1,
                                        zdot[1] * h + (p1 - z[1]) * em1,
                                        zdot[2] * h + (p2 - z[2]) * em1], dtype=np.float64)
        return ConsensusMessage(follower=self.follower, step=step, estimate=self._p, drift=drift,
                                degree=len(self.neighbors))

    def update(self, t: float, received: list[ConsensusMessage]) -> np.ndarray:
        """Advance p_i^d from t to t + dt given the neighbours' messages of this exchange (eq. 2)."""
        self._update(t, received)
        return self.estimate

    def _update(self, t: float, received: list[ConsensusMessage]) -> None:
        """:meth:`update` without building the returned array."""
        est, dri, deg = self._nb_estimate, self._nb_drift, self._nb_degree
        for r, msg in enumerate(received):
            est[r] = msg.estimate
            dri[r] = msg.drift
            deg[r] = msg.degree
        self._update_arrays(t)

    def _update_arrays(self, t: float) -> None:
        """:meth:`update` from the neighbours' messages already in ``_nb_estimate``, ``_nb_drift``, ``_nb_degree``."""
        p0, p1, p2, breaches, rmax = _consensus_update(t, self._p, self._drift, self._nb_estimate, self._nb_drift,
                                                       self._nb_degree, self._orient, self._edges,
                                                       self.initialised, self._prm)
        if self._orient.shape[0]:  # with no edge there are no funnels to size: never initialised
            if self.initialised:
                self.breaches += breaches
                w = self.worst_ratio
                self.worst_ratio = rmax if rmax > w else w  # Python's max(w, rmax): NaN never replaces w
                self.last_ratio_max = rmax
            self.initialised = True
        self._p = np.array((p0, p1, p2), dtype=np.float64)
