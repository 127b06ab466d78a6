"""Leader measurement filter: a linear tracking differentiator (Remark 2, ref. [30]).

x1' = x2, x2' = -r^2 (x1 - y) - 2 r x2: critically damped, x1 follows the noisy
samples y, x2 reconstructs their velocity. Discretised exactly for y held over
one step, so the filter adds no error of its own beyond the hold.

The filters keep their state as flat float64 arrays ``_x1``, ``_x2`` (leader-major,
3 per leader), advanced in place by compiled kernels (a follower filters a few
leaders times three axes; numpy's per-call overhead would dominate).
``reset``/``update`` take arrays, ``position``/``velocity`` read the state out as
arrays of the samples' shape; step code uses the flat methods ``_reset_flat``/
``_update_flat`` (lists or arrays) and the kernels :func:`complementary_step` and
:func:`differentiator_step` directly.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from agents._jit import kernel

__all__ = ["TrackingDifferentiator", "ComplementaryFilter", "make_leader_filter", "complementary_step",
           "differentiator_step", "KIND_NONE", "KIND_COMPLEMENTARY", "KIND_DIFFERENTIATOR"]


KIND_NONE, KIND_COMPLEMENTARY, KIND_DIFFERENTIATOR = 0, 1, 2
"""``_kind`` of each filter class (and 0 for raw samples), as the step kernels take it."""


def _flat(a) -> np.ndarray:
    return np.array(a, dtype=np.float64).reshape(-1)


@kernel
def differentiator_step(y, x1, x2, c) -> None:
    """:class:`TrackingDifferentiator` over one step, in place: y (L, 3) held; c = (a11, a12, b1, a21, a22, b2)."""
    a11, a12, b1, a21, a22, b2 = c[0], c[1], c[2], c[3], c[4], c[5]
    for r in range(y.shape[0]):
        for m in range(3):
            e = 3 * r + m
            p = x1[e]
            q = x2[e]
            s = y[r, m]
            x1[e] = a11 * p + a12 * q + b1 * s
            x2[e] = a21 * p + a22 * q + b2 * s


@kernel
def complementary_step(y, v, x1, x2, c) -> None:
    """:class:`ComplementaryFilter` over one step, in place: y, v (L, 3); c = (dt, exp(-r dt))."""
    dt, decay = c[0], c[1]
    for r in range(y.shape[0]):
        for m in range(3):
            e = 3 * r + m
            s = y[r, m]
            w = v[r, m]
            x2[e] = w
            x1[e] = s + w * dt + (x1[e] - s) * decay


class _FlatState:
    """x1 (position) and x2 (velocity) as flat float64 arrays, shaped like the samples on read-out."""

    _shape: tuple = (0, 3)
    _x1: np.ndarray | None = None
    _x2: np.ndarray | None = None

    @property
    def position(self) -> np.ndarray | None:
        return None if self._x1 is None else np.array(self._x1, dtype=np.float64).reshape(self._shape)

    @property
    def velocity(self) -> np.ndarray | None:
        return None if self._x2 is None else np.array(self._x2, dtype=np.float64).reshape(self._shape)


class TrackingDifferentiator(_FlatState):
    """Filters (L, 3) leader positions; ``position`` and ``velocity`` are its estimates."""

    def __init__(self, *, bandwidth: float, dt: float):
        r = bandwidth
        a = np.array([[0.0, 1.0, 0.0], [-r * r, -2.0 * r, r * r], [0.0, 0.0, 0.0]])
        phi = expm(a * dt)
        self.a11, self.a12, self.b1 = (float(v) for v in phi[0])
        self.a21, self.a22, self.b2 = (float(v) for v in phi[1])
        self._c = np.array([self.a11, self.a12, self.b1, self.a21, self.a22, self.b2], dtype=np.float64)

    _kind = KIND_DIFFERENTIATOR

    def reset(self, y, v=None) -> None:
        y = np.asarray(y, dtype=np.float64)
        self._reset_flat(y, None if v is None or len(v) == 0 else v)
        self._shape = y.shape

    def update(self, y, v=None) -> None:
        """Advance one step with the sample y held (v unused: this filter reconstructs it)."""
        self._update_flat(y, None)

    def _reset_flat(self, y, v) -> None:
        self._x1 = _flat(y)
        self._shape = (self._x1.size // 3, 3)
        self._x2 = np.zeros_like(self._x1) if v is None or len(v) == 0 else _flat(v)

    def _update_flat(self, y, v) -> None:
        differentiator_step(_flat(y).reshape(-1, 3), self._x1, self._x2, self._c)


class ComplementaryFilter(_FlatState):
    """x1' = v + r (y - x1): trusts the measured leader velocity v, corrects drift from y.

    Exact over one step for y moving with v (y + v tau): x1+ = y + v h + (x1 - y) exp(-r h),
    so a leader in steady motion is tracked with no lag, unlike a pure low-pass.
    """

    def __init__(self, *, bandwidth: float, dt: float):
        self.decay = math.exp(-bandwidth * dt)
        self.dt = dt
        self._c = np.array([dt, self.decay], dtype=np.float64)

    _kind = KIND_COMPLEMENTARY

    def reset(self, y, v) -> None:
        y = np.asarray(y, dtype=np.float64)
        self._reset_flat(y, v)
        self._shape = y.shape

    def update(self, y, v) -> None:
        self._update_flat(y, v)

    def _reset_flat(self, y, v) -> None:
        self._x1 = _flat(y)
        self._shape = (self._x1.size // 3, 3)
        self._x2 = _flat(v)

    def _update_flat(self, y, v) -> None:
        complementary_step(_flat(y).reshape(-1, 3), _flat(v).reshape(-1, 3), self._x1, self._x2, self._c)


def make_leader_filter(spec, dt: float):
    """The filter the scenario's sensing.leader_filter names, or None for raw samples."""
    if spec.kind == "tracking_differentiator":
        return TrackingDifferentiator(bandwidth=spec.bandwidth_radps, dt=dt)
    if spec.kind == "complementary":
        return ComplementaryFilter(bandwidth=spec.bandwidth_radps, dt=dt)
    return None
