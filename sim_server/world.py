"""The simulated world of section 4: leaders, disturbed followers, sensors.

Pure numpy/scipy, no I/O. Every vector is in the world frame (x, y, z; z up),
SI units. Indices are 0-based. Time is t = step * dt, recomputed from the
integer step so it never drifts.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy.interpolate import CubicSpline

from protocol.formations import halfspaces, tetrahedron_offsets
from protocol.messages import FollowerObservation, TeamObservation
from protocol.scenario import Scenario

__all__ = [
    "LeaderTrajectory",
    "Disturbance",
    "World",
    "initial_follower_positions",
    "tetrahedron_offsets",
    "pairwise_min_distance",
    "inside_hull",
    "hull_inradius",
    "hull_centre",
    "detections_within",
]

_START_ATTEMPTS = 100_000
_NOISE_BLOCK = 1024  # leader-noise samples drawn per follower per refill
# Control steps whose leader centre and velocity one spline call evaluates: a scipy call costs
# tens of microseconds, nearly all of it overhead, and the points are evaluated one by one
# either way, so a block gives the same numbers as per-step calls.
_LEADER_BLOCK = 1024
# Follower rows (steps x N) of disturbance increments one numpy pass evaluates: ~20 ufunc calls a step on
# (N, 3) arrays cost more than the numbers; the block bounds the memory (3 MiB, dv and dp) at any N.
_DISTURBANCE_BLOCK_ROWS = 1 << 16


class LeaderTrajectory:
    """The leaders: a rigid formation (Scenario.leader_offsets) whose centre follows a closed cubic spline.

    The centre passes through `leaders.waypoints` points uniform in [-b, b]^3
    (b = leaders.waypoint_box_m) at equally spaced times over one period
    `leaders.period_s`, and repeats with that period.
    """

    def __init__(self, scenario: Scenario, rng: np.random.Generator):
        lc = scenario.leaders
        b = lc.waypoint_box_m
        pts = rng.uniform(-b, b, size=(lc.waypoints, 3))
        self.period = float(lc.period_s)
        self.waypoints = pts
        """The random points, (W, 3) [m; world]; waypoint k is reached at t = k * period / W."""
        knots = np.linspace(0.0, self.period, lc.waypoints + 1)
        # Periodic boundary conditions need the first point repeated at the end.
        self.spline = CubicSpline(knots, np.vstack([pts, pts[:1]]), axis=0, bc_type="periodic")
        self.offsets = np.array(scenario.leader_offsets)
        """Leader j's position minus the centre, (M, 3) [m; world]; constant (no rotation)."""
        self.count = self.offsets.shape[0]

    def centre(self, t: float) -> np.ndarray:
        """Formation centre at time t [s], (3,) [m; world]."""
        return self.spline(float(t))

    def positions(self, t: float) -> np.ndarray:
        """Leader positions at time t [s], (M, 3) [m; world]."""
        return self.spline(float(t)) + self.offsets

    def velocities(self, t: float) -> np.ndarray:
        """Leader velocities at time t [s], (M, 3) [m/s; world]; all equal (rigid translation)."""
        return np.repeat(self.spline(float(t), 1)[None, :], self.count, axis=0)


