"""One follower's controller: cyber layer (eq. 2) + physical layer (eqs. 7-10).

The step code every engine runs. It sees only what follower i would see: its
own observation (state, detections, observed leaders) and its G^f neighbours'
consensus messages. No I/O here; engines and transports carry the numbers.

One control step k, in this order (the tick order of every engine):
  1. ``begin(obs)``       -> the ConsensusMessage of exchange 0 to publish;
  2. ``exchange(msgs)``   -> the next exchange's message, or None when the step's
                             ``consensus_substeps`` exchanges are done;
  3. ``command()``        -> (u_k, FollowerStatus): the acceleration to hold over
                             [t_k, t_k + h).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.consensus import ConsensusEstimator
from agents.funnels import initial_funnel, recovered_funnel, transformed_distance
from agents.leader_filter import make_leader_filter
from agents.tracking import (
    acceleration_command,
    distance_funnel_rate,
    reference_velocity,
    repulsive_velocity,
    unit,
)
from protocol.messages import ConsensusMessage, FollowerObservation

__all__ = ["Follower", "FollowerStatus"]


@dataclass(slots=True)
class FollowerStatus:
    """Follower i's internals at step k, for logs and figures (not sent to the vehicle)."""

    estimate: np.ndarray
    """p_i^d(t_k) [m; world]."""
    leader_average: np.ndarray
    """z_i(t_k): filtered average of the observed leaders [m; world]."""
    distance_error: float
    """e_i^d = |p_i^d - p_i^f| [m]."""
    distance_funnel: float
    """rho_i^d [m] (eq. 9)."""
    velocity_error: float
    """e_i^v = |v_i^r - v_i^f| [m/s]."""
    velocity_funnel: float
    """rho_i^v [m/s]."""
    command: np.ndarray
    """u_i^f [m/s^2; world] (eq. 10)."""
    repulsive_velocity: np.ndarray
    """v_i^col [m/s; world] (eq. 8)."""
    consensus_ratio: float
    """max |p_i^d - p_j^d| / rho_ij over edges and axes at this sample."""


