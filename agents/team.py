"""The whole team's control period in one compiled pass: every follower's own step kernels, follower after follower.

The same kernels a :class:`agents.follower.Follower` calls (its finiteness checks, its leader filter,
:func:`agents.consensus.node_drift`, :func:`agents.consensus.consensus_step`,
:func:`agents.follower.physical_step`) on the same numbers, so every follower's command is the
per-follower step's bit for bit; only the loop around them is compiled. The state is the
followers' own records stacked, one row (or one block of rows) per follower, and the tick is
agents/driver.py's as the in-process engine runs it: every follower's message of step k (sense,
prepare) before any follower reads its G^f neighbours' (exchange, command).
"""

from __future__ import annotations

import numpy as np

from agents.consensus import consensus_step, node_drift
from agents.follower import Follower, N_OUT, all_finite, all_finite_rows, physical_step
from agents.jit import kernel, records
from agents.leader_filter import (COMPLEMENTARY, DIFFERENTIATOR, ComplementaryFilter, TrackingDifferentiator,
                                  complementary_average, differentiated_average, filter_start, mean_rows)
from protocol.messages import TeamStatus

__all__ = ["Team", "team_step"]

_node_drift = kernel(node_drift)  # the equation as written in agents/consensus.py, compiled for the loop

# which leader filter (Follower.filter): none (raw average), tracking differentiator, complementary
_RAW, _DIFFERENTIATOR, _COMPLEMENTARY = 0, 1, 2
# team_step's result: -1, or follower * _FAULTS + fault
_OWN_NONFINITE, _FIRST_LEADERS_NONFINITE, _FAULTS = 0, 1, 2


