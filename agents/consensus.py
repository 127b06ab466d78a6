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

from agents.funnels import (FUNNEL, barrier_flow, consensus_funnel, exponential_funnel, funnel_decay, initial_funnel,
                            recovered_funnel)
from agents.jit import kernel, record, records
from protocol.messages import ConsensusMessage

__all__ = ["ConsensusEstimator", "CONSENSUS", "EDGE", "ESTIMATOR", "consensus_gains", "node_drift", "solve_edge_barrier",
           "EDGE_TOL", "consensus_step", "edge_flow", "estimate_rate", "exchange_step", "message_drift"]

_NEWTON_ITERATIONS = 40  # worst case; from last step's root Newton takes 3 (sometimes 4) iterations
_START_LIMIT = 0.999  # the warm start is clipped to [-0.999, 0.999]: atanh and 1/(1 - xi^2) stay finite there
EDGE_TOL = 1e-14
"""The edge solve stops at a Newton step below this: tens of ulp of a root in (-1, 1), quadratic convergence."""

CONSENSUS = np.dtype([
    ("funnel", FUNNEL),  # rho_ij: every edge and axis alike (Table 1)
    ("k", "f8"),  # eq. (2)'s edge gain [m/s]
    ("k_r", "f8"),  # eq. (2)'s node gain [1/s]
    ("h", "f8"),  # one exchange period [s]
    ("edge_barrier", "f8"),  # 2 h k [m^2]: the edge solve's a, per unit max(deg a, deg b) / rho+
    ("flow_gain", "f8"),  # h k [m^2]: the edge flow F, per unit J_T(xi) T(xi) / rho+
    ("tol", "f8"),  # the edge solve's Newton tolerance
], align=True)
"""The constants of eq. (2) and its sampled exchange."""

EDGE = np.dtype([
    ("sign", "f8"),  # +1 where this follower is the edge's lower id (it gives the flow), -1 otherwise
    ("rho0", "f8"),  # rho_ij^0 [m]
    ("t0", "f8"),  # t_ij^0 [s]: rho_ij(t) = (rho0 - rho_inf) exp(-lambda (t - t0)) + rho_inf
    ("xi", "f8"),  # the last root xi_ij (the next solve's warm start)
    ("ratio", "f8"),  # |p_i^d - p_j^d| / rho_ij at the last sample
], align=True)
"""One element (edge, axis) of a follower's consensus funnels."""

ESTIMATOR = np.dtype([
    ("p", "f8", (3,)),  # p_i^d [m; world], advanced in place by each exchange
    ("drift", "f8", (3,)),  # D_i of the last message [m]
    ("last_ratio_max", "f8"),  # max |p_i^d - p_j^d| / rho_ij at the last sample (0 before the first)
    ("worst_ratio", "f8"),  # the largest of those so far (after the first sample)
    ("breaches", "i8"),  # consensus funnel breaches (each re-sized from the current error)
    ("initialised", "?"),  # the funnels are sized (at the first exchange)
], align=True)
"""A follower's estimator state between exchanges."""


def consensus_gains(cyber, numerics, h: float) -> np.ndarray:
    """The :data:`CONSENSUS` record of the scenario's ``cyber`` and ``numerics`` sections, exchanging every h [s]."""
    return record(CONSENSUS, funnel=consensus_funnel(cyber, numerics), k=cyber.k, k_r=cyber.k_r, h=h,
                  edge_barrier=2.0 * h * cyber.k, flow_gain=h * cyber.k, tol=EDGE_TOL)


def node_drift(p, z, zdot, h: float, decay: float) -> tuple[float, float, float]:
    """D_i [m]: the exact increment of p' = -k_r (p - z(t)) + zdot over h with z linear in t (eq. 2's node term).

    D_i = zdot h + (p - z)(exp(-k_r h) - 1); ``p``, ``z`` (3) [m], ``zdot`` (3) [m/s], ``decay`` = expm1(-k_r h).
    """
    return (zdot[0] * h + (p[0] - z[0]) * decay, zdot[1] * h + (p[1] - z[1]) * decay,
            zdot[2] * h + (p[2] - z[2]) * decay)


@kernel
def edge_flow(xi: float, rho: float, k: float) -> float:
    """One edge's term of eq. (2), one axis: k/rho J_T(xi) T(xi) [m/s], xi = (p_i^d - p_j^d)/rho_ij."""
    return k / rho * barrier_flow(xi)


@kernel
def estimate_rate(p, z, zdot, coupling, k_r: float):
    """p_dot_i^d of eq. (2) as printed [m/s]: -k_r (p - z) + zdot - coupling, ``coupling`` (3) the sum of the
    follower's :func:`edge_flow` terms signed as its end of each edge."""
    return (-k_r * (p[0] - z[0]) + zdot[0] - coupling[0], -k_r * (p[1] - z[1]) + zdot[1] - coupling[1],
            -k_r * (p[2] - z[2]) + zdot[2] - coupling[2])


