"""One follower's controller: cyber layer (eq. 2) + physical layer (eqs. 7-10).

It sees only what follower i would see: its own observation (state, detections, observed
leaders) and its G^f neighbours' consensus messages. No I/O here: agents/driver.py advances
it one control period at a time, in the tick order written there, and the engines carry the
numbers. The arithmetic of each step is in compiled kernels (``_physical_command`` here,
``_consensus_update`` in agents/consensus.py, the leader filters'); ``NUMBA_DISABLE_JIT=1``
runs the same source as plain Python (tests/test_engines.py compares the two).
"""

from __future__ import annotations

import math
import numpy as np

from agents._jit import kernel
from agents.consensus import ConsensusEstimator, _consensus_update
from agents.funnels import initial_width, recovered_width, transformed_scalar
from agents.leader_filter import KIND_COMPLEMENTARY, complementary_step, differentiator_step, make_leader_filter
from agents.tracking import _hold_eps, _reference_gain, _repulsive, _unit3
from protocol.messages import ConsensusMessage, FollowerStatus

__all__ = ["Follower", "FollowerStatus"]




# The physical layer's state between samples (Follower._phys), its constants (Follower._prm_phys), its
# counters (Follower._cnt) and what a sample reports (_physical_command's ``out``): index names.
_RHO_D, _RHO_V0, _T_V0, _EPS_V, _VR, _PEAK_D, _PEAK_V = 0, 1, 2, 3, 4, 7, 8  # _VR: v_r at the last sample (3)
_N_PHYS = 9
_C_DIST, _C_VEL, _C_CONTACT, _C_NONFINITE = 0, 1, 2, 3
_O_U, _O_E_D, _O_RHO_D, _O_E_V, _O_RHO_V, _O_VCOL = 0, 3, 4, 5, 6, 7  # _O_U and _O_VCOL: 3 each
_N_OUT = 10


@kernel
def _finite_rows(a) -> bool:
    """A (K, 3) array all finite."""
    for r in range(a.shape[0]):
        for m in range(3):
            if not math.isfinite(a[r, m]):
                return False
    return True


@kernel
def _all_finite(pos, vel, det) -> bool:
    """Own state (3,) (3,) and detections (K, 3) all finite."""
    for m in range(3):
        if not (math.isfinite(pos[m]) and math.isfinite(vel[m])):
            return False
    return _finite_rows(det)


@kernel
def _all_finite_rows(a, b) -> bool:
    """Two (K, 3) arrays all finite."""
    return _finite_rows(a) and _finite_rows(b)


@kernel
def _mean_rows(x) -> tuple[float, float, float]:
    """Mean over the rows of a flat (K, 3) array exactly as numpy's mean(axis=0): 0 + rows in order, / K."""
    k = x.shape[0] // 3
    if k == 0:
        return math.nan, math.nan, math.nan
    s0 = s1 = s2 = 0.0
    for r in range(0, 3 * k, 3):
        s0 += x[r]
        s1 += x[r + 1]
        s2 += x[r + 2]
    return s0 / k, s1 / k, s2 / k


@kernel
def _filtered_average(kind, lp, lv, x1, x2, c, measured):
    """One step of the leader filter (in place on x1, x2), then z_i and zdot_i: (z (3), zdot (3))."""
    if kind == KIND_COMPLEMENTARY:
        complementary_step(lp, lv, x1, x2, c)
    else:
        differentiator_step(lp, x1, x2, c)
    z0, z1, z2 = _mean_rows(x1)
    if measured:
        zd0, zd1, zd2 = _mean_rows(lv.ravel())
    else:
        zd0, zd1, zd2 = _mean_rows(x2)
    return z0, z1, z2, zd0, zd1, zd2


