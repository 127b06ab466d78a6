"""Prescribed-performance building blocks: the error map T, its Jacobian, funnels.

Compiled scalar functions (agents.jit), called by the step kernels and by the reference engine's
right-hand side alike; from Python they take and return floats (``numpy.vectorize`` maps them over
arrays). A funnel's constants are one :data:`FUNNEL` record.
"""

from __future__ import annotations

import math

import numpy as np

from agents.jit import kernel, record

__all__ = [
    "FUNNEL",
    "consensus_funnel",
    "distance_funnel",
    "velocity_funnel",
    "error_map",
    "error_map_jacobian",
    "barrier_flow",
    "barrier_flow_derivative",
    "funnel_decay",
    "exponential_funnel",
    "initial_funnel",
    "recovered_funnel",
    "transformed_distance",
]

FUNNEL = np.dtype([
    ("rho_inf", "f8"),  # rho_inf [m]: the width the funnel decays to
    ("lam", "f8"),  # lambda [1/s]: its decay rate
    ("gain", "f8"),  # Table 1's rho(0) = gain |e(0)| + offset [-]
    ("offset", "f8"),  # [m]
    ("ratio_max", "f8"),  # a normalised error e/rho at or past this is a breach [-]
    ("widen", "?"),  # after a breach: widen to e/rho = recovery_ratio (else re-size by Table 1's rule)
    ("recovery_ratio", "f8"),  # [-]
], align=True)
"""One funnel's constants: its decay, its Table 1 sizing, its breach and recovery."""


def _funnel(numerics, recovery: str, *, rho_inf: float, lam: float, gain: float, offset: float) -> np.ndarray:
    return record(FUNNEL, rho_inf=rho_inf, lam=lam, gain=gain, offset=offset, ratio_max=numerics.funnel_ratio_max,
                  widen=recovery == "widen", recovery_ratio=numerics.recovery_ratio)


def consensus_funnel(cyber, numerics) -> np.ndarray:
    """The :data:`FUNNEL` of every edge's consensus error rho_ij (eq. 2, Table 1)."""
    return _funnel(numerics, numerics.consensus_recovery, rho_inf=cyber.rho_inf, lam=cyber.lambda_,
                   gain=cyber.rho0_gain, offset=cyber.rho0_offset)


def distance_funnel(physical, numerics) -> np.ndarray:
    """The :data:`FUNNEL` of the distance error rho_i^d (eq. 9, Table 1)."""
    return _funnel(numerics, numerics.distance_recovery, rho_inf=physical.rho_d_inf, lam=physical.lambda_d,
                   gain=physical.rho_d0_gain, offset=physical.rho_d0_offset)


def velocity_funnel(physical, numerics) -> np.ndarray:
    """The :data:`FUNNEL` of the velocity error rho_i^v (eq. 10, Table 1)."""
    return _funnel(numerics, numerics.velocity_recovery, rho_inf=physical.rho_v_inf, lam=physical.lambda_v,
                   gain=physical.rho_v0_gain, offset=physical.rho_v0_offset)


@kernel
def error_map(xi: float) -> float:
    """T(xi) = 1/2 ln((1 + xi)/(1 - xi)) = atanh(xi) on (-1, 1) (eq. 2); +-inf at +-1, NaN beyond."""
    if -1.0 < xi < 1.0:
        return math.atanh(xi)
    if xi == 1.0 or xi == -1.0:
        return math.copysign(math.inf, xi)
    return math.nan


@kernel
def error_map_jacobian(xi: float) -> float:
    """J_T(xi) = 1/(1 - xi^2): eq. (2)'s Jacobian of T (diagonal, one axis); inf at +-1."""
    q = 1.0 - xi * xi
    return 1.0 / q if q != 0.0 else math.inf


@kernel
def barrier_flow(xi: float) -> float:
    """J_T(xi) T(xi) = atanh(xi)/(1 - xi^2): one edge's pull in eq. (2), per unit k/rho."""
    if -1.0 < xi < 1.0:
        return math.atanh(xi) / (1.0 - xi * xi)
    return error_map(xi) * math.inf if xi == xi else math.nan


@kernel
def barrier_flow_derivative(xi: float) -> float:
    """d/dxi [atanh(xi)/(1 - xi^2)] = (1 + 2 xi atanh(xi))/(1 - xi^2)^2 (> 0: the flow is monotone)."""
    if -1.0 < xi < 1.0:
        q = 1.0 - xi * xi
        return (1.0 + 2.0 * xi * math.atanh(xi)) / (q * q)
    return math.inf if abs(xi) == 1.0 else math.nan


@kernel
def funnel_decay(elapsed: float, f) -> float:
    """exp(-lambda (t - t0)) of funnel ``f`` (:data:`FUNNEL`), ``elapsed`` = t - t0 [s]."""
    return math.exp(-f.lam * elapsed)


@kernel
def exponential_funnel(rho0: float, decay: float, f) -> float:
    """rho(t) = (rho0 - rho_inf) exp(-lambda (t - t0)) + rho_inf [m] (Section 3.1, Step 3); ``decay`` is
    :func:`funnel_decay` (the exchange of eq. 2 shares one among all the edges sized at the same t0)."""
    return (rho0 - f.rho_inf) * decay + f.rho_inf


@kernel
def initial_funnel(error: float, f) -> float:
    """Table 1's rho(0) = gain |e(0)| + offset [m], so the error starts strictly inside."""
    return f.gain * abs(error) + f.offset


@kernel
def recovered_funnel(error: float, f) -> float:
    """A breached funnel's new width [m]: Table 1's initial rule, or (``f.widen``) the error widened
    to e/rho = recovery_ratio."""
    return abs(error) / f.recovery_ratio if f.widen else f.gain * abs(error) + f.offset


@kernel
def transformed_distance(ratio: float) -> float:
    """epsilon = ln(1/(1 - e/rho)) for e/rho in [0, 1) (eqs. 7, 9, 10); inf at 1, NaN past it."""
    if ratio < 1.0:
        return -math.log1p(-ratio)
    return math.inf if ratio == 1.0 else math.nan
