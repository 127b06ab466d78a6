"""One follower's controller: cyber layer (eq. 2) + physical layer (eqs. 7-10).

It sees only what follower i would see: its own observation (state, detections, observed
leaders) and its G^f neighbours' consensus messages. No I/O here: agents/driver.py advances
it one control period at a time, in the tick order written there, and the engines carry the
numbers. The arithmetic of each step is in compiled kernels: :func:`physical_step` here, a short
composition of the named equations of agents/tracking.py and agents/funnels.py;
:func:`agents.consensus.consensus_step`; the leader filters'. ``NUMBA_DISABLE_JIT=1`` runs the
same source as plain Python (tests/test_engines.py compares the two).
"""

from __future__ import annotations

import math

import numpy as np

from agents.consensus import ESTIMATOR, ConsensusEstimator, exchange_step, message_drift
from agents.funnels import exponential_funnel, funnel_decay, initial_funnel, recovered_funnel, transformed_distance
from agents.jit import kernel, records
from agents.leader_filter import (COMPLEMENTARY, DIFFERENTIATOR, ComplementaryFilter, TrackingDifferentiator,
                                  complementary_average, differentiated_average, filter_start, make_leader_filter,
                                  mean_rows)
from agents.tracking import (TRACKING, distance_funnel_step, end_of_hold_command, reference_velocity,
                             repulsive_velocity, tracking_gains, unit)
from protocol.messages import ConsensusMessage, FollowerStatus

__all__ = ["Follower", "FollowerStatus", "PHYSICAL", "PHYSICAL_STATE", "TICK", "N_OUT", "physical_step", "all_finite",
           "all_finite_rows", "sense_step", "prepare_step", "command_step", "FILTER_NONE", "FILTER_DIFFERENTIATOR",
           "FILTER_COMPLEMENTARY", "SENSED", "REJECTED", "FIRST_REJECTED"]

PHYSICAL_STATE = np.dtype([
    ("rho_d", "f8"),  # rho_i^d over the coming step [m] (eq. 9)
    ("rho_v0", "f8"),  # rho_i^v's rho0 [m/s] ...
    ("t_v0", "f8"),  # ... and t0 [s]
    ("eps_v", "f8"),  # the last end-of-hold eps (the next solve's warm start)
    ("v_r", "f8", (3,)),  # v_r at the last sample [m/s] (its step predicts the coming one)
    ("peak_d", "f8"),  # the largest e_d/rho_d so far
    ("peak_v", "f8"),  # the largest e_v/rho_v so far
    ("distance_breaches", "i8"),
    ("velocity_breaches", "i8"),
    ("contacts", "i8"),
    ("nonfinite_commands", "i8"),
], align=True)
"""The physical layer's state between samples, and its counters."""

PHYSICAL = np.dtype([("gains", TRACKING), ("state", PHYSICAL_STATE)], align=True)
"""A follower's physical layer: its constants (agents.tracking.TRACKING) and its state (one argument: a kernel
call from Python pays ~0.2 us per record it is given)."""

# what a sample reports (physical_step's ``out``, (10,)): u (3), e_d, rho_d, e_v, rho_v, v_col (3)
O_U, O_E_D, O_RHO_D, O_E_V, O_RHO_V, O_VCOL = 0, 3, 4, 5, 6, 7
N_OUT = 10


@kernel
def _finite_rows(a) -> bool:
    """A (K, 3) array all finite."""
    for r in range(a.shape[0]):
        for m in range(3):
            if not math.isfinite(a[r, m]):
                return False
    return True


@kernel
def all_finite(pos, vel, det) -> bool:
    """Own state (3,) (3,) and detections (K, 3) all finite."""
    for m in range(3):
        if not (math.isfinite(pos[m]) and math.isfinite(vel[m])):
            return False
    return _finite_rows(det)


@kernel
def all_finite_rows(a, b) -> bool:
    """Two (K, 3) arrays all finite."""
    return _finite_rows(a) and _finite_rows(b)


