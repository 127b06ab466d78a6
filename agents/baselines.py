"""The comparison baselines of section 4: ref. [15]'s prescribed-time containment, with and without eq. (8).

The paper compares its scheme with "[15]" (Wang, Song, Hill, Krstic, IEEE TCYB 2019) run with Table 1's
performance specifications (Fig. 10: per-coordinate errors inside funnels decaying like exp(-2t)), then
with eq. (8)'s repulsive field added on the same, fixed, funnels (Fig. 12). It prints neither law; the
one here is a reconstruction (docs/comparison.md says what is confirmed and what is not). Follower i,
every vector per coordinate m = x, y, z:

* neighbourhood containment error over G^f and G^l (unit weights), d_i = |N_i^f| + |N_i^l|:
      e_i = sum_{j in N_i^f} (p_i - p_j) + sum_{k in N_i^l} (p_i - y_k) = d_i p_i - sum_j p_j - |N_i^l| z_i,
  and its rate from the velocities (y_k, z_i: the observed leaders as the scenario's leader filter
  gives them, exactly as the proposed scheme sees them);
* fixed funnel rho_i^m(t) = (rho_i^m(0) - rho_inf) exp(-lambda t) + rho_inf, rho_i^m(0) = gain |e_i^m(0)| + offset
  (Table 1's rule), normalised error xi = e / rho and transformed error T(xi) = atanh(xi) (eq. 2's map);
* [15]'s time scaling mu(t) = (T/(T - t))^h on [0, T), mu = 1 from T on, enters as the gain
  kappa(t) = a + phi(t), phi = mu_dot/mu = h/(T - t) (capped at ``phi_max`` for the sampled loop);
* the law, in the two-level form of eqs. (7) and (10) with linear velocity feedback:
      e_dot_i^* = -c1 kappa T(xi_i) - lambda (rho_i - rho_inf) xi_i          (error-rate reference)
      v_i^r     = (e_dot_i^* + sum_j v_j + |N_i^l| z_dot_i) / d_i  [+ eta v_i^col]   (the velocity that gives it)
      u_i       = -c2 kappa (v_i - v_i^r)
  Near consensus (xi small) this is u_i = -(c2/d_i)(kappa e_dot_i + (c1/rho_i) kappa^2 e_i) + bounded terms:
  the form u = -c1' (a + phi)^2 e_p - c2' (a + phi) e_v of [15]'s second-order prescribed-time laws.

No funnel adaptation and no breach recovery: a normalised error at or past ``numerics.funnel_ratio_max``
is a funnel breach, where the barrier (and so the law) is singular. It is counted (``distance_breaches``,
one a sample), the law is evaluated at the largest normalised error the sampled barrier can take
(``+-funnel_ratio_max``) so the command stays finite, and the run goes on; callers read when it
happened from the statuses (below). A non-finite command (or one a float32 cannot carry) is replaced by
zero and counted (``nonfinite_commands``).

Neighbours' states travel in the ordinary :class:`ConsensusMessage` (so every engine's transport
carries them unchanged): ``estimate`` = p_j^f [m; world], ``drift`` = v_j^f [m/s; world], ``degree`` =
|N_j^f|; one exchange per step. :class:`FollowerStatus` fields, for the baseline:

* ``estimate``: c_i = (sum_j p_j + |N_i^l| z_i) / d_i, the point where e_i = 0 given the neighbours [m];
* ``distance_error`` / ``distance_funnel``: |e_i^m| and rho_i^m of the coordinate m with the largest
  |xi| (unclipped: a ratio >= funnel_ratio_max is a breach);
* ``velocity_error``: |v_i - v_i^r| [m/s]; ``velocity_funnel`` and ``consensus_ratio``: NaN (none);
* ``command``: u_i as sent; ``repulsive_velocity``: v_i^col (zero without repulsion).

``status()`` is a :class:`BaselineStatus`, which adds the three coordinates (Fig. 10; not on the wire).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.funnels import error_map
from agents.leader_filter import leader_average, make_leader_filter
from agents.tracking import repulsion, repulsive_velocity
from protocol.messages import ConsensusMessage, FollowerStatus
from protocol.scenario import ScenarioError

__all__ = [
    "PrescribedTimeContainment",
    "BaselineStatus",
    "time_scaling_rate",
    "containment_matrix",
    "exponent_roots",
    "check_exponent_condition",
]

_isfinite = math.isfinite
_F32_MAX = float(np.finfo(np.float32).max)  # the command travels as a MAVLink float: beyond this it is inf


def _sendable(x: float) -> bool:
    return -_F32_MAX <= x <= _F32_MAX  # False for NaN and +-inf too


def time_scaling_rate(t: float, *, T: float, h: float, phi_max: float = math.inf) -> float:
    """phi(t) = mu_dot/mu = h/(T - t) on [0, T) (capped at ``phi_max``), 0 from T on (mu = 1)."""
    if t >= T:
        return 0.0
    return min(h / (T - t), phi_max)


def containment_matrix(scenario) -> np.ndarray:
    """H D^-1: e_ddot = H u for the stacked errors (H = L^f + diag |N_i^l|), the law divides by d_i.

    Its eigenvalues sigma are those of the symmetric D^-1/2 H D^-1/2: real and in (0, 2).
    """
    n = scenario.team.followers
    H = np.zeros((n, n))
    for i, row in enumerate(scenario.neighbors):
        for j in row:
            H[i, j] -= 1.0
        H[i, i] = len(row) + len(scenario.leader_sets[i])
    return H / np.diag(H)[None, :]


def exponent_roots(sigma: float, *, c1_eff: float, c2: float, h: float) -> tuple[complex, complex]:
    """Exponents r of e ~ (T - t)^r as t -> T for one mode sigma of the law as printed (phi unbounded).

    Near consensus a mode obeys e_ddot = -sigma c2 (kappa e_dot + c1_eff kappa^2 e), kappa ~ h/(T - t),
    c1_eff = c1/rho(T): an Euler equation in s = T - t whose solutions s^r have
    r^2 - (1 + sigma c2 h) r + sigma c2 c1_eff h^2 = 0. The command goes like s^(r - 2): bounded as
    t -> T iff Re r >= 2 for both roots.
    """
    b = 1.0 + sigma * c2 * h
    q = 4.0 * (sigma * c2 * c1_eff * h * h / b) / b  # 4c/b^2, formed so that large gains do not overflow
    half = 0.5 * b * (complex(1.0 - q) ** 0.5)
    return 0.5 * b - half, 0.5 * b + half


def check_exponent_condition(scenario) -> dict:
    """Refuse (ScenarioError naming the field) a baseline whose command is unbounded as t -> T on this graph.

    Both exponents of every mode sigma of :func:`containment_matrix` need Re r > 2, i.e.
    (E1) sigma c2 h > 3 and (E2) 2 - 2 sigma c2 h + sigma c2 c1_eff h^2 > 0. E1 does not involve c1 and is
    checked here; E2 holds for every sigma when c1_eff h >= 2, i.e. c1 h >= 2 rho(T), which each follower
    checks at t = 0 once its funnels are set (:class:`PrescribedTimeContainment`). Returns the modes, the
    smallest c2 and the smallest Re r at the steady funnel (c1_eff = c1/rho_inf).
    """
    ct = scenario.controller
    sig = np.sort(np.linalg.eigvals(containment_matrix(scenario)).real)
    need = 3.0 / (sig[0] * ct.h)
    if not sig[0] * ct.c2 * ct.h > 3.0:
        raise ScenarioError(
            f"controller.c2: the prescribed-time law needs sigma c2 h > 3 on every mode of G^f and G^l "
            f"(smallest sigma = {sig[0]:.4f}, h = {ct.h:g}): c2 > {need:.4g}, got {ct.c2:g}")
    roots = [r for x in sig for r in exponent_roots(float(x), c1_eff=ct.c1 / ct.rho_inf, c2=ct.c2, h=ct.h)]
    return {"sigma": sig.tolist(), "c2_min": float(need), "min_real_exponent": min(r.real for r in roots)}


@dataclass(slots=True)
class BaselineStatus(FollowerStatus):
    """:class:`FollowerStatus` plus the baseline's three coordinates (in-process only; not on the wire)."""

    coordinate_error: np.ndarray = None
    """e_i, (3,) [m; world]: the neighbourhood containment error."""
    coordinate_funnel: np.ndarray = None
    """rho_i, (3,) [m]: its fixed funnels."""


