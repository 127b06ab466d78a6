"""What a run measured: per-step metrics, the stored time series, summary.json.

Engines feed a :class:`Recorder` the ground truth at every control sample; it
keeps running extrema every sample and the time series at the record rate.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from sim_server.world import hull_centre, hull_inradius, inside_hull

__all__ = ["Recorder", "write_outputs", "SUMMARY_KEYS"]

SUMMARY_KEYS = (
    "scenario", "engine", "seed", "duration_s", "dt_s", "steps", "wall_s", "rtf", "min_distance_m",
    "collisions", "contained_from_s", "estimate_error_tail_m", "theorem1_bound_m", "consensus_breaches",
    "distance_breaches", "velocity_breaches", "peak_accel_mps2", "finite", "trajectory_digest",
)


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
        """One control sample: ground truth (positions (N,3), leaders (M,3)) and the followers' internals."""
        self.samples += 1
        self.t_last = t
        self._digest.update(np.ascontiguousarray(positions, dtype=np.float64).tobytes())
        if not np.isfinite(positions).all():
            self.finite = False
        d_ff = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=2)
        d_ff = d_ff[np.triu_indices(self.n, 1)]
        d_fl = np.linalg.norm(positions[:, None, :] - leaders[None, :, :], axis=2)
        mff = float(d_ff.min()) if d_ff.size else math.inf
        mfl = float(d_fl.min())
        self.min_ff = min(self.min_ff, mff)
        self.min_fl = min(self.min_fl, mfl)
        mind = min(mff, mfl)
        if mind < self.two_r:
            self.collisions += 1
        inside = inside_hull(positions, leaders)
        if inside.all():
            if not self.contained_now:
                self.contained_since = t
            self.contained_now = True
        else:
            self.contained_now = False
        if estimates is not None and target is not None and k >= self.steps // 2:
            err = float(np.linalg.norm(estimates - target, axis=1).max())
            self.error_tail = max(self.error_tail, err) if math.isfinite(err) else math.inf
        if accel is not None:
            a = float(np.linalg.norm(accel, axis=1).max())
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
            s["inside"].append(inside)
            nan = np.full(self.n, np.nan)
            s["estimates"].append(np.array(estimates) if estimates is not None else np.full((self.n, 3), np.nan))
            s["target"].append(np.array(target) if target is not None else np.full(3, np.nan))
            if statuses is not None:
                s["distance_error"].append([st.distance_error for st in statuses])
                s["distance_funnel"].append([st.distance_funnel for st in statuses])
                s["velocity_error"].append([st.velocity_error for st in statuses])
                s["velocity_funnel"].append([st.velocity_funnel for st in statuses])
                s["consensus_ratio"].append([st.consensus_ratio for st in statuses])
            else:
                for key in ("distance_error", "distance_funnel", "velocity_error", "velocity_funnel", "consensus_ratio"):
                    s[key].append(nan)
            s["accel_norm"].append(np.linalg.norm(accel, axis=1) if accel is not None else nan)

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
