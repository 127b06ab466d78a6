"""What a run measured: per-step metrics, the stored time series, summary.json.

Engines feed a :class:`Recorder` the ground truth at every control sample; it
keeps running extrema every sample and the time series at the record rate.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from agents.jit import kernel
from protocol.formations import halfspaces
from protocol.messages import TeamStatus
from sim_server.world import hull_centre, inside_hull

__all__ = ["Recorder", "SUMMARY_KEYS", "true_estimate_target", "min_distances", "inside_translated_hull"]

SUMMARY_KEYS = (
    "scenario", "engine", "seed", "duration_s", "dt_s", "steps", "wall_s", "rtf", "min_distance_m",
    "collisions", "contained_from_s", "estimate_error_tail_m", "theorem1_bound_m", "consensus_breaches",
    "distance_breaches", "velocity_breaches", "peak_accel_mps2", "finite", "trajectory_digest",
    "status", "error", "verdict", "tail_from_s", "why_null",
)


_BREACHES = ("consensus_breaches", "distance_breaches", "velocity_breaches")

# the FollowerStatus fields stored per follower at the record rate
_STATUS_SERIES = ("distance_error", "distance_funnel", "velocity_error", "velocity_funnel", "consensus_ratio")

_BATCH = 512  # control samples whose metrics one vectorised pass computes (~0.5 ms at N = 5)
CHUNK_S = 1.0
"""At most this much simulated time between two flushes: what a crash can lose of the streamed outputs [s]."""


def _norms(v: np.ndarray) -> np.ndarray:
    """|v| over the last axis as np.linalg.norm computes it: sqrt((v0^2 + v1^2) + v2^2)."""
    q = v * v
    return np.sqrt(q[..., 0] + q[..., 1] + q[..., 2])


@kernel
def _least_squared_distances(P, L, ff, fl) -> None:
    """Per sample b (P (B, N, 3), L (B, M, 3)): the least squared centre distance over follower pairs
    a < c into ``ff[b]`` and over follower-leader pairs into ``fl[b]`` (inf where there is no such pair).

    Each square summed as (d0^2 + d1^2) + d2^2, numpy's order; the least of them is exact whatever the
    order of the pairs. For finite samples only: a NaN square is skipped (the caller redoes those).
    """
    n, m = P.shape[1], L.shape[1]
    for b in range(P.shape[0]):
        least_ff = least_fl = math.inf
        for a in range(n):
            p0, p1, p2 = P[b, a, 0], P[b, a, 1], P[b, a, 2]
            for c in range(a + 1, n):
                d0, d1, d2 = p0 - P[b, c, 0], p1 - P[b, c, 1], p2 - P[b, c, 2]
                q = d0 * d0 + d1 * d1 + d2 * d2
                if q < least_ff:
                    least_ff = q
            for j in range(m):
                d0, d1, d2 = p0 - L[b, j, 0], p1 - L[b, j, 1], p2 - L[b, j, 2]
                q = d0 * d0 + d1 * d1 + d2 * d2
                if q < least_fl:
                    least_fl = q
        ff[b] = least_ff
        fl[b] = least_fl


def min_distances(P: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample (P (B, N, 3), L (B, M, 3)): min follower-follower and follower-leader centre distance.

    sqrt of the least squared distance (sqrt is monotone and correctly rounded: the same as the
    least distance); inf where there is no such pair. Finite samples only (see _min_distances_np).
    Compiled: O(N^2) pairs per sample without an (B, N^2) temporary (at N = 1000, gigabytes).
    """
    ff, fl = np.empty(P.shape[0]), np.empty(P.shape[0])
    _least_squared_distances(np.ascontiguousarray(P), np.ascontiguousarray(L), ff, fl)
    return np.sqrt(ff), np.sqrt(fl)


def _min_distances_np(positions: np.ndarray, leaders: np.ndarray) -> tuple[float, float]:
    """The same for one sample with np.linalg.norm (NaN-propagating), for samples with non-finite positions."""
    n = positions.shape[0]
    d_ff = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=2)
    d_ff = d_ff[np.triu_indices(n, 1)]
    d_fl = np.linalg.norm(positions[:, None, :] - leaders[None, :, :], axis=2)
    mff = float(d_ff.min()) if d_ff.size else math.inf
    mfl = float(d_fl.min()) if d_fl.size else math.inf
    return mff, mfl


