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
* eqs. (7)-(10), the agents' own functions (agents/tracking.py, funnels.py) called
  per follower (:func:`closed_loop`), with p_dot^d = the eq. (2) right-hand side, eq. (9)
  integrated as an ODE, u applied continuously (no sample-and-hold, no float32 rounding); eq. (10)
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
the agents do (``agents.funnels.recovered_funnel`` with the scenario's funnel records;
t^0 = t_event; rho_i^d is a state and is simply reset), counted, and the integration
restarts from there. The event is checked at the end of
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

from agents.consensus import consensus_gains, edge_flow, estimate_rate
from agents.funnels import exponential_funnel, funnel_decay, initial_funnel, recovered_funnel, transformed_distance
from agents.jit import kernel, records
from agents.tracking import (acceleration_command, distance_funnel_rate, reference_velocity, repulsive_velocity,
                             tracking_gains, unit)
from launch.analysis.metrics import Recorder
from launch.engines.inprocess import true_estimate_target
from protocol.messages import FollowerStatus
from sim_server.world import World

__all__ = ["run_reference", "ReferenceModel", "closed_loop", "fast_leaders", "MAX_RESTARTS", "MAX_RHS_EVALUATIONS"]

MAX_RESTARTS = 10_000
"""Breach restarts allowed in one run before it is stopped with an error."""
MAX_RHS_EVALUATIONS = 5_000_000
"""Right-hand-side evaluations allowed in one run (about 8 min of CPU; Table 1 over 20 s needs ~0.8 M)."""
WINDOW_S = 1.0
"""Length of one solve_ivp call [s]: the recorder and ``progress`` are fed after each window."""
_EVENT_TOL = 1e-9
"""At a breach event, every normalised error within this of funnel_ratio_max is recovered."""

FOLLOWER_EVAL = np.dtype([
    ("e_d", "f8"), ("r_d", "f8"),  # |e_d| [m], |e_d|/rho_d (unclamped)
    ("e_v", "f8"), ("rho_v", "f8"), ("r_v", "f8"),  # |e_v| [m/s], rho_v [m/s], |e_v|/rho_v (unclamped)
    ("u", "f8", (3,)),  # eq. (10) [m/s^2]
    ("v_col", "f8", (3,)),  # eq. (8) [m/s]
    ("contacts", "i8"),  # detected agents closer than 2R + gap floor
], align=True)
"""What :func:`closed_loop` computes for one follower besides the state derivative."""


class ReferenceBudgetExceeded(RuntimeError):
    """Too many right-hand-side evaluations: the run is stopped rather than left to hang."""


@dataclass(slots=True)
class _Eval:
    """Everything the closed loop computes at one (t, y)."""

    dy: np.ndarray
    p: np.ndarray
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
    contacts: int


