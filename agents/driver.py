"""The follower driver: one control period of any controller (agents/controllers.py), for every engine.

The tick of step k (sample time t_k), in this order:

1. **sense**: own state and detections (``controller.sense``); a sample that is not finite is
   counted and the last good one kept.
2. **prepare**: the observed leaders, and the cyber layer's message for the G^f neighbours
   (``prepare``), published. In lockstep a controller whose message needs only the leaders
   (``cyber_ahead``) published it already, right after step k - 1's setpoint, from the
   leaders' sample of step k that the sensors carried ahead: the neighbours' messages then
   travel while the world integrates (docs/performance.md).
3. **exchange**: the link writes the neighbours' messages of step k into ``received``
   (estimates, drifts (deg, 3) [m], degrees (deg,); row r is ``neighbors[r]``'s), then ``exchange``
   applies them (eq. 2).
4. **command**: u_k (``command``, (3,) [m/s^2; world], overwritten by the next), held over [t_k, t_k + h).
5. **publish**: the setpoint with the status and counters (``status_values``, the numbers of
   ``status().values()``; ``report``); then, with the look-ahead, step k + 1's message.
6. **log**: the caller's, after the period: ``status()`` and ``report()`` hold step k's numbers.

Every controller also says which step it ``prepared`` last (-1: none). Engines differ only in the
link (``publish_estimate(msg)``, ``gather_estimates(step, controller)``, ``publish_setpoint(step, t, u,
controller)``): Zenoh in a follower process (agents/runtime.py), a
MAVLink vehicle on the wall clock (agents/flight.py), a list in one process
(launch/engines/inprocess.py: its followers share a thread, so it runs 1-2 of all before 3-5 of any).

Each step of the proposed controller is one compiled kernel over its records (agents/follower.py), so the tick
written here can also run as one compiled call: a lockstep follower process runs steps 1.. of the proposed
controller so (agents/lockstep.py: the wire's readers, these calls in this order, the answer framed), and
tests/test_lockstep.py holds it to this driver byte for byte; the team engine's pass is the same calls
follower after follower (agents/team.py).
"""

from __future__ import annotations

import numpy as np

__all__ = ["advance", "begin", "finish", "sensed", "fill_received"]


def sensed(obs) -> tuple:
    """An observation's fields in :func:`begin`'s order."""
    return (obs.step, obs.t, obs.position, obs.velocity, obs.detections, obs.leader_positions,
            obs.leader_velocities)


def fill_received(received: tuple, msgs) -> None:
    """Write ConsensusMessages, in ``neighbors`` order, into a controller's ``received``."""
    estimate, drift, degree = received
    for r, msg in enumerate(msgs):
        estimate[r] = msg.estimate
        drift[r] = msg.drift
        degree[r] = msg.degree


def advance(controller, link, step: int, t: float, position, velocity, detections, leader_positions,
            leader_velocities, ahead: tuple | None = None) -> np.ndarray:
    """One control period of ``controller`` over ``link`` (:func:`begin` then :func:`finish`); returns u_k."""
    begin(controller, link, step, t, position, velocity, detections, leader_positions, leader_velocities)
    return finish(controller, link, step, t, ahead)


def begin(controller, link, step: int, t: float, position, velocity, detections, leader_positions,
          leader_velocities) -> None:
    """Steps 1-2: sense; prepare and publish step k's message unless it went out ahead."""
    controller.sense(step, t, position, velocity, detections)
    if controller.prepared != step:
        link.publish_estimate(controller.prepare(step, t, leader_positions, leader_velocities))


def finish(controller, link, step: int, t: float, ahead: tuple | None = None) -> np.ndarray:
    """Steps 3-5; ``ahead``: step k + 1's (t, leader positions, leader velocities), or None."""
    link.gather_estimates(step, controller)
    controller.exchange()
    u = controller.command()
    link.publish_setpoint(step, t, u, controller)
    if ahead is not None and controller.cyber_ahead:
        t1, lp1, lv1 = ahead
        link.publish_estimate(controller.prepare(step + 1, t1, lp1, lv1))
    return u
