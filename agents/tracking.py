"""Physical layer: local prescribed-performance tracking with collision avoidance (eqs. 7-10).

One compiled function per equation (agents.jit), called by the follower's step kernel
(agents/follower.py), by the reference engine's right-hand side (launch/engines/reference.py)
and by the tests. Vectors are 3-sequences (tuples inside the kernels, (3,) arrays from Python)
in the world frame, SI units; a function returns a vector as a 3-tuple. Sums run left to right,
as numpy's reductions do. The gains are one :data:`TRACKING` record.
"""

from __future__ import annotations

import math

import numpy as np

from agents.funnels import FUNNEL, distance_funnel, velocity_funnel
from agents.jit import kernel, record

__all__ = [
    "REPULSION",
    "TRACKING",
    "repulsion",
    "tracking_gains",
    "unit",
    "repulsive_velocity",
    "reference_velocity",
    "funnel_relaxation",
    "distance_funnel_rate",
    "distance_funnel_step",
    "acceleration_command",
    "end_of_hold_eps",
    "end_of_hold_command",
]

_HOLD_ITERATIONS = 60
"""Newton iterations allowed in :func:`end_of_hold_eps` (from the warm start it takes 2-4; 60 is never reached)."""
_HOLD_TOL = 1e-12
"""Newton stops at a step below this in eps (u = k_v eps: 1e-11 m/s^2 with k_v = 10)."""

REPULSION = np.dtype([
    ("two_r", "f8"),  # 2R [m]: the centre distance at contact
    ("gap_floor", "f8"),  # [m]: the smallest surface gap eq. (8) divides by; closer is a contact
    ("far_gain", "f8"),  # 1/(d_r - 2R) [1/m]: where the term vanishes
], align=True)
"""Eq. (8)'s geometry."""

TRACKING = np.dtype([
    ("k_d", "f8"),  # eq. (7): gain on eps_d [m/s]
    ("eta", "f8"),  # eq. (7): gain on v_col [-]
    ("gamma", "f8"),  # eq. (9): funnel adaptation gain [1/s] (0: the ablation)
    ("k_v", "f8"),  # eq. (10): gain on eps_v [m/s^2]
    ("distance", FUNNEL),  # rho_d: eqs. (7), (9); lambda_d, rho_d_inf, Table 1's sizing
    ("velocity", FUNNEL),  # rho_v: eq. (10)
    ("repulsion", REPULSION),  # eq. (8)
    ("h", "f8"),  # control period [s]: u is held over [t_k, t_k + h)
    ("distance_decay", "f8"),  # exp(-lambda_d h): eq. (9)'s linear decay over one step
    ("h_k_v", "f8"),  # h k_v [m/s]: eq. (10) at the end of the hold
], align=True)
"""The physical layer's constants, each the value the formula it belongs to computes."""


def repulsion(scenario) -> np.ndarray:
    """The :data:`REPULSION` record of ``scenario``: R, d_r, numerics.repulsion_gap_floor_m."""
    two_r = 2.0 * scenario.team.radius_m
    return record(REPULSION, two_r=two_r, gap_floor=scenario.numerics.repulsion_gap_floor_m,
                  far_gain=1.0 / (scenario.sensing.detection_radius_m - two_r))


def tracking_gains(scenario) -> np.ndarray:
    """The :data:`TRACKING` record of ``scenario`` (its physical section, sampled at its control period)."""
    ph, num, h = scenario.physical, scenario.numerics, scenario.dt
    return record(TRACKING, k_d=ph.k_d, eta=ph.eta, gamma=ph.gamma, k_v=ph.k_v,
                  distance=distance_funnel(ph, num), velocity=velocity_funnel(ph, num), repulsion=repulsion(scenario),
                  h=h, distance_decay=math.exp(-ph.lambda_d * h), h_k_v=h * ph.k_v)


@kernel
def unit(v):
    """(v / |v|, |v|) of a 3-vector; the zero vector maps to itself (its direction is then unused)."""
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n == 0.0:
        return (0.0, 0.0, 0.0), 0.0
    return (v[0] / n, v[1] / n, v[2] / n), n


@kernel
def repulsive_velocity(position, detections, rep):
    """v_i^col of eq. (8): sum over detected j of (1/(|p_i - p_j| - 2R) - 1/(d_r - 2R)) (p_i - p_j) [m/s].

    ``position`` p_i (3) [m], ``detections`` p_j (K, 3) [m], ``rep`` a :data:`REPULSION` record.
    Returns (v_col (3), smallest surface gap [m] or inf, contacts): a gap below ``rep.gap_floor``
    (contact, where (8) is singular) is evaluated at the floor and counted.
    """
    p0, p1, p2 = position[0], position[1], position[2]
    floor = rep.gap_floor
    contacts = 0
    gmin = math.inf
    s0 = s1 = s2 = 0.0
    for r in range(detections.shape[0]):
        d0 = p0 - detections[r, 0]
        d1 = p1 - detections[r, 1]
        d2 = p2 - detections[r, 2]
        gap = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - rep.two_r
        if gap < floor:
            contacts += 1
        if (gap < gmin or gap != gap) and gmin == gmin:
            gmin = gap  # NaN-propagating, as numpy's min
        gain = 1.0 / (floor if gap < floor else gap) - rep.far_gain
        # beyond d_r the term would turn attractive; detections are within d_r by definition, clamp anyway
        if gain < 0.0:
            gain = 0.0
        s0 += gain * d0
        s1 += gain * d1
        s2 += gain * d2
    return (s0, s1, s2), gmin, contacts


