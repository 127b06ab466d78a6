"""What a run measured: per-step metrics, the stored time series, summary.json.

Engines feed a :class:`Recorder` the ground truth at every control sample; it
keeps running extrema every sample and the time series at the record rate.
"""

from __future__ import annotations

import hashlib
import json
import math
from itertools import chain as _chain
from pathlib import Path

import numpy as np

from protocol.messages import TeamStatus
from sim_server.world import hull_centre, hull_inradius, inside_hull

__all__ = ["Recorder", "write_outputs", "SUMMARY_KEYS"]

SUMMARY_KEYS = (
    "scenario", "engine", "seed", "duration_s", "dt_s", "steps", "wall_s", "rtf", "min_distance_m",
    "collisions", "contained_from_s", "estimate_error_tail_m", "theorem1_bound_m", "consensus_breaches",
    "distance_breaches", "velocity_breaches", "peak_accel_mps2", "finite", "trajectory_digest",
)


# the FollowerStatus fields stored per follower at the record rate
_STATUS_SERIES = ("distance_error", "distance_funnel", "velocity_error", "velocity_funnel", "consensus_ratio")

_isfinite = math.isfinite
_sqrt = math.sqrt


def _norm3(x: float, y: float, z: float) -> float:
    """|(x, y, z)| as np.linalg.norm computes it: sqrt((x^2 + y^2) + z^2)."""
    return _sqrt(x * x + y * y + z * z)


def _max_norm_of(norms: list) -> float:
    """max of a list, NaN-propagating (as numpy's max); -inf when empty is never needed here."""
    m = norms[0]
    for v in norms:
        if v != v:
            return v
        if v > m:
            m = v
    return m


def _max_norm(rows: list) -> float:
    return _max_norm_of([_norm3(*r) for r in rows])


def _min_distances(P: list, L: list) -> tuple[float, float]:
    """(min follower-follower, min follower-leader) centre distance over finite positions; inf if no pair."""
    n = len(P)
    m_ff = math.inf
    for a in range(n):
        xa, ya, za = P[a]
        for b in range(a + 1, n):
            xb, yb, zb = P[b]
            dx = xa - xb
            dy = ya - yb
            dz = za - zb
            s2 = dx * dx + dy * dy + dz * dz
            if s2 < m_ff:
                m_ff = s2
    m_fl = math.inf
    for xa, ya, za in P:
        for xb, yb, zb in L:
            dx = xa - xb
            dy = ya - yb
            dz = za - zb
            s2 = dx * dx + dy * dy + dz * dz
            if s2 < m_fl:
                m_fl = s2
    return _sqrt(m_ff), _sqrt(m_fl)


def _min_distances_np(positions: np.ndarray, leaders: np.ndarray) -> tuple[float, float]:
    """The same with numpy (NaN-propagating), for samples with non-finite positions."""
    n = positions.shape[0]
    d_ff = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=2)
    d_ff = d_ff[np.triu_indices(n, 1)]
    d_fl = np.linalg.norm(positions[:, None, :] - leaders[None, :, :], axis=2)
    mff = float(d_ff.min()) if d_ff.size else math.inf
    mfl = float(d_fl.min()) if d_fl.size else math.inf
    return mff, mfl


