"""Which controller a follower runs: one factory, so every engine builds the same one.

Every controller has the step surface agents/driver.py drives. The scenario's ``controller.kind`` chooses:

* ``proposed``: :class:`agents.follower.Follower`, eqs. (2), (7)-(10) (its ablation without the funnel
  adaptation of eq. (9) is the same controller with ``physical.gamma = 0``);
* ``prescribed_time``: the comparison baseline [15] (:mod:`agents.baselines`), no collision avoidance;
* ``prescribed_time_repulsive``: the same with eq. (8)'s repulsive field, funnels fixed.
"""

from __future__ import annotations

from agents.baselines import PrescribedTimeContainment, check_exponent_condition
from agents.follower import Follower
from protocol.scenario import CONTROLLER_KINDS as KINDS

__all__ = ["make_controller", "KINDS"]


def make_controller(*, scenario, follower: int):
    """The controller of follower ``follower`` (0-based) as the scenario chooses it.

    A baseline whose command would be unbounded as t -> T on the scenario's graph is refused
    (:func:`agents.baselines.check_exponent_condition` raises ScenarioError naming the field).
    """
    kind = scenario.controller.kind
    if kind == "proposed":
        return Follower(scenario=scenario, follower=follower)
    if kind not in KINDS:
        raise ValueError(f"controller.kind: unknown controller {kind!r}")
    check_exponent_condition(scenario)
    return PrescribedTimeContainment(scenario=scenario, follower=follower, repulsive=kind == "prescribed_time_repulsive")
