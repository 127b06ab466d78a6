"""Message schemas between the world, the followers and the network (pure data).

Every vector is in the shared world frame (x, y, z; z up) and SI units unless a
field says otherwise. The wire encodings live beside this module in protocol/.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FollowerObservation", "LeaderLookahead", "TeamObservation", "ConsensusMessage", "FollowerStatus",
           "TeamStatus", "mavlink_float", "merge_counters"]


def mavlink_float(x: np.ndarray) -> np.ndarray:
    """Round to float32 and back, as a MAVLink float field does.

    LOCAL_POSITION_NED and SET_POSITION_TARGET_LOCAL_NED carry float32; every
    engine rounds at exactly these places so their trajectories agree bit for bit.
    """
    return np.asarray(x, dtype=np.float64).astype(np.float32).astype(np.float64)


def merge_counters(reports) -> dict:
    """The team's counters from each follower's ``report()``: sums, and maxima for the ``worst_*`` ratios."""
    out: dict = {}
    for report in reports:
        for key, v in report.items():
            out[key] = max(out.get(key, 0), v) if key.startswith("worst") else out.get(key, 0) + v
    return out


@dataclass(frozen=True, slots=True)
class LeaderLookahead:
    """Follower i's observed leaders at step k + 1, carried with step k's sensors by the lockstep.

    The leaders move on their own (nothing a follower does changes them), so their sample of
    step k + 1 is known before the world reaches k + 1. A follower uses it only to prepare its
    cyber-layer message of step k + 1 once step k's command is out: the same numbers it would
    compute when step k + 1's sensors arrive, one network hop earlier (docs/performance.md).
    """

    t: float
    """t_{k+1} [s]."""
    leader_positions: np.ndarray
    """As FollowerObservation.leader_positions, at step k + 1."""
    leader_velocities: np.ndarray


@dataclass(frozen=True, slots=True)
class FollowerObservation:
    """What follower i knows from its own sensors at step k (sample time t)."""

    follower: int
    """0-based follower id."""
    step: int
    t: float
    """Sample time [s]."""
    position: np.ndarray
    """p_i^f, shape (3,) [m; world], float32-rounded (it travels as LOCAL_POSITION_NED)."""
    velocity: np.ndarray
    """v_i^f, shape (3,) [m/s; world], float32-rounded."""
    detections: np.ndarray
    """Centres of the agents (followers and leaders) within d_r, shape (K, 3) [m; world]."""
    leader_positions: np.ndarray
    """Noisy positions of the leaders in N_i^l, shape (|N_i^l|, 3) [m; world], held at the sensor rate."""
    leader_velocities: np.ndarray
    """Their velocities, shape (|N_i^l|, 3) [m/s; world]; shape (0, 3) when not measured."""
    ahead: LeaderLookahead | None = None
    """The observed leaders of step k + 1 (lockstep sensors only; None at the last step)."""


@dataclass(slots=True)
class TeamObservation:
    """Every follower's FollowerObservation of step k, stacked: what the sim server sends at step k.

    One array per kind of row for the whole team, so the world fills it and the wire encodes it
    with a few numpy calls per step instead of a few per follower; :meth:`observation` unstacks
    follower i's (World.observe_all is exactly that, for every engine). Not frozen: one is built
    every step, and a frozen dataclass's __init__ (object.__setattr__ per field) costs ~2 us.
    """

    step: int
    t: float
    """Sample time [s]."""
    position: np.ndarray
    """p^f, shape (N, 3) [m; world], float32-rounded (as FollowerObservation.position)."""
    velocity: np.ndarray
    """v^f, shape (N, 3) [m/s; world], float32-rounded."""
    detections: np.ndarray
    """Follower 0's detections, then follower 1's, ..., shape (sum of detection_counts, 3) [m; world]."""
    detection_counts: np.ndarray
    """How many rows of ``detections`` are follower i's, (N,) int64."""
    leader_rows: np.ndarray
    """Per follower in id order: its observed leaders' positions, their velocities, then (with the
    look-ahead) the same two of step k + 1; shape (sum of leader_counts, 3) [m, m/s; world]."""
    leader_counts: np.ndarray
    """Per follower, the row counts of those blocks: (|N_i^l|, velocities, next positions, next velocities),
    (N, 4) int64."""
    ahead_t: float | None = None
    """t_{k+1} [s] when the rows carry the look-ahead, else None (the last step)."""

    def observation(self, i: int) -> FollowerObservation:
        """Follower i's observation, as its own FollowerObservation (views of the stacked rows)."""
        d0 = int(self.detection_counts[:i].sum())
        r0 = int(self.leader_counts[:i].sum())
        n_lp, n_lv, n_lp1, n_lv1 = self.leader_counts[i].tolist()
        r1 = r0 + n_lp
        r2 = r1 + n_lv
        r3 = r2 + n_lp1
        rows = self.leader_rows
        ahead = None if self.ahead_t is None else LeaderLookahead(self.ahead_t, rows[r2:r3], rows[r3:r3 + n_lv1])
        return FollowerObservation(
            follower=i, step=self.step, t=self.t, position=self.position[i].copy(), velocity=self.velocity[i].copy(),
            detections=self.detections[d0:d0 + self.detection_counts[i]], leader_positions=rows[r0:r1],
            leader_velocities=rows[r1:r2], ahead=ahead)