def _inside_tetrahedron(P: list, V: list) -> list | None:
    """inside_hull(P, V) for a tetrahedron V (4 vertices): barycentric coordinates all > 0.

    The 3x3 system (columns v0 - v3, v1 - v3, v2 - v3) is solved by its adjugate
    (Cramer's rule) instead of LAPACK: the same coordinates up to rounding.
    """
    (x0, y0, z0), (x1, y1, z1), (x2, y2, z2), (x3, y3, z3) = V
    a0, a1, a2 = x0 - x3, y0 - y3, z0 - z3  # column 0
    b0, b1, b2 = x1 - x3, y1 - y3, z1 - z3  # column 1
    c0, c1, c2 = x2 - x3, y2 - y3, z2 - z3  # column 2
    # rows of the adjugate: cross products of the columns
    r00, r01, r02 = b1 * c2 - b2 * c1, b2 * c0 - b0 * c2, b0 * c1 - b1 * c0
    r10, r11, r12 = c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0
    r20, r21, r22 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    det = a0 * r00 + a1 * r01 + a2 * r02
    if det == 0.0:
        return None  # degenerate hull: inside_hull (LAPACK) reports it
    out = []
    for x, y, z in P:
        px, py, pz = x - x3, y - y3, z - z3
        l0 = (r00 * px + r01 * py + r02 * pz) / det
        l1 = (r10 * px + r11 * py + r12 * pz) / det
        l2 = (r20 * px + r21 * py + r22 * pz) / det
        out.append(l0 > 0.0 and l1 > 0.0 and l2 > 0.0 and 1.0 - (l0 + l1 + l2) > 0.0)
    return out


