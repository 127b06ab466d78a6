"""The team engine: the in-process engine with every follower's step in one compiled pass (agents/team.py).

The same kernels on the same numbers as the per-follower step, in the same tick order, so its
trajectory is the in-process engine's bit for bit (tests/test_team_engine.py); it runs the
controller of eqs. (2), (7)-(10) only (``controller.kind = "proposed"``).
"""

from __future__ import annotations

from agents.team import Team
from launch.engines.inprocess import run_inprocess
from protocol.scenario import ScenarioError

__all__ = ["run_team", "check_team"]


def check_team(scenario) -> None:
    """Refuse (ScenarioError naming the field) a scenario whose controller the team engine does not run."""
    kind = scenario.controller.kind
    if kind != "proposed":
        raise ScenarioError(f"controller.kind: the team engine runs 'proposed' only, not {kind!r} "
                            "(use --engine inprocess)")


class _TeamStepper:
    """launch.engines.inprocess's step surface over :class:`agents.team.Team`."""

    engine = "team"

    def __init__(self, scenario):
        check_team(scenario)
        self.team = Team(scenario)

    def step(self, world) -> tuple:
        obs = world.observe_team()
        u = self.team.step(obs)
        statuses = self.team.status()
        return obs, u, statuses, statuses.estimate

    def reports(self) -> list[dict]:
        return self.team.reports()

    def logged(self, obs, statuses) -> tuple:
        """(observations, statuses, controllers) for a RunLogger: no controllers, so no per-edge consensus."""
        n = len(statuses)
        return [obs.observation(i) for i in range(n)], [statuses.status(i) for i in range(n)], None


def run_team(scenario, **kwargs):
    """:func:`launch.engines.inprocess.run_inprocess` with the team's step; the same arguments and results."""
    return run_inprocess(scenario, stepper=_TeamStepper, **kwargs)
