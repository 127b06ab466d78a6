"""Physical layer: local prescribed-performance tracking with collision avoidance (eqs. 7-10).

Pure functions over (3,) numpy arrays; all vectors in the world frame, SI units.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "repulsive_velocity",
    "reference_velocity",
    "distance_funnel_rate",
    "acceleration_command",
    "unit",
]


def unit(v):
    """(v / |v|, |v|); the zero vector maps to itself (the unit vector is then undefined and unused)."""
    n = math.sqrt(float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))
    if n == 0.0:
        return np.zeros(3), 0.0
    return v / n, n


def repulsive_velocity(position, detections, *, radius, detection_radius, gap_floor):
    """v_i^col of eq. (8): sum over detected agents j of (1/(|p_i - p_j| - 2R) - 1/(d_r - 2R)) (p_i - p_j).

    ``detections`` is (K, 3). Returns (v_col (3,), smallest surface gap [m] or inf, contacts):
    a gap below ``gap_floor`` (contact, where (8) is singular) is evaluated at the floor and counted.
    """
    if len(detections) == 0:
        return np.zeros(3), math.inf, 0
    diff = position - detections
    dist = np.sqrt((diff * diff).sum(axis=1))
    gap = dist - 2.0 * radius
    contacts = int((gap < gap_floor).sum())
    gain = 1.0 / np.maximum(gap, gap_floor) - 1.0 / (detection_radius - 2.0 * radius)
    # beyond d_r the term would turn attractive; detections are within d_r by definition, clamp anyway
    gain = np.maximum(gain, 0.0)
    return (gain[:, None] * diff).sum(axis=0), float(gap.min()), contacts


def reference_velocity(eps_d, unit_d, ratio_d, rho_d, estimate_rate, v_col, *, k_d, lam, rho_d_inf, eta):
    """v_i^r of eq. (7): k_d eps_d e_d + p_dot^d + lam (rho_d - rho_inf) (e_d/rho_d) e_d + eta v_col."""
    return (k_d * eps_d + lam * (rho_d - rho_d_inf) * ratio_d) * unit_d + estimate_rate + eta * v_col


def distance_funnel_rate(rho_d, eps_d, unit_d, v_col, *, lam, rho_d_inf, gamma):
    """rho_dot^d of eq. (9): -lam (rho_d - rho_inf) - gamma min(0, eps_d e_d^T v_col)."""
    push = eps_d * float(unit_d @ v_col)
    return -lam * (rho_d - rho_d_inf) - gamma * min(0.0, push)


def acceleration_command(eps_v, unit_v, *, k_v):
    """u_i^f of eq. (10): k_v eps_v e_v."""
    return k_v * eps_v * unit_v
