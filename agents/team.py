"""The whole team's control period in one compiled pass: every follower's own step kernels, follower after follower.

The kernels a :class:`agents.follower.Follower`'s methods are (:func:`agents.follower.sense_step`,
:func:`agents.follower.prepare_step`, :func:`agents.consensus.exchange_step`, :func:`agents.follower.command_step`)
on the same numbers, so every follower's command is the per-follower step's bit for bit; only the loop
around them is compiled. The state is the
followers' own records stacked, one row (or one block of rows) per follower, and the tick is
agents/driver.py's as the in-process engine runs it: every follower's message of step k (sense,
prepare) before any follower reads its G^f neighbours' (exchange, command).
"""

from __future__ import annotations

import numpy as np

from agents.consensus import exchange_step
from agents.follower import (FIRST_REJECTED, N_OUT, SENSED, Follower, O_E_D, O_E_V, O_RHO_D, O_RHO_V, O_VCOL,
                             command_step, prepare_step, sense_step)
from agents.jit import kernel
from protocol.messages import TeamStatus

__all__ = ["Team", "team_step"]

# team_step's result: -1, or follower * _FAULTS + fault
_OWN_NONFINITE, _FIRST_LEADERS_NONFINITE, _FAULTS = 0, 1, 2


@kernel
def team_step(step, t, pos, vel, det, det_count, det_start, lead, lead_start, n_lp, n_lv, nb, nb_start, nb_est,
              nb_drift, nb_degree, ticks, estimators, edges, cgains, layers, sensed, h, drift_decay, kind, td_gains,
              cf_gains, x1, x2, x_start, out) -> int:
    """Step k of every follower: Follower.sense, prepare (all), then exchange and command (each), by the
    Follower's own kernels on row i of the stacked records.

    Per step: ``pos``, ``vel`` (N, 3) own states, ``det`` stacked detections, ``det_count[i]`` of them
    follower i's (their offsets go to the scratch ``det_start`` (N + 1,)); ``lead`` stacked observed leaders
    (positions then, if measured, velocities: ``n_lp[i]``, ``n_lv[i]`` rows from ``lead_start[i]``).
    Constant: ``nb`` the G^f neighbours flat, follower i's at ``nb_start[i]:nb_start[i + 1]`` (``edges``'
    records at 3 times that), ``nb_*`` scratch rows of that length; ``cgains`` CONSENSUS; ``h``,
    ``drift_decay`` node_drift's; ``kind`` the leader filter, ``td_gains``/``cf_gains`` its record. State, row
    (or block) i follower i's: ``ticks`` (N,) TICK, ``estimators`` (N,) ESTIMATOR, ``layers`` (N,) PHYSICAL,
    ``sensed`` (N, rows, 3), the filter's ``x1``, ``x2`` at ``x_start[i]:x_start[i + 1]``, ``out`` (N, 10).
    Returns -1, or follower * 2 + fault for an observation the run cannot go on from (the team engine stops
    on any own observation that is not finite).
    """
    n = pos.shape[0]
    det_start[0] = 0
    for i in range(n):
        det_start[i + 1] = det_start[i] + det_count[i]
    for i in range(n):  # sense and prepare: every message of the step is out before any is read
        if sense_step(step, t, pos[i], vel[i], det[det_start[i]:det_start[i + 1]], ticks[i:i + 1],
                      sensed[i]) != SENSED:
            return i * _FAULTS + _OWN_NONFINITE
        a, s0, s1 = lead_start[i], x_start[i], x_start[i + 1]
        if prepare_step(step, t, lead[a:a + n_lp[i]], lead[a + n_lp[i]:a + n_lp[i] + n_lv[i]], ticks[i:i + 1],
                        estimators[i:i + 1], kind, td_gains, cf_gains, x1[s0:s1], x2[s0:s1], h,
                        drift_decay) == FIRST_REJECTED:
            return i * _FAULTS + _FIRST_LEADERS_NONFINITE
    for i in range(n):  # exchange (eq. 2 from the neighbours' messages of step k) and command
        b0, b1 = nb_start[i], nb_start[i + 1]
        for r in range(b0, b1):
            j = nb[r]
            for m in range(3):  # j's message of step k: its prepared p_j^d(t_k) and D_j
                nb_est[r, m] = ticks[j].pd_k[m]
                nb_drift[r, m] = estimators[j].drift[m]
            nb_degree[r] = nb_start[j + 1] - nb_start[j]
        exchange_step(t, estimators[i:i + 1], nb_est[b0:b1], nb_drift[b0:b1], nb_degree[b0:b1], edges[3 * b0:3 * b1],
                      cgains)
        command_step(ticks[i:i + 1], estimators[i:i + 1], layers[i:i + 1], sensed[i], out[i])
    return -1


def _starts(counts) -> np.ndarray:
    """Offsets of consecutive blocks of ``counts`` rows: (len + 1,), block i at [s[i], s[i + 1])."""
    return np.concatenate(([0], np.cumsum(np.asarray(counts, dtype=np.int64)))).astype(np.int64)


