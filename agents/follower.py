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

import copy
import math

import numpy as np

from agents.consensus import ConsensusEstimator, consensus_step
from agents.funnels import exponential_funnel, funnel_decay, initial_funnel, recovered_funnel, transformed_distance
from agents.jit import kernel, records
from agents.leader_filter import leader_average, make_leader_filter
from agents.tracking import (TRACKING, distance_funnel_step, end_of_hold_command, reference_velocity,
                             repulsive_velocity, tracking_gains, unit)
from protocol.messages import ConsensusMessage, FollowerStatus

__all__ = ["Follower", "FollowerStatus", "PHYSICAL", "PHYSICAL_STATE", "N_OUT", "physical_step", "all_finite",
           "all_finite_rows"]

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
_O_U, _O_E_D, _O_RHO_D, _O_E_V, _O_RHO_V, _O_VCOL = 0, 3, 4, 5, 6, 7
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
    out[_O_E_D] = e_d
    out[_O_RHO_D] = rho_d
    out[_O_E_V] = e_v
    out[_O_RHO_V] = rho_v
    out[_O_VCOL] = v_col[0]
    out[_O_VCOL + 1] = v_col[1]
    out[_O_VCOL + 2] = v_col[2]
    # (e_d^T v_col summed left to right: numpy's BLAS dot may fuse or reorder, so this differs by rounding)
    s.rho_d = distance_funnel_step(rho_d, eps_d, unit_d, v_col, g)


_kernels_loaded = False


def _load_kernels(f) -> None:
    """Load (or compile) the step kernels once per process, on scratch copies of ``f``'s state.

    Numba compiles a kernel at its first call; from the on-disk cache loading still takes tens of
    milliseconds, which belong to start-up, not to the first step of a run.
    """
    global _kernels_loaded
    if _kernels_loaded:
        return
    z3 = np.zeros(3)
    all_finite(z3, z3, np.zeros((0, 3)))
    physical_step(0, 0.0, np.ones(3), z3, z3, z3, np.ones((1, 3)), f._layer.copy(), np.zeros(N_OUT))
    est = f.estimator
    d = len(est.neighbors)
    consensus_step(0.0, z3, z3, np.zeros((d, 3)), np.zeros((d, 3)), np.ones(d), est._edges.copy(), False, est.gains)
    rows = np.zeros((1, 3))
    all_finite_rows(rows, rows)
    if f.filter is not None:
        scratch = copy.copy(f.filter)
        scratch.reset(rows, rows)
        scratch.average(rows, rows)
    _kernels_loaded = True