@kernel
def physical_step(step, t, pd, pn, pos, vel, det, layer, out) -> None:
    """Eqs. (7)-(10) at sample t_k, and eq. (9) over the coming step: Follower.command's numbers.

    ``pd``, ``pn``: p_i^d at t_k and t_k + h (3,) [m]; ``pos``, ``vel``: own state (3,) [m, m/s];
    ``det``: detections (K, 3) [m]; ``layer``: the follower's :data:`PHYSICAL` record (its state
    updated); ``out`` (10,): u (3) [m/s^2], e_d, rho_d [m], e_v, rho_v [m/s], v_col (3) [m/s].
    """
    g = layer[0].gains
    s = layer[0].state
    h = g.h
    rate = ((pn[0] - pd[0]) / h, (pn[1] - pd[1]) / h, (pn[2] - pd[2]) / h)  # p_dot^d over the step
    unit_d, e_d = unit((pd[0] - pos[0], pd[1] - pos[1], pd[2] - pos[2]))
    v_col, _, contacts = repulsive_velocity(pos, det, g.repulsion)
    # v_r's last step predicts its next one, except where v_r jumped for a reason that does not
    # repeat: the first sample, a distance-funnel recovery (eps_d resets), a contact (eq. 8 clamped)
    predict = step != 0
    if contacts:
        s.contacts += contacts
        predict = False
    if step == 0:
        s.rho_d = initial_funnel(e_d, g.distance)
    rho_d = s.rho_d
    r_d = e_d / rho_d
    if r_d > s.peak_d:
        s.peak_d = r_d
    if r_d >= g.distance.ratio_max:
        s.distance_breaches += 1
        rho_d = recovered_funnel(e_d, g.distance)
        s.rho_d = rho_d
        r_d = e_d / rho_d
        predict = False
    eps_d = transformed_distance(r_d)
    v_r = reference_velocity(eps_d, r_d, rho_d, unit_d, rate, v_col, g)
    w = (v_r[0] - vel[0], v_r[1] - vel[1], v_r[2] - vel[2])
    _, e_v = unit(w)
    if step == 0:
        s.rho_v0 = initial_funnel(e_v, g.velocity)
        s.t_v0 = t
    rho_v = exponential_funnel(s.rho_v0, funnel_decay(t - s.t_v0, g.velocity), g.velocity)
    r_v = e_v / rho_v
    if r_v > s.peak_v:
        s.peak_v = r_v
    if r_v >= g.velocity.ratio_max:
        s.velocity_breaches += 1
        s.rho_v0 = recovered_funnel(e_v, g.velocity)
        s.t_v0 = t
        rho_v = s.rho_v0
    # eq. (10) at t_k + h: w = (v_r - v)(t_k) + the predicted step of v_r
    if predict:
        w = (w[0] + (v_r[0] - s.v_r[0]), w[1] + (v_r[1] - s.v_r[1]), w[2] + (v_r[2] - s.v_r[2]))
    s.v_r[0] = v_r[0]
    s.v_r[1] = v_r[1]
    s.v_r[2] = v_r[2]
    rho_next = exponential_funnel(s.rho_v0, funnel_decay(t + h - s.t_v0, g.velocity), g.velocity)
    u, eps_v = end_of_hold_command(w, rho_next, s.eps_v, g)
    s.eps_v = eps_v
    if not (math.isfinite(u[0]) and math.isfinite(u[1]) and math.isfinite(u[2])):
        s.nonfinite_commands += 1
        u = (0.0, 0.0, 0.0)
        s.eps_v = 0.0
    out[0] = u[0]
    out[1] = u[1]
    out[2] = u[2]
    out[O_E_D] = e_d
    out[O_RHO_D] = rho_d
    out[O_E_V] = e_v
    out[O_RHO_V] = rho_v
    out[O_VCOL] = v_col[0]
    out[O_VCOL + 1] = v_col[1]
    out[O_VCOL + 2] = v_col[2]
    # (e_d^T v_col summed left to right: numpy's BLAS dot may fuse or reorder, so this differs by rounding)
    s.rho_d = distance_funnel_step(rho_d, eps_d, unit_d, v_col, g)


TICK = np.dtype([
    ("pd_k", "f8", (3,)),  # p_i^d(t_k) of the prepared step: its message's estimate, eq. (7)'s p_i^d [m]
    ("z", "f8", (3,)),  # z_i(t_k) of the prepared step [m] ...
    ("zdot", "f8", (3,)),  # ... and z_dot_i [m/s]
    ("status_pd", "f8", (3,)),  # p_i^d(t_k) and z_i(t_k) of the last command, for its status
    ("status_z", "f8", (3,)),
    ("t_cyber", "f8"),  # t_k of the prepared step [s]
    ("sensed_t", "f8"),  # t_k of the last sample [s]
    ("sensed_step", "i8"),  # the last sample's step (-1: none)
    ("prepared", "i8"),  # the step of the last prepare (-1: none)
    ("n_det", "i8"),  # detections in the last good sample (rows 2.. of the follower's ``sensed``)
    ("rejected", "i8"),  # rejected observations (own state or leaders not finite)
    ("leaders_seen", "?"),  # a finite leader observation came
], align=True)
"""A follower's tick between the driver's calls (agents/driver.py): what sense and prepare left for command."""