@dataclass(slots=True)
class ConsensusMessage:
    """What follower j tells its G^f neighbours at step k (see docs/discretization.md).

    Not frozen, as TeamObservation: every follower builds one every step."""

    follower: int
    step: int
    estimate: np.ndarray
    """p_j^d[k], shape (3,) [m; world]."""
    drift: np.ndarray
    """D_j: p_j^d's own (uncoupled) increment over the coming exchange period, shape (3,) [m]."""
    degree: int
    """|N_j^f|, which sets the edge weight 1/max(deg i, deg j)."""


@dataclass(slots=True)
class FollowerStatus:
    """Follower i's internals at step k, for logs, figures and the run summary (not sent to the vehicle)."""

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

    @classmethod
    def from_values(cls, f) -> "FollowerStatus":
        """The status of :meth:`values`' 17 numbers (the vectors: views of one new array)."""
        v = np.array(f[:16], dtype=np.float64)
        return cls(estimate=v[0:3], leader_average=v[3:6], distance_error=f[6], distance_funnel=f[7],
                   velocity_error=f[8], velocity_funnel=f[9], command=v[10:13], repulsive_velocity=v[13:16],
                   consensus_ratio=f[16])

    def values(self) -> list:
        """Its 17 numbers in the wire's STATUS order (protocol/wire.py): estimate, leader average, e_d,
        rho_d, e_v, rho_v, command, v_col, consensus ratio."""
        v = [np.asarray(x, dtype=np.float64).tolist() for x in (self.estimate, self.leader_average, self.command,
                                                                 self.repulsive_velocity)]
        return [*v[0], *v[1], float(self.distance_error), float(self.distance_funnel), float(self.velocity_error),
                float(self.velocity_funnel), *v[2], *v[3], float(self.consensus_ratio)]


@dataclass(slots=True)
class TeamStatus:
    """Every follower's FollowerStatus at one step, as columns: row i is follower i's.

    What the sim server decodes from the N status attachments at once (protocol.wire.decode_team_status);
    the fields mean what FollowerStatus's do, with a leading axis of length N. Not frozen, as
    TeamObservation (one every step).
    """

    estimate: np.ndarray
    """p^d, (N, 3) [m; world]."""
    leader_average: np.ndarray
    """z, (N, 3) [m; world]."""
    distance_error: np.ndarray
    """e^d, (N,) [m]."""
    distance_funnel: np.ndarray
    """rho^d, (N,) [m]."""
    velocity_error: np.ndarray
    """e^v, (N,) [m/s]."""
    velocity_funnel: np.ndarray
    """rho^v, (N,) [m/s]."""
    command: np.ndarray
    """u^f, (N, 3) [m/s^2; world]."""
    repulsive_velocity: np.ndarray
    """v^col, (N, 3) [m/s; world]."""
    consensus_ratio: np.ndarray
    """(N,)."""

    def __len__(self) -> int:
        return self.distance_error.shape[0]

    def status(self, i: int) -> FollowerStatus:
        """Follower i's row as a FollowerStatus."""
        return FollowerStatus(
            estimate=self.estimate[i].copy(), leader_average=self.leader_average[i].copy(),
            distance_error=float(self.distance_error[i]), distance_funnel=float(self.distance_funnel[i]),
            velocity_error=float(self.velocity_error[i]), velocity_funnel=float(self.velocity_funnel[i]),
            command=self.command[i].copy(), repulsive_velocity=self.repulsive_velocity[i].copy(),
            consensus_ratio=float(self.consensus_ratio[i]))