class PrescribedTimeContainment:
    """Follower ``follower``'s baseline controller; ``repulsive`` adds eq. (8) (gain physical.eta).

    The step surface of agents/driver.py.
    """

    def __init__(self, *, scenario, follower: int, repulsive: bool):
        sc = scenario
        ct = sc.controller
        self.i = follower
        self.neighbors = list(sc.neighbors[follower])
        self.n_leaders = len(sc.leader_sets[follower])
        self.d = float(len(self.neighbors) + self.n_leaders)
        self.repulsive = repulsive
        self.T, self.hexp, self.a, self.c1, self.c2 = ct.T_s, ct.h, ct.a, ct.c1, ct.c2
        self.phi_max = ct.phi_max
        self.lam, self.rho_inf = ct.lambda_, ct.rho_inf
        self.rho0_gain, self.rho0_offset = ct.rho0_gain, ct.rho0_offset
        self.eta = sc.physical.eta
        self.repulsion = repulsion(sc)[0]
        self.ratio_max = sc.numerics.funnel_ratio_max
        self.filter = make_leader_filter(sc.sensing, sc.dt)
        self._step = -1
        self._t = 0.0
        self.prepared = -1
        self._leaders_seen = False
        self.rho0 = [0.0, 0.0, 0.0]
        self._pos = self._vel = self._z = self._zdot = [0.0, 0.0, 0.0]
        self._det = np.zeros((0, 3))
        self._nsum_p = self._nsum_v = [0.0, 0.0, 0.0]
        self._nb_estimate = np.zeros((len(self.neighbors), 3))
        self._nb_drift = np.zeros((len(self.neighbors), 3))
        self.received = (self._nb_estimate, self._nb_drift, np.zeros(len(self.neighbors)))
        self._status: BaselineStatus | None = None
        self._exchanged = False
        self._ff_prev: list | None = None
        self.dt = sc.dt
        self.counters = dict.fromkeys(("distance_breaches", "velocity_breaches", "consensus_breaches", "contacts",
                                       "nonfinite_commands", "rejected_observations"), 0)
        self.worst_ratio = 0.0

    cyber_ahead = False
    """Its message is the follower's own state (p_i, v_i), so it cannot be prepared before the
    step's sensors arrive (see agents.follower.Follower.cyber_ahead)."""

    def report(self) -> dict:
        return {**self.counters, "worst_distance_ratio": self.worst_ratio}

    # -- tick ------------------------------------------------------------------------
    def sense(self, step: int, t: float, position: np.ndarray, velocity: np.ndarray,
              detections: np.ndarray) -> None:
        """Own state (3,) (3,) and detections (K, 3) of step k; a sample that is not finite is counted, the last kept."""
        pos, vel = position.tolist(), velocity.tolist()
        if all(map(_isfinite, pos + vel + detections.ravel().tolist())):
            self._pos, self._vel, self._det = pos, vel, detections
        else:
            self.counters["rejected_observations"] += 1
            if self._step < 0:
                raise ValueError(f"follower {self.i}: first observation is not finite")
        self._step, self._t = step, t

    def prepare(self, step: int, t: float, leader_positions: np.ndarray,
                leader_velocities: np.ndarray) -> ConsensusMessage:
        """The observed leaders of step k (after :meth:`sense`); returns (p_i, v_i) for the G^f neighbours."""
        lp = leader_positions.ravel().tolist()
        lv = leader_velocities.ravel().tolist()
        if all(map(_isfinite, lp + lv)):
            self._z, self._zdot = leader_average(self.filter, step, leader_positions, leader_velocities)
            self._leaders_seen = True
        else:
            self.counters["rejected_observations"] += 1
            if not self._leaders_seen:
                raise ValueError(f"follower {self.i}: first leader observation is not finite")
        self._exchanged = False
        self.prepared = step
        return ConsensusMessage(follower=self.i, step=step, estimate=np.array(self._pos, dtype=np.float64),
                                drift=np.array(self._vel, dtype=np.float64), degree=len(self.neighbors))

    def exchange(self) -> None:
        """The neighbours' (p_j, v_j) of step k from :attr:`received` (one round)."""
        sp = [0.0, 0.0, 0.0]
        sv = [0.0, 0.0, 0.0]
        for p, v in zip(self._nb_estimate.tolist(), self._nb_drift.tolist()):
            for m in range(3):
                sp[m] += p[m]
                sv[m] += v[m]
        self._nsum_p, self._nsum_v = sp, sv
        self._exchanged = True

    def command(self) -> np.ndarray:
        """u_k of the reconstructed law (module docstring), held over [t_k, t_k + h)."""
        if not self._exchanged:
            raise RuntimeError(f"follower {self.i}: command() before the step's exchange")
        t = self._t
        d, nl = self.d, self.n_leaders
        pos, vel, z, zdot = self._pos, self._vel, self._z, self._zdot
        sp, sv = self._nsum_p, self._nsum_v
        e = [d * pos[m] - sp[m] - nl * z[m] for m in range(3)]
        if self._step == 0:
            self.rho0 = [self.rho0_gain * abs(x) + self.rho0_offset for x in e]
            rho_T = max(self.rho0) * math.exp(-self.lam * self.T) + self.rho_inf
            if self.c1 * self.hexp < 2.0 * rho_T:
                raise ValueError(
                    f"follower {self.i}: controller.c1: the prescribed-time law needs c1 h >= 2 rho(T) = "
                    f"{2.0 * rho_T:.4g} for a bounded command as t -> T (E2), got {self.c1 * self.hexp:.4g}")
        decay = math.exp(-self.lam * t)
        rho = [(r0 - self.rho_inf) * decay + self.rho_inf for r0 in self.rho0]
        xi = [e[m] / rho[m] for m in range(3)]
        worst = max(range(3), key=lambda m: abs(xi[m]))
        r_worst = abs(xi[worst])
        if r_worst > self.worst_ratio:
            self.worst_ratio = r_worst
        lim = self.ratio_max
        if r_worst >= lim:
            self.counters["distance_breaches"] += 1
        kappa = self.a + time_scaling_rate(t, T=self.T, h=self.hexp, phi_max=self.phi_max)
        g1, g2 = self.c1 * kappa, self.c2 * kappa
        v_col = [0.0, 0.0, 0.0]
        if self.repulsive:
            vc, _, contacts = repulsive_velocity(tuple(pos), self._det, self.repulsion)
            self.counters["contacts"] += contacts
            v_col = [self.eta * c for c in vc]
        u = [0.0, 0.0, 0.0]
        v_r = [0.0, 0.0, 0.0]
        # the neighbours' and leaders' mean velocity, and its rate over the last step (their acceleration)
        ff = [(sv[m] + nl * zdot[m]) / d for m in range(3)]
        prev = self._ff_prev if self._ff_prev is not None else ff
        self._ff_prev = ff
        for m in range(3):
            x = min(max(xi[m], -lim), lim)  # past the barrier the sampled law takes its largest value
            rate = -g1 * error_map(x) - self.lam * (rho[m] - self.rho_inf) * x
            v_r[m] = rate / d + ff[m] + v_col[m]
            u[m] = -g2 * (vel[m] - v_r[m]) + (ff[m] - prev[m]) / self.dt
        if not all(map(_sendable, u)):
            self.counters["nonfinite_commands"] += 1
            u = [0.0, 0.0, 0.0]
        u = np.array(u, dtype=np.float64)
        self._status = BaselineStatus(
            estimate=np.array([(sp[m] + nl * z[m]) / d for m in range(3)], dtype=np.float64),
            leader_average=np.array(z, dtype=np.float64),
            distance_error=abs(e[worst]), distance_funnel=rho[worst],
            velocity_error=math.dist(vel, v_r), velocity_funnel=math.nan,
            command=u, repulsive_velocity=np.array(v_col, dtype=np.float64), consensus_ratio=math.nan,
            coordinate_error=np.array(e, dtype=np.float64), coordinate_funnel=np.array(rho, dtype=np.float64),
        )
        return u

    def status(self) -> BaselineStatus:
        return self._status

    def status_values(self) -> list:
        return self._status.values()