class Recorder:
    """Accumulates a run's measurements; ``summary()`` and ``timeseries()`` read them out."""

    def __init__(self, scenario, *, engine: str, seed: int, steps: int, dt: float):
        self.sc = scenario
        self.engine = engine
        self.seed = seed
        self.steps = steps
        self.dt = dt
        self.n = scenario.team.followers
        self.two_r = 2.0 * scenario.team.radius_m
        every = scenario.run.control_rate_hz / scenario.run.record_rate_hz
        self.record_every = max(1, int(round(every)))
        self._digest = hashlib.sha256()
        self.samples = 0
        self.min_ff = math.inf
        self.min_fl = math.inf
        self.collisions = 0
        self.contained_now = False
        self.contained_since = None
        self.error_tail = 0.0
        self.peak_accel = 0.0
        self.finite = True
        self.t_last = 0.0
        self.series: dict[str, list] = {k: [] for k in (
            "t", "positions", "leaders", "centre", "estimates", "target", "distance_error", "distance_funnel",
            "velocity_error", "velocity_funnel", "accel_norm", "consensus_ratio", "min_distance",
            "max_centre_distance", "inside")}

    def record(self, k, t, positions, leaders, *, estimates=None, target=None, statuses=None, accel=None):
        """One control sample: ground truth (positions (N,3), leaders (M,3)) and the followers' internals.

        ``statuses``: the followers' FollowerStatus in id order, or one TeamStatus (the sim server's).

        The per-sample metrics are computed on Python floats (a handful of 3-vectors: cheaper than
        numpy calls), in numpy's order of operations: |x| = sqrt((x0^2 + x1^2) + x2^2) as
        np.linalg.norm computes it, and min |x| as sqrt(min |x|^2) (sqrt is monotone and
        correctly rounded, so the two are equal).
        """
        self.samples += 1
        self.t_last = t
        pos = np.ascontiguousarray(positions, dtype=np.float64)
        self._digest.update(pos.tobytes())
        lead = np.asarray(leaders, dtype=np.float64)
        P = pos.tolist()
        L = lead.tolist()
        pos_finite = all(map(_isfinite, _chain(*P)))
        if not pos_finite:
            self.finite = False
        inside = None
        if pos_finite and all(map(_isfinite, _chain(*L))):
            mff, mfl = _min_distances(P, L)
            if lead.shape == (4, 3):
                inside = _inside_tetrahedron(P, L)
        else:
            mff, mfl = _min_distances_np(pos, lead)
        if inside is None:
            inside = inside_hull(pos, lead).tolist()
        self.min_ff = min(self.min_ff, mff)
        self.min_fl = min(self.min_fl, mfl)
        mind = min(mff, mfl)
        if mind < self.two_r:
            self.collisions += 1
        if all(inside):
            if not self.contained_now:
                self.contained_since = t
            self.contained_now = True
        else:
            self.contained_now = False
        if estimates is not None and target is not None and k >= self.steps // 2:
            tx, ty, tz = np.asarray(target, dtype=np.float64).tolist()
            err = _max_norm([(x - tx, y - ty, z - tz)
                             for x, y, z in np.asarray(estimates, dtype=np.float64).tolist()])
            self.error_tail = max(self.error_tail, err) if math.isfinite(err) else math.inf
        a_norm = None
        if accel is not None:
            a_norm = [_norm3(*row) for row in np.asarray(accel, dtype=np.float64).tolist()]
            a = _max_norm_of(a_norm)
            if not math.isfinite(a):
                self.finite = False
            else:
                self.peak_accel = max(self.peak_accel, a)
        if k % self.record_every == 0:
            s = self.series
            c = hull_centre(leaders)
            s["t"].append(t)
            s["positions"].append(np.array(positions))
            s["leaders"].append(np.array(leaders))
            s["centre"].append(c)
            s["min_distance"].append(mind)
            s["max_centre_distance"].append(float(np.linalg.norm(positions - c, axis=1).max()))
            s["inside"].append(np.array(inside, dtype=bool))
            nan = np.full(self.n, np.nan)
            s["estimates"].append(np.array(estimates) if estimates is not None else np.full((self.n, 3), np.nan))
            s["target"].append(np.array(target) if target is not None else np.full(3, np.nan))
            for key in _STATUS_SERIES:
                if statuses is None:
                    s[key].append(nan)
                elif isinstance(statuses, TeamStatus):
                    s[key].append(getattr(statuses, key))
                else:
                    s[key].append([getattr(st, key) for st in statuses])
            s["accel_norm"].append(np.array(a_norm) if a_norm is not None else nan)

    @property
    def digest(self) -> str:
        return self._digest.hexdigest()

    def summary(self, *, wall_s: float, counters: dict, status: str = "ok", error: str | None = None,
                extra: dict | None = None) -> dict:
        sc = self.sc
        duration = self.t_last
        out = {
            "scenario": sc.name,
            "engine": self.engine,
            "seed": self.seed,
            "status": status,
            "error": error,
            "duration_s": duration,
            "dt_s": self.dt,
            "steps": max(self.samples - 1, 0),
            "wall_s": wall_s,
            "rtf": duration / wall_s if wall_s > 0 else None,
            "min_distance_m": min(self.min_ff, self.min_fl),
            "min_follower_distance_m": self.min_ff,
            "min_leader_distance_m": self.min_fl,
            "collisions": self.collisions,
            "contained_from_s": self.contained_since if self.contained_now else None,
            "estimate_error_tail_m": self.error_tail,
            "theorem1_bound_m": sc.theorem1_bound_m,
            "hull_inradius_m": hull_inradius(sc.leaders.edge_m),
            "consensus_breaches": int(counters.get("consensus_breaches", 0)),
            "distance_breaches": int(counters.get("distance_breaches", 0)),
            "velocity_breaches": int(counters.get("velocity_breaches", 0)),
            "contacts": int(counters.get("contacts", 0)),
            "nonfinite_commands": int(counters.get("nonfinite_commands", 0)),
            "peak_accel_mps2": self.peak_accel,
            "finite": bool(self.finite and counters.get("nonfinite_commands", 0) == 0),
            "trajectory_digest": self.digest,
        }
        for key in ("worst_consensus_ratio", "worst_distance_ratio", "worst_velocity_ratio"):
            if key in counters:
                out[key] = counters[key]
        if extra:
            out.update(extra)
        return out

    def timeseries(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=bool if k == "inside" else float) for k, v in self.series.items()}


def _clean(obj):
    """JSON has no inf/NaN: write them as null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def write_outputs(out: Path, summary: dict, series: dict[str, np.ndarray]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "timeseries.npz", **series)
    (out / "summary.json").write_text(json.dumps(_clean(summary), indent=2) + "\n")