@kernel
def _physical_command(step, t, h, pd, pn, pos, vel, det, st, prm, cnt, out):
    """Eqs. (7)-(10) at sample t_k, and eq. (9) over the coming step: Follower.command's numbers.

    pd, pn: p_i^d at t_k and t_k + h (3,); pos, vel: own state (3,); det: detections (K, 3);
    st, cnt updated in place; out: u (3), e_d, rho_d, e_v, rho_v, v_col (3).
    """
    (ratio_max, d0_gain, d0_offset, k_d, lambda_d, rho_d_inf, eta, v0_gain, v0_offset, rho_v_inf, lambda_v,
     k_v, gamma, two_r, gap_floor, far_gain, decay, hk_v, recovery_ratio) = (
        prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7], prm[8], prm[9], prm[10], prm[11],
        prm[12], prm[13], prm[14], prm[15], prm[16], prm[17], prm[20])
    d_widen = prm[18] != 0.0
    v_widen = prm[19] != 0.0
    r0 = (pn[0] - pd[0]) / h
    r1 = (pn[1] - pd[1]) / h
    r2 = (pn[2] - pd[2]) / h
    p0, p1, p2 = pos[0], pos[1], pos[2]
    ud0, ud1, ud2, e_d = _unit3(pd[0] - p0, pd[1] - p1, pd[2] - p2)
    c0, c1, c2, _, contacts = _repulsive(p0, p1, p2, det, two_r, gap_floor, far_gain)
    # v_r's last step predicts its next one, except where v_r jumped for a reason that does not
    # repeat: the first sample, a distance-funnel recovery (eps_d resets), a contact (eq. 8 clamped)
    predict = step != 0
    if contacts:
        cnt[_C_CONTACT] += contacts
        predict = False
    if step == 0:
        st[_RHO_D] = initial_width(e_d, d0_gain, d0_offset)  # Table 1's rho(0)
    rho_d = st[_RHO_D]
    r_d = e_d / rho_d
    if r_d > st[_PEAK_D]:
        st[_PEAK_D] = r_d
    if r_d >= ratio_max:
        cnt[_C_DIST] += 1
        rho_d = recovered_width(e_d, d0_gain, d0_offset, d_widen, recovery_ratio)
        st[_RHO_D] = rho_d
        r_d = e_d / rho_d
        predict = False
    eps_d = transformed_scalar(r_d)
    s = _reference_gain(eps_d, r_d, rho_d, k_d, lambda_d, rho_d_inf)
    vr0 = s * ud0 + r0 + eta * c0
    vr1 = s * ud1 + r1 + eta * c1
    vr2 = s * ud2 + r2 + eta * c2
    w0 = vr0 - vel[0]
    w1 = vr1 - vel[1]
    w2 = vr2 - vel[2]
    e_v = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if step == 0:
        st[_RHO_V0] = initial_width(e_v, v0_gain, v0_offset)
        st[_T_V0] = t
    rho_v = (st[_RHO_V0] - rho_v_inf) * math.exp(-lambda_v * (t - st[_T_V0])) + rho_v_inf
    r_v = e_v / rho_v
    if r_v > st[_PEAK_V]:
        st[_PEAK_V] = r_v
    if r_v >= ratio_max:
        cnt[_C_VEL] += 1
        st[_RHO_V0] = recovered_width(e_v, v0_gain, v0_offset, v_widen, recovery_ratio)
        st[_T_V0] = t
        rho_v = st[_RHO_V0]
    # eq. (10) at t_k + h: w = (v_r - v)(t_k) + predicted step of v_r; u = k_v eps(e+/rho_v+) w/|w|
    if predict:
        w0 += vr0 - st[_VR]
        w1 += vr1 - st[_VR + 1]
        w2 += vr2 - st[_VR + 2]
    st[_VR] = vr0
    st[_VR + 1] = vr1
    st[_VR + 2] = vr2
    rho_next = (st[_RHO_V0] - rho_v_inf) * math.exp(-lambda_v * (t + h - st[_T_V0])) + rho_v_inf
    uw0, uw1, uw2, wn = _unit3(w0, w1, w2)
    eps_v = _hold_eps(wn, rho_next, hk_v, st[_EPS_V])
    st[_EPS_V] = eps_v
    g = k_v * eps_v
    u0 = g * uw0
    u1 = g * uw1
    u2 = g * uw2
    if not (math.isfinite(u0) and math.isfinite(u1) and math.isfinite(u2)):
        cnt[_C_NONFINITE] += 1
        u0 = u1 = u2 = 0.0
        st[_EPS_V] = 0.0
    out[0] = u0
    out[1] = u1
    out[2] = u2
    out[_O_E_D] = e_d
    out[_O_RHO_D] = rho_d
    out[_O_E_V] = e_v
    out[_O_RHO_V] = rho_v
    out[_O_VCOL] = c0
    out[_O_VCOL + 1] = c1
    out[_O_VCOL + 2] = c2
    # eq. (9) over [t, t + h): the linear decay exactly, the relaxation input held
    # (e_d^T v_col summed left to right: numpy's BLAS dot may fuse or reorder, so this differs by rounding)
    push = eps_d * (ud0 * c0 + ud1 * c1 + ud2 * c2)
    relax = -gamma * (push if push < 0.0 else 0.0)  # min(0, push), as Python's min(0.0, push)
    st[_RHO_D] = rho_d_inf + (rho_d - rho_d_inf) * decay + relax * (1.0 - decay) / lambda_d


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
    _all_finite(z3, z3, np.zeros((0, 3)))
    _physical_command(0, 0.0, f.h, np.ones(3), z3, z3, z3, np.ones((1, 3)), f._phys.copy(), f._prm_phys,
                      f._cnt.copy(), np.zeros(_N_OUT))
    est = f.estimator
    d = est._orient.shape[0]
    _consensus_update(0.0, z3, z3, np.zeros((d, 3)), np.zeros((d, 3)), np.ones(d), est._orient,
                      est._edges.copy(), False, est._prm)
    rows = np.zeros((1, 3))
    _all_finite_rows(rows, rows)
    filt = f.filter
    if filt is not None:
        _filtered_average(filt._kind, rows, rows, np.zeros(3), np.zeros(3), filt._c, f._measured)
    _kernels_loaded = True