@kernel
def solve_edge_barrier(c: float, rho: float, a: float, x: float, tol: float) -> tuple[float, float]:
    """Solve rho xi + a J_T(xi) T(xi) = c for xi in (-1, 1): (xi, J_T(xi) T(xi)), the sampled eq. (2)'s edge.

    The left side is odd and strictly increasing, so the root is unique. Newton from ``x`` (last
    step's root: the roots move little per step), falling back to bisection of the bracket whenever
    a Newton step would leave it; it stops at a Newton step below ``tol``, so the root depends only
    on its own numbers and is reproducible (both ends of an edge get it bit for bit). The second
    value is :func:`agents.funnels.barrier_flow` as ``atanh(xi) / (1 - xi^2)``, and the Newton slope
    its derivative, from one atanh; when the last Newton step leaves xi unchanged it is the value the
    iteration already computed (the same numbers).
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


@kernel
def consensus_step(t, p, drift, nb_estimate, nb_drift, nb_degree, edges, initialised, gains):
    """Eq. (2) over one exchange for follower i: returns (p0, p1, p2, new breaches, max ratio).

    ``p``, ``drift`` its p_i^d and D_i (3,); ``nb_*`` the neighbours' estimates and drifts (deg, 3) and
    degrees (deg,); ``edges`` (3 deg,) :data:`EDGE` records, element e = 3 row + axis, updated in place;
    ``gains`` a :data:`CONSENSUS` record. The max ratio is NaN if a ratio was NaN (numpy's max), -inf before the funnels are sized.
    """
    g = gains[0]
    f = g.funnel
    t_next = t + g.h
    fd = float(nb_degree.shape[0])
    rmax = -math.inf
    nan_ratio = False
    breaches = 0
    # exp(-lambda (t - t0)) per distinct t0 (all elements share t0 until a breach)
    t0_now = t0_next = decay_now = decay_next = math.nan
    # sum over edges of the signed flows, from 0 as numpy's sum(axis=0)
    s0 = s1 = s2 = 0.0
    for r in range(nb_degree.shape[0]):
        o = edges[3 * r].sign
        deg_nb = nb_degree[r]
        m_ab = deg_nb if deg_nb > fd else fd  # max(deg a, deg b)
        for m in range(3):
            edge = edges[3 * r + m]
            # canonical orientation: delta = p_low - p_high, computed alike at both ends
            delta = o * (p[m] - nb_estimate[r, m])
            if initialised:
                if edge.t0 != t0_now:
                    t0_now = edge.t0
                    decay_now = funnel_decay(t - t0_now, f)
                ratio = abs(delta) / exponential_funnel(edge.rho0, decay_now, f)
                edge.ratio = ratio
                if ratio > rmax:
                    rmax = ratio
                elif ratio != ratio:
                    nan_ratio = True
                if ratio >= f.ratio_max:
                    # re-initialise the breached element's funnel from the current error, as Table 1 does at t = 0
                    breaches += 1
                    edge.rho0 = recovered_funnel(delta, f)
                    edge.t0 = t
            else:
                edge.rho0 = initial_funnel(delta, f)  # Table 1's rho(0)
                edge.t0 = t
            if edge.t0 != t0_next:
                t0_next = edge.t0
                decay_next = funnel_decay(t_next - t0_next, f)
            rho_next = exponential_funnel(edge.rho0, decay_next, f)
            xi, bf = solve_edge_barrier(delta + o * (drift[m] - nb_drift[r, m]), rho_next,
                                        m_ab * g.edge_barrier / rho_next, edge.xi, g.tol)
            edge.xi = xi
            # F = h k / rho+ J_T(xi) T(xi): h edge_flow(xi, rho+, k) taken at the implicit root
            flow = o * (g.flow_gain / rho_next * bf)
            if m == 0:
                s0 += flow
            elif m == 1:
                s1 += flow
            else:
                s2 += flow
    if nan_ratio:
        rmax = math.nan
    return p[0] + drift[0] - s0, p[1] + drift[1] - s1, p[2] + drift[2] - s2, breaches, rmax


_node_drift = kernel(node_drift)  # the equation as written above, compiled for the kernels below


@kernel
def message_drift(state, z, zdot, h: float, decay: float) -> None:
    """D_i of this step's message (:func:`node_drift` from p_i^d and z_i, z_dot_i (3,)) into ``state``
    (an :data:`ESTIMATOR` record)."""
    s = state[0]
    d = _node_drift(s.p, z, zdot, h, decay)
    s.drift[0], s.drift[1], s.drift[2] = d


@kernel(inline=True)
def exchange_step(t, state, nb_estimate, nb_drift, nb_degree, edges, gains) -> None:
    """Eq. (2) over one exchange on the :data:`ESTIMATOR` record ``state``, in place (:func:`consensus_step`
    from its p_i^d and D_i): p_i^d advanced, the breaches and ratios counted. With no edge there are no
    funnels to size: never initialised."""
    s = state[0]
    p0, p1, p2, breaches, rmax = consensus_step(t, s.p, s.drift, nb_estimate, nb_drift, nb_degree, edges,
                                                s.initialised, gains)
    if nb_degree.shape[0] > 0:
        if s.initialised:
            s.breaches += breaches
            w = s.worst_ratio
            s.worst_ratio = rmax if rmax > w else w  # Python's max(w, rmax): NaN never replaces w
            s.last_ratio_max = rmax
        s.initialised = True
    s.p[0], s.p[1], s.p[2] = p0, p1, p2


class ConsensusEstimator:
    """Follower i's estimator (2) with its consensus funnels rho_ij.

    Parameters are keyword-only: ``follower`` (0-based id), ``neighbors`` (sorted
    0-based ids), ``cyber`` and ``numerics`` (scenario sections), ``dt`` (one
    exchange period [s]).

    The constants are one :data:`CONSENSUS` record (``gains``); the funnels are (3 deg,) :data:`EDGE`
    records, edge-major (element e = 3 * row + axis), updated by the compiled :func:`consensus_step`;
    ``estimate`` and ``last_ratio`` read the state out as copies ((3,) and (deg, 3)).
    """

    def __init__(self, *, follower: int, neighbors: list[int], cyber, dt: float, numerics):
        self.follower = follower
        self.neighbors = list(neighbors)
        self.gains = consensus_gains(cyber, numerics, dt)
        self._h, self._drift_decay = dt, math.expm1(-cyber.k_r * dt)  # node_drift's, as Python floats
        d = len(self.neighbors)
        self.state = records(ESTIMATOR)
        """p_i^d, D_i and the counters (:data:`ESTIMATOR`), advanced in place by the compiled kernels."""
        self._s = self.state.view(np.ndarray)[0]  # a plain record: reading a recarray's costs ~5 us
        fields = self.state.view(np.ndarray)  # views of the fields read every step (a record's field: ~0.4 us)
        self._p, self._drift, self._last_ratio_max = fields["p"][0], fields["drift"][0], fields["last_ratio_max"]
        self._edges = records(EDGE, 3 * d)
        self._edges["sign"] = [1.0 if follower < j else -1.0 for j in self.neighbors for _ in range(3)]
        self._nb_estimate = np.zeros((d, 3))
        self._nb_drift = np.zeros((d, 3))
        self._nb_degree = np.zeros(d)
        self.received = (self._nb_estimate, self._nb_drift, self._nb_degree)
        """Where an exchange's neighbour messages go, row r for ``neighbors[r]``: estimates (deg, 3),
        drifts (deg, 3), degrees (deg,); :meth:`update` fills them from ConsensusMessage objects."""

    @property
    def estimate(self) -> np.ndarray:
        """p_i^d, (3,) [m; world]."""
        return self._p.copy()

    @property
    def initialised(self) -> bool:
        """Whether the funnels are sized (at the first exchange)."""
        return bool(self._s["initialised"])

    @property
    def breaches(self) -> int:
        """Consensus funnel breaches so far."""
        return int(self._s["breaches"])

    @property
    def worst_ratio(self) -> float:
        """max |xi_ij| seen at a sample so far (after the first)."""
        return float(self._s["worst_ratio"])

    @property
    def last_ratio_max(self) -> float:
        """max of ``last_ratio`` (0 before the first sample, or with no edges)."""
        return float(self._last_ratio_max[0])

    @property
    def last_ratio(self) -> np.ndarray:
        """|p_i^d - p_j^d| / rho_ij at the last sample, (deg, 3)."""
        return self._edges["ratio"].reshape(-1, 3).copy()

    # -- estimator -------------------------------------------------------------------
    def reset(self, estimate) -> None:
        """p_i^d(0); the funnels are sized at the first exchange, from the neighbours' p_j^d(0)."""
        self._s["p"] = np.asarray(estimate, dtype=np.float64).reshape(3)
        self._s["initialised"] = False

    def funnel(self, t):
        """rho_ij(t), shape (deg, 3)."""
        f = self.gains[0]["funnel"]
        return np.array([exponential_funnel(e["rho0"], funnel_decay(t - e["t0"], f), f) for e in self._edges],
                        dtype=np.float64).reshape(-1, 3)

    def message(self, step: int, z, zdot) -> ConsensusMessage:
        """Compute this step's drift D_i from z_i, z_dot_i (3 numbers each) and the message for the G^f neighbours."""
        message_drift(self.state, np.asarray(z, dtype=np.float64).reshape(3),
                      np.asarray(zdot, dtype=np.float64).reshape(3), self._h, self._drift_decay)
        return ConsensusMessage(follower=self.follower, step=step, estimate=self._p.copy(), drift=self._drift.copy(),
                                degree=len(self.neighbors))

    def update(self, t: float, received: list[ConsensusMessage]) -> np.ndarray:
        """Advance p_i^d from t to t + dt given the neighbours' messages of this exchange (eq. 2)."""
        est, dri, deg = self._nb_estimate, self._nb_drift, self._nb_degree
        for r, msg in enumerate(received):
            est[r] = msg.estimate
            dri[r] = msg.drift
            deg[r] = msg.degree
        self._update_arrays(t)
        return self.estimate

    def _update_arrays(self, t: float) -> None:
        """:meth:`update` from the neighbours' messages already in ``_nb_estimate``, ``_nb_drift``, ``_nb_degree``."""
        exchange_step(t, self.state, self._nb_estimate, self._nb_drift, self._nb_degree, self._edges, self.gains)