class Team:
    """Every follower of ``scenario`` (``controller.kind = "proposed"``) as stacked records, for :func:`team_step`.

    Built from the followers' own constructors (agents.follower.Follower), so every record starts as a
    Follower's does; :meth:`step` is :func:`agents.driver.begin` for every follower then
    :func:`agents.driver.finish` for each, as the in-process engine drives them.
    """

    def __init__(self, scenario):
        sc = scenario
        self.n = n = sc.team.followers
        followers = [Follower(scenario=sc, follower=i) for i in range(n)]
        f0, est0 = followers[0], followers[0].estimator
        self.ticks = np.concatenate([f._tick for f in followers])
        self.estimators = np.concatenate([f.estimator.state for f in followers])
        self.layers = np.concatenate([f._layer for f in followers])
        self.edges = np.concatenate([f.estimator._edges for f in followers])
        self.sensed = np.stack([f._sensed for f in followers])
        self.cgains = est0.gains
        self.h, self.drift_decay = est0._h, est0._drift_decay
        self.kind, self.td_gains, self.cf_gains = f0._kind, f0._td_gains, f0._cf_gains
        self.nb = np.array([j for row in sc.neighbors for j in row], dtype=np.int64)
        self.nb_start = _starts([len(row) for row in sc.neighbors])
        k = self.nb.shape[0]
        self.nb_est, self.nb_drift, self.nb_degree = np.zeros((k, 3)), np.zeros((k, 3)), np.zeros(k)
        observed = [len(s) for s in sc.leader_sets]
        measured = sc.sensing.leader_velocity == "measured"
        self.n_lp = np.array(observed, dtype=np.int64)
        self.n_lv = self.n_lp if measured else np.zeros(n, dtype=np.int64)
        self.lead_start = _starts(self.n_lp + self.n_lv)[:-1]
        self.x_start = 3 * _starts(self.n_lp)
        self.x1 = np.concatenate([f._x1 for f in followers])
        self.x2 = np.concatenate([f._x2 for f in followers])
        self.out = np.zeros((n, N_OUT))
        self.det_start = np.zeros(n + 1, dtype=np.int64)

    def step(self, obs) -> np.ndarray:
        """Every follower's step k from the world's TeamObservation (no look-ahead); u_k (N, 3), overwritten
        by the next step. A follower whose own observation is not finite, or whose first leader observation
        is not, stops the run (ValueError naming it)."""
        fault = team_step(obs.step, obs.t, obs.position, obs.velocity, obs.detections,
                          np.array(obs.detection_counts, dtype=np.int64), self.det_start, obs.leader_rows,
                          self.lead_start, self.n_lp, self.n_lv, self.nb, self.nb_start, self.nb_est, self.nb_drift,
                          self.nb_degree, self.ticks, self.estimators, self.edges, self.cgains, self.layers,
                          self.sensed, self.h, self.drift_decay, self.kind, self.td_gains, self.cf_gains, self.x1,
                          self.x2, self.x_start, self.out)
        if fault >= 0:
            i, what = divmod(fault, _FAULTS)
            raise ValueError(f"follower {i}: " + ("first leader observation is not finite"
                                                  if what == _FIRST_LEADERS_NONFINITE else
                                                  f"own observation at step {obs.step} is not finite"))
        return self.out[:, 0:3]

    def status(self) -> TeamStatus:
        """Every follower's FollowerStatus of the last step, as columns (new arrays)."""
        o = self.out.copy()
        ticks, est = self.ticks.view(np.ndarray), self.estimators.view(np.ndarray)
        return TeamStatus(estimate=ticks["status_pd"].copy(), leader_average=ticks["status_z"].copy(),
                          distance_error=o[:, O_E_D], distance_funnel=o[:, O_RHO_D], velocity_error=o[:, O_E_V],
                          velocity_funnel=o[:, O_RHO_V], command=o[:, 0:3], repulsive_velocity=o[:, O_VCOL:O_VCOL + 3],
                          consensus_ratio=est["last_ratio_max"].copy())

    def reports(self) -> list[dict]:
        """Every follower's ``Follower.report()``, in id order."""
        s = self.layers.view(np.ndarray)["state"]
        est, ticks = self.estimators.view(np.ndarray), self.ticks.view(np.ndarray)
        rows = zip(*(s[k].tolist() for k in ("distance_breaches", "velocity_breaches", "contacts", "nonfinite_commands",
                                             "peak_d", "peak_v")), ticks["rejected"].tolist(), est["breaches"].tolist(),
                   est["worst_ratio"].tolist())
        return [{"distance_breaches": d, "velocity_breaches": v, "contacts": c, "nonfinite_commands": nf,
                 "rejected_observations": rejected, "consensus_breaches": breaches, "worst_consensus_ratio": worst,
                 "worst_distance_ratio": peak_d, "worst_velocity_ratio": peak_v}
                for d, v, c, nf, peak_d, peak_v, rejected, breaches, worst in rows]
