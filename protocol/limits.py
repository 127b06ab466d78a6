"""What a received number may be: the physically possible bounds of a scenario's world.

Every decoder of protocol/wire.py checks what it returns against a :class:`WireLimits`: finite,
inside the arena, no faster than anything in it can go, at a step of the run. The bounds are
loose on purpose (an honest run never comes near them: docs/security.md has the margins measured
on every bundled scenario); they exist to refuse numbers no world of this scenario can produce,
such as the forged 3e13 m of issue 15, before they reach a state.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["WireLimits", "ARENA_MARGIN", "CROSSING_TIME_S"]

ARENA_MARGIN = 10.0
"""The arena's half-width over the scenario's own extent (waypoint or start box, plus the formation's
edge): measured, every bundled scenario stays within 1/12 of it over 20 s (6.2 m of 76 m, paper-tuned)."""
CROSSING_TIME_S = 0.1
"""No agent crosses the arena's half-width faster than this: the speed limit is half-width / 0.1 s
(760 m/s for paper-tuned, against 22 m/s at most measured, with gamma = 0)."""


@dataclass(frozen=True, slots=True)
class WireLimits:
    """The bounds every decoder checks, derived from one scenario (:meth:`from_scenario`)."""

    position_m: float
    """Half-width of the arena box: every position and estimate component lies in [-b, b] [m; world]."""
    speed_mps: float
    """Largest speed of any agent [m/s] (each velocity component, and each drift per step, lies within it)."""
    accel_mps2: float
    """Largest acceleration a setpoint or status may carry [m/s^2]: reaching the speed limit in one step."""
    steps: int
    """The run's last control step; a step past it is refused."""
    dt_s: float
    """Control period [s]: the sample time of step k is k dt."""
    followers: int
    leaders: int
    degrees: tuple[int, ...]
    """|N_j^f| of every follower j: the degree an ESTIMATE of j must carry."""
    substeps: int = 1
    """Consensus exchanges per step (one: agents/driver.py): an exchange index must be below it."""

    @classmethod
    def from_scenario(cls, sc) -> "WireLimits":
        extent = max(sc.leaders.waypoint_box_m, sc.followers.start_box_m) + 2.0 * sc.hull_circumradius_m
        init = sc.followers.initial_positions_m
        if init:
            extent = max(extent, max(abs(x) for row in init for x in row))
        box = ARENA_MARGIN * extent
        speed = box / CROSSING_TIME_S
        return cls(position_m=box, speed_mps=speed, accel_mps2=speed / sc.dt, steps=sc.steps, dt_s=sc.dt,
                   followers=sc.team.followers, leaders=sc.team.leaders,
                   degrees=tuple(len(nb) for nb in sc.neighbors))

    def time_of(self, step: int) -> float:
        """The lockstep's sample time of ``step`` [s]."""
        return step * self.dt_s