class Follower:
    """Follower ``follower`` of ``scenario``: the whole per-agent controller.

    The step surface of agents/driver.py (``sense``, ``prepare``, ``exchange``, ``command``,
    ``status``, ``status_values``, ``report``). The step's arithmetic runs in compiled kernels
    (agents._jit) over the state arrays ``_phys``, ``_cnt`` and the estimator's; the methods
    only move numbers in and out.
    """

    def __init__(self, *, scenario, follower: int):
        self.i = follower
        sc = scenario
        self.h = sc.dt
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
            dt=self.h,
            numerics=sc.numerics,
        )
        self.recovery_d = (sc.numerics.distance_recovery, sc.numerics.recovery_ratio)
        self.recovery_v = (sc.numerics.velocity_recovery, sc.numerics.recovery_ratio)
        self.filter = make_leader_filter(sc.sensing.leader_filter, self.h)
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
        ph = self.ph
        # rho_d, rho_v(0), t_v0, eps_v (the warm start of the end-of-hold solve), v_r at the last sample
        # (its step predicts the coming one), the peak e/rho of the two funnels
        self._phys = np.zeros(_N_PHYS)
        self._cnt = np.zeros(4, dtype=np.int64)  # distance and velocity breaches, contacts, nonfinite commands
        self._out = np.zeros(_N_OUT)
        # the constants, each the value the formula it belongs to would compute
        self._prm_phys = np.array([
            self.ratio_max, ph.rho_d0_gain, ph.rho_d0_offset, ph.k_d, ph.lambda_d, ph.rho_d_inf, ph.eta,
            ph.rho_v0_gain, ph.rho_v0_offset, ph.rho_v_inf, ph.lambda_v, ph.k_v, ph.gamma,
            2.0 * self.radius, self.gap_floor,
            1.0 / (self.detection_radius - 2.0 * self.radius),  # eq. (8)'s 1/(d_r - 2R)
            math.exp(-ph.lambda_d * self.h),  # eq. (9)'s linear decay over one step
            self.h * ph.k_v,  # h k_v of the end-of-hold solve of eq. (10)
            1.0 if self.recovery_d[0] == "widen" else 0.0, 1.0 if self.recovery_v[0] == "widen" else 0.0,
            sc.numerics.recovery_ratio], dtype=np.float64)
        self._measured = self.velocity_source == "measured"
        _load_kernels(self)

    # -- counters, with the estimator's -----------------------------------------------
    def report(self) -> dict:
        c = self._cnt.tolist()
        ph = self._phys
        return {"distance_breaches": c[_C_DIST], "velocity_breaches": c[_C_VEL], "contacts": c[_C_CONTACT],
                "nonfinite_commands": c[_C_NONFINITE], **self.counters,
                "consensus_breaches": self.estimator.breaches,
                "worst_consensus_ratio": self.estimator.worst_ratio,
                "worst_distance_ratio": float(ph[_PEAK_D]), "worst_velocity_ratio": float(ph[_PEAK_V])}

    # -- tick ------------------------------------------------------------------------
    def _leader_average(self, step: int, lp: np.ndarray, lv: np.ndarray):
        """z_i and its velocity from the observed leaders (L, 3) each, through the leader filter."""
        filt = self.filter
        if filt is None:
            return _mean_rows(lp.ravel()), _mean_rows(lv.ravel())
        if step == 0:
            filt._reset_flat(lp, lv)
            return _mean_rows(filt._x1), _mean_rows(lv.ravel() if self._measured else filt._x2)
        z0, z1, z2, zd0, zd1, zd2 = _filtered_average(filt._kind, lp, lv, filt._x1, filt._x2, filt._c,
                                                      self._measured)
        return (z0, z1, z2), (zd0, zd1, zd2)

    def sense(self, step: int, t: float, position: np.ndarray, velocity: np.ndarray,
              detections: np.ndarray) -> None:
        """The physical layer's inputs of step k: own position, velocity (3,) and detections (K, 3).

        A sample that is not finite must not reach the controller: the last good one is kept
        and the rejection counted.
        """
        if _all_finite(position, velocity, detections):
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
        if _all_finite_rows(lp, lv):
            self._z, self._zdot = self._leader_average(step, lp, lv)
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
        _physical_command(self._sensed_step, self._sensed_t, self.h, self._pd_k, self.estimator._p, self._pos,
                          self._vel, self._det, self._phys, self._prm_phys, self._cnt, out)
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
