"""One follower's controller: cyber layer (eq. 2) + physical layer (eqs. 7-10).

The step code every engine runs. It sees only what follower i would see: its
own observation (state, detections, observed leaders) and its G^f neighbours'
consensus messages. No I/O here; engines and transports carry the numbers.

One control step k, in this order (the tick order of every engine):
  1. ``begin(obs)``       -> the ConsensusMessage of exchange 0 to publish
                             (= ``sense(obs)``, own state and detections, then
                             ``prepare(k, t, leaders)``, the cyber layer's input; the
                             lockstep runtime calls ``prepare`` for step k + 1 as soon as
                             step k's command is out, from the leaders' sample sent ahead);
  2. ``exchange(msgs)``   -> the next exchange's message, or None when the step's
                             ``consensus_substeps`` exchanges are done;
  3. ``command()``        -> (u_k, FollowerStatus): the acceleration to hold over
                             [t_k, t_k + h).
"""

from __future__ import annotations

import math
import numpy as np

from agents.consensus import ConsensusEstimator
from agents.funnels import initial_funnel, recovered_funnel, transformed_distance
from agents.leader_filter import make_leader_filter
from agents.tracking import _hold_eps, _reference3, _repulsive, _unit3
from protocol.messages import ConsensusMessage, FollowerObservation, FollowerStatus

__all__ = ["Follower", "FollowerStatus"]


_isfinite = math.isfinite
_exp = math.exp
_sqrt = math.sqrt


def _mean_rows(flat: list) -> list:
    """Mean over the rows of a flat (K, 3) list exactly as numpy's mean(axis=0): 0 + rows in order, / K."""
    k = len(flat) // 3
    if k == 0:
        return [math.nan, math.nan, math.nan]
    s0 = s1 = s2 = 0.0
    for r in range(0, 3 * k, 3):
        s0 += flat[r]
        s1 += flat[r + 1]
        s2 += flat[r + 2]
    return [s0 / k, s1 / k, s2 / k]