@kernel
def closed_loop(t, y, z, zdot, leaders, accel, ea, eb, c_rho0, c_t0, v_rho0, v_t0, cons, track, detection_radius,
                dy, xi, out) -> None:
    """Eqs. (1), (2), (7)-(10) of the whole team at (t, y), per follower with the agents' equations.

    ``y`` (10 N) is p (N, 3), v (N, 3), p^d (N, 3), rho^d (N); ``z``, ``zdot`` (N, 3) the observed
    leaders' averages, ``leaders`` (M, 3) their positions, ``accel`` (N, 3) the disturbance; ``ea``,
    ``eb`` (Q,) the edges (a < b) with their funnels' rho0, t0 (Q, 3); ``v_rho0``, ``v_t0`` (N,) the
    velocity funnels'; ``cons``, ``track``: the CONSENSUS and TRACKING records. Writes dy (10 N),
    xi (Q, 3) unclamped and ``out`` (N,) :data:`FOLLOWER_EVAL`. Normalised errors are capped at the
    funnels' ratio_max inside the barrier terms (eqs. 2, 7, 9, 10): the solver may probe trial states
    past a funnel; the breach event, which sees the uncapped ratios, stops the integration there.
    """
    c = cons[0]
    g = track[0]
    n = z.shape[0]
    p = y[:3 * n].reshape(n, 3)
    v = y[3 * n:6 * n].reshape(n, 3)
    pd = y[6 * n:9 * n].reshape(n, 3)
    rmax = c.funnel.ratio_max
    # eq. (2): each edge's flow, taken from its lower end and given to its upper one
    coupling = np.zeros((n, 3))
    for q in range(ea.shape[0]):
        a, b = ea[q], eb[q]
        for m in range(3):
            rho = exponential_funnel(c_rho0[q, m], funnel_decay(t - c_t0[q, m], c.funnel), c.funnel)
            x = (pd[a, m] - pd[b, m]) / rho
            xi[q, m] = x
            flow = edge_flow(min(max(x, -rmax), rmax), rho, c.k)
            coupling[a, m] += flow
            coupling[b, m] -= flow
    # eq. (8) sees every other follower and every leader within d_r (true positions)
    centres = np.concatenate((p, leaders))
    det = np.empty_like(centres)
    for i in range(n):
        pi = p[i]
        k = 0
        for j in range(centres.shape[0]):
            d0, d1, d2 = pi[0] - centres[j, 0], pi[1] - centres[j, 1], pi[2] - centres[j, 2]
            if j != i and math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) <= detection_radius:
                det[k] = centres[j]
                k += 1
        v_col, _, contacts = repulsive_velocity(pi, det[:k], g.repulsion)
        pd_dot = estimate_rate(pd[i], z[i], zdot[i], coupling[i], c.k_r)
        unit_d, e_d = unit((pd[i, 0] - pi[0], pd[i, 1] - pi[1], pd[i, 2] - pi[2]))
        rho_d = y[9 * n + i]
        r_d = e_d / max(rho_d, 1e-300)
        r_dc = min(r_d, rmax)
        eps_d = transformed_distance(r_dc)
        v_r = reference_velocity(eps_d, r_dc, rho_d, unit_d, pd_dot, v_col, g)
        unit_v, e_v = unit((v_r[0] - v[i, 0], v_r[1] - v[i, 1], v_r[2] - v[i, 2]))
        rho_v = exponential_funnel(v_rho0[i], funnel_decay(t - v_t0[i], g.velocity), g.velocity)
        r_v = e_v / rho_v
        u = acceleration_command(transformed_distance(min(r_v, rmax)), unit_v, g)
        o = out[i]
        for m in range(3):
            dy[3 * i + m] = v[i, m]  # eq. (1)
            dy[3 * n + 3 * i + m] = u[m] + accel[i, m]
            dy[6 * n + 3 * i + m] = pd_dot[m]
            o.u[m] = u[m]
            o.v_col[m] = v_col[m]
        dy[9 * n + i] = distance_funnel_rate(rho_d, eps_d, unit_d, v_col, g)
        o.e_d = e_d
        o.r_d = r_d
        o.e_v = e_v
        o.rho_v = rho_v
        o.r_v = r_v
        o.contacts = contacts


def _each(fn, x: np.ndarray, f) -> np.ndarray:
    """``fn(x, f)`` for every element of the array ``x`` (agents.funnels' scalar functions)."""
    return np.array([fn(e, f) for e in np.ravel(x).tolist()], dtype=np.float64).reshape(np.shape(x))