FILTER_NONE, FILTER_DIFFERENTIATOR, FILTER_COMPLEMENTARY = 0, 1, 2
"""The leader filter (Remark 2): none (the raw average), the tracking differentiator, the complementary filter."""

SENSED, REJECTED, FIRST_REJECTED = 0, 1, 2
"""What :func:`sense_step` and :func:`prepare_step` return: taken; not finite (counted, the last good sample
kept); not finite and nothing good before (the follower cannot go on)."""


@kernel(inline=True)
def sense_step(step, t, pos, vel, det, tick, sensed) -> int:
    """Follower.sense: own position, velocity (3,) and detections (K, 3) into rows 0, 1, 2.. of ``sensed``
    if they are finite (and fit), else counted in ``tick`` (:data:`TICK`) and the last good sample kept."""
    s = tick[0]
    code = SENSED
    n = det.shape[0]
    if all_finite(pos, vel, det) and n + 2 <= sensed.shape[0]:
        for m in range(3):
            sensed[0, m] = pos[m]
            sensed[1, m] = vel[m]
        for r in range(n):
            for m in range(3):
                sensed[2 + r, m] = det[r, m]
        s.n_det = n
    else:
        s.rejected += 1
        code = FIRST_REJECTED if s.sensed_step < 0 else REJECTED
    s.sensed_step = step
    s.sensed_t = t
    return code


@kernel(inline=True)
def prepare_step(step, t, lp, lv, tick, estimator, kind, td_gains, cf_gains, x1, x2, h, drift_decay) -> int:
    """Follower.prepare: z_i, z_dot_i of step k from the observed leaders ``lp``, ``lv`` (L, 3) (their mean, or
    the ``kind`` of leader filter's step on its flat state ``x1``, ``x2`` (3 L,), started at step 0), and the
    message's D_i (:func:`agents.consensus.message_drift`) into ``estimator`` (:data:`ESTIMATOR`; p_i^d(0) = z_i at
    step 0). Leaders not finite (or not the filter's count) are counted in ``tick`` and the last z_i kept."""
    s = tick[0]
    code = SENSED
    if all_finite_rows(lp, lv) and (kind == FILTER_NONE or 3 * lp.shape[0] == x1.shape[0] == x2.shape[0]):
        if kind == FILTER_NONE:
            zi, zdi = mean_rows(lp.ravel()), mean_rows(lv.ravel())
        elif step == 0:
            zi, zdi = filter_start(lp, lv, x1, x2, td_gains[0].measured if kind == FILTER_DIFFERENTIATOR
                                   else cf_gains[0].measured)
        elif kind == FILTER_DIFFERENTIATOR:
            zi, zdi = differentiated_average(lp, lv, x1, x2, td_gains)
        else:
            zi, zdi = complementary_average(lp, lv, x1, x2, cf_gains)
        s.z[0], s.z[1], s.z[2] = zi
        s.zdot[0], s.zdot[1], s.zdot[2] = zdi
        s.leaders_seen = True
    else:
        s.rejected += 1
        if not s.leaders_seen:
            return FIRST_REJECTED
        code = REJECTED
    s.prepared = step
    s.t_cyber = t
    e = estimator[0]
    if step == 0:  # p_i^d(0) = z_i(0); the funnels are sized at the first exchange
        for m in range(3):
            e.p[m] = s.z[m]
        e.initialised = False
    for m in range(3):
        s.pd_k[m] = e.p[m]
    message_drift(estimator, s.z, s.zdot, h, drift_decay)
    return code


@kernel(inline=True)
def command_step(tick, estimator, layer, sensed, out) -> bool:
    """Follower.command: :func:`physical_step` at the last sample (``sensed``'s rows) from p_i^d(t_k) and the
    exchange's p_i^d(t_k + h) (``estimator``'s); False (nothing done) unless sense and prepare were of one step."""
    s = tick[0]
    if s.sensed_step != s.prepared:
        return False
    physical_step(s.sensed_step, s.sensed_t, s.pd_k, estimator[0].p, sensed[0], sensed[1], sensed[2:2 + s.n_det],
                  layer, out)
    for m in range(3):
        s.status_pd[m] = s.pd_k[m]
        s.status_z[m] = s.z[m]
    return True

