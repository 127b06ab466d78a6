"""Prescribed-performance building blocks: the error map T, its Jacobian, funnels.

Pure functions over numpy arrays or Python floats; no I/O. A Python float
(``isinstance(x, float)``, numpy's float64 scalar included) takes the ``math``
path, which is what every follower's step code uses: a few scalar operations
cost far less through ``math`` than through numpy's per-call overhead. Arrays
take the numpy path. The two agree to rounding (libm vs numpy's own kernels);
each is deterministic for its inputs.
"""

from __future__ import annotations

import math

import numpy as np

from agents._jit import kernel

__all__ = [
    "error_map",
    "error_map_jacobian",
    "barrier_flow",
    "barrier_flow_derivative",
    "exponential_funnel",
    "initial_funnel",
    "recovered_funnel",
    "transformed_distance",
    "initial_width",
    "recovered_width",
    "transformed_scalar",
]


def _atanh(x: float) -> float:
    """math.atanh extended to the closed interval as numpy's arctanh is: +-inf at +-1, NaN beyond."""
    if -1.0 < x < 1.0:
        return math.atanh(x)
    if x == 1.0 or x == -1.0:
        return math.copysign(math.inf, x)
    return math.nan


def error_map(xi):
    """T(xi) = 1/2 ln((1 + xi)/(1 - xi)) = atanh(xi), element-wise on (-1, 1) (eq. 2)."""
    if isinstance(xi, float):
        return _atanh(xi)
    return np.arctanh(xi)


def error_map_jacobian(xi):
    """J_T(xi) = 1/(1 - xi^2), element-wise: the diagonal of eq. (2)'s Jacobian."""
    if isinstance(xi, float):
        q = 1.0 - xi * xi
        return 1.0 / q if q != 0.0 else math.inf
    return 1.0 / (1.0 - xi * xi)


def barrier_flow(xi):
    """J_T(xi) T(xi) = atanh(xi)/(1 - xi^2): one edge's pull in eq. (2), per unit k/rho."""
    if isinstance(xi, float):
        if -1.0 < xi < 1.0:
            return math.atanh(xi) / (1.0 - xi * xi)
        return _atanh(xi) * math.inf if xi == xi else math.nan
    return np.arctanh(xi) / (1.0 - xi * xi)


def barrier_flow_derivative(xi):
    """d/dxi [atanh(xi)/(1 - xi^2)] = (1 + 2 xi atanh(xi))/(1 - xi^2)^2 (> 0: the flow is monotone)."""
    if isinstance(xi, float):
        if -1.0 < xi < 1.0:
            q = 1.0 - xi * xi
            return (1.0 + 2.0 * xi * math.atanh(xi)) / (q * q)
        return math.inf if abs(xi) == 1.0 else math.nan
    q = 1.0 - xi * xi
    return (1.0 + 2.0 * xi * np.arctanh(xi)) / (q * q)


def exponential_funnel(t, rho0, rho_inf, lam):
    """rho(t) = (rho0 - rho_inf) exp(-lam t) + rho_inf (Section 3.1, Step 3)."""
    if isinstance(t, float) and isinstance(rho0, float):
        return (rho0 - rho_inf) * math.exp(-lam * t) + rho_inf
    return (rho0 - rho_inf) * np.exp(-lam * t) + rho_inf


@kernel
def initial_width(error: float, gain: float, offset: float) -> float:
    """:func:`initial_funnel` of one scalar error (the step kernels call this one)."""
    return gain * abs(error) + offset


@kernel
def recovered_width(error: float, gain: float, offset: float, widen: bool, ratio: float) -> float:
    """:func:`recovered_funnel` of one scalar error; ``widen`` is mode == "widen"."""
    return abs(error) / ratio if widen else gain * abs(error) + offset


@kernel
def transformed_scalar(ratio: float) -> float:
    """:func:`transformed_distance` of one scalar ratio: inf at 1, NaN past it (numpy's log1p there)."""
    if ratio < 1.0:
        return -math.log1p(-ratio)
    return math.inf if ratio == 1.0 else math.nan


def initial_funnel(error, gain, offset):
    """Table 1's rho(0) = gain * |e(0)| + offset, so the error starts strictly inside."""
    if isinstance(error, float):
        return initial_width(error, gain, offset)
    return gain * np.abs(error) + offset


def recovered_funnel(error, gain, offset, mode, ratio):
    """A breached funnel's new width: Table 1's initial rule, or the error widened to e/rho = ratio."""
    if isinstance(error, float):
        return recovered_width(error, gain, offset, mode != "reinitialise", ratio)
    mag = np.abs(error)
    if mode == "reinitialise":
        return gain * mag + offset
    return mag / ratio


def transformed_distance(ratio):
    """epsilon = ln(1/(1 - e/rho)) for e/rho in [0, 1) (eqs. 7, 9, 10)."""
    if isinstance(ratio, float):
        return transformed_scalar(ratio)
    return -np.log1p(-ratio)
