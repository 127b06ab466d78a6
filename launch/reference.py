"""``corral reference``: the continuous-time closed loop of the whole team, centralised.

The yardstick for the sampled engines. One ODE for the whole team, integrated with
``scipy.integrate.solve_ivp`` (``numerics.reference_method``, ``reference_rtol``,
``reference_atol``), with the state

    p_i^f (N, 3), v_i^f (N, 3), p_i^d (N, 3), rho_i^d (N)

and the piecewise-constant funnel parameters (rho_ij^0, t_ij^0) per G^f edge and
axis and (rho_i^{v,0}, t_i^{v,0}) per follower, which change only at a breach.

What it is, and how it differs from the sampled engine (launch.inprocess):

* eq. (2) in continuous time, exactly as printed (no sampled edge solve, no
  1/max(deg) edge weights, no neighbour exchanges);
* eqs. (7)-(10) with p_dot^d = the eq. (2) right-hand side, eq. (9) integrated as
  an ODE, u applied continuously (no sample-and-hold, no float32 rounding);
* the leaders are the TRUE noise-free states of ``World.leaders`` (positions(t),
  velocities(t)): the continuous reference has no sensor noise, no sensor
  hold and no leader filter, whatever ``sensing`` says; the detections of eq. (8)
  are the true positions of the other followers and of all leaders within d_r;
* the disturbance is ``World.disturbance.accel(t)``, the follower starts
  ``World.positions`` at step 0, with zero velocity.

Breaches: a terminal event fires when the largest normalised error (|xi_ij^m|
per edge and axis, e_i^d / rho_i^d, e_i^v / rho_i^v) reaches
``numerics.funnel_ratio_max``. The breached funnels are recovered exactly as
agents/consensus.py and agents/follower.py do (rho^0 = gain |e| + offset,
t^0 = t_event; rho_i^d is a state and is simply reset), counted, and the
integration restarts from there. Restarts and right-hand-side evaluations are
bounded; past either bound the run stops with an error (it never hangs).

The output is sampled on the control grid t_k = k dt, k = 0..steps, from the
solver's dense output, and fed to the same :class:`launch.metrics.Recorder`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from agents.follower import FollowerStatus
from launch.inprocess import true_estimate_target
from launch.metrics import Recorder
from sim_server.world import World

__all__ = ["run_reference", "ReferenceModel", "MAX_RESTARTS", "MAX_RHS_EVALUATIONS"]

MAX_RESTARTS = 10_000
"""Breach restarts allowed in one run before it is stopped with an error."""
MAX_RHS_EVALUATIONS = 20_000_000
"""Right-hand-side evaluations allowed in one run (about 15 min of CPU) before it is stopped."""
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
        # each follower's incident edges, for its FollowerStatus.consensus_ratio
        self.incident = [np.flatnonzero(self.inc[i] != 0.0) for i in range(n)]
        self._not_self = ~np.eye(n, n + m, dtype=bool)
        # piecewise-constant funnel parameters (set by init_state / recover)
        self.c_rho0 = np.zeros((self.q, 3))
        self.c_t0 = np.zeros((self.q, 3))
        self.v_rho0 = np.zeros(n)
        self.v_t0 = np.zeros(n)
        self.rhs_evals = 0
        self.rhs_budget = MAX_RHS_EVALUATIONS
        self.worst = {"consensus": 0.0, "distance": 0.0, "velocity": 0.0}

    # ---- state -------------------------------------------------------------
    def split(self, y):
        n = self.n
        return (y[: 3 * n].reshape(n, 3), y[3 * n: 6 * n].reshape(n, 3),
                y[6 * n: 9 * n].reshape(n, 3), y[9 * n: 10 * n])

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
    def evaluate(self, t: float, y: np.ndarray) -> _Eval:
        """Eqs. (1), (2), (7)-(10) at (t, y), vectorised over followers and edges.

        Normalised errors are capped at funnel_ratio_max inside the barrier terms
        (ln(1/(1-r)), atanh, 1/(1-xi^2)): the solver may probe trial states past a
        funnel; the breach event, which sees the uncapped ratios, stops it there.
        """
        cy, ph, n = self.cy, self.ph, self.n
        rmax = self.ratio_max
        p, v, pd, rho_d = self.split(y)
        lead = self.world.leaders
        lp = lead.positions(t)
        lv = lead.velocities(t)
        z = self.W @ lp
        zdot = self.W @ lv

        # eq. (2): per edge and axis, xi = (p_a^d - p_b^d)/rho_ab(t), flow = k/rho J_T(xi) T(xi)
        rho_c = (self.c_rho0 - cy.rho_inf) * np.exp(-cy.lambda_ * (t - self.c_t0)) + cy.rho_inf
        xi = (pd[self.ea] - pd[self.eb]) / rho_c
        xc = np.clip(xi, -rmax, rmax)
        flow = (cy.k / rho_c) * np.arctanh(xc) / (1.0 - xc * xc)
        pd_dot = -cy.k_r * (pd - z) + zdot - self.inc @ flow

        # eq. (8): repulsion from every other follower and every leader within d_r (true positions)
        centres = np.vstack([p, lp])
        diff = p[:, None, :] - centres[None, :, :]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        gap = dist - self.two_r
        detected = self._not_self & (dist <= self.d_r)
        gain = np.where(detected, np.maximum(1.0 / np.maximum(gap, self.gap_floor) - self.inv_range, 0.0), 0.0)
        v_col = np.einsum("ij,ijk->ik", gain, diff)
        contacts = int((detected & (gap < self.gap_floor)).sum())
        min_gap = np.where(detected, gap, np.inf).min(axis=1)

        # distance error, eq. (7) and eq. (9)
        ed_vec = pd - p
        e_d = np.sqrt((ed_vec * ed_vec).sum(axis=1))
        ud = np.divide(ed_vec, e_d[:, None], out=np.zeros_like(ed_vec), where=e_d[:, None] > 0.0)
        rho_d_safe = np.maximum(rho_d, 1e-300)
        r_d = e_d / rho_d_safe
        r_dc = np.minimum(r_d, rmax)
        eps_d = -np.log1p(-r_dc)
        v_r = ((ph.k_d * eps_d + ph.lambda_d * (rho_d - ph.rho_d_inf) * r_dc)[:, None] * ud
               + pd_dot + ph.eta * v_col)
        push = eps_d * (ud * v_col).sum(axis=1)
        rho_d_dot = -ph.lambda_d * (rho_d - ph.rho_d_inf) - ph.gamma * np.minimum(0.0, push)

        # velocity error and eq. (10)
        ev_vec = v_r - v
        e_v = np.sqrt((ev_vec * ev_vec).sum(axis=1))
        uv = np.divide(ev_vec, e_v[:, None], out=np.zeros_like(ev_vec), where=e_v[:, None] > 0.0)
        rho_v = (self.v_rho0 - ph.rho_v_inf) * np.exp(-ph.lambda_v * (t - self.v_t0)) + ph.rho_v_inf
        r_v = e_v / rho_v
        eps_v = -np.log1p(-np.minimum(r_v, rmax))
        u = (ph.k_v * eps_v)[:, None] * uv

        # eq. (1)
        v_dot = u + self.world.disturbance.accel(t)
        dy = np.concatenate([v.ravel(), v_dot.ravel(), pd_dot.ravel(), rho_d_dot])
        return _Eval(dy=dy, p=p, v=v, pd=pd, rho_d=rho_d, leaders=lp, z=z, xi=xi, r_d=r_d, r_v=r_v,
                     e_d=e_d, e_v=e_v, rho_v=rho_v, u=u, v_col=v_col, min_gap=min_gap, contacts=contacts)

    def rhs(self, t, y):
        self.rhs_evals += 1
        if self.rhs_evals > self.rhs_budget:
            raise ReferenceBudgetExceeded(
                f"reference: more than {self.rhs_budget} right-hand-side evaluations by t = {t:.6g} s")
        dy = self.evaluate(t, y).dy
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
        if hc.any():
            delta = ev.xi * ((self.c_rho0 - cy.rho_inf) * np.exp(-cy.lambda_ * (t - self.c_t0)) + cy.rho_inf)
            self.c_rho0 = np.where(hc, cy.rho0_gain * np.abs(delta) + cy.rho0_offset, self.c_rho0)
            self.c_t0 = np.where(hc, t, self.c_t0)
        if hd.any():
            y[9 * n: 10 * n] = np.where(hd, ph.rho_d0_gain * ev.e_d + ph.rho_d0_offset, y[9 * n: 10 * n])
        if hv.any():
            # e_v depends on rho_d through eq. (7): size rho_v from e_v after the rho_d reset
            ev2 = self.evaluate(t, y) if hd.any() else ev
            self.v_rho0 = np.where(hv, ph.rho_v0_gain * ev2.e_v + ph.rho_v0_offset, self.v_rho0)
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
                  ) -> tuple[Recorder, dict, float, str | None]:
    """Integrate ``scenario``'s continuous closed loop; returns (recorder, counters, wall seconds, error or None).

    Same contract as :func:`launch.inprocess.run_inprocess`: an exception (or the
    restart / evaluation budget running out, or a solver failure) ends the run;
    what was recorded so far is kept and the error is returned.
    ``max_step`` is passed to solve_ivp (the breach event is checked at every solver step).
    """
    sc = scenario
    n = sc.team.followers
    steps, dt = sc.steps, sc.dt
    rec = Recorder(sc, engine="reference", seed=seed, steps=steps, dt=dt)
    counters = {"consensus_breaches": 0, "distance_breaches": 0, "velocity_breaches": 0, "contacts": 0,
                "nonfinite_commands": 0, "worst_consensus_ratio": 0.0, "worst_distance_ratio": 0.0,
                "worst_velocity_ratio": 0.0, "restarts": 0, "rhs_evaluations": 0, "solver_steps": 0}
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

        if steps == 0:
            record_grid(1, None)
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
    return rec, counters, wall, error
