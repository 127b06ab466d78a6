"""Prescribed-performance building blocks: the error map T, its Jacobian, funnels.

Pure functions over numpy arrays (or floats); no I/O.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "error_map",
    "error_map_jacobian",
    "barrier_flow",
    "barrier_flow_derivative",
    "exponential_funnel",
    "initial_funnel",
    "recovered_funnel",
    "transformed_distance",
]


def error_map(xi):
    """T(xi) = 1/2 ln((1 + xi)/(1 - xi)) = atanh(xi), element-wise on (-1, 1) (eq. 2)."""
    return np.arctanh(xi)


def error_map_jacobian(xi):
    """J_T(xi) = 1/(1 - xi^2), element-wise: the diagonal of eq. (2)'s Jacobian."""
    return 1.0 / (1.0 - xi * xi)


def barrier_flow(xi):
    """J_T(xi) T(xi) = atanh(xi)/(1 - xi^2): one edge's pull in eq. (2), per unit k/rho."""
    return np.arctanh(xi) / (1.0 - xi * xi)


def barrier_flow_derivative(xi):
    """d/dxi [atanh(xi)/(1 - xi^2)] = (1 + 2 xi atanh(xi))/(1 - xi^2)^2 (> 0: the flow is monotone)."""
    q = 1.0 - xi * xi
    return (1.0 + 2.0 * xi * np.arctanh(xi)) / (q * q)


def exponential_funnel(t, rho0, rho_inf, lam):
    """rho(t) = (rho0 - rho_inf) exp(-lam t) + rho_inf (Section 3.1, Step 3)."""
    return (rho0 - rho_inf) * np.exp(-lam * t) + rho_inf


def initial_funnel(error, gain, offset):
    """Table 1's rho(0) = gain * |e(0)| + offset, so the error starts strictly inside."""
    return gain * np.abs(error) + offset


def recovered_funnel(error, gain, offset, mode, ratio):
    """A breached funnel's new width: Table 1's initial rule, or the error widened to e/rho = ratio."""
    if mode == "reinitialise":
        return gain * np.abs(error) + offset
    return np.abs(error) / ratio


def transformed_distance(ratio):
    """epsilon = ln(1/(1 - e/rho)) for e/rho in [0, 1) (eqs. 7, 9, 10)."""
    return -np.log1p(-ratio)
