"""A flight follower's internals for whoever records: decimated STATUS messages over Zenoh.

In lockstep the sim server reads every follower's status from its setpoint's attachment. A
flight follower's setpoint goes to its vehicle over MAVLink instead, so it also puts its status
(wire.encode_status: p^d, e^d and rho^d, e^v and rho^v, u, v_col, the consensus ratio) on
keys.status_key at the run's record rate; the recorder (the MAVLink sim server) keeps each
follower's latest in a :class:`StatusBoard` and records it with the world's samples.
"""

from __future__ import annotations

import numpy as np

from protocol import wire
from protocol.keys import RunKeys, status_key
from protocol.messages import TeamStatus

__all__ = ["publish_status", "StatusBoard"]


def publish_status(session, keys: RunKeys, scenario, follower: int, step: int, status) -> None:
    """Put follower ``follower``'s status of controller step ``step`` on its status key, at the record rate."""
    if step % scenario.run.decimation() == 0:
        session.put(status_key(keys, follower), wire.encode_status(follower=follower, step=step, status=status,
                                                                   counters={}))


class StatusBoard:
    """Every follower's latest status as the columns of a TeamStatus (NaN rows until heard).

    ``take(key, payload)`` for each message received; a malformed one, another follower's on a
    key, or a non-finite one is refused and counted in ``rejected`` (by reason), never raised."""

    def __init__(self, keys: RunKeys, n: int):
        self.keys = keys
        nan3, nan = np.full((n, 3), np.nan), np.full(n, np.nan)
        self.team = TeamStatus(estimate=nan3.copy(), leader_average=nan3.copy(), distance_error=nan.copy(),
                               distance_funnel=nan.copy(), velocity_error=nan.copy(), velocity_funnel=nan.copy(),
                               command=nan3.copy(), repulsive_velocity=nan3.copy(), consensus_ratio=nan.copy())
        self.heard = np.zeros(n, dtype=np.int64)
        self.rejected: dict[str, int] = {}

    def take(self, key: str, payload: bytes) -> bool:
        try:
            i = self.keys.follower_of(str(key))
            if i >= len(self.heard):
                raise wire.WireError("unknown_follower", f"{key}: no such follower")
            _, st = wire.decode_status_sample(payload, follower=i)
        except (ValueError, wire.WireError) as err:
            reason = err.reason if isinstance(err, wire.WireError) else "bad_key"
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            return False
        t = self.team
        for name in ("estimate", "leader_average", "command", "repulsive_velocity"):
            getattr(t, name)[i] = getattr(st, name)
        for name in ("distance_error", "distance_funnel", "velocity_error", "velocity_funnel", "consensus_ratio"):
            getattr(t, name)[i] = getattr(st, name)
        self.heard[i] += 1
        return True