class Follower:
    """Follower ``follower`` of ``scenario``: the whole per-agent controller.

    The step runs on Python floats (3-vectors as lists): the observation's arrays
    are read once in :meth:`begin`, and numpy arrays are built only for what
    leaves the follower (messages, command, status).
    """

    def __init__(self, *, scenario, follower: int):
        self.i = follower
        sc = scenario
        self.h = sc.dt
        self.substeps = sc.numerics.consensus_substeps
        self.ratio_max = sc.numerics.funnel_ratio_max
        self.ph = sc.physical
        self.radius = sc.team.radius_m
        self.detection_radius = sc.sensing.detection_radius_m
        self.gap_floor = sc.numerics.repulsion_gap_floor_m
        self.velocity_source = sc.sensing.leader_velocity
        self.estimator = ConsensusEstimator(
            follower=follower,
            neighbors=sc.neighbors[follower],
            cyber=sc.cyber,
            dt=self.h / self.substeps,
            numerics=sc.numerics,
        )
        self.recovery_d = (sc.numerics.distance_recovery, sc.numerics.recovery_ratio)
        self.recovery_v = (sc.numerics.velocity_recovery, sc.numerics.recovery_ratio)
        self.filter = make_leader_filter(sc.sensing.leader_filter, self.h)
        self.rho_d = 0.0
        self.rho_v0 = 0.0
        self.t_v0 = 0.0
        self._vr_prev = [0.0, 0.0, 0.0]  # v_r at the last sample: its step predicts the coming one
        self._eps_v = 0.0  # last eps_v: the warm start of the end-of-hold solve
        self.step_index = -1
        self.obs: FollowerObservation | None = None
        self.exchanges_done = 0
        self._t_cyber = 0.0
        self._leaders_seen = False
        self.estimate_k = np.zeros(3)
        self._pd_k = [0.0, 0.0, 0.0]
        self._z = [0.0, 0.0, 0.0]
        self._zdot = [0.0, 0.0, 0.0]
        self._pos = self._vel = [0.0, 0.0, 0.0]
        self._det: list = []
        self.counters = {
            "distance_breaches": 0,
            "velocity_breaches": 0,
            "contacts": 0,
            "nonfinite_commands": 0,
            "rejected_observations": 0,
        }
        self.peak_ratio = {"distance": 0.0, "velocity": 0.0}
        # step constants, each the value the formula it belongs to would compute
        self._hs = self.h / self.substeps
        self._two_r = 2.0 * self.radius
        self._far_gain = 1.0 / (self.detection_radius - 2.0 * self.radius)  # eq. (8)'s 1/(d_r - 2R)
        self._decay_d = math.exp(-self.ph.lambda_d * self.h)  # eq. (9)'s linear decay over one step
        self._hk_v = self.h * self.ph.k_v  # h k_v of the end-of-hold solve of eq. (10)
        self._measured = self.velocity_source == "measured"

    # -- counters, with the estimator's -----------------------------------------------
    def report(self) -> dict:
        return {**self.counters, "consensus_breaches": self.estimator.breaches,
                "worst_consensus_ratio": self.estimator.worst_ratio,
                "worst_distance_ratio": self.peak_ratio["distance"],
                "worst_velocity_ratio": self.peak_ratio["velocity"]}

    @property
    def z(self) -> np.ndarray:
        """z_i(t_k): filtered average of the observed leaders, (3,) [m; world]."""
        return np.array(self._z, dtype=np.float64)

    @property
    def zdot(self) -> np.ndarray:
        """Its velocity, (3,) [m/s; world]."""
        return np.array(self._zdot, dtype=np.float64)

    # -- tick ------------------------------------------------------------------------
    def _leader_average(self, step: int, lp: list, lv: list):
        y = lp
        filt = self.filter
        if filt is not None:
            if step == 0:
                filt._reset_flat(lp, lv)
            else:
                filt._update_flat(lp, lv)
            y = filt._x1
        v = lv if self._measured else filt._x2
        return _mean_rows(y), _mean_rows(v)

    def begin(self, obs: FollowerObservation) -> ConsensusMessage:
        """Take step k's observation; return exchange 0's message for the G^f neighbours.

        The same as :meth:`sense` then :meth:`prepare` with the observation's leaders.
        """
        self.sense(obs)
        return self.prepare(obs.step, obs.t, obs.leader_positions, obs.leader_velocities)

    def sense(self, obs: FollowerObservation) -> None:
        """The physical layer's inputs of step k: own state and detections.

        A sample that is not finite must not reach the controller: the last good one is kept
        and the rejection counted.
        """
        pos = obs.position.tolist()
        vel = obs.velocity.tolist()
        det = obs.detections.ravel().tolist()
        if all(map(_isfinite, pos + vel + det)):
            self._pos, self._vel, self._det = pos, vel, det
        else:
            self.counters["rejected_observations"] += 1
            if self.obs is None:
                raise ValueError(f"follower {self.i}: first observation is not finite")
        self.obs = obs

    cyber_ahead = True
    """The message of step k depends on the observed leaders and this follower's estimate only
    (not on its own state), so a lockstep transport may :meth:`prepare` it as soon as step
    k - 1's command is out and the leaders' sample of step k is known."""

    def prepare(self, step: int, t: float, leader_positions: np.ndarray,
                leader_velocities: np.ndarray) -> ConsensusMessage:
        """The cyber layer's inputs of step k (the observed leaders); exchange 0's message (eq. 2)."""
        lp = leader_positions.ravel().tolist()
        lv = leader_velocities.ravel().tolist()
        if all(map(_isfinite, lp + lv)):
            self._z, self._zdot = self._leader_average(step, lp, lv)
            self._leaders_seen = True
        else:
            self.counters["rejected_observations"] += 1
            if not self._leaders_seen:
                raise ValueError(f"follower {self.i}: first leader observation is not finite")
        self.step_index = step
        self._t_cyber = t
        est = self.estimator
        if step == 0:
            est.reset(self._z)
        self._pd_k = est._p  # the estimator replaces its list on update, never mutates it
        self.exchanges_done = 0
        msg = est._message(step, self._z, self._zdot)
        self.estimate_k = msg.estimate  # p_i^d(t_k): the array exchange 0 publishes
        return msg

    def exchange(self, received: list[ConsensusMessage]) -> ConsensusMessage | None:
        """Apply one exchange's neighbour messages (ordered as ``estimator.neighbors``)."""
        hs = self._hs
        t = self._t_cyber + self.exchanges_done * hs
        est = self.estimator
        step = self.step_index
        for msg, j in zip(received, est.neighbors):
            if msg.follower != j or msg.step != step:
                raise ValueError(f"follower {self.i}: expected step {step} from {j}, got {msg.step} from {msg.follower}")
        est._update(t, received)
        self.exchanges_done += 1
        if self.exchanges_done == self.substeps:
            return None
        z, zdot = self._z, self._zdot
        tau = self.exchanges_done * hs
        z_sub = [z[0] + zdot[0] * tau, z[1] + zdot[1] * tau, z[2] + zdot[2] * tau]
        return est._message(step, z_sub, zdot)

    def command(self):
        """u_k from eqs. (7)-(10), and the funnel update (9) over the coming step.

        Eq. (10) is evaluated at the end of the hold (docs/discretization.md): the velocity error
        predicted at t_k + h, with v_r advancing by its last step and u held, is put through the
        barrier of rho_v(t_k + h), so a sampled step can never carry the predicted error past the
        funnel, however stiff the barrier is there. As h -> 0 this is eq. (10) at t_k.
        """
        ph, obs, h = self.ph, self.obs, self.h
        if obs is None or obs.step != self.step_index:
            raise RuntimeError(f"follower {self.i}: command() needs sense() and prepare() of the same step")
        t = obs.t
        pd = self._pd_k
        pn = self.estimator._p
        pd_rate = [(pn[0] - pd[0]) / h, (pn[1] - pd[1]) / h, (pn[2] - pd[2]) / h]
        p0, p1, p2 = self._pos
        ud, e_d = _unit3(pd[0] - p0, pd[1] - p1, pd[2] - p2)
        v_col, _, contacts = _repulsive(p0, p1, p2, self._det, self._two_r, self.gap_floor, self._far_gain)
        counters, peak = self.counters, self.peak_ratio
        ratio_max = self.ratio_max
        # v_r's last step predicts its next one, except where v_r jumped for a reason that does not
        # repeat: the first sample, a distance-funnel recovery (eps_d resets), a contact (eq. 8 clamped)
        predict = obs.step != 0
        if contacts:
            counters["contacts"] += contacts
            predict = False
        if obs.step == 0:
            self.rho_d = float(initial_funnel(e_d, ph.rho_d0_gain, ph.rho_d0_offset))
        rho_d = self.rho_d
        r_d = e_d / rho_d
        if r_d > peak["distance"]:
            peak["distance"] = r_d
        if r_d >= ratio_max:
            counters["distance_breaches"] += 1
            self.rho_d = rho_d = float(recovered_funnel(e_d, ph.rho_d0_gain, ph.rho_d0_offset, *self.recovery_d))
            r_d = e_d / rho_d
            predict = False
        eps_d = transformed_distance(r_d)
        v_r = _reference3(eps_d, ud, r_d, rho_d, pd_rate, v_col, ph.k_d, ph.lambda_d, ph.rho_d_inf, ph.eta)
        v0, v1, v2 = self._vel
        w0, w1, w2 = v_r[0] - v0, v_r[1] - v1, v_r[2] - v2
        e_v = _sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if obs.step == 0:
            self.rho_v0 = float(initial_funnel(e_v, ph.rho_v0_gain, ph.rho_v0_offset))
            self.t_v0 = t
        rho_v = (self.rho_v0 - ph.rho_v_inf) * _exp(-ph.lambda_v * (t - self.t_v0)) + ph.rho_v_inf
        r_v = e_v / rho_v
        if r_v > peak["velocity"]:
            peak["velocity"] = r_v
        if r_v >= ratio_max:
            counters["velocity_breaches"] += 1
            self.rho_v0 = float(recovered_funnel(e_v, ph.rho_v0_gain, ph.rho_v0_offset, *self.recovery_v))
            self.t_v0 = t
            rho_v = self.rho_v0
        # eq. (10) at t_k + h: w = (v_r - v)(t_k) + predicted step of v_r; u = k_v eps(e+/rho_v+) w/|w|
        if predict:
            vp = self._vr_prev
            w0 += v_r[0] - vp[0]
            w1 += v_r[1] - vp[1]
            w2 += v_r[2] - vp[2]
        self._vr_prev = v_r
        rho_next = (self.rho_v0 - ph.rho_v_inf) * _exp(-ph.lambda_v * (t + h - self.t_v0)) + ph.rho_v_inf
        uw, wn = _unit3(w0, w1, w2)
        self._eps_v = eps_v = _hold_eps(wn, rho_next, self._hk_v, self._eps_v)
        g = ph.k_v * eps_v
        u = [g * uw[0], g * uw[1], g * uw[2]]
        if not (_isfinite(u[0]) and _isfinite(u[1]) and _isfinite(u[2])):
            counters["nonfinite_commands"] += 1
            u = [0.0, 0.0, 0.0]
            self._eps_v = 0.0
        u = np.array(u, dtype=np.float64)
        status = FollowerStatus(
            estimate=self.estimate_k, leader_average=np.array(self._z, dtype=np.float64), distance_error=e_d,
            distance_funnel=rho_d, velocity_error=e_v, velocity_funnel=rho_v, command=u,
            repulsive_velocity=np.array(v_col, dtype=np.float64),
            consensus_ratio=float(self.estimator.last_ratio_max),
        )
        # eq. (9) over [t, t + h): the linear decay exactly, the relaxation input held
        # (e_d^T v_col summed left to right: numpy's BLAS dot may fuse or reorder, so this differs by rounding)
        decay = self._decay_d
        relax = -ph.gamma * min(0.0, eps_d * (ud[0] * v_col[0] + ud[1] * v_col[1] + ud[2] * v_col[2]))
        self.rho_d = ph.rho_d_inf + (rho_d - ph.rho_d_inf) * decay + relax * (1.0 - decay) / ph.lambda_d
        return u, status