class Follower:
    """Follower ``follower`` of ``scenario``: the whole per-agent controller."""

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
        self.recovery = (sc.numerics.breach_recovery, sc.numerics.recovery_ratio)
        self.filter = make_leader_filter(sc.sensing.leader_filter, self.h)
        self.rho_d = 0.0
        self.rho_v0 = 0.0
        self.t_v0 = 0.0
        self.step_index = -1
        self.obs: FollowerObservation | None = None
        self.exchanges_done = 0
        self.estimate_k = np.zeros(3)
        self.z = np.zeros(3)
        self.zdot = np.zeros(3)
        self.counters = {
            "distance_breaches": 0,
            "velocity_breaches": 0,
            "contacts": 0,
            "nonfinite_commands": 0,
            "rejected_observations": 0,
        }
        self.peak_ratio = {"distance": 0.0, "velocity": 0.0}

    # -- counters shared with the estimator -------------------------------------------
    @property
    def consensus_breaches(self) -> int:
        return self.estimator.breaches

    def report(self) -> dict:
        return {**self.counters, "consensus_breaches": self.estimator.breaches,
                "worst_consensus_ratio": self.estimator.worst_ratio,
                "worst_distance_ratio": self.peak_ratio["distance"],
                "worst_velocity_ratio": self.peak_ratio["velocity"]}

    # -- tick ------------------------------------------------------------------------
    def _leader_average(self, obs: FollowerObservation):
        y = obs.leader_positions
        if self.filter is not None:
            if obs.step == 0:
                self.filter.reset(y, obs.leader_velocities)
            else:
                self.filter.update(y, obs.leader_velocities)
            y = self.filter.position
        if self.velocity_source == "measured":
            v = obs.leader_velocities
        else:
            v = self.filter.velocity
        return y.mean(axis=0), v.mean(axis=0)

    def begin(self, obs: FollowerObservation) -> ConsensusMessage:
        """Take step k's observation; return exchange 0's message for the G^f neighbours."""
        finite = (
            np.isfinite(obs.position).all()
            and np.isfinite(obs.velocity).all()
            and np.isfinite(obs.leader_positions).all()
            and np.isfinite(obs.leader_velocities).all()
            and np.isfinite(obs.detections).all()
        )
        if not finite:
            # a broken sensor sample must not reach the estimator's state; keep the last good one
            self.counters["rejected_observations"] += 1
            if self.obs is None:
                raise ValueError(f"follower {self.i}: first observation is not finite")
            obs = FollowerObservation(
                follower=obs.follower, step=obs.step, t=obs.t, position=self.obs.position,
                velocity=self.obs.velocity, detections=self.obs.detections,
                leader_positions=self.obs.leader_positions, leader_velocities=self.obs.leader_velocities,
            )
        else:
            self.z, self.zdot = self._leader_average(obs)
        self.obs = obs
        self.step_index = obs.step
        if obs.step == 0:
            self.estimator.reset(self.z)
        self.estimate_k = self.estimator.estimate.copy()
        self.exchanges_done = 0
        return self.estimator.message(obs.step, self.z, self.zdot)

    def exchange(self, received: list[ConsensusMessage]) -> ConsensusMessage | None:
        """Apply one exchange's neighbour messages (ordered as ``estimator.neighbors``)."""
        hs = self.h / self.substeps
        t = self.obs.t + self.exchanges_done * hs
        for msg, j in zip(received, self.estimator.neighbors):
            if msg.follower != j or msg.step != self.step_index:
                raise ValueError(f"follower {self.i}: expected step {self.step_index} from {j}, got {msg.step} from {msg.follower}")
        self.estimator.update(t, received)
        self.exchanges_done += 1
        if self.exchanges_done == self.substeps:
            return None
        z_sub = self.z + self.zdot * (self.exchanges_done * hs)
        return self.estimator.message(self.step_index, z_sub, self.zdot)

    def command(self):
        """u_k from eqs. (7)-(10), and the funnel update (9) over the coming step."""
        ph, obs, h = self.ph, self.obs, self.h
        t = obs.t
        pd = self.estimate_k
        pd_rate = (self.estimator.estimate - pd) / h
        ud, e_d = unit(pd - obs.position)
        v_col, _, contacts = repulsive_velocity(
            obs.position, obs.detections, radius=self.radius,
            detection_radius=self.detection_radius, gap_floor=self.gap_floor,
        )
        self.counters["contacts"] += contacts
        if obs.step == 0:
            self.rho_d = float(initial_funnel(e_d, ph.rho_d0_gain, ph.rho_d0_offset))
        r_d = e_d / self.rho_d
        self.peak_ratio["distance"] = max(self.peak_ratio["distance"], r_d)
        if r_d >= self.ratio_max:
            self.counters["distance_breaches"] += 1
            self.rho_d = float(recovered_funnel(e_d, ph.rho_d0_gain, ph.rho_d0_offset, *self.recovery))
            r_d = e_d / self.rho_d
        eps_d = float(transformed_distance(r_d))
        v_r = reference_velocity(
            eps_d, ud, r_d, self.rho_d, pd_rate, v_col,
            k_d=ph.k_d, lam=ph.lambda_d, rho_d_inf=ph.rho_d_inf, eta=ph.eta,
        )
        uv, e_v = unit(v_r - obs.velocity)
        if obs.step == 0:
            self.rho_v0 = float(initial_funnel(e_v, ph.rho_v0_gain, ph.rho_v0_offset))
            self.t_v0 = t
        rho_v = (self.rho_v0 - ph.rho_v_inf) * math.exp(-ph.lambda_v * (t - self.t_v0)) + ph.rho_v_inf
        r_v = e_v / rho_v
        self.peak_ratio["velocity"] = max(self.peak_ratio["velocity"], r_v)
        if r_v >= self.ratio_max:
            self.counters["velocity_breaches"] += 1
            self.rho_v0 = float(recovered_funnel(e_v, ph.rho_v0_gain, ph.rho_v0_offset, *self.recovery))
            self.t_v0 = t
            rho_v = self.rho_v0
            r_v = e_v / rho_v
        eps_v = float(transformed_distance(r_v))
        u = acceleration_command(eps_v, uv, k_v=ph.k_v)
        if not np.isfinite(u).all():
            self.counters["nonfinite_commands"] += 1
            u = np.zeros(3)
        status = FollowerStatus(
            estimate=pd, leader_average=self.z, distance_error=e_d, distance_funnel=self.rho_d,
            velocity_error=e_v, velocity_funnel=rho_v, command=u, repulsive_velocity=v_col,
            consensus_ratio=float(self.estimator.last_ratio.max()) if self.estimator.last_ratio.size else 0.0,
        )
        # eq. (9) over [t, t + h): the linear decay exactly, the relaxation input held
        decay = math.exp(-ph.lambda_d * h)
        relax = -ph.gamma * min(0.0, eps_d * float(ud @ v_col))
        self.rho_d = ph.rho_d_inf + (self.rho_d - ph.rho_d_inf) * decay + relax * (1.0 - decay) / ph.lambda_d
        return u, status