class Disturbance:
    """d_i(t): per follower and axis, a sin(w t + phi) [m/s^2; world].

    a, w, phi are drawn uniform in the scenario's disturbance ranges, in that
    order, each as an (N, 3) array.
    """

    def __init__(self, scenario: Scenario, rng: np.random.Generator):
        dc = scenario.disturbance
        n = scenario.team.followers
        self.amplitude = rng.uniform(*dc.amplitude_mps2, size=(n, 3))
        """a [m/s^2], (N, 3)."""
        self.frequency = rng.uniform(*dc.frequency_radps, size=(n, 3))
        """w [rad/s], (N, 3)."""
        self.phase = rng.uniform(*dc.phase_rad, size=(n, 3))
        """phi [rad], (N, 3)."""
        self._h = math.nan  # step length the cached factors below belong to

    def accel(self, t: float) -> np.ndarray:
        """d(t), (N, 3) [m/s^2; world]."""
        return self.amplitude * np.sin(self.frequency * t + self.phase)

    def increments(self, t: float, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact contribution of d over [t, t+h] [s]: (dv (N,3) [m/s], dp (N,3) [m]).

        dv = int_t^{t+h} d, dp = int_t^{t+h} int_t^s d. Written with half-angle
        identities rather than as differences of cosines/sines, which cancel
        badly when w h is small (h = 1 ms): same values, full precision.
        """
        if h != self._h:
            # The plant always steps by dt: the h-only factors are computed once.
            a, w = self.amplitude, self.frequency
            x = w * h
            s_half = np.sin(0.5 * x)
            self._half_x = 0.5 * x
            self._kv = (a / w) * 2.0 * s_half
            self._kp_cos = (a / (w * w)) * _x_minus_sin(x)
            self._kp_sin = (a / (w * w)) * 2.0 * s_half * s_half
            self._h = h
        th0 = self.frequency * t + self.phase
        # cos(th0) - cos(th0 + x) = 2 sin(th0 + x/2) sin(x/2),  x = w h
        dv = self._kv * np.sin(th0 + self._half_x)
        # w h cos(th0) - (sin(th0 + x) - sin(th0)) = cos(th0)(x - sin x) + sin(th0)(1 - cos x)
        dp = self._kp_cos * np.cos(th0) + self._kp_sin * np.sin(th0)
        return dv, dp


# (-1)^k / (2k+3)!, k = 0..8: the Taylor series of x - sin(x) through x^19.
_XMS_COEF = tuple((-1) ** k / math.factorial(2 * k + 3) for k in range(9))


def _x_minus_sin(x: np.ndarray) -> np.ndarray:
    """x - sin(x) to full relative precision (the difference cancels for small x)."""
    x2 = x * x
    # Series for |x| < 1 (truncation < 1e-16 relative); above, the difference no longer cancels.
    acc = np.full_like(x, _XMS_COEF[-1])
    for c in _XMS_COEF[-2::-1]:
        acc = acc * x2 + c
    return np.where(np.abs(x) < 1.0, x * x2 * acc, x - np.sin(x))


@numba.njit(cache=True, nogil=True)
def detections_within(pos, centres, d_r, counts, columns) -> int:
    """Which centres (N + M, 3) follower i (``pos`` (N, 3)) detects: those other than its own within d_r [m].

    Row by row, each row's centres in id order, the columns go to ``columns`` and each row's count to
    ``counts``; returns how many. |p_i - c_j| is sqrt((d0^2 + d2^2) + d1^2): the order numpy's einsum
    ("ijk,ijk->ij", two SIMD lanes) sums it in, which the digests were pinned with (tests/test_team_engine.py holds
    the two equal). Compiled: the (N, N + M, 3) differences of a vectorised test cost more than the test.
    """
    found = 0
    for i in range(pos.shape[0]):
        row = found
        for j in range(centres.shape[0]):
            d0, d1, d2 = pos[i, 0] - centres[j, 0], pos[i, 1] - centres[j, 1], pos[i, 2] - centres[j, 2]
            if j != i and math.sqrt((d0 * d0 + d2 * d2) + d1 * d1) <= d_r:
                columns[found] = j
                found += 1
        counts[i] = found - row
    return found


@numba.njit(cache=True, nogil=True)
def _sensed(pos, vel, c, cv, offsets, d_r, columns):
    """The step's shared sensor numbers: p^f and v^f rounded to float32 (MAVLink's fields, as
    protocol.messages.mavlink_float), the detections (rows of the centres: followers by id, then the true
    leaders by id) and each follower's count, as :func:`detections_within` finds them, and the true leader
    positions c + offsets and velocities (cv each: the formation translates), (M, 3) each."""
    n, m = pos.shape[0], offsets.shape[0]
    lp, lv = np.empty((m, 3)), np.empty((m, 3))
    for j in range(m):
        for k in range(3):
            lp[j, k] = c[k] + offsets[j, k]
            lv[j, k] = cv[k]
    pos32, vel32 = np.empty((n, 3)), np.empty((n, 3))
    centres = np.empty((n + m, 3))
    for i in range(n):
        for k in range(3):
            pos32[i, k] = np.float32(pos[i, k])
            vel32[i, k] = np.float32(vel[i, k])
            centres[i, k] = pos[i, k]
    centres[n:] = lp
    counts = np.empty(n, dtype=np.int64)
    found = detections_within(pos, centres, d_r, counts, columns)
    det = np.empty((found, 3))
    for r in range(found):
        det[r] = centres[columns[r]]
    return pos32, vel32, det, counts, lp, lv


@numba.njit(cache=True, nogil=True)
def _leader_rows(c, off, noise, c1, noise1, cv, cv1, pick):
    """Observed leader rows: source row r < L is (c + off_r) + noise_r (numpy's order), L + r the same of step
    k + 1 (c1, noise1), 2L the leaders' velocity cv, 2L + 1 that of step k + 1; row i of the result is source
    row pick[i] (World._team_rows_init)."""
    n_rows = off.shape[0]
    src = np.empty((2 * n_rows + 2, 3))
    for r in range(n_rows):
        for k in range(3):
            src[r, k] = (c[k] + off[r, k]) + noise[r, k]
            src[n_rows + r, k] = (c1[k] + off[r, k]) + noise1[r, k]
    src[2 * n_rows] = cv
    src[2 * n_rows + 1] = cv1
    out = np.empty((pick.shape[0], 3))
    for i in range(pick.shape[0]):
        out[i] = src[pick[i]]
    return out


@numba.njit(cache=True, nogil=True)
def _integrate(pos, vel, u, h, dv, dp):
    """(every u finite, p + h v + (h^2 / 2) u + dp, v + h u + dv), in that order of operations (World.step_plant),
    as fresh arrays (meaningless unless every u is finite)."""
    n = pos.shape[0]
    p1, v1 = np.empty((n, 3)), np.empty((n, 3))
    hh = 0.5 * h * h
    finite = True
    for i in range(n):
        for k in range(3):
            finite &= math.isfinite(u[i, k])
            p1[i, k] = ((pos[i, k] + h * vel[i, k]) + hh * u[i, k]) + dp[i, k]
            v1[i, k] = (vel[i, k] + h * u[i, k]) + dv[i, k]
    return finite, p1, v1


@numba.njit(cache=True, nogil=True)
def _advance_and_observe(pos, vel, u, h, dv, dp, c, cv, offsets, d_r, columns, team_offsets, noise, c1, noise1, cv1,
                         pick):
    """:func:`_integrate`, then :func:`_sensed` of the new state and :func:`_leader_rows`: World.step_plant and
    observe_team in one pass (World.step_and_observe); their results, in that order."""
    finite, p1, v1 = _integrate(pos, vel, u, h, dv, dp)
    pos32, vel32, det, counts, lp, lv = _sensed(p1, v1, c, cv, offsets, d_r, columns)
    rows = _leader_rows(c, team_offsets, noise, c1, noise1, cv, cv1, pick)
    return finite, p1, v1, pos32, vel32, det, counts, lp, lv, rows


def initial_follower_positions(
    scenario: Scenario, rng: np.random.Generator, leader_positions_t0: np.ndarray
) -> np.ndarray:
    """Follower starts uniform in [-b, b]^3 (b = followers.start_box_m), (N, 3) [m; world].

    Rejection sampling, one follower at a time: every follower-follower and
    follower-leader centre distance exceeds 2R + followers.start_clearance_m.
    """
    n = scenario.team.followers
    b = scenario.followers.start_box_m
    dmin = 2.0 * scenario.team.radius_m + scenario.followers.start_clearance_m
    leaders = np.asarray(leader_positions_t0, dtype=np.float64).reshape(-1, 3)
    placed = np.empty((n, 3))
    k = 0
    for _ in range(_START_ATTEMPTS):
        if k == n:
            break
        c = rng.uniform(-b, b, size=3)
        others = np.vstack([leaders, placed[:k]])
        if others.shape[0] == 0 or np.min(np.linalg.norm(others - c, axis=1)) > dmin:
            placed[k] = c
            k += 1
    if k < n:
        raise ValueError(
            f"followers.start_box_m: could not place {n} followers with centre distance > {dmin:g} m"
            f" from each other and the leaders in [-{b:g}, {b:g}]^3 after {_START_ATTEMPTS} attempts"
        )
    return placed


def pairwise_min_distance(followers: np.ndarray, leaders: np.ndarray) -> tuple[float, float]:
    """(min follower-follower, min follower-leader) centre distance [m]; inf if no such pair."""
    f = np.asarray(followers, dtype=np.float64).reshape(-1, 3)
    l = np.asarray(leaders, dtype=np.float64).reshape(-1, 3)
    ff = math.inf
    if f.shape[0] > 1:
        d = np.linalg.norm(f[:, None, :] - f[None, :, :], axis=-1)
        ff = float(d[np.triu_indices(f.shape[0], 1)].min())
    fl = math.inf
    if f.shape[0] and l.shape[0]:
        fl = float(np.linalg.norm(f[:, None, :] - l[None, :, :], axis=-1).min())
    return ff, fl


def inside_hull(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Which points lie strictly inside the convex hull of `vertices` (M, 3), M >= 4: bool (K,).

    A tetrahedron by barycentric coordinates, all > 0; more vertices by the hull's faces
    (protocol.formations.halfspaces). Points on a face count as outside. A flat hull raises
    np.linalg.LinAlgError (it has no interior).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
        raise ValueError(f"inside_hull: vertices must be (M >= 4, 3), got {v.shape}")
    if v.shape[0] > 4:
        try:
            faces = halfspaces(v)
        except ValueError as err:
            raise np.linalg.LinAlgError(str(err)) from None
        return np.all(p @ faces[:, :3].T + faces[:, 3] < 0.0, axis=1)
    basis = (v[:3] - v[3]).T  # columns v0-v3, v1-v3, v2-v3
    lam = np.linalg.solve(basis, (p - v[3]).T).T  # (K, 3)
    lam4 = 1.0 - lam.sum(axis=1)
    return np.all(lam > 0.0, axis=1) & (lam4 > 0.0)


def hull_inradius(edge: float) -> float:
    """Inradius of a regular tetrahedron of edge `edge` [m]: edge / (2 sqrt 6) [m]."""
    return edge / (2.0 * math.sqrt(6.0))


def hull_centre(vertices: np.ndarray) -> np.ndarray:
    """Centroid of the hull's vertices (M, 3), (3,) [m; world] (the formation centre); of each of a stack
    (..., M, 3) alike."""
    return np.asarray(vertices, dtype=np.float64).mean(axis=-2)


class World:
    """Plant, leaders and sensors for one run; advance with :meth:`step_plant`.

    Randomness: SeedSequence(seed).spawn(4) feeds, independently, the waypoints,
    the follower starts, the disturbances and the leader-sensor noise, so a
    change in one consumer never shifts another. Leader noise for follower i is
    one stream per follower (spawned from the 4th child), drawn in blocks and
    indexed by sensor sample number, so it depends on neither call order nor
    which steps were observed.
    """

    def __init__(self, scenario: Scenario, seed: int | None = None):
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else int(seed)
        ss_wp, ss_start, ss_dist, ss_noise = np.random.SeedSequence(self.seed).spawn(4)
        self.leaders = LeaderTrajectory(scenario, np.random.default_rng(ss_wp))
        self.disturbance = Disturbance(scenario, np.random.default_rng(ss_dist))
        self.n = scenario.team.followers
        self.m = scenario.team.leaders
        if self.leaders.count != self.m:
            raise ValueError(f"team.leaders: the formation has {self.leaders.count} leaders, not {self.m}")
        self.dt = scenario.dt
        self._step = 0

        sens = scenario.sensing
        self._d_r = float(sens.detection_radius_m)
        self._noise_a = float(sens.leader_noise_m)
        self._sensor_rate = float(sens.leader_sensor_rate_hz)
        self._measured_vel = sens.leader_velocity == "measured"
        self._leader_sets = [np.asarray(s, dtype=np.intp) for s in scenario.leader_sets]
        self._noise_rng = [np.random.default_rng(s) for s in ss_noise.spawn(self.n)]
        self._noise_block = [np.empty((0, len(s), 3)) for s in self._leader_sets]
        self._noise_block_idx = [-1] * self.n
        self._team_rows_init()

        self._detected = np.empty(self.n * (self.n + self.m), dtype=np.int64)  # detections_within's columns
        self._leader_blk = -1
        self._dist_blk = -1
        # no more steps than the run has: a short run at 100 Hz would otherwise pay for 1024
        self._dist_block = max(1, min(_LEADER_BLOCK, _DISTURBANCE_BLOCK_ROWS // self.n, scenario.steps + 1))

        self._cache_step = -1
        given = scenario.followers.initial_positions_m
        if given is None:
            pos0 = initial_follower_positions(scenario, np.random.default_rng(ss_start), self.leaders.positions(0.0))
        else:
            pos0 = np.array(given, dtype=np.float64)
            gap = np.linalg.norm(pos0[:, None, :] - self.leaders.positions(0.0)[None, :, :], axis=2).min()
            if gap <= 2.0 * scenario.team.radius_m + scenario.followers.start_clearance_m:
                raise ValueError(f"followers.initial_positions_m: a follower overlaps a leader at t = 0 ({gap:.3f} m)")
        self._set_state(pos0, np.zeros((self.n, 3)))

    # ---- state ------------------------------------------------------------
    @property
    def step(self) -> int:
        """Control steps taken so far."""
        return self._step

    @property
    def t(self) -> float:
        """Current time, step * dt [s]."""
        return self._step * self.dt

    @property
    def positions(self) -> np.ndarray:
        """Follower positions p_i^f, (N, 3) [m; world]; read-only, assign to change."""
        return self._pos

    @positions.setter
    def positions(self, value) -> None:
        self._set_state(value, self._vel)

    @property
    def velocities(self) -> np.ndarray:
        """Follower velocities v_i^f, (N, 3) [m/s; world]; read-only, assign to change."""
        return self._vel

    @velocities.setter
    def velocities(self, value) -> None:
        self._set_state(self._pos, value)

    def _set_state(self, pos, vel) -> None:
        pos = np.array(pos, dtype=np.float64)
        vel = np.array(vel, dtype=np.float64)
        if pos.shape != (self.n, 3) or vel.shape != (self.n, 3):
            raise ValueError(f"world state must be ({self.n}, 3), got {pos.shape} and {vel.shape}")
        # Read-only so nobody mutates in place behind the per-step cache.
        pos.flags.writeable = False
        vel.flags.writeable = False
        self._pos, self._vel = pos, vel
        self._cache_step = -1

    def _team_rows_init(self) -> None:
        """Constant layout of observe_team's leader rows: which source row goes where.

        The source rows of a step are every follower's observed leaders stacked in follower
        order (L = sum |N_i^l| rows), those of step k + 1 after them, then the leaders' velocity
        of k and of k + 1 (one row each: the formation translates rigidly). ``_team_pick``
        gathers follower 0's blocks (positions, velocities, then the look-ahead's two), then
        follower 1's, ...: the order of FollowerObservation's fields and of the SENSORS rows.
        """
        flat = [int(j) for s in self._leader_sets for j in s]
        self._team_offsets = self.leaders.offsets[np.array(flat, dtype=np.intp)].reshape(-1, 3)
        n_rows = len(flat)
        pick, pick_ahead, counts, counts_ahead = [], [], [], []
        start = 0
        for s in self._leader_sets:
            a = len(s)
            own = list(range(start, start + a))
            vel = a if self._measured_vel else 0
            pick += own + [n_rows] * vel
            pick_ahead += own + [2 * n_rows] * vel + [n_rows + r for r in own] + [2 * n_rows + 1] * vel
            counts.append((a, vel, 0, 0))
            counts_ahead.append((a, vel, a, vel))
            start += a
        # _leader_rows' source layout: step k's rows, step k + 1's, v_k, v_{k+1}
        self._team_pick = np.array([2 * n_rows if r == n_rows else r for r in pick], dtype=np.int64)
        self._team_pick_ahead = np.array(pick_ahead, dtype=np.int64)
        self._team_counts = np.array(counts, dtype=np.int64).reshape(-1, 4)
        self._team_counts_ahead = np.array(counts_ahead, dtype=np.int64).reshape(-1, 4)
        self._team_noise_blocks: dict[int, np.ndarray] = {}

    def _leader_sample(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Formation centre and its velocity at t = step * dt, (3,) each, from the block cache."""
        blk = step // _LEADER_BLOCK
        if blk != self._leader_blk:
            k0 = blk * _LEADER_BLOCK
            ts = np.arange(k0, k0 + _LEADER_BLOCK, dtype=np.float64) * self.dt  # = step * dt, as self.t
            spline = self.leaders.spline
            self._leader_c = spline(ts)
            self._leader_v = spline(ts, 1)
            self._leader_blk = blk
        r = step - blk * _LEADER_BLOCK
        return self._leader_c[r], self._leader_v[r]

    def warm(self) -> None:
        """Load :meth:`step_and_observe`'s compiled kernel (numba's cache: tenths of a second at its first call)
        before a lockstep's clock starts; the state does not change (the step's disturbance block is the one it
        uses)."""
        dv, dp = self._disturbance_sample(self._step)
        c, cv = self._leader_sample(self._step)
        rows = self._team_offsets
        _advance_and_observe(self._pos, self._vel, np.zeros((self.n, 3)), self.dt, dv, dp, c, cv, self.leaders.offsets,
                             self._d_r, self._detected.copy(), rows, np.zeros_like(rows), c, np.zeros_like(rows), cv,
                             self._team_pick)

    def _disturbance_sample(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Disturbance.increments over [step dt, (step + 1) dt], (N, 3) each, from a block of steps evaluated
        at once: the same elementwise operations (t = step * dt as self.t), one numpy pass per block."""
        blk = step // self._dist_block
        if blk != self._dist_blk:
            k0 = blk * self._dist_block
            ts = np.arange(k0, k0 + self._dist_block, dtype=np.float64) * self.dt
            self._dist_dv, self._dist_dp = self.disturbance.increments(ts[:, None, None], self.dt)
            self._dist_blk = blk
        r = step - blk * self._dist_block
        return self._dist_dv[r], self._dist_dp[r]

    def _refresh(self) -> None:
        """Evaluate everything shared by the step's observations once."""
        t = self.t
        c, cv = self._leader_sample(self._step)
        self._hold(t, self._sensor_sample(t), _sensed(self._pos, self._vel, c, cv, self.leaders.offsets, self._d_r,
                                                     self._detected))

    def _hold(self, t: float, s: int, sensed: tuple) -> None:
        """The current step's shared sensor numbers (:func:`_sensed`'s), at t, with its leader-sensor sample s."""
        self._pos32, self._vel32, self._detections, self._detection_counts, self._lp, self._lv = sensed
        self._lp.flags.writeable = False  # handed out as copies only
        self._lv.flags.writeable = False
        self._t, self._sensor_s, self._cache_step = t, s, self._step

    def _sensor_sample(self, t: float) -> int:
        """Index of the leader-sensor sample held at time t."""
        return math.floor(t * self._sensor_rate + 1e-9)

    def _draw_noise(self, i: int, blk: int) -> None:
        """Bring follower i's noise stream to block number blk."""
        if blk < self._noise_block_idx[i]:
            raise RuntimeError("leader noise: time went backwards")
        rng = self._noise_rng[i]
        shape = (_NOISE_BLOCK, len(self._leader_sets[i]), 3)
        while self._noise_block_idx[i] < blk:
            # Skipped blocks are still drawn so sample s is always the same number.
            self._noise_block[i] = rng.uniform(-self._noise_a, self._noise_a, size=shape)
            self._noise_block_idx[i] += 1

    def _team_noise(self, s: int) -> np.ndarray:
        """Every follower's held noise sample s, stacked in follower order, (sum |N_i^l|, 3) [m].

        Follower i's sample s is row s % _NOISE_BLOCK of its stream's block s // _NOISE_BLOCK: the
        followers' blocks side by side, joined once a block (every _NOISE_BLOCK samples).
        """
        blk = s // _NOISE_BLOCK
        joined = self._team_noise_blocks.get(blk)
        if joined is None:
            for i in range(self.n):
                self._draw_noise(i, blk)  # raises for a block older than the streams (time went backwards)
            joined = self._team_noise_blocks[blk] = np.concatenate(self._noise_block, axis=1)
            # the last two blocks: a step's own sample and its look-ahead's can straddle a boundary,
            # and the step may be observed again (observe after observe_all) after the look-ahead's
            for old in [b for b in self._team_noise_blocks if b < blk - 1]:
                del self._team_noise_blocks[old]
        return joined[s % _NOISE_BLOCK]

    # ---- sensors ----------------------------------------------------------
    def observe(self, i: int) -> FollowerObservation:
        """What follower i (0-based) senses at the current step."""
        if not 0 <= i < self.n:
            raise IndexError(f"observe: follower {i} is not in 0..{self.n - 1}")
        return self.observe_team().observation(i)

    def observe_all(self, *, ahead: bool = False) -> list[FollowerObservation]:
        """observe(i) for i = 0..N-1; with ``ahead``, each carries its observed leaders of the next step.

        The leaders move on their own, so their next sample is the one the next step will observe
        (the same noise sample: the noise stream is indexed by sample number, never by call).
        Follower i's is :meth:`observe_team`'s row block i: one mechanism for every engine.
        """
        team = self.observe_team(ahead=ahead)
        return [team.observation(i) for i in range(self.n)]

    def observe_team(self, *, ahead: bool = False) -> TeamObservation:
        """Every follower's observation of the current step, stacked (TeamObservation): two compiled passes.

        The sim server's encoder (protocol.wire.encode_sensors_team) reads the stacked rows directly;
        :meth:`observe_all` unstacks them. Observed leader j of follower i is (c + offset_j) + noise
        (c the formation centre), detections are the centres within d_r in id order.
        """
        if self._cache_step != self._step:
            self._refresh()
        c, cv = self._leader_sample(self._step)
        noise = self._team_noise(self._sensor_s)
        t1 = None
        if ahead:
            step1 = self._step + 1
            t1 = step1 * self.dt  # = self.t at the next step
            c1, cv1 = self._leader_sample(step1)
            rows = _leader_rows(c, self._team_offsets, noise, c1, self._team_noise(self._sensor_sample(t1)), cv, cv1,
                                self._team_pick_ahead)
            counts = self._team_counts_ahead
        else:
            rows = _leader_rows(c, self._team_offsets, noise, c, noise, cv, cv, self._team_pick)
            counts = self._team_counts
        return TeamObservation(
            step=self._step, t=self._t, position=self._pos32, velocity=self._vel32, detections=self._detections,
            detection_counts=self._detection_counts, leader_rows=rows, leader_counts=counts, ahead_t=t1)

    def leader_positions_true(self) -> np.ndarray:
        """True leader positions at the current t, (M, 3) [m; world]."""
        if self._cache_step != self._step:
            self._refresh()
        return self._lp.copy()

    def leader_velocities_true(self) -> np.ndarray:
        """True leader velocities at the current t, (M, 3) [m/s; world]."""
        if self._cache_step != self._step:
            self._refresh()
        return self._lv.copy()

    def step_and_observe(self, u: np.ndarray, *, ahead: bool = False) -> TeamObservation:
        """:meth:`step_plant` then :meth:`observe_team` (``ahead`` as there), in one compiled pass: the sim
        server's step, the same numbers (the same kernels, the noise and leader samples drawn in the same order)."""
        u = self._checked_u(u)
        dv, dp = self._disturbance_sample(self._step)
        step = self._step + 1
        t = step * self.dt  # = self.t once stepped
        c, cv = self._leader_sample(step)
        s = self._sensor_sample(t)
        noise = self._team_noise(s)
        t1 = None
        if ahead:
            t1 = (step + 1) * self.dt
            c1, cv1 = self._leader_sample(step + 1)
            noise1 = self._team_noise(self._sensor_sample(t1))
            pick, counts = self._team_pick_ahead, self._team_counts_ahead
        else:
            c1, cv1, noise1, pick, counts = c, cv, noise, self._team_pick, self._team_counts
        finite, pos, vel, *sensed, rows = _advance_and_observe(
            self._pos, self._vel, u, self.dt, dv, dp, c, cv, self.leaders.offsets, self._d_r, self._detected,
            self._team_offsets, noise, c1, noise1, cv1, pick)
        if not finite:
            self._refuse_u(u)
        pos.flags.writeable = False  # fresh arrays owned here: no copy or check needed
        vel.flags.writeable = False
        self._step = step
        self._pos, self._vel = pos, vel
        self._hold(t, s, sensed)
        return TeamObservation(step=step, t=t, position=self._pos32, velocity=self._vel32, detections=self._detections,
                               detection_counts=self._detection_counts, leader_rows=rows, leader_counts=counts,
                               ahead_t=t1)

    # ---- plant ------------------------------------------------------------
    def _checked_u(self, u) -> np.ndarray:
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.shape != (self.n, 3):
            raise ValueError(f"step_plant: u must be ({self.n}, 3), got {u.shape}")
        return u

    def _refuse_u(self, u: np.ndarray):
        bad = sorted({int(r) for r in np.argwhere(~np.isfinite(u))[:, 0]})
        raise ValueError(f"step_plant: non-finite control for follower(s) {bad} at step {self._step}")

    def step_plant(self, u: np.ndarray) -> None:
        """Advance one dt with u held: p' = v, v' = u + d(t), integrated exactly.

        u: (N, 3) [m/s^2; world]. Non-finite u is refused (ValueError).
        """
        u = self._checked_u(u)
        dv, dp = self._disturbance_sample(self._step)
        finite, pos, vel = _integrate(self._pos, self._vel, u, self.dt, dv, dp)
        if not finite:
            self._refuse_u(u)
        self._step += 1
        # pos and vel are fresh (N, 3) float64 arrays owned here: no copy or check needed
        pos.flags.writeable = False
        vel.flags.writeable = False
        self._pos, self._vel = pos, vel
        self._cache_step = -1