class Follower:
    """Follower ``follower`` of ``scenario``: the whole per-agent controller.

    The step surface of agents/driver.py (``sense``, ``prepare``, ``exchange``, ``command``,
    ``status``, ``status_values``, ``report``). The step's arithmetic runs in compiled kernels
    (agents.jit) over the record ``_layer`` (:data:`PHYSICAL`: the gains, built once from the
    scenario, and the state) and the estimator's; the methods
    only move numbers in and out.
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
        self.filter = make_leader_filter(sc.sensing, self.h)
        self.received = self.estimator.received
        self.prepared = -1
        """The step of the last :meth:`prepare` (-1: none)."""
        self._sensed_step = -1
        self._sensed_t = 0.0
        self._t_cyber = 0.0
        self._leaders_seen = False
        self.estimate_k = np.zeros(3)
        self._status_pd = self.estimate_k  # p_i^d(t_k) and z_i(t_k) of the last command, for its status
        self._status_z = [0.0, 0.0, 0.0]
        self._pd_k = np.zeros(3)
        self._z = [0.0, 0.0, 0.0]
        self._zdot = [0.0, 0.0, 0.0]
        self._pos = self._vel = np.zeros(3)
        self._det = np.zeros((0, 3))
        self.counters = {"rejected_observations": 0}
        self._layer = records(PHYSICAL)
        self._layer["gains"] = tracking_gains(sc)
        self._state = self._layer.view(np.ndarray)["state"]  # a view: reading a recarray's record costs ~5 us
        self._out = np.zeros(N_OUT)
        _load_kernels(self)

    # -- counters, with the estimator's -----------------------------------------------
    def report(self) -> dict:
        s = dict(zip(PHYSICAL_STATE.names, self._state.item()))  # Python numbers, one call
        est = self.estimator
        return {"distance_breaches": s["distance_breaches"], "velocity_breaches": s["velocity_breaches"],
                "contacts": s["contacts"], "nonfinite_commands": s["nonfinite_commands"], **self.counters,
                "consensus_breaches": est.breaches, "worst_consensus_ratio": est.worst_ratio,
                "worst_distance_ratio": s["peak_d"], "worst_velocity_ratio": s["peak_v"]}

    # -- tick ------------------------------------------------------------------------
    def sense(self, step: int, t: float, position: np.ndarray, velocity: np.ndarray,
              detections: np.ndarray) -> None:
        """The physical layer's inputs of step k: own position, velocity (3,) and detections (K, 3).

        A sample that is not finite must not reach the controller: the last good one is kept
        and the rejection counted.
        """
        if all_finite(position, velocity, detections):
            self._pos, self._vel, self._det = position, velocity, detections
        else:
            self.counters["rejected_observations"] += 1
            if self._sensed_step < 0:
                raise ValueError(f"follower {self.i}: first observation is not finite")
        self._sensed_step = step
        self._sensed_t = t

    cyber_ahead = True
    """The message of step k depends on the observed leaders and this follower's estimate only
    (not on its own state), so a lockstep transport may :meth:`prepare` it as soon as step
    k - 1's command is out and the leaders' sample of step k is known."""

    def prepare(self, step: int, t: float, leader_positions: np.ndarray,
                leader_velocities: np.ndarray) -> ConsensusMessage:
        """The cyber layer's inputs of step k (the observed leaders, (L, 3) each); its message (eq. 2)."""
        lp, lv = leader_positions, leader_velocities
        if all_finite_rows(lp, lv):
            self._z, self._zdot = leader_average(self.filter, step, lp, lv)
            self._leaders_seen = True
        else:
            self.counters["rejected_observations"] += 1
            if not self._leaders_seen:
                raise ValueError(f"follower {self.i}: first leader observation is not finite")
        self.prepared = step
        self._t_cyber = t
        est = self.estimator
        if step == 0:
            est.reset(self._z)
        self._pd_k = est._p  # the estimator replaces its list on update, never mutates it
        msg = est._message(step, self._z, self._zdot)
        self.estimate_k = msg.estimate  # p_i^d(t_k): the array the message carries
        return msg

    def exchange(self) -> None:
        """Eq. (2) over the step, from the neighbours' messages of step k in :attr:`received`
        (written by the link, ``estimator.neighbors`` order; the link checked who sent them)."""
        self.estimator._update_arrays(self._t_cyber)

    def command(self) -> np.ndarray:
        """u_k from eqs. (7)-(10), and the funnel update (9) over the coming step; (3,), overwritten
        by the next command.

        Eq. (10) is evaluated at the end of the hold (docs/discretization.md): the velocity error
        predicted at t_k + h, with v_r advancing by its last step and u held, is put through the
        barrier of rho_v(t_k + h), so a sampled step can never carry the predicted error past the
        funnel, however stiff the barrier is there. As h -> 0 this is eq. (10) at t_k.
        """
        if self._sensed_step != self.prepared:
            raise RuntimeError(f"follower {self.i}: command() needs sense() and prepare() of the same step")
        out = self._out
        physical_step(self._sensed_step, self._sensed_t, self._pd_k, self.estimator._p, self._pos, self._vel,
                      self._det, self._layer, out)
        self._status_pd, self._status_z = self.estimate_k, self._z
        return out[0:3]

    def status(self) -> FollowerStatus:
        """The FollowerStatus of the last :meth:`command` (new arrays, not views of its buffer)."""
        return FollowerStatus.from_values(self.status_values())

    def status_values(self) -> list:
        """The numbers of ``status().values()`` without the object (the wire's STATUS order)."""
        o = self._out.tolist()
        return [*self._status_pd.tolist(), *self._status_z, o[_O_E_D], o[_O_RHO_D], o[_O_E_V], o[_O_RHO_V],
                *o[0:3], *o[_O_VCOL:_O_VCOL + 3], float(self.estimator.last_ratio_max)]