_kernels_loaded = False


def _load_kernels(f) -> None:
    """Load (or compile) the step kernels once per process, on scratch copies of ``f``'s state.

    Numba compiles a kernel at its first call; from the on-disk cache loading still takes tens of
    milliseconds, which belong to start-up, not to the first step of a run.
    """
    global _kernels_loaded
    if _kernels_loaded:
        return
    z3, rows = np.zeros(3), np.zeros((1, 3))
    tick, est, sensed = f._tick.copy(), f.estimator.state.copy(), f._sensed.copy()
    sense_step(0, 0.0, z3, z3, np.zeros((0, 3)), tick, sensed)
    prepare_step(0, 0.0, rows, rows, tick, est, f._kind, f._td_gains, f._cf_gains, f._x1.copy(), f._x2.copy(),
                 1.0, 0.0)
    e = f.estimator
    d = len(e.neighbors)
    exchange_step(0.0, est, np.zeros((d, 3)), np.zeros((d, 3)), np.ones(d), e._edges.copy(), e.gains)
    command_step(tick, est, f._layer.copy(), sensed, np.zeros(N_OUT))
    _kernels_loaded = True


class Follower:
    """Follower ``follower`` of ``scenario``: the whole per-agent controller.

    The step surface of agents/driver.py (``sense``, ``prepare``, ``exchange``, ``command``,
    ``status``, ``status_values``, ``report``): each method one compiled kernel (agents.jit) over the
    follower's records, which hold all of its state: ``_tick`` (:data:`TICK`), the estimator's
    (:data:`agents.consensus.ESTIMATOR` and its edges), ``_layer`` (:data:`PHYSICAL`: the gains, built once
    from the scenario, and the state), the leader filter's ``_x1``, ``_x2`` and the last good sample
    ``_sensed``; the methods only move numbers in and out. agents/lockstep.py runs the same kernels in one call.
    """

    def __init__(self, *, scenario, follower: int):
        self.i = follower
        sc = scenario
        self.h = sc.dt
        self.estimator = ConsensusEstimator(
            follower=follower,
            neighbors=sc.neighbors[follower],
            cyber=sc.cyber,
            dt=self.h,
            numerics=sc.numerics,
        )
        self.filter = filt = make_leader_filter(sc.sensing, self.h)
        self._kind = {TrackingDifferentiator: FILTER_DIFFERENTIATOR, ComplementaryFilter: FILTER_COMPLEMENTARY}.get(
            type(filt), FILTER_NONE)
        self._td_gains = filt.gains if self._kind == FILTER_DIFFERENTIATOR else records(DIFFERENTIATOR)
        self._cf_gains = filt.gains if self._kind == FILTER_COMPLEMENTARY else records(COMPLEMENTARY)
        observed = 3 * len(sc.leader_sets[follower])
        self._x1, self._x2 = np.zeros(observed), np.zeros(observed)  # the filter's state, leader-major
        if filt is not None:
            filt.x1, filt.x2 = self._x1, self._x2
        self.received = self.estimator.received
        self._tick = records(TICK)
        tick = self._tick.view(np.ndarray)  # views of its fields: a record's field costs ~0.4 us a read
        tick["sensed_step"] = tick["prepared"] = -1
        self._pd_k, self._status_pd, self._status_z = tick["pd_k"][0], tick["status_pd"][0], tick["status_z"][0]
        self._prepared, self._t_cyber, self._rejected = tick["prepared"], tick["t_cyber"], tick["rejected"]
        self._sensed = np.zeros((2 + max(sc.team.followers + sc.team.leaders - 1, 0), 3))
        self._layer = records(PHYSICAL)
        self._layer["gains"] = tracking_gains(sc)
        self._state = self._layer.view(np.ndarray)["state"]  # a view: reading a recarray's record costs ~5 us
        self._out = np.zeros(N_OUT)
        _load_kernels(self)

    @property
    def prepared(self) -> int:
        """The step of the last :meth:`prepare` (-1: none)."""
        return int(self._prepared[0])

    @property
    def estimate_k(self) -> np.ndarray:
        """p_i^d(t_k) of the prepared step (3,) [m]."""
        return self._pd_k.copy()

    # -- counters, with the estimator's -----------------------------------------------
    def report(self) -> dict:
        s = dict(zip(PHYSICAL_STATE.names, self._state.item()))  # Python numbers, one call
        e = dict(zip(ESTIMATOR.names, self.estimator.state.view(np.ndarray).item()))
        return {"distance_breaches": s["distance_breaches"], "velocity_breaches": s["velocity_breaches"],
                "contacts": s["contacts"], "nonfinite_commands": s["nonfinite_commands"],
                "rejected_observations": int(self._rejected[0]), "consensus_breaches": e["breaches"],
                "worst_consensus_ratio": e["worst_ratio"], "worst_distance_ratio": s["peak_d"],
                "worst_velocity_ratio": s["peak_v"]}

    # -- tick ------------------------------------------------------------------------
    def sense(self, step: int, t: float, position: np.ndarray, velocity: np.ndarray,
              detections: np.ndarray) -> None:
        """The physical layer's inputs of step k: own position, velocity (3,) and detections (K, 3).

        A sample that is not finite must not reach the controller: the last good one is kept
        and the rejection counted.
        """
        if detections.shape[0] + 2 > self._sensed.shape[0]:
            self._sensed = np.concatenate((self._sensed, np.zeros((detections.shape[0] + 2 - len(self._sensed), 3))))
        if sense_step(step, t, position, velocity, detections, self._tick, self._sensed) == FIRST_REJECTED:
            raise ValueError(f"follower {self.i}: first observation is not finite")

    cyber_ahead = True
    """The message of step k depends on the observed leaders and this follower's estimate only
    (not on its own state), so a lockstep transport may :meth:`prepare` it as soon as step
    k - 1's command is out and the leaders' sample of step k is known."""

    def prepare(self, step: int, t: float, leader_positions: np.ndarray,
                leader_velocities: np.ndarray) -> ConsensusMessage:
        """The cyber layer's inputs of step k (the observed leaders, (L, 3) each); its message (eq. 2)."""
        lp, lv = leader_positions, leader_velocities
        if step == 0 and self._kind != FILTER_NONE and 3 * lp.shape[0] != self._x1.shape[0]:
            self._x1, self._x2 = np.zeros(lp.size), np.zeros(lp.size)  # the filter starts from what it sees
            self.filter.x1, self.filter.x2 = self._x1, self._x2
        est = self.estimator
        if prepare_step(step, t, lp, lv, self._tick, est.state, self._kind, self._td_gains, self._cf_gains,
                        self._x1, self._x2, est._h, est._drift_decay) == FIRST_REJECTED:
            raise ValueError(f"follower {self.i}: first leader observation is not finite")
        return self.message()

    def message(self) -> ConsensusMessage:
        """The message of the prepared step (new arrays)."""
        est = self.estimator
        return ConsensusMessage(follower=self.i, step=int(self._prepared[0]), estimate=self._pd_k.copy(),
                                drift=est._drift.copy(), degree=len(est.neighbors))

    def exchange(self) -> None:
        """Eq. (2) over the step, from the neighbours' messages of step k in :attr:`received`
        (written by the link, ``estimator.neighbors`` order; the link checked who sent them)."""
        self.estimator._update_arrays(self._t_cyber[0])

    def command(self) -> np.ndarray:
        """u_k from eqs. (7)-(10), and the funnel update (9) over the coming step; (3,), overwritten
        by the next command.

        Eq. (10) is evaluated at the end of the hold (docs/discretization.md): the velocity error
        predicted at t_k + h, with v_r advancing by its last step and u held, is put through the
        barrier of rho_v(t_k + h), so a sampled step can never carry the predicted error past the
        funnel, however stiff the barrier is there. As h -> 0 this is eq. (10) at t_k.
        """
        if not command_step(self._tick, self.estimator.state, self._layer, self._sensed, self._out):
            raise RuntimeError(f"follower {self.i}: command() needs sense() and prepare() of the same step")
        return self._out[0:3]

    def status(self) -> FollowerStatus:
        """The FollowerStatus of the last :meth:`command` (new arrays, not views of its buffer)."""
        return FollowerStatus.from_values(self.status_values())

    def status_values(self) -> list:
        """The numbers of ``status().values()`` without the object (the wire's STATUS order)."""
        o = self._out.tolist()
        return [*self._status_pd.tolist(), *self._status_z.tolist(), o[O_E_D], o[O_RHO_D], o[O_E_V], o[O_RHO_V],
                *o[0:3], *o[O_VCOL:O_VCOL + 3], float(self.estimator._last_ratio_max[0])]
