"""``corral reference``: the continuous-time closed loop of the whole team, centralised.

The yardstick for the sampled engines. One ODE for the whole team, integrated with
``scipy.integrate.solve_ivp`` (``numerics.reference_method``, ``reference_rtol``,
``reference_atol``), with the state

    p_i^f (N, 3), v_i^f (N, 3), p_i^d (N, 3), rho_i^d (N)

and the piecewise-constant funnel parameters (rho_ij^0, t_ij^0) per G^f edge and
axis and (rho_i^{v,0}, t_i^{v,0}) per follower, which change only at a breach.

What it is, and how it differs from the sampled engine (launch.engines.inprocess):

* eq. (2) in continuous time, exactly as printed: gain k on every edge, no
  sampled edge solve, no neighbour exchanges (the h -> 0 limit of
  agents/consensus.py's sampled scheme);
* eqs. (7)-(10) with p_dot^d = the eq. (2) right-hand side, eq. (9) integrated as
  an ODE, u applied continuously (no sample-and-hold, no float32 rounding); eq. (10)
  as printed, at every instant (the sampled engine evaluates it at the end of each
  hold, docs/discretization.md: this is its h -> 0 limit);
* the leaders are the TRUE noise-free states of ``World.leaders`` (positions(t),
  velocities(t)): the continuous reference has no sensor noise, no sensor
  hold and no leader filter, whatever ``sensing`` says; the detections of eq. (8)
  are the true positions of the other followers and of all leaders within d_r;
* the disturbance is ``World.disturbance.accel(t)``, the follower starts
  ``World.positions`` at step 0, with zero velocity; p_i^d(0) = z_i(0).

Breaches: a terminal event fires when the largest normalised error (|xi_ij^m|
per edge and axis, e_i^d / rho_i^d, e_i^v / rho_i^v) reaches
``numerics.funnel_ratio_max``. The breached funnels are recovered as
agents/consensus.py and agents/follower.py do, with
``agents.funnels.recovered_funnel`` and the scenario's recovery mode for that
funnel ("reinitialise": rho^0 = gain |e| + offset; "widen": rho^0 = |e| /
recovery_ratio; t^0 = t_event; rho_i^d is a state and is simply reset), counted,
and the integration restarts from there. The event is checked at the end of
every solver step; limiting the step to dt changed no breach count and moved the
positions by < 2e-6 m over 6 s (paper gains with lambda_d = lambda_v = 0.5), so
``max_step`` is unlimited by default. Restarts and right-hand-side evaluations are
bounded; past either bound the run stops with an error (it never hangs).

The output is sampled on the control grid t_k = k dt, k = 0..steps, from the
solver's dense output, and fed to the same :class:`launch.analysis.metrics.Recorder`.
The ``worst_*_ratio`` counters are maxima over every solver step end, event
search point and grid sample, capped at funnel_ratio_max (the trajectory past a
breach event is discarded); ``peak_accel_solver_mps2`` is max |u| over the same
points (the Recorder's peak_accel_mps2 sees the grid samples only). Also counted:
``restarts`` (breach events), ``rhs_evaluations``, ``solver_steps``. ``contacts`` counts (follower, detected agent) pairs
closer than 2R + repulsion_gap_floor at grid samples, as the followers count them
per control step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from protocol.messages import FollowerStatus
from agents.funnels import recovered_funnel
from launch.engines.inprocess import true_estimate_target
from launch.analysis.metrics import Recorder
from sim_server.world import World

__all__ = ["run_reference", "ReferenceModel", "recovery_modes", "MAX_RESTARTS", "MAX_RHS_EVALUATIONS"]

MAX_RESTARTS = 10_000
"""Breach restarts allowed in one run before it is stopped with an error."""
MAX_RHS_EVALUATIONS = 5_000_000
"""Right-hand-side evaluations allowed in one run (about 8 min of CPU; Table 1 over 20 s needs ~0.8 M)."""
WINDOW_S = 1.0
"""Length of one solve_ivp call [s]: the recorder and ``progress`` are fed after each window."""
_EVENT_TOL = 1e-9
"""At a breach event, every normalised error within this of funnel_ratio_max is recovered."""


class ReferenceBudgetExceeded(RuntimeError):
    """Too many right-hand-side evaluations: the run is stopped rather than left to hang."""


@dataclass(slots=True)
class _Eval:
    """Everything the closed loop computes at one (t, y)."""

    dy: np.ndarray
    p: np.ndarray
    v: np.ndarray
    pd: np.ndarray
    rho_d: np.ndarray
    leaders: np.ndarray
    z: np.ndarray
    xi: np.ndarray  # (Q, 3), unclamped
    r_d: np.ndarray  # (N,), unclamped
    r_v: np.ndarray  # (N,), unclamped
    e_d: np.ndarray
    e_v: np.ndarray
    rho_v: np.ndarray
    u: np.ndarray
    v_col: np.ndarray
    min_gap: np.ndarray  # (N,) smallest surface gap to a detected agent, inf if none
    contacts: int


def recovery_modes(numerics) -> dict[str, tuple[str, float]]:
    """(mode, recovery_ratio) per funnel kind, as agents.funnels.recovered_funnel takes them.

    From ``numerics.{consensus,distance,velocity}_recovery`` and ``numerics.recovery_ratio``,
    the same fields agents/consensus.py and agents/follower.py read.
    """
    ratio = float(numerics.recovery_ratio)
    return {kind: (getattr(numerics, f"{kind}_recovery"), ratio) for kind in ("consensus", "distance", "velocity")}


def _fast_leaders(lead):
    """A cheaper evaluation of ``lead.positions(t)``, ``lead.velocities(t)`` from the same spline pieces.

    ``LeaderTrajectory`` is a rigid translation along a periodic cubic spline; its
    CubicSpline call dominates the right-hand side, so the pieces are evaluated
    here directly (Horner). Used only if it reproduces ``positions`` and
    ``velocities`` to 1e-12 at 64 probe times over two periods (else None: the
    world's own methods are called).
    """
    try:
        sp = lead.spline
        x = np.asarray(sp.x, dtype=np.float64)
        c = np.asarray(sp.c, dtype=np.float64)  # (4, pieces, 3)
        offsets = np.asarray(lead.offsets, dtype=np.float64)
        if c.shape[0] != 4 or c.ndim != 3 or sp.extrapolate != "periodic":
            return None
    except AttributeError:
        return None
    x0, span, last = float(x[0]), float(x[-1] - x[0]), len(x) - 2
    m = offsets.shape[0]

    def states(t):
        tt = x0 + (float(t) - x0) % span
        i = min(max(int(np.searchsorted(x, tt, side="right")) - 1, 0), last)
        h = tt - x[i]
        c0, c1, c2, c3 = c[0, i], c[1, i], c[2, i], c[3, i]
        centre = ((c0 * h + c1) * h + c2) * h + c3
        vel = (3.0 * c0 * h + 2.0 * c1) * h + c2
        return centre + offsets, np.broadcast_to(vel, (m, 3))

    probe = np.random.default_rng(0).uniform(0.0, 2.0 * lead.period, 64)
    for t in np.concatenate([[0.0], x, probe]):
        pp, vv = states(t)
        if not (np.allclose(pp, lead.positions(t), rtol=0, atol=1e-12)
                and np.allclose(vv, lead.velocities(t), rtol=0, atol=1e-12)):
            return None
    return states


class ReferenceModel:
    """The centralised closed loop (eqs. 1, 2, 7-10) with its funnel parameters.

    State layout of ``y`` (length 10 N): p (N,3), v (N,3), p^d (N,3), rho^d (N).
    """

    def __init__(self, scenario, world: World):
        sc = scenario
        self.sc = sc
        self.world = world
        self.n = n = sc.team.followers
        self.m = m = sc.team.leaders
        cy, ph = sc.cyber, sc.physical
        self.cy, self.ph = cy, ph
        self.ratio_max = float(sc.numerics.funnel_ratio_max)
        self.two_r = 2.0 * sc.team.radius_m
        self.d_r = float(sc.sensing.detection_radius_m)
        self.gap_floor = float(sc.numerics.repulsion_gap_floor_m)
        self.inv_range = 1.0 / (self.d_r - self.two_r)
        # z_i = W_i . p^l: the average of the leaders follower i observes (true states)
        self.W = np.zeros((n, m))
        for i, s in enumerate(sc.leader_sets):
            self.W[i, s] = 1.0 / len(s)
        edges = sc.edges
        self.q = len(edges)
        self.ea = np.array([a for a, _ in edges], dtype=np.intp)
        self.eb = np.array([b for _, b in edges], dtype=np.intp)
        # incidence: edge (a, b), a < b, with xi = (p_a - p_b)/rho; a receives -flow, b +flow
        self.inc = np.zeros((n, self.q))
        self.inc[self.ea, np.arange(self.q)] = 1.0
        self.inc[self.eb, np.arange(self.q)] = -1.0
        self.edge_k = np.full((self.q, 1), cy.k)  # (Q, 1): the gain of each edge in eq. (2)
        # each follower's incident edges, for its FollowerStatus.consensus_ratio
        self.incident = [np.flatnonzero(self.inc[i] != 0.0) for i in range(n)]
        self._not_self = ~np.eye(n, n + m, dtype=bool)
        self._centres = np.empty((n + m, 3))
        self._dy = np.empty(10 * n)
        self._fast = _fast_leaders(world.leaders)
        # piecewise-constant funnel parameters (set by init_state / recover)
        self.c_rho0 = np.zeros((self.q, 3))
        self.c_t0 = np.zeros((self.q, 3))
        self.v_rho0 = np.zeros(n)
        self.v_t0 = np.zeros(n)
        self.rhs_evals = 0
        self.rhs_budget = MAX_RHS_EVALUATIONS
        self.worst = {"consensus": 0.0, "distance": 0.0, "velocity": 0.0, "accel": 0.0}
        self.recovery = recovery_modes(sc.numerics)

    # ---- state -------------------------------------------------------------
    def init_state(self) -> np.ndarray:
        """y(0) and the initial funnels of Table 1 (every t^0 = 0)."""
        n, cy, ph = self.n, self.cy, self.ph
        w = self.world
        p0 = np.array(w.positions, dtype=np.float64)
        v0 = np.zeros((n, 3))
        pd0 = self.W @ w.leaders.positions(0.0)  # p_i^d(0) = z_i(0)
        e_d0 = np.linalg.norm(pd0 - p0, axis=1)
        rho_d0 = ph.rho_d0_gain * e_d0 + ph.rho_d0_offset
        self.c_rho0 = cy.rho0_gain * np.abs(pd0[self.ea] - pd0[self.eb]) + cy.rho0_offset
        self.c_t0 = np.zeros((self.q, 3))
        y0 = np.concatenate([p0.ravel(), v0.ravel(), pd0.ravel(), rho_d0])
        # rho_v^0 = gain e_v(0) + offset; e_v does not depend on rho_v, so any positive value sizes it
        self.v_rho0 = np.ones(n)
        self.v_t0 = np.zeros(n)
        ev = self.evaluate(0.0, y0)
        self.v_rho0 = ph.rho_v0_gain * ev.e_v + ph.rho_v0_offset
        return y0

    # ---- the closed loop ---------------------------------------------------
    def leader_states(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """True leader positions and velocities at t, (M, 3) each [m, m/s; world]."""
        if self._fast is not None:
            return self._fast(t)
        lead = self.world.leaders
        return lead.positions(t), lead.velocities(t)

    def evaluate(self, t: float, y: np.ndarray, full: bool = True):
        """Eqs. (1), (2), (7)-(10) at (t, y), vectorised over followers and edges.

        Returns the state derivative, or with ``full`` an :class:`_Eval` with every
        intermediate. Normalised errors are capped at funnel_ratio_max inside the
        barrier terms (ln(1/(1-r)), atanh, 1/(1-xi^2)): the solver may probe trial
        states past a funnel; the breach event, which sees the uncapped ratios,
        stops the integration there, so no kept state ever uses the cap.
        """
        cy, ph, n = self.cy, self.ph, self.n
        rmax = self.ratio_max
        p = y[: 3 * n].reshape(n, 3)
        v = y[3 * n: 6 * n].reshape(n, 3)
        pd = y[6 * n: 9 * n].reshape(n, 3)
        rho_d = y[9 * n:]
        lp, lv = self.leader_states(t)
        z = self.W @ lp  # z_i: average of the observed leaders (true positions)
        zdot = self.W @ lv

        # eq. (2): per edge and axis, xi = (p_a^d - p_b^d)/rho_ab(t), flow = k/rho J_T(xi) T(xi)
        rho_c = (self.c_rho0 - cy.rho_inf) * np.exp(-cy.lambda_ * (t - self.c_t0)) + cy.rho_inf
        xi = (pd[self.ea] - pd[self.eb]) / rho_c
        xc = np.minimum(np.maximum(xi, -rmax), rmax)
        flow = (self.edge_k / rho_c) * np.arctanh(xc) / (1.0 - xc * xc)
        pd_dot = -cy.k_r * (pd - z) + zdot - self.inc @ flow

        # eq. (8): repulsion from every other follower and every leader within d_r (true positions)
        centres = self._centres
        centres[:n] = p
        centres[n:] = lp
        diff = p[:, None, :] - centres[None, :, :]
        dist = np.sqrt((diff * diff).sum(axis=2))
        gap = dist - self.two_r
        detected = self._not_self & (dist <= self.d_r)
        gain = np.maximum(1.0 / np.maximum(gap, self.gap_floor) - self.inv_range, 0.0)
        gain[~detected] = 0.0
        v_col = (gain[:, :, None] * diff).sum(axis=1)

        # distance error, eqs. (7) and (9)
        ed_vec = pd - p
        e_d = np.sqrt((ed_vec * ed_vec).sum(axis=1))
        ud = ed_vec / np.where(e_d > 0.0, e_d, 1.0)[:, None]  # the zero vector maps to itself (tracking.unit)
        r_d = e_d / np.maximum(rho_d, 1e-300)
        r_dc = np.minimum(r_d, rmax)
        eps_d = -np.log1p(-r_dc)
        v_r = ((ph.k_d * eps_d + ph.lambda_d * (rho_d - ph.rho_d_inf) * r_dc)[:, None] * ud
               + pd_dot + ph.eta * v_col)
        push = eps_d * (ud * v_col).sum(axis=1)
        rho_d_dot = -ph.lambda_d * (rho_d - ph.rho_d_inf) - ph.gamma * np.minimum(0.0, push)

        # velocity error and eq. (10)
        ev_vec = v_r - v
        e_v = np.sqrt((ev_vec * ev_vec).sum(axis=1))
        uv = ev_vec / np.where(e_v > 0.0, e_v, 1.0)[:, None]
        rho_v = (self.v_rho0 - ph.rho_v_inf) * np.exp(-ph.lambda_v * (t - self.v_t0)) + ph.rho_v_inf
        r_v = e_v / rho_v
        eps_v = -np.log1p(-np.minimum(r_v, rmax))
        u = (ph.k_v * eps_v)[:, None] * uv

        # eq. (1)
        dy = self._dy
        dy[: 3 * n] = y[3 * n: 6 * n]
        dy[3 * n: 6 * n] = (u + self.world.disturbance.accel(t)).ravel()
        dy[6 * n: 9 * n] = pd_dot.ravel()
        dy[9 * n:] = rho_d_dot
        if not full:
            return dy.copy()
        contacts = int((detected & (gap < self.gap_floor)).sum())
        min_gap = np.where(detected, gap, np.inf).min(axis=1)
        return _Eval(dy=dy.copy(), p=p.copy(), v=v.copy(), pd=pd.copy(), rho_d=rho_d.copy(), leaders=lp.copy(),
                     z=z, xi=xi, r_d=r_d, r_v=r_v, e_d=e_d, e_v=e_v, rho_v=rho_v, u=u, v_col=v_col,
                     min_gap=min_gap, contacts=contacts)

    def rhs(self, t, y):
        self.rhs_evals += 1
        if self.rhs_evals > self.rhs_budget:
            raise ReferenceBudgetExceeded(
                f"reference: more than {self.rhs_budget} right-hand-side evaluations by t = {t:.6g} s")
        dy = self.evaluate(t, y, full=False)
        if not np.all(np.isfinite(dy)):
            raise FloatingPointError(f"reference: non-finite right-hand side at t = {t:.6g} s")
        return dy

    def ratios(self, ev: _Eval) -> np.ndarray:
        """All normalised errors, the breach event's arguments: |xi| (3Q), e_d/rho_d (N), e_v/rho_v (N)."""
        return np.concatenate([np.abs(ev.xi).ravel(), ev.r_d, ev.r_v])

    def note_worst(self, ev: _Eval) -> None:
        """Running maxima of the normalised errors, capped at funnel_ratio_max.

        A solver step that ends past the limit is cut back to the breach event (where
        the ratio is exactly funnel_ratio_max) and the part beyond it is discarded, so
        no point of the kept trajectory lies past the limit.
        """
        w, rmax = self.worst, self.ratio_max
        w["accel"] = max(w["accel"], float(np.sqrt((ev.u * ev.u).sum(axis=1)).max()))
        if ev.xi.size:
            w["consensus"] = max(w["consensus"], min(float(np.abs(ev.xi).max()), rmax))
        w["distance"] = max(w["distance"], min(float(ev.r_d.max()), rmax))
        w["velocity"] = max(w["velocity"], min(float(ev.r_v.max()), rmax))

    def breach_event(self, t, y):
        """max normalised error - funnel_ratio_max; also tracks the worst ratios at every solver point."""
        ev = self.evaluate(t, y)
        self.note_worst(ev)
        return float(self.ratios(ev).max()) - self.ratio_max

    breach_event.terminal = True
    breach_event.direction = 1.0

    def recover(self, t: float, y: np.ndarray) -> tuple[np.ndarray, dict]:
        """At a breach: re-initialise every funnel at the limit from its current error (as the agents do)."""
        cy, ph, n = self.cy, self.ph, self.n
        ev = self.evaluate(t, y)
        rat = self.ratios(ev)
        hit = rat >= self.ratio_max - _EVENT_TOL
        hit[int(np.argmax(rat))] = True
        q3 = 3 * self.q
        hc = hit[:q3].reshape(self.q, 3)
        hd = hit[q3: q3 + n]
        hv = hit[q3 + n:]
        y = y.copy()
        rec = self.recovery
        if hc.any():
            delta = ev.xi * ((self.c_rho0 - cy.rho_inf) * np.exp(-cy.lambda_ * (t - self.c_t0)) + cy.rho_inf)
            new = recovered_funnel(delta, cy.rho0_gain, cy.rho0_offset, *rec["consensus"])
            self.c_rho0 = np.where(hc, new, self.c_rho0)
            self.c_t0 = np.where(hc, t, self.c_t0)
        if hd.any():
            new = recovered_funnel(ev.e_d, ph.rho_d0_gain, ph.rho_d0_offset, *rec["distance"])
            y[9 * n: 10 * n] = np.where(hd, new, y[9 * n: 10 * n])
        if hv.any():
            # e_v depends on rho_d through eq. (7): size rho_v from e_v after the rho_d reset
            ev2 = self.evaluate(t, y) if hd.any() else ev
            new = recovered_funnel(ev2.e_v, ph.rho_v0_gain, ph.rho_v0_offset, *rec["velocity"])
            self.v_rho0 = np.where(hv, new, self.v_rho0)
            self.v_t0 = np.where(hv, t, self.v_t0)
        return y, {"consensus_breaches": int(hc.sum()), "distance_breaches": int(hd.sum()),
                   "velocity_breaches": int(hv.sum())}

    def statuses(self, ev: _Eval) -> list[FollowerStatus]:
        axi = np.abs(ev.xi)
        out = []
        for i in range(self.n):
            inc = self.incident[i]
            out.append(FollowerStatus(
                estimate=ev.pd[i].copy(), leader_average=ev.z[i].copy(), distance_error=float(ev.e_d[i]),
                distance_funnel=float(ev.rho_d[i]), velocity_error=float(ev.e_v[i]),
                velocity_funnel=float(ev.rho_v[i]), command=ev.u[i].copy(), repulsive_velocity=ev.v_col[i].copy(),
                consensus_ratio=float(axi[inc].max()) if inc.size else 0.0,
            ))
        return out


def run_reference(scenario, *, seed: int, progress=None, max_step: float = math.inf,
                  max_restarts: int = MAX_RESTARTS, max_rhs_evaluations: int = MAX_RHS_EVALUATIONS,
                  recorder: Recorder | None = None) -> tuple[Recorder, dict, float, str | None]:
    """Integrate ``scenario``'s continuous closed loop; returns (recorder, counters, wall seconds, error or None).

    Same contract as :func:`launch.engines.inprocess.run_inprocess`: an exception (or the
    restart / evaluation budget running out, or a solver failure) ends the run;
    what was recorded so far is kept and the error is returned.
    ``max_step`` is passed to solve_ivp; the breach event is checked at the end of every solver
    step, and limiting the step to dt changed no breach count in the runs measured (see module doc).
    """
    sc = scenario
    steps, dt = sc.steps, sc.dt
    rec = recorder or Recorder(sc, engine="reference", seed=seed, steps=steps, dt=dt)
    counters = {"consensus_breaches": 0, "distance_breaches": 0, "velocity_breaches": 0, "contacts": 0,
                "nonfinite_commands": 0, "worst_consensus_ratio": 0.0, "worst_distance_ratio": 0.0,
                "worst_velocity_ratio": 0.0, "restarts": 0, "rhs_evaluations": 0, "solver_steps": 0,
                "peak_accel_solver_mps2": 0.0}
    rec.counters_source = lambda: counters
    error = None
    t_wall0 = time.perf_counter()
    model = None
    try:
        world = World(sc, seed)
        model = ReferenceModel(sc, world)
        model.rhs_budget = int(max_rhs_evaluations)
        y = model.init_state()
        num = sc.numerics
        window = max(1, int(round(WINDOW_S / dt)))
        k_next = 0  # next grid index to record
        t_cur = 0.0

        def record_grid(k_stop: int, sol) -> None:
            nonlocal k_next
            while k_next < k_stop:
                k = k_next
                t_k = k * dt
                yk = sol(t_k) if sol is not None else y
                ev = model.evaluate(t_k, yk)
                model.note_worst(ev)
                if not (np.isfinite(yk).all() and np.isfinite(ev.u).all()):
                    counters["nonfinite_commands"] += int((~np.isfinite(ev.u).all(axis=1)).sum())
                    raise FloatingPointError(f"reference: non-finite state at t = {t_k:.6g} s")
                counters["contacts"] += ev.contacts
                statuses = model.statuses(ev)
                rec.record(k, t_k, ev.p.copy(), ev.leaders.copy(), estimates=ev.pd.copy(),
                           target=true_estimate_target(sc, ev.leaders), statuses=statuses, accel=ev.u.copy())
                if progress is not None:
                    progress(k, t_k, statuses)
                k_next += 1

        record_grid(1, None)  # t_0 from y(0) itself, so even a failing first window leaves a sample
        while k_next <= steps:
            k_end = min(steps, (k_next // window + 1) * window)  # window's last grid index
            t_end = k_end * dt
            if t_end <= t_cur:  # only the final grid point is left and we stand on it
                record_grid(k_end + 1, None)
                break
            sol = solve_ivp(model.rhs, (t_cur, t_end), y, method=num.reference_method, rtol=num.reference_rtol,
                            atol=num.reference_atol, dense_output=True, events=model.breach_event,
                            max_step=max_step)
            counters["solver_steps"] += max(len(sol.t) - 1, 0)
            if sol.status == -1:
                raise RuntimeError(f"reference: {num.reference_method} failed at t = {sol.t[-1]:.6g} s: {sol.message}")
            t_stop = float(sol.t[-1])
            y_stop = sol.y[:, -1].copy()
            if sol.status == 1:  # breach: grid points before the event use the old funnels
                k_stop = k_next + int(np.count_nonzero(np.arange(k_next, k_end + 1) * dt < t_stop))
                record_grid(k_stop, sol.sol)
                y, got = model.recover(t_stop, y_stop)
                for key, v in got.items():
                    counters[key] += v
                counters["restarts"] += 1
                if counters["restarts"] > max_restarts:
                    raise RuntimeError(f"reference: more than {max_restarts} breach restarts by t = {t_stop:.6g} s")
                t_cur = t_stop
            else:
                record_grid(k_end + 1 if k_end == steps else k_end, sol.sol)
                y, t_cur = y_stop, t_end
                if k_end == steps:
                    break
    except Exception as exc:  # noqa: BLE001 - the run's partial outputs must survive any failure
        error = f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t_wall0
    if model is not None:
        counters["worst_consensus_ratio"] = model.worst["consensus"]
        counters["worst_distance_ratio"] = model.worst["distance"]
        counters["worst_velocity_ratio"] = model.worst["velocity"]
        counters["rhs_evaluations"] = model.rhs_evals
        counters["peak_accel_solver_mps2"] = model.worst["accel"]
    return rec, counters, wall, error