@kernel
def team_step(step, t, pos, vel, det, det_count, det_start, lead, lead_start, n_lp, n_lv, nb, nb_start, nb_est,
              nb_drift, nb_degree, layers, edges, cgains, h, drift_decay, kind, td_gains, cf_gains, x1, x2, x_start, p,
              msg_est, msg_drift, z, zdot, flags, counts, ratios, out) -> int:
    """Step k of every follower: Follower.sense, prepare (all), then exchange and command (each).

    Per step: ``pos``, ``vel`` (N, 3) own states, ``det`` stacked detections, ``det_count[i]`` of them
    follower i's (their offsets go to the scratch ``det_start`` (N + 1,)); ``lead`` stacked observed leaders
    (positions then, if measured, velocities: ``n_lp[i]``, ``n_lv[i]`` rows from ``lead_start[i]``).
    Constant: ``nb`` the G^f neighbours flat, follower i's at ``nb_start[i]:nb_start[i + 1]`` (``edges``'
    records at 3 times that), ``nb_*`` scratch rows of that length; ``layers`` (N,) PHYSICAL; ``cgains`` CONSENSUS;
    ``h``, ``drift_decay`` node_drift's; ``kind`` the leader filter, ``td_gains``/``cf_gains`` its
    record; ``x1``, ``x2`` its state, follower i's at ``x_start[i]:x_start[i + 1]``. State (N, ...):
    ``p`` p_i^d; ``msg_est``, ``msg_drift`` the messages of step k; ``z``, ``zdot``; ``flags`` (N, 2)
    estimator initialised, leaders seen; ``counts`` (N, 2) consensus breaches, rejected observations;
    ``ratios`` (N, 2) last and worst consensus ratio; ``out`` (N, 10) physical_step's.
    Returns -1, or follower * 2 + fault for an observation the run cannot go on from.
    """
    n = pos.shape[0]
    det_start[0] = 0
    for i in range(n):
        det_start[i + 1] = det_start[i] + det_count[i]
    for i in range(n):  # sense and prepare: every message of the step is out before any is read
        if not all_finite(pos[i], vel[i], det[det_start[i]:det_start[i + 1]]):
            return i * _FAULTS + _OWN_NONFINITE
        a = lead_start[i]
        lp = lead[a:a + n_lp[i]]
        lv = lead[a + n_lp[i]:a + n_lp[i] + n_lv[i]]
        if all_finite_rows(lp, lv):
            s0, s1 = x_start[i], x_start[i + 1]
            if kind == _RAW:
                zi, zdi = mean_rows(lp.ravel()), mean_rows(lv.ravel())
            elif step == 0:
                measured = td_gains[0].measured if kind == _DIFFERENTIATOR else cf_gains[0].measured
                zi, zdi = filter_start(lp, lv, x1[s0:s1], x2[s0:s1], measured)
            elif kind == _DIFFERENTIATOR:
                zi, zdi = differentiated_average(lp, lv, x1[s0:s1], x2[s0:s1], td_gains)
            else:
                zi, zdi = complementary_average(lp, lv, x1[s0:s1], x2[s0:s1], cf_gains)
            z[i, 0], z[i, 1], z[i, 2] = zi
            zdot[i, 0], zdot[i, 1], zdot[i, 2] = zdi
            flags[i, 1] = True
        else:
            counts[i, 1] += 1
            if not flags[i, 1]:
                return i * _FAULTS + _FIRST_LEADERS_NONFINITE
        if step == 0:
            p[i, 0], p[i, 1], p[i, 2] = z[i, 0], z[i, 1], z[i, 2]
            flags[i, 0] = False
        msg_est[i, 0], msg_est[i, 1], msg_est[i, 2] = p[i, 0], p[i, 1], p[i, 2]
        d = _node_drift(p[i], z[i], zdot[i], h, drift_decay)
        msg_drift[i, 0], msg_drift[i, 1], msg_drift[i, 2] = d
    for i in range(n):  # exchange (eq. 2 from the neighbours' messages of step k) and command
        b0, b1 = nb_start[i], nb_start[i + 1]
        for r in range(b0, b1):
            j = nb[r]
            for m in range(3):
                nb_est[r, m] = msg_est[j, m]
                nb_drift[r, m] = msg_drift[j, m]
            nb_degree[r] = nb_start[j + 1] - nb_start[j]
        p0, p1, p2, breaches, rmax = consensus_step(t, msg_est[i], msg_drift[i], nb_est[b0:b1], nb_drift[b0:b1],
                                                    nb_degree[b0:b1], edges[3 * b0:3 * b1], flags[i, 0], cgains)
        if b1 > b0:  # with no edge there are no funnels to size: never initialised
            if flags[i, 0]:
                counts[i, 0] += breaches
                w = ratios[i, 1]
                ratios[i, 1] = rmax if rmax > w else w
                ratios[i, 0] = rmax
            flags[i, 0] = True
        p[i, 0], p[i, 1], p[i, 2] = p0, p1, p2
        physical_step(step, t, msg_est[i], p[i], pos[i], vel[i], det[det_start[i]:det_start[i + 1]],
                      layers[i:i + 1], out[i])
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
        est0 = followers[0].estimator
        self.layers = np.concatenate([f._layer for f in followers])
        self.edges = np.concatenate([f.estimator._edges for f in followers])
        self.cgains = est0.gains
        self.h, self.drift_decay = est0._h, est0._drift_decay
        filt = followers[0].filter
        self.kind = {TrackingDifferentiator: _DIFFERENTIATOR, ComplementaryFilter: _COMPLEMENTARY}.get(type(filt), _RAW)
        self.td_gains = filt.gains if self.kind == _DIFFERENTIATOR else records(DIFFERENTIATOR)
        self.cf_gains = filt.gains if self.kind == _COMPLEMENTARY else records(COMPLEMENTARY)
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
        self.x1, self.x2 = np.zeros(self.x_start[-1]), np.zeros(self.x_start[-1])
        self.p, self.msg_est, self.msg_drift = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        self.z, self.zdot = np.zeros((n, 3)), np.zeros((n, 3))
        self.flags = np.zeros((n, 2), dtype=np.bool_)
        self.counts = np.zeros((n, 2), dtype=np.int64)
        self.ratios = np.zeros((n, 2))
        self.out = np.zeros((n, N_OUT))
        self.det_start = np.zeros(n + 1, dtype=np.int64)

    def step(self, obs) -> np.ndarray:
        """Every follower's step k from the world's TeamObservation (no look-ahead); u_k (N, 3), overwritten
        by the next step. A follower whose own observation is not finite, or whose first leader observation
        is not, stops the run (ValueError naming it)."""
        fault = team_step(obs.step, obs.t, obs.position, obs.velocity, obs.detections,
                          np.array(obs.detection_counts, dtype=np.int64), self.det_start, obs.leader_rows,
                          self.lead_start, self.n_lp, self.n_lv, self.nb, self.nb_start, self.nb_est, self.nb_drift,
                          self.nb_degree, self.layers, self.edges, self.cgains,
                          self.h, self.drift_decay, self.kind, self.td_gains, self.cf_gains, self.x1, self.x2,
                          self.x_start, self.p, self.msg_est, self.msg_drift, self.z, self.zdot, self.flags,
                          self.counts, self.ratios, self.out)
        if fault >= 0:
            i, what = divmod(fault, _FAULTS)
            raise ValueError(f"follower {i}: " + ("first leader observation is not finite"
                                                  if what == _FIRST_LEADERS_NONFINITE else
                                                  f"own observation at step {obs.step} is not finite"))
        return self.out[:, 0:3]

    def status(self) -> TeamStatus:
        """Every follower's FollowerStatus of the last step, as columns (new arrays)."""
        o = self.out.copy()
        return TeamStatus(estimate=self.msg_est.copy(), leader_average=self.z.copy(), distance_error=o[:, 3],
                          distance_funnel=o[:, 4], velocity_error=o[:, 5], velocity_funnel=o[:, 6],
                          command=o[:, 0:3], repulsive_velocity=o[:, 7:10], consensus_ratio=self.ratios[:, 0].copy())

    def reports(self) -> list[dict]:
        """Every follower's ``Follower.report()``, in id order."""
        s = self.layers["state"]
        rows = zip(*(s[k].tolist() for k in ("distance_breaches", "velocity_breaches", "contacts", "nonfinite_commands",
                                             "peak_d", "peak_v")), self.counts.tolist(), self.ratios[:, 1].tolist())
        return [{"distance_breaches": d, "velocity_breaches": v, "contacts": c, "nonfinite_commands": nf,
                 "rejected_observations": rejected, "consensus_breaches": breaches, "worst_consensus_ratio": worst,
                 "worst_distance_ratio": peak_d, "worst_velocity_ratio": peak_v}
                for d, v, c, nf, peak_d, peak_v, (breaches, rejected), worst in rows]
