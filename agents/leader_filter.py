"""Leader measurement filter: a linear tracking differentiator (Remark 2, ref. [30]).

x1' = x2, x2' = -r^2 (x1 - y) - 2 r x2: critically damped, x1 follows the noisy
samples y, x2 reconstructs their velocity. Discretised exactly for y held over
one step, so the filter adds no error of its own beyond the hold.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

__all__ = ["TrackingDifferentiator", "ComplementaryFilter", "make_leader_filter"]


class TrackingDifferentiator:
    """Filters (L, 3) leader positions; ``position`` and ``velocity`` are its estimates."""

    def __init__(self, *, bandwidth: float, dt: float):
        r = bandwidth
        a = np.array([[0.0, 1.0, 0.0], [-r * r, -2.0 * r, r * r], [0.0, 0.0, 0.0]])
        phi = expm(a * dt)
        self.a11, self.a12, self.b1 = phi[0]
        self.a21, self.a22, self.b2 = phi[1]
        self.position = None
        self.velocity = None

    def reset(self, y, v=None) -> None:
        self.position = np.array(y, dtype=float)
        self.velocity = np.zeros_like(self.position) if v is None or len(v) == 0 else np.array(v, dtype=float)

    def update(self, y, v=None) -> None:
        """Advance one step with the sample y held (v unused: this filter reconstructs it)."""
        x1, x2 = self.position, self.velocity
        self.position = self.a11 * x1 + self.a12 * x2 + self.b1 * y
        self.velocity = self.a21 * x1 + self.a22 * x2 + self.b2 * y


class ComplementaryFilter:
    """x1' = v + r (y - x1): trusts the measured leader velocity v, corrects drift from y.

    Exact over one step for y moving with v (y + v tau): x1+ = y + v h + (x1 - y) exp(-r h),
    so a leader in steady motion is tracked with no lag, unlike a pure low-pass.
    """

    def __init__(self, *, bandwidth: float, dt: float):
        self.decay = math.exp(-bandwidth * dt)
        self.dt = dt
        self.position = None
        self.velocity = None

    def reset(self, y, v) -> None:
        self.position = np.array(y, dtype=float)
        self.velocity = np.array(v, dtype=float)

    def update(self, y, v) -> None:
        self.velocity = v
        self.position = y + v * self.dt + (self.position - y) * self.decay


def make_leader_filter(spec, dt: float):
    """The filter the scenario's sensing.leader_filter names, or None for raw samples."""
    if spec.kind == "tracking_differentiator":
        return TrackingDifferentiator(bandwidth=spec.bandwidth_radps, dt=dt)
    if spec.kind == "complementary":
        return ComplementaryFilter(bandwidth=spec.bandwidth_radps, dt=dt)
    return None