def _inside_tetrahedra(P: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, which followers lie strictly inside the tetrahedron V (B, 4, 3): (B, N) bool, and det (B,).

    inside_hull's barycentric test, with the 3x3 system (columns v0 - v3, v1 - v3, v2 - v3) solved
    by its adjugate (Cramer's rule) instead of LAPACK: the same coordinates up to rounding. Where
    det == 0 (a degenerate hull) the flags mean nothing: the caller asks inside_hull.
    """
    v3 = V[:, 3:4, :]
    cols = V[:, :3, :] - v3  # rows a, b, c: the columns v0 - v3, v1 - v3, v2 - v3
    a, b, c = cols[:, 0], cols[:, 1], cols[:, 2]
    # the adjugate's rows: cross products b x c, c x a, a x b, each component written out
    adj = np.empty((V.shape[0], 3, 3))
    for row, (u, w) in enumerate(((b, c), (c, a), (a, b))):
        adj[:, row, 0] = u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1]
        adj[:, row, 1] = u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2]
        adj[:, row, 2] = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
    r0 = adj[:, 0]
    det = a[:, 0] * r0[:, 0] + a[:, 1] * r0[:, 1] + a[:, 2] * r0[:, 2]
    q = adj[:, None, :, :] * (P - v3)[:, :, None, :]  # (B, N, 3, 3)
    lam = (q[..., 0] + q[..., 1] + q[..., 2]) / det[:, None, None]
    l0, l1, l2 = lam[..., 0], lam[..., 1], lam[..., 2]
    return (l0 > 0.0) & (l1 > 0.0) & (l2 > 0.0) & (1.0 - (l0 + l1 + l2) > 0.0), det


def inside_translated_hull(P: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, which followers lie strictly inside the hull of L (B, M, 3): (B, N) bool, and (B,) whether
    the sample's hull is the first one's translated (the flags mean nothing elsewhere: the caller asks
    inside_hull). The leaders translate rigidly, so one hull's faces serve the whole batch."""
    c = L.mean(axis=1, keepdims=True)
    shape = L - c
    same = np.all(np.abs(shape - shape[:1]) <= 1e-9 * (1.0 + np.abs(shape[:1])), axis=(1, 2))
    try:
        faces = halfspaces(shape[0])
    except ValueError:
        return np.zeros(P.shape[:2], dtype=bool), np.zeros(P.shape[0], dtype=bool)
    return np.all((P - c) @ faces[:, :3].T + faces[:, 3] < 0.0, axis=2), same


def true_estimate_target(scenario, leaders: np.ndarray) -> np.ndarray:
    """(1/N) sum_i (1/|N_i^l|) sum_{j in N_i^l} p_j^l: the point Theorem 1 says every p_i^d reaches.

    On Python floats, summed in numpy's order (from 0, rows in turn, then divided by the count),
    so it equals ``np.mean([leaders[s].mean(axis=0) for s in leader_sets], axis=0)`` bit for bit.
    """
    return _estimate_target(*_flat_sets(scenario.leader_sets), np.asarray(leaders, dtype=np.float64))


def _flat_sets(leader_sets: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """The leader sets as (members, starts): set i is members[starts[i]:starts[i + 1]]."""
    members = np.array([j for s in leader_sets for j in s], dtype=np.int64)
    return members, np.cumsum([0] + [len(s) for s in leader_sets], dtype=np.int64)


@kernel
def _estimate_target(members, starts, leaders) -> np.ndarray:
    """:func:`true_estimate_target` over :func:`_flat_sets`: each set summed from 0 in order, / its size, then the
    sets' means summed in order, / their number (an empty set's mean is NaN, as numpy's)."""
    a0 = a1 = a2 = 0.0
    n = starts.shape[0] - 1
    for i in range(n):
        x = y = z = 0.0
        for r in range(starts[i], starts[i + 1]):
            j = members[r]
            x += leaders[j, 0]
            y += leaders[j, 1]
            z += leaders[j, 2]
        k = starts[i + 1] - starts[i]
        size = float(k) if k else math.nan
        a0 += x / size
        a1 += y / size
        a2 += z / size
    out = np.empty(3)
    out[0], out[1], out[2] = a0 / n, a1 / n, a2 / n
    return out


@kernel
def _estimate_targets(members, starts, leaders, out) -> None:
    """:func:`_estimate_target` of each sample's leaders (B, M, 3) into ``out`` (B, 3)."""
    for b in range(leaders.shape[0]):
        out[b] = _estimate_target(members, starts, leaders[b])


class Recorder:
    """Accumulates a run's measurements; ``summary()`` and ``timeseries()`` read them out.

    :meth:`record` only copies a sample into a buffer; every _BATCH samples, at most CHUNK_S of
    simulated time (and before any read-out: :meth:`flush`) one vectorised pass computes their
    metrics, elementwise in the order of operations the per-sample formulas had, so the numbers
    are the same bit for bit. The running values (min_ff ... peak_accel, finite) are current after
    a flush, and ``on_chunk(recorder)`` (if set: launch.analysis.outputs.RunWriter) is called then,
    so the outputs on disk follow the run. ``stop`` (if set: a protocol.plumbing.lifetime.StopSignals)
    is looked at before each sample: a stop signal ends the run there, between two whole samples.
    ``counters_source`` (if set) gives the followers' counters so far, for a summary written mid-run.
    """

    def __init__(self, scenario, *, engine: str, seed: int, steps: int, dt: float, stop=None, on_chunk=None):
        self.sc = scenario
        self.engine = engine
        self.seed = seed
        self.steps = steps
        self.dt = dt
        self.n = n = scenario.team.followers
        self.two_r = 2.0 * scenario.team.radius_m
        self._target_sets = _flat_sets(scenario.leader_sets)
        self.record_every = scenario.run.decimation()
        self._batch = max(1, min(_BATCH, int(CHUNK_S * scenario.run.control_rate_hz)))
        self.stop = stop
        self.on_chunk = on_chunk
        self.counters_source = None
        self.tail_samples = 0
        self.accel_samples = 0
        self._digest = hashlib.sha256()
        self.samples = 0
        self.min_ff = math.inf
        self.min_fl = math.inf
        self.collisions = 0
        self.contained_now = False
        self.contained_since = None
        self.error_tail = 0.0
        self.peak_accel = 0.0
        self._finite = True
        self.t_last = 0.0
        self.series: dict[str, list] = {k: [] for k in (
            "t", "positions", "leaders", "centre", "estimates", "target", "distance_error", "distance_funnel",
            "velocity_error", "velocity_funnel", "accel_norm", "consensus_ratio", "min_distance",
            "max_centre_distance", "inside")}
        m = scenario.team.leaders
        self._pos = np.empty((_BATCH, n, 3))
        self._lead = np.empty((_BATCH, m, 3))
        self._est = np.zeros((_BATCH, n, 3))
        self._target = np.zeros((_BATCH, 3))
        self._accel = np.zeros((_BATCH, n, 3))
        self._t: list = []
        self._err_on: list = []  # the sample counts for the estimate-error tail
        self._accel_on: list = []
        self._target_due: list = []  # the sample's default target is computed by the flush (batched)
        self._deferred: list = []  # (sample in the buffer, its index in the series) of recorded samples

    def warm(self) -> None:
        """Load the compiled kernels :meth:`record` and :meth:`flush` call (from numba's cache: tenths of a
        second at the first call), so a run's first flush does not stall its lockstep. Records nothing."""
        n, m = self.n, self.sc.team.leaders
        min_distances(np.zeros((1, n, 3)), np.zeros((1, m, 3)))
        _estimate_targets(*self._target_sets, np.zeros((1, m, 3)), np.empty((1, 3)))

    @property
    def finite(self) -> bool:
        """Every position and command so far was finite."""
        self.flush()
        return self._finite

    def uses_target(self, k: int) -> bool:
        """Whether :meth:`record` reads ``target`` at step k (the error tail's half and the record rate)."""
        return k >= self.steps // 2 or k % self.record_every == 0

    def record(self, k, t, positions, leaders, *, estimates=None, target=None, statuses=None, accel=None):
        """One control sample: ground truth (positions (N,3), leaders (M,3)) and the followers' internals.

        ``statuses``: the followers' FollowerStatus in id order, or one TeamStatus (the sim server's).
        ``target`` (default: :func:`true_estimate_target` of ``leaders``, where it is used). Everything is
        copied: the caller may reuse its arrays.
        """
        if self.stop is not None and self.stop.received:
            self.stop.raise_at(t)
        due = target is None and estimates is not None and self.uses_target(k)  # the flush computes it
        self.samples += 1
        self.t_last = t
        b = len(self._t)
        self._pos[b] = positions
        self._lead[b] = leaders
        self._t.append(t)
        self._target_due.append(due)
        on = estimates is not None and (due or target is not None) and k >= self.steps // 2
        self._err_on.append(on)
        if on:
            self._est[b] = estimates
            if not due:
                self._target[b] = target
        self._accel_on.append(accel is not None)
        if accel is not None:
            self._accel[b] = accel
        if k % self.record_every == 0:
            s = self.series
            s["t"].append(t)
            s["positions"].append(np.array(positions))
            s["leaders"].append(np.array(leaders))
            nan = np.full(self.n, np.nan)
            s["estimates"].append(np.array(estimates) if estimates is not None else np.full((self.n, 3), np.nan))
            s["target"].append(None if due else np.array(target) if target is not None else np.full(3, np.nan))
            for key in _STATUS_SERIES:
                if statuses is None:
                    s[key].append(nan)
                elif isinstance(statuses, TeamStatus):
                    s[key].append(getattr(statuses, key))
                else:
                    s[key].append([getattr(st, key) for st in statuses])
            for key in ("centre", "max_centre_distance", "min_distance", "inside", "accel_norm"):
                s[key].append(None)  # filled in by the flush
            self._deferred.append((b, len(s["t"]) - 1))
        if b + 1 == self._batch:
            self.flush()

    def flush(self) -> None:
        """Compute the metrics of the buffered samples and empty the buffer."""
        f = len(self._t)
        if f == 0:
            return
        P, L = self._pos[:f], self._lead[:f]
        self._digest.update(P.tobytes())  # the samples' (N, 3) float64 blocks, one after the other
        due = np.flatnonzero(self._target_due)
        if due.size:
            targets = np.empty((due.size, 3))
            _estimate_targets(*self._target_sets, np.ascontiguousarray(L[due]), targets)
            self._target[due] = targets
        with np.errstate(all="ignore"):  # non-finite samples are redone below, one by one
            pos_ok = np.isfinite(P).all(axis=(1, 2))
            ok = pos_ok & np.isfinite(L).all(axis=(1, 2))
            mff, mfl = min_distances(P, L)
            if L.shape[1] == 4:
                inside, det = _inside_tetrahedra(P, L)
                redo = np.flatnonzero(~ok | (det == 0.0))
            else:
                inside, same = inside_translated_hull(P, L)
                redo = np.flatnonzero(~ok | ~same)
            for b in redo.tolist():
                if not ok[b]:
                    mff[b], mfl[b] = _min_distances_np(P[b], L[b])
                try:
                    inside[b] = inside_hull(P[b], L[b])
                except np.linalg.LinAlgError:  # a flat hull has no interior: nobody is strictly inside
                    inside[b] = False
            if not pos_ok.all():
                self._finite = False
            # Python's min(a, b) keeps a unless b < a (a NaN never replaces a number)
            self.min_ff = min(self.min_ff, float(np.fmin.reduce(mff)))
            self.min_fl = min(self.min_fl, float(np.fmin.reduce(mfl)))
            mind = np.where(mfl < mff, mfl, mff)
            self.collisions += int(np.count_nonzero(mind < self.two_r))
            self._contain(inside.all(axis=1))
            err_on = np.array(self._err_on)
            self.tail_samples += int(np.count_nonzero(err_on))
            if err_on.any():
                # per sample, the max over followers: NaN if any is NaN (as numpy's max)
                err = _norms(self._est[:f][err_on] - self._target[:f][err_on][:, None, :]).max(axis=1)
                self.error_tail = max(self.error_tail, float(err.max())) if np.isfinite(err).all() else math.inf
            accel_on = np.array(self._accel_on)
            self.accel_samples += int(np.count_nonzero(accel_on))
            a_norm = _norms(self._accel[:f])
            if accel_on.any():
                a = a_norm[accel_on].max(axis=1)
                fin = np.isfinite(a)
                if not fin.all():
                    self._finite = False
                if fin.any():
                    self.peak_accel = max(self.peak_accel, float(a[fin].max()))
        s = self.series
        nan = np.full(self.n, np.nan)
        rows = [b for b, _ in self._deferred]
        centre = hull_centre(L[rows])
        spread = np.linalg.norm(P[rows] - centre[:, None, :], axis=2).max(axis=1)
        for j, (b, i) in enumerate(self._deferred):
            s["centre"][i] = centre[j]
            s["max_centre_distance"][i] = float(spread[j])
            if self._target_due[b]:
                s["target"][i] = self._target[b].copy()
            s["min_distance"][i] = float(mind[b])
            s["inside"][i] = inside[b].copy()
            s["accel_norm"][i] = a_norm[b].copy() if self._accel_on[b] else nan
        self._deferred.clear()
        self._target_due.clear()
        self._t.clear()
        self._err_on.clear()
        self._accel_on.clear()
        if self.on_chunk is not None:
            self.on_chunk(self)

    def _contain(self, all_inside: np.ndarray) -> None:
        """Containment state after these samples: contained since the first of the last unbroken run inside."""
        out = np.flatnonzero(~all_inside)
        if out.size and out[-1] == all_inside.size - 1:
            self.contained_now = False
            return
        start = int(out[-1]) + 1 if out.size else 0
        if start > 0 or not self.contained_now:
            self.contained_since = self._t[start]
        self.contained_now = True

    @property
    def digest(self) -> str:
        self.flush()
        return self._digest.hexdigest()

    @property
    def tail_from_s(self) -> float:
        """Where the tail starts (the estimate error's window, and containment's): step steps // 2 [s]."""
        return (self.steps // 2) * self.dt

    def _nulls(self, counters: dict) -> dict:
        """Why each metric that has no samples behind it is null."""
        at = f"the run stopped at t = {self.t_last:.6g} s" if self.samples else "no sample was recorded"
        why = {}
        if not self.samples:
            why["min_distance_m"] = at
        if not self.tail_samples:
            why["estimate_error_tail_m"] = f"no sample in the tail (t >= {self.tail_from_s:.6g} s): {at}"
        if not self.accel_samples:
            why["peak_accel_mps2"] = f"no command recorded: {at}"
        for key in _BREACHES:
            if key not in counters:
                why[key] = "no follower reported its counters"
        return why

    def summary(self, *, wall_s: float, counters: dict, status: str = "ok", error: str | None = None,
                extra: dict | None = None) -> dict:
        """summary.json's numbers; a metric with no samples behind it is None, its reason in ``why_null``.

        ``status`` is what the engine saw (ok: ran to its end; failed); launch.analysis.verdict
        turns the numbers into the run's status and verdict.
        """
        self.flush()
        sc = self.sc
        duration = self.t_last
        nulls = self._nulls(counters)

        def known(key, value):
            return None if key in nulls else value

        out = {
            "scenario": sc.name,
            "engine": self.engine,
            "seed": self.seed,
            "status": status,
            "error": error,
            "duration_s": duration,
            "dt_s": self.dt,
            "steps": max(self.samples - 1, 0),
            "samples": self.samples,
            "wall_s": wall_s,
            "rtf": duration / wall_s if wall_s > 0 else None,
            "min_distance_m": known("min_distance_m", min(self.min_ff, self.min_fl)),
            "min_follower_distance_m": self.min_ff,
            "min_leader_distance_m": self.min_fl,
            "collisions": self.collisions,
            "contained_from_s": self.contained_since if self.contained_now else None,
            "tail_from_s": self.tail_from_s,
            "estimate_error_tail_m": known("estimate_error_tail_m", self.error_tail),
            "theorem1_bound_m": sc.theorem1_bound_m,
            "hull_inradius_m": sc.hull_inradius_m,
            **{key: known(key, int(counters.get(key, 0))) for key in _BREACHES},
            "contacts": int(counters.get("contacts", 0)),
            "nonfinite_commands": int(counters.get("nonfinite_commands", 0)),
            "rejected_observations": int(counters.get("rejected_observations", 0)),
            "peak_accel_mps2": known("peak_accel_mps2", self.peak_accel),
            "finite": bool(self.finite and counters.get("nonfinite_commands", 0) == 0),
            "trajectory_digest": self.digest,
            "why_null": nulls,
        }
        for key in ("worst_consensus_ratio", "worst_distance_ratio", "worst_velocity_ratio"):
            if key in counters:
                out[key] = counters[key]
        if extra:
            out.update(extra)
        return out

    @property
    def complete_rows(self) -> int:
        """Rows of ``series`` whose every value is in (the metrics of the rest come with the next flush)."""
        return len(self.series["t"]) - len(self._deferred)

    def series_shapes(self) -> dict[str, tuple]:
        """Each stored series' per-sample shape (N followers, M leaders), in the order of ``series``."""
        n, m = self.n, self.sc.team.leaders
        per = {"positions": (n, 3), "leaders": (m, 3), "centre": (3,), "estimates": (n, 3), "target": (3,),
               "min_distance": (), "max_centre_distance": (), "t": ()}
        return {k: per.get(k, (n,)) for k in self.series}

    def timeseries(self) -> dict[str, np.ndarray]:
        self.flush()
        return {k: np.asarray(v, dtype=bool if k == "inside" else float) for k, v in self.series.items()}
