"""The Recorder's batched metrics equal the per-sample formulas bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from launch.analysis.metrics import Recorder
from protocol.messages import FollowerStatus
from protocol.scenario import load_scenario
from sim_server.world import inside_hull, tetrahedron_offsets


def _norm(v) -> float:
    x, y, z = (float(c) for c in v)
    return math.sqrt(x * x + y * y + z * z)  # np.linalg.norm's order: (x^2 + y^2) + z^2


class _PerSample:
    """The metrics one sample at a time on Python floats: what Recorder.record computed before it batched."""

    def __init__(self, sc, steps):
        self.steps, self.two_r = steps, 2.0 * sc.team.radius_m
        self.min_ff = self.min_fl = math.inf
        self.collisions, self.contained_now, self.contained_since = 0, False, None
        self.error_tail, self.peak_accel, self.finite = 0.0, 0.0, True
        self.mind, self.inside, self.accel_norm = [], [], []

    def record(self, k, t, pos, lead, est, target, accel):
        if np.isfinite(pos).all() and np.isfinite(lead).all():
            n = len(pos)
            ff = [sum(c * c for c in (pos[a] - pos[b]).tolist()) for a in range(n) for b in range(a + 1, n)]
            fl = [sum(c * c for c in (p - q).tolist()) for p in pos for q in lead]
            mff, mfl = math.sqrt(min(ff)), math.sqrt(min(fl))  # sqrt(min |d|^2)
        else:
            self.finite = self.finite and bool(np.isfinite(pos).all())
            d_ff = np.linalg.norm(pos[:, None] - pos[None], axis=2)[np.triu_indices(len(pos), 1)]
            mff, mfl = float(d_ff.min()), float(np.linalg.norm(pos[:, None] - lead[None], axis=2).min())
        inside = self._inside(pos, lead)
        self.min_ff, self.min_fl = min(self.min_ff, mff), min(self.min_fl, mfl)
        mind = min(mff, mfl)
        self.collisions += mind < self.two_r
        if all(inside):
            if not self.contained_now:
                self.contained_since = t
            self.contained_now = True
        else:
            self.contained_now = False
        if est is not None and k >= self.steps // 2:
            norms = [_norm(e - target) for e in est]
            err = math.nan if any(v != v for v in norms) else max(norms)
            self.error_tail = max(self.error_tail, err) if math.isfinite(err) else math.inf
        norms = [_norm(a) for a in accel]
        amax = math.nan if any(v != v for v in norms) else max(norms)
        if math.isfinite(amax):
            self.peak_accel = max(self.peak_accel, amax)
        else:
            self.finite = False
        self.mind.append(mind)
        self.inside.append(inside)
        self.accel_norm.append(norms)

    @staticmethod
    def _inside(pos, V):
        if not (np.isfinite(pos).all() and np.isfinite(V).all()):
            return inside_hull(pos, V).tolist()
        a, b, c = (V[j] - V[3] for j in range(3))
        rows = []
        for u, w in ((b, c), (c, a), (a, b)):  # the adjugate's rows: cross products, written out
            u0, u1, u2 = u.tolist()
            w0, w1, w2 = w.tolist()
            rows.append((u1 * w2 - u2 * w1, u2 * w0 - u0 * w2, u0 * w1 - u1 * w0))
        a0, a1, a2 = a.tolist()
        det = a0 * rows[0][0] + a1 * rows[0][1] + a2 * rows[0][2]
        out = []
        for p in pos:
            px, py, pz = (p - V[3]).tolist()
            l0, l1, l2 = ((r0 * px + r1 * py + r2 * pz) / det for r0, r1, r2 in rows)
            out.append(l0 > 0.0 and l1 > 0.0 and l2 > 0.0 and 1.0 - (l0 + l1 + l2) > 0.0)
        return out


@pytest.mark.parametrize("steps,faults", [(300, False), (1200, True), (2000, False), (511, False), (512, True)])
def test_batched_metrics_equal_the_per_sample_formulas(steps, faults):
    """Across batch boundaries, containment runs that start, break and span batches, near-collisions,
    and (with faults) non-finite positions, leaders, estimates and commands."""
    sc = load_scenario("paper-tuned")
    rec = Recorder(sc, engine="test", seed=0, steps=steps, dt=sc.dt)
    ref = _PerSample(sc, steps)
    rng = np.random.default_rng(steps)
    offsets = tetrahedron_offsets(2.0)
    for k in range(steps + 1):
        t = k * sc.dt
        centre = rng.normal(size=3) * 0.05
        lead = centre + offsets
        pos = centre + rng.normal(size=(5, 3)) * (0.05 if (k // 37) % 3 else 0.4)
        if k % 131 == 7:
            pos[1] = pos[0] + 1e-3  # touching
        est = pos + rng.normal(size=(5, 3)) * 0.01
        accel = rng.normal(size=(5, 3)) * 10.0
        if faults:
            if k % 97 == 5:
                pos[2, 1] = np.nan
            if k % 173 == 9:
                lead[1, 0] = np.inf
            if k % 211 == 3:
                est[4, 2] = np.nan
            if k % 301 == 1:
                accel[0, 0] = np.inf
        use_est = k % 89 != 0  # some samples come without the followers' internals
        statuses = [FollowerStatus(estimate=est[i], leader_average=est[i], distance_error=0.1 * i, distance_funnel=1.0,
                                   velocity_error=0.2, velocity_funnel=1.0, command=accel[i],
                                   repulsive_velocity=accel[i], consensus_ratio=0.5) for i in range(5)]
        with np.errstate(all="ignore"):
            rec.record(k, t, pos, lead, estimates=est if use_est else None, target=centre if use_est else None,
                       statuses=statuses, accel=accel)
            ref.record(k, t, pos, lead, est if use_est else None, centre, accel)
    s = rec.summary(wall_s=1.0, counters={})
    assert s["min_follower_distance_m"] == ref.min_ff and s["min_leader_distance_m"] == ref.min_fl
    assert s["collisions"] == ref.collisions
    assert s["contained_from_s"] == (ref.contained_since if ref.contained_now else None)
    assert s["estimate_error_tail_m"] == ref.error_tail and s["peak_accel_mps2"] == ref.peak_accel
    assert s["finite"] == ref.finite == (not faults)
    ts = rec.timeseries()
    every = rec.record_every
    np.testing.assert_array_equal(ts["min_distance"], ref.mind[::every])  # NaN where a position was
    assert ts["inside"].tolist() == ref.inside[::every]
    np.testing.assert_array_equal(ts["accel_norm"], ref.accel_norm[::every])
    if not faults and steps >= 1000:
        assert ref.contained_now or ref.contained_since is not None  # containment was exercised


def test_a_target_skipped_where_it_is_not_used_changes_nothing():
    sc = load_scenario("paper-tuned")
    steps = 400
    every, lazy = (Recorder(sc, engine="test", seed=0, steps=steps, dt=sc.dt) for _ in range(2))
    rng = np.random.default_rng(3)
    for k in range(steps + 1):
        lead = tetrahedron_offsets(2.0)
        pos, est, accel = rng.normal(size=(3, 5, 3)) * 0.2
        target = rng.normal(size=3) * 0.01
        every.record(k, k * sc.dt, pos, lead, estimates=est, target=target, accel=accel)
        lazy.record(k, k * sc.dt, pos, lead, estimates=est, target=target if lazy.uses_target(k) else None,
                    accel=accel)
    assert every.summary(wall_s=1.0, counters={}) == lazy.summary(wall_s=1.0, counters={})
    a, b = every.timeseries(), lazy.timeseries()
    assert all(a[key].tobytes() == b[key].tobytes() for key in a)