@kernel
def reference_velocity(eps_d, ratio_d, rho_d, unit_d, estimate_rate, v_col, g):
    """v_i^r of eq. (7) [m/s]: (k_d eps_d + lambda_d (rho_d - rho_d_inf) e_d/rho_d) e_d/|e_d| + p_dot^d + eta v_col.

    ``eps_d`` (:func:`agents.funnels.transformed_distance` of ``ratio_d`` = |e_d|/rho_d), ``rho_d`` [m],
    ``unit_d`` e_d/|e_d| (3), ``estimate_rate`` p_dot^d (3) [m/s], ``v_col`` (3) [m/s], ``g`` :data:`TRACKING`.
    """
    s = g.k_d * eps_d + g.distance.lam * (rho_d - g.distance.rho_inf) * ratio_d
    return (s * unit_d[0] + estimate_rate[0] + g.eta * v_col[0],
            s * unit_d[1] + estimate_rate[1] + g.eta * v_col[1],
            s * unit_d[2] + estimate_rate[2] + g.eta * v_col[2])


@kernel
def funnel_relaxation(eps_d, unit_d, v_col, g) -> float:
    """Eq. (9)'s adaptation -gamma min(0, eps_d e_d^T v_col) [m/s]: the distance funnel widens only
    where tracking and avoidance conflict (e_d^T summed left to right)."""
    push = eps_d * (unit_d[0] * v_col[0] + unit_d[1] * v_col[1] + unit_d[2] * v_col[2])
    return -g.gamma * (push if push < 0.0 else 0.0)  # min(0, push) as Python's min(0.0, push), NaN to 0


@kernel
def distance_funnel_rate(rho_d, eps_d, unit_d, v_col, g) -> float:
    """rho_dot^d of eq. (9) [m/s]: -lambda_d (rho_d - rho_d_inf) - gamma min(0, eps_d e_d^T v_col)."""
    return -g.distance.lam * (rho_d - g.distance.rho_inf) + funnel_relaxation(eps_d, unit_d, v_col, g)


@kernel
def distance_funnel_step(rho_d, eps_d, unit_d, v_col, g) -> float:
    """rho^d(t_k + h) [m]: eq. (9) over one control period, the linear decay exactly, the adaptation held."""
    f = g.distance
    decay = g.distance_decay
    return f.rho_inf + (rho_d - f.rho_inf) * decay + funnel_relaxation(eps_d, unit_d, v_col, g) * (1.0 - decay) / f.lam


@kernel
def acceleration_command(eps_v, unit_v, g):
    """u_i^f of eq. (10) [m/s^2]: k_v eps_v e_v/|e_v|; ``unit_v`` (3)."""
    s = g.k_v * eps_v
    return s * unit_v[0], s * unit_v[1], s * unit_v[2]


@kernel
def end_of_hold_eps(w: float, rho: float, a: float, x: float) -> float:
    """eps >= 0 with rho (1 - exp(-eps)) + a eps = w: eq. (10)'s eps at the end of the hold.

    ``w`` is |predicted velocity error without control| over the step [m/s], ``rho`` the velocity
    funnel at the end of the step [m/s], ``a`` = h k_v [m/s], ``x`` a warm start (last step's eps).
    The left side is increasing and concave in eps, from 0 to infinity, so the root is unique and
    Newton converges from any start (from above, the first step lands below the root; from below,
    it climbs without overshoot; a landing below 0 is moved to 0). The root is finite (eps <= w / a)
    and 1 - exp(-eps) < 1: the predicted ratio is inside the funnel whatever w is.
    """
    if not w > 0.0:
        return 0.0
    if not 0.0 <= x <= w / a:
        x = w / a  # an upper bound: at eps = w / a the left side exceeds w
    for _ in range(_HOLD_ITERATIONS):
        ex = math.exp(-x)
        xn = x - (rho * (1.0 - ex) + a * x - w) / (rho * ex + a)
        if xn < 0.0:
            xn = 0.0  # a step from above may land below 0; from 0 (where the left side is -w) it climbs
        step = xn - x
        x = xn
        if -_HOLD_TOL <= step <= _HOLD_TOL:
            break
    return x  # NaN passes through, so a broken input is caught as a non-finite command


@kernel
def end_of_hold_command(w, rho_next, eps_start, g):
    """Sampled eq. (10), evaluated at the end of the hold interval: (u (3) [m/s^2], eps).

    The velocity error over [t, t + h) with u held is e(t + h) = w - h u (disturbance unknown, left
    out), ``w`` (3) = (v_r - v)(t) + the predicted step v_r(t + h) - v_r(t). The command
    u = k_v eps(|e(t+h)| / rho_next) e(t+h)/|e(t+h)| is parallel to w, and |e(t+h)| =
    rho_next (1 - exp(-eps)), so eps solves rho_next (1 - exp(-eps)) + h k_v eps = |w|
    (:func:`end_of_hold_eps`, warm-started at ``eps_start``). As h -> 0 this is eq. (10) at t.
    """
    unit_w, w_norm = unit(w)
    eps = end_of_hold_eps(w_norm, rho_next, g.h_k_v, eps_start)
    return acceleration_command(eps, unit_w, g), eps
