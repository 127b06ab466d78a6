"""Leader measurement filter: a linear tracking differentiator (Remark 2, ref. [30]).

x1' = x2, x2' = -r^2 (x1 - y) - 2 r x2: critically damped, x1 follows the noisy
samples y, x2 reconstructs their velocity. Discretised exactly for y held over
one step, so the filter adds no error of its own beyond the hold.

The filters keep their state as flat lists of Python floats (a follower filters
a few leaders times three axes; numpy's per-call overhead would dominate).
``reset``/``update`` take arrays, ``position``/``velocity`` read the state out as
arrays of the samples' shape; the follower's step code uses the flat-list
methods ``_reset_flat``/``_update_flat`` and the lists ``_x1``/``_x2`` directly.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

__all__ = ["TrackingDifferentiator", "ComplementaryFilter", "make_leader_filter"]


def _flat(a) -> list:
    return np.asarray(a, dtype=np.float64).ravel().tolist()


class _FlatState:
    """x1 (position) and x2 (velocity) as flat lists, shaped like the samples on read-out."""

    _shape: tuple = (0, 3)
    _x1: list | None = None
    _x2: list | None = None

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

    def reset(self, y, v=None) -> None:
        y = np.asarray(y, dtype=np.float64)
        self._reset_flat(y.ravel().tolist(), None if v is None or len(v) == 0 else _flat(v))
        self._shape = y.shape

    def update(self, y, v=None) -> None:
        """Advance one step with the sample y held (v unused: this filter reconstructs it)."""
        self._update_flat(_flat(y), None)

    def _reset_flat(self, y: list, v: list | None) -> None:
        self._shape = (len(y) // 3, 3)
        self._x1 = list(y)
        self._x2 = [0.0] * len(y) if not v else list(v)

    def _update_flat(self, y: list, v: list | None) -> None:
        a11, a12, b1, a21, a22, b2 = self.a11, self.a12, self.b1, self.a21, self.a22, self.b2
        x1, x2 = self._x1, self._x2
        self._x1 = [a11 * p + a12 * q + b1 * s for p, q, s in zip(x1, x2, y)]
        self._x2 = [a21 * p + a22 * q + b2 * s for p, q, s in zip(x1, x2, y)]


class ComplementaryFilter(_FlatState):
    """x1' = v + r (y - x1): trusts the measured leader velocity v, corrects drift from y.

    Exact over one step for y moving with v (y + v tau): x1+ = y + v h + (x1 - y) exp(-r h),
    so a leader in steady motion is tracked with no lag, unlike a pure low-pass.
    """

    def __init__(self, *, bandwidth: float, dt: float):
        self.decay = math.exp(-bandwidth * dt)
        self.dt = dt

    def reset(self, y, v) -> None:
        y = np.asarray(y, dtype=np.float64)
        self._reset_flat(y.ravel().tolist(), _flat(v))
        self._shape = y.shape

    def update(self, y, v) -> None:
        self._update_flat(_flat(y), _flat(v))

    def _reset_flat(self, y: list, v: list) -> None:
        self._shape = (len(y) // 3, 3)
        self._x1 = list(y)
        self._x2 = list(v)

    def _update_flat(self, y: list, v: list) -> None:
        dt, decay = self.dt, self.decay
        self._x2 = v
        self._x1 = [s + w * dt + (p - s) * decay for s, w, p in zip(y, v, self._x1)]


def make_leader_filter(spec, dt: float):
    """The filter the scenario's sensing.leader_filter names, or None for raw samples."""
    if spec.kind == "tracking_differentiator":
        return TrackingDifferentiator(bandwidth=spec.bandwidth_radps, dt=dt)
    if spec.kind == "complementary":
        return ComplementaryFilter(bandwidth=spec.bandwidth_radps, dt=dt)
    return None
