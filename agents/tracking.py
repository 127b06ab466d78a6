"""Physical layer: local prescribed-performance tracking with collision avoidance (eqs. 7-10).

Pure functions; all vectors in the world frame, SI units. The public functions
take and return (3,) numpy arrays; each is a thin wrapper over a private compiled
kernel on scalars (agents._jit), which is what the follower's step code calls: for
three components, scalar arithmetic is far cheaper than numpy calls. Sums run in
numpy's order (left to right over axes and over rows), so wrapper and kernel give
the same numbers (numpy's reductions start from 0 and add in order; so do these).
"""

from __future__ import annotations

import math

import numpy as np

from agents._jit import kernel

__all__ = [
    "repulsive_velocity",
    "reference_velocity",
    "distance_funnel_rate",
    "acceleration_command",
    "end_of_hold_command",
    "unit",
]

_HOLD_ITERATIONS = 60
"""Newton iterations allowed in :func:`_hold_eps` (from the warm start it takes 2-4; 60 is never reached)."""
_HOLD_TOL = 1e-12
"""Newton stops at a step below this in eps (u = k_v eps: 1e-11 m/s^2 with k_v = 10)."""


def _vec(v) -> list:
    return np.asarray(v, dtype=np.float64).reshape(3).tolist()


@kernel
def _unit3(v0: float, v1: float, v2: float) -> tuple[float, float, float, float]:
    """:func:`unit` on three floats: (v / |v| as three floats, |v|)."""
    n = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if n == 0.0:
        return 0.0, 0.0, 0.0, 0.0
    return v0 / n, v1 / n, v2 / n, n


def unit(v):
    """(v / |v|, |v|); the zero vector maps to itself (the unit vector is then undefined and unused)."""
    *u, n = _unit3(*_vec(v))
    return np.array(u, dtype=np.float64), n


@kernel
def _repulsive(p0: float, p1: float, p2: float, det: np.ndarray, two_r: float, floor: float, far_gain: float):
    """:func:`repulsive_velocity` on scalars: ``det`` (K, 3); far_gain = 1/(d_r - 2R).

    Returns (v_col as three floats, smallest gap or inf, contacts).
    """
    contacts = 0
    gmin = math.inf
    s0 = s1 = s2 = 0.0
    for r in range(det.shape[0]):
        d0 = p0 - det[r, 0]
        d1 = p1 - det[r, 1]
        d2 = p2 - det[r, 2]
        gap = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - two_r
        if gap < floor:
            contacts += 1
        if (gap < gmin or gap != gap) and gmin == gmin:
            gmin = gap  # NaN-propagating, as numpy's min
        # a gap below the floor (contact, where (8) is singular) is evaluated at the floor
        gain = 1.0 / (floor if gap < floor else gap) - far_gain
        # beyond d_r the term would turn attractive; detections are within d_r by definition, clamp anyway
        if gain < 0.0:
            gain = 0.0
        s0 += gain * d0
        s1 += gain * d1
        s2 += gain * d2
    return s0, s1, s2, gmin, contacts


def repulsive_velocity(position, detections, *, radius, detection_radius, gap_floor):
    """v_i^col of eq. (8): sum over detected agents j of (1/(|p_i - p_j| - 2R) - 1/(d_r - 2R)) (p_i - p_j).

    ``detections`` is (K, 3). Returns (v_col (3,), smallest surface gap [m] or inf, contacts):
    a gap below ``gap_floor`` (contact, where (8) is singular) is evaluated at the floor and counted.
    """
    det = np.ascontiguousarray(detections, dtype=np.float64).reshape(-1, 3)
    *v, gmin, contacts = _repulsive(*_vec(position), det, 2.0 * radius, gap_floor,
                                    1.0 / (detection_radius - 2.0 * radius))
    return np.array(v, dtype=np.float64), float(gmin), int(contacts)


@kernel
def _reference_gain(eps_d, ratio_d, rho_d, k_d, lam, rho_d_inf) -> float:
    """The scalar multiplying e_d/|e_d| in eq. (7): k_d eps_d + lam (rho_d - rho_inf) e_d/rho_d."""
    return k_d * eps_d + lam * (rho_d - rho_d_inf) * ratio_d


def reference_velocity(eps_d, unit_d, ratio_d, rho_d, estimate_rate, v_col, *, k_d, lam, rho_d_inf, eta):
    """v_i^r of eq. (7): k_d eps_d e_d + p_dot^d + lam (rho_d - rho_inf) (e_d/rho_d) e_d + eta v_col."""
    s = _reference_gain(eps_d, ratio_d, rho_d, k_d, lam, rho_d_inf)
    return np.array([s * u + r + eta * c for u, r, c in zip(_vec(unit_d), _vec(estimate_rate), _vec(v_col))],
                    dtype=np.float64)


def _dot3(a: list, b: list) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def distance_funnel_rate(rho_d, eps_d, unit_d, v_col, *, lam, rho_d_inf, gamma):
    """rho_dot^d of eq. (9): -lam (rho_d - rho_inf) - gamma min(0, eps_d e_d^T v_col)."""
    push = eps_d * _dot3(_vec(unit_d), _vec(v_col))
    return -lam * (rho_d - rho_d_inf) - gamma * min(0.0, push)


def acceleration_command(eps_v, unit_v, *, k_v):
    """u_i^f of eq. (10): k_v eps_v e_v."""
    g = k_v * eps_v
    return np.array([g * c for c in _vec(unit_v)], dtype=np.float64)


@kernel
def _hold_eps(w: float, rho: float, a: float, x: float) -> float:
    """eps >= 0 with rho (1 - exp(-eps)) + a eps = w: eq. (10)'s eps at the end of the hold.

    ``w`` is |predicted velocity error without control| over the step, ``rho`` the velocity funnel
    at the end of the step, ``a`` = h k_v, ``x`` a warm start (last step's eps). The left side is
    increasing and concave in eps, from 0 to infinity, so the root is unique and Newton converges
    from any start (from above, the first step lands below the root; from below, it climbs without
    overshoot; a landing below 0 is moved to 0). The root is finite (eps <= w / a) and 1 - exp(-eps) < 1: the predicted ratio is
    inside the funnel whatever w is.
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


def end_of_hold_command(velocity_error, reference_step, rho_next, *, k_v, h, eps_start=0.0):
    """Sampled eq. (10), evaluated at the end of the hold interval: (u (3,), eps).

    The velocity error over [t, t + h) with u held is e(t + h) = w - h u (disturbance unknown, left
    out), w = (v_r - v)(t) + reference_step, where reference_step predicts v_r(t + h) - v_r(t). The
    command u = k_v eps(|e(t+h)| / rho_next) e(t+h)/|e(t+h)| is parallel to w, and |e(t+h)| =
    rho_next (1 - exp(-eps)), so eps solves rho_next (1 - exp(-eps)) + h k_v eps = |w|
    (:func:`_hold_eps`). As h -> 0 this is eq. (10) at t.
    """
    e = _vec(velocity_error)
    d = _vec(reference_step)
    u0, u1, u2, wn = _unit3(e[0] + d[0], e[1] + d[1], e[2] + d[2])
    eps = _hold_eps(wn, float(rho_next), h * k_v, float(eps_start))
    g = k_v * eps
    return np.array([g * u0, g * u1, g * u2], dtype=np.float64), eps