def fast_leaders(lead):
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
        self.ratio_max = float(sc.numerics.funnel_ratio_max)
        self.cons = consensus_gains(sc.cyber, sc.numerics, sc.dt)  # its funnel, k and k_r (not its sampling)
        self.track = tracking_gains(sc)  # its gains, funnels and eq. (8)'s geometry
        self.funnels = {"consensus": self.cons[0]["funnel"], "distance": self.track[0]["distance"],
                        "velocity": self.track[0]["velocity"]}
        # z_i = W_i . p^l: the average of the leaders follower i observes (true states)
        self.W = np.zeros((n, m))
        for i, s in enumerate(sc.leader_sets):
            self.W[i, s] = 1.0 / len(s)
        edges = sc.edges
        self.q = len(edges)
        self.ea = np.array([a for a, _ in edges], dtype=np.intp)
        self.eb = np.array([b for _, b in edges], dtype=np.intp)
        # each follower's incident edges, for its FollowerStatus.consensus_ratio
        self.incident = [np.flatnonzero((self.ea == i) | (self.eb == i)) for i in range(n)]
        self._dy = np.empty(10 * n)
        self._xi = np.empty((self.q, 3))
        self._out = records(FOLLOWER_EVAL, n)
        self._fast = fast_leaders(world.leaders)
        # piecewise-constant funnel parameters (set by init_state / recover)
        self.c_rho0 = np.zeros((self.q, 3))
        self.c_t0 = np.zeros((self.q, 3))
        self.v_rho0 = np.zeros(n)
        self.v_t0 = np.zeros(n)
        self.rhs_evals = 0
        self.rhs_budget = MAX_RHS_EVALUATIONS
        self.worst = {"consensus": 0.0, "distance": 0.0, "velocity": 0.0, "accel": 0.0}

    # ---- state -------------------------------------------------------------
    def init_state(self) -> np.ndarray:
        """y(0) and the initial funnels of Table 1 (every t^0 = 0)."""
        n, f = self.n, self.funnels
        w = self.world
        p0 = np.array(w.positions, dtype=np.float64)
        v0 = np.zeros((n, 3))
        pd0 = self.W @ w.leaders.positions(0.0)  # p_i^d(0) = z_i(0)
        rho_d0 = _each(initial_funnel, np.linalg.norm(pd0 - p0, axis=1), f["distance"])
        self.c_rho0 = _each(initial_funnel, pd0[self.ea] - pd0[self.eb], f["consensus"])
        self.c_t0 = np.zeros((self.q, 3))
        y0 = np.concatenate([p0.ravel(), v0.ravel(), pd0.ravel(), rho_d0])
        # rho_v^0 = gain e_v(0) + offset; e_v does not depend on rho_v, so any positive value sizes it
        self.v_rho0 = np.ones(n)
        self.v_t0 = np.zeros(n)
        self.v_rho0 = _each(initial_funnel, self.evaluate(0.0, y0).e_v, f["velocity"])
        return y0

    # ---- the closed loop ---------------------------------------------------
    def leader_states(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """True leader positions and velocities at t, (M, 3) each [m, m/s; world]."""
        if self._fast is not None:
            return self._fast(t)
        lead = self.world.leaders
        return lead.positions(t), lead.velocities(t)

    def evaluate(self, t: float, y: np.ndarray, full: bool = True):
        """Eqs. (1), (2), (7)-(10) at (t, y) (:func:`closed_loop`, leaders true, disturbance the world's).

        Returns the state derivative, or with ``full`` an :class:`_Eval` with every intermediate.
        """
        n = self.n
        y = np.ascontiguousarray(y, dtype=np.float64)
        lp, lv = self.leader_states(t)
        z = self.W @ lp  # z_i: average of the observed leaders (true positions)
        closed_loop(t, y, z, self.W @ lv, np.ascontiguousarray(lp), self.world.disturbance.accel(t), self.ea, self.eb,
                    self.c_rho0, self.c_t0, self.v_rho0, self.v_t0, self.cons, self.track,
                    self.sc.sensing.detection_radius_m, self._dy, self._xi, self._out)
        if not full:
            return self._dy.copy()
        o = self._out
        return _Eval(dy=self._dy.copy(), p=y[:3 * n].reshape(n, 3).copy(), pd=y[6 * n:9 * n].reshape(n, 3).copy(),
                     rho_d=y[9 * n:].copy(), leaders=lp.copy(), z=z,
                     xi=self._xi.copy(), r_d=o["r_d"].copy(), r_v=o["r_v"].copy(), e_d=o["e_d"].copy(),
                     e_v=o["e_v"].copy(), rho_v=o["rho_v"].copy(), u=o["u"].copy(), v_col=o["v_col"].copy(),
                     contacts=int(o["contacts"].sum()))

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
        n, f = self.n, self.funnels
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
            fc = f["consensus"]
            rho = [exponential_funnel(r0, funnel_decay(t - t0, fc), fc) for r0, t0 in zip(self.c_rho0.ravel().tolist(),
                                                                                           self.c_t0.ravel().tolist())]
            new = _each(recovered_funnel, ev.xi * np.reshape(rho, (-1, 3)), fc)
            self.c_rho0 = np.where(hc, new, self.c_rho0)
            self.c_t0 = np.where(hc, t, self.c_t0)
        if hd.any():
            y[9 * n: 10 * n] = np.where(hd, _each(recovered_funnel, ev.e_d, f["distance"]), y[9 * n: 10 * n])
        if hv.any():
            # e_v depends on rho_d through eq. (7): size rho_v from e_v after the rho_d reset
            ev2 = self.evaluate(t, y) if hd.any() else ev
            self.v_rho0 = np.where(hv, _each(recovered_funnel, ev2.e_v, f["velocity"]), self.v_rho0)
            self.v_t0 = np.where(hv, t, self.v_t0)
        return y, {"consensus_breaches": int(hc.sum()), "distance_breaches": int(hd.sum()),
                   "velocity_breaches": int(hv.sum())}

    def statuses(self, ev: _Eval) -> list[FollowerStatus]:
        axi = np.abs(ev.xi)
        return [FollowerStatus(
            estimate=ev.pd[i].copy(), leader_average=ev.z[i].copy(), distance_error=float(ev.e_d[i]),
            distance_funnel=float(ev.rho_d[i]), velocity_error=float(ev.e_v[i]),
            velocity_funnel=float(ev.rho_v[i]), command=ev.u[i].copy(), repulsive_velocity=ev.v_col[i].copy(),
            consensus_ratio=float(axi[inc].max()) if inc.size else 0.0,
        ) for i, inc in enumerate(self.incident)]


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
        counters.update({f"worst_{k}_ratio": model.worst[k] for k in ("consensus", "distance", "velocity")},
                        rhs_evaluations=model.rhs_evals, peak_accel_solver_mps2=model.worst["accel"])
    return rec, counters, wall, error
