"""Scenario: the one data file that fixes a run (team, graphs, gains, rates, seed).

A scenario is TOML, validated at load by :func:`load_scenario`. Every error names
the offending field (``graphs.follower_neighbors``, ``cyber.k_r`` ...). Indices
in the file are 1-based, as printed in the paper; in memory they are 0-based.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from protocol import formations
from protocol.graphs import (FOLLOWER_GRAPHS, LEADER_GRAPHS, follower_graph, graph_diameter, leader_graph, max_degree,
                             sampled_consensus, sampled_consensus_speeds)
from protocol.vehicles import Fault, Vehicles

__all__ = [
    "Scenario",
    "ScenarioError",
    "load_scenario",
    "parse_scenario",
    "bundled_scenarios",
    "graph_diameter",
    "SCHEMA",
    "CONTROLLER_KINDS",
    "NAME_PATTERN",
]

SCHEMA = "corral.scenario/1"
_SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"

PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]


CONTROLLER_KINDS = ("proposed", "prescribed_time", "prescribed_time_repulsive")
"""``controller.kind``: the proposed scheme, the baseline [15], the baseline with eq. (8) (Controller below)."""


class ScenarioError(ValueError):
    """A scenario was refused; the message names the field."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Team(_Section):
    followers: Annotated[int, Field(ge=1)]
    """N, the number of followers."""
    leaders: Annotated[int, Field(ge=1)]
    """M, the number of leaders; follows from leaders.formation when left out."""
    radius_m: PosFloat
    """R, every agent's radius [m]."""


class FollowerGraph(_Section):
    """A generated G^f (protocol/graphs.py: follower_graph)."""

    kind: Literal[FOLLOWER_GRAPHS]
    degree: Annotated[int, Field(ge=2)] | None = None
    """random_connected only: the maximum degree (fewer than degree + 1 followers end below it); 3 when left
    out (issue 20's family), so a sweep can vary ``kind`` alone."""
    seed: Annotated[int, Field(ge=0)] = 0
    """random_connected only; the run's seed does not change the graph."""


class LeaderGraph(_Section):
    """A generated G^l (protocol/graphs.py: leader_graph)."""

    kind: Literal[LEADER_GRAPHS]
    count: Annotated[int, Field(ge=1)] | None = None
    """round_robin and random: the leaders each follower observes."""
    seed: Annotated[int, Field(ge=0)] = 0
    """random only."""


class Graphs(_Section):
    follower_neighbors: list[list[int]]
    """N_i^f for i = 1..N (1-based follower ids); G^f is undirected. Generated from follower_graph when
    that is given (listed in the scenario's ``derived``)."""
    observed_leaders: list[list[int]]
    """N_i^l for i = 1..N (1-based leader ids): the leaders follower i observes (G^l). Generated from
    leader_graph when that is given."""
    follower_graph: FollowerGraph | None = None
    leader_graph: LeaderGraph | None = None


class Leaders(_Section):
    """The rigid formation (protocol/formations.py) and its centre's path.

    Size: ``edge_m`` (regular solids) or ``inradius_m`` (any but explicit); with neither, the packing
    rule sizes it (Scenario.packed_inradius_m, docs/discretization.md 'Beyond the paper's graph')."""

    formation: Literal[formations.FORMATIONS]
    edge_m: PosFloat | None = None
    """Edge of a regular tetrahedron, cube or octahedron [m]."""
    inradius_m: PosFloat | None = None
    """Depth of the formation's centre in its hull [m] (the inradius of a regular solid)."""
    count: Annotated[int, Field(ge=4)] | None = None
    """random only: M, the number of leaders."""
    seed: Annotated[int, Field(ge=0)] = 0
    """random only: the draw of the points."""
    roundness: Annotated[float, Field(gt=0, le=0.5, allow_inf_nan=False)] = 0.3
    """random only: the centre's depth over the largest centre-vertex distance is at least this."""
    coordinates_m: list[tuple[Finite, Finite, Finite]] | None = None
    """explicit only: the leaders' positions about the formation's centre [m] (shifted to their centroid)."""
    waypoints: Annotated[int, Field(ge=3)]
    """Random points the formation centre's periodic cubic spline passes through."""
    waypoint_box_m: PosFloat
    """Waypoints are uniform in [-b, b]^3 [m]."""
    period_s: PosFloat
    """Time for the centre to go once round the closed spline [s]."""


class Followers(_Section):
    start_box_m: PosFloat
    """Followers start uniform in [-b, b]^3 [m]."""
    start_clearance_m: NonNegFloat
    """Minimum gap between two agents' surfaces at t = 0 [m] (centre distance > 2R + gap)."""
    initial_positions_m: list[tuple[Finite, Finite, Finite]] | None = None
    """Explicit p_i^f(0) [m; world], one per follower; random in the start box when absent."""


class Disturbance(_Section):
    amplitude_mps2: tuple[NonNegFloat, NonNegFloat]
    frequency_radps: tuple[PosFloat, PosFloat]
    phase_rad: tuple[Finite, Finite]


class LeaderFilter(_Section):
    kind: Literal["none", "tracking_differentiator", "complementary"]
    """How noisy leader positions y are smoothed before eq. (2) sees them:
    "tracking_differentiator" (Remark 2, [30]): x1' = x2, x2' = -r^2 (x1 - y) - 2 r x2, x2 also
    reconstructs the velocity; "complementary": x1' = v_measured + r (y - x1), no lag when the
    leader velocity is measured; "none": raw samples (the paper)."""
    bandwidth_radps: PosFloat
    """r above [rad/s]."""


class Sensing(_Section):
    detection_radius_m: PosFloat
    """d_r: agents within this centre distance are detected [m] (needs d_r > 2R)."""
    leader_noise_m: NonNegFloat
    """Leader position noise, uniform in [-a, a] per axis [m]."""
    leader_sensor_rate_hz: PosFloat
    """Rate of new leader position samples; held between samples."""
    leader_velocity: Literal["measured", "differentiator"]
    """Where v_j^l in eq. (2) comes from: the sensor, or the tracking differentiator."""
    leader_filter: LeaderFilter


class Cyber(_Section):
    """Eq. (2) and its consensus funnels rho_ij (Table 1)."""

    k: PosFloat
    k_r: PosFloat
    lambda_: PosFloat = Field(alias="lambda")
    rho_inf: PosFloat
    rho0_gain: Annotated[float, Field(ge=1, allow_inf_nan=False)]
    """rho_ij^{0,m} = gain * |p_i^{d,m}(0) - p_j^{d,m}(0)| + offset."""
    rho0_offset: PosFloat


class Physical(_Section):
    """Eqs. (7)-(10): distance funnel (9), velocity funnel, gains (Table 1)."""

    k_d: PosFloat
    eta: PosFloat
    gamma: NonNegFloat
    """0 disables the funnel adaptation of eq. (9) (an ablation)."""
    k_v: PosFloat
    lambda_d: PosFloat
    rho_d_inf: PosFloat
    rho_d0_gain: Annotated[float, Field(ge=1, allow_inf_nan=False)]
    rho_d0_offset: PosFloat
    lambda_v: PosFloat
    rho_v_inf: PosFloat
    rho_v0_gain: Annotated[float, Field(ge=1, allow_inf_nan=False)]
    rho_v0_offset: PosFloat


class Numerics(_Section):
    funnel_ratio_max: Annotated[float, Field(gt=0.5, lt=1.0, allow_inf_nan=False)]
    """A normalised error e/rho at or past this is a breach: recovered and counted."""
    consensus_recovery: Literal["reinitialise", "widen"]
    """After a breach of rho_ij: "reinitialise" it as Table 1 does at t = 0 (rho = gain |e| + offset),
    or "widen" it just enough that e/rho = recovery_ratio (keeps the barrier's effort high)."""
    distance_recovery: Literal["reinitialise", "widen"]
    """The same for rho_i^d (eq. 9)."""
    velocity_recovery: Literal["reinitialise", "widen"]
    """The same for rho_i^v."""
    recovery_ratio: Annotated[float, Field(gt=0.0, lt=1.0, allow_inf_nan=False)]
    repulsion_gap_floor_m: PosFloat
    """Smallest surface gap ||p_i - p_j|| - 2R that eq. (8) divides by; closer is a contact, counted."""
    reference_rtol: PosFloat
    reference_atol: PosFloat
    reference_method: Literal["LSODA", "Radau", "BDF", "RK45", "DOP853"]


class Run(_Section):
    duration_s: PosFloat
    control_rate_hz: PosFloat
    """Follower control and communication rate; the plant holds u between samples."""
    record_rate_hz: PosFloat
    """Rate of the stored time series (timeseries.npz); never changes the trajectory."""

    def decimation(self, rate_hz: float | None = None) -> int:
        """Control steps per kept sample at ``rate_hz`` (default: record_rate_hz), at least 1."""
        return max(1, int(round(self.control_rate_hz / (self.record_rate_hz if rate_hz is None else rate_hz))))


class Validation(_Section):
    accept: list[Literal["theorem1_kr_gt_lambda", "control_rate_below_minimum", "sampled_consensus_gap",
                         "estimate_overrun"]] = []
    """Theorem conditions this scenario knowingly violates (e.g. Table 1 has k_r = lambda), a
    control rate below :attr:`Scenario.min_control_rate_hz`, a G^f whose sampled consensus holds an
    edge past its funnel (:attr:`Scenario.sampled_consensus_ratio`), or one whose consensus transient
    drives a follower faster than eq. (8) can stop it (:attr:`Scenario.estimate_overrun`): to study
    the loop failing."""


class Controller(_Section):
    """Which law the followers run (agents/controllers.py); the baseline's parameters (docs/comparison.md).

    "proposed": eqs. (2), (7)-(10). "prescribed_time": the comparison baseline of section 4, ref. [15]
    as reconstructed in agents/baselines.py: a prescribed-performance containment law on each follower's
    neighbourhood containment error over G^f and G^l, per-coordinate funnels (Fig. 10), gains scaled by
    [15]'s time scaling mu(t) = (T/(T - t))^h, no collision avoidance. "prescribed_time_repulsive": the
    same plus eq. (8)'s repulsive field (gain physical.eta) on the same fixed funnels (no eq. 9).
    The fields below are read by the baselines only.
    """

    kind: Literal[CONTROLLER_KINDS] = "proposed"
    T_s: PosFloat = 3.0
    """[15]'s prescribed time T [s]: mu = (T/(T - t))^h on [0, T), mu = 1 from T on."""
    h: Annotated[float, Field(gt=2, allow_inf_nan=False)] = 3.0
    """[15]'s exponent h > 2 of mu; phi = mu_dot/mu = h/(T - t)."""
    a: PosFloat = 2.0
    """Constant part of the gain kappa(t) = a + phi(t) [1/s] (the gain that remains from T on)."""
    c1: PosFloat = 0.5
    """Barrier gain [m]: the error-rate reference is -c1 kappa T(e/rho) - lambda (rho - rho_inf) e/rho."""
    c2: PosFloat = 20.0
    """Velocity gain [-]: u = -c2 kappa (v - v_r)."""
    phi_max: Annotated[float, Field(gt=0)] = 8.0
    """Cap on phi [1/s] for the sampled loop (inf: [15] as printed, whose gain has no bound as t -> T)."""
    lambda_: PosFloat = Field(default=2.0, alias="lambda")
    """Decay rate of the per-coordinate funnels [1/s] (Table 1 / Fig. 10: exp(-2t))."""
    rho_inf: PosFloat = 0.01
    rho0_gain: Annotated[float, Field(ge=1, allow_inf_nan=False)] = 1.5
    """rho_i^m(0) = gain * |e_i^m(0)| + offset (Table 1's rule)."""
    rho0_offset: PosFloat = 0.1


NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,39}$")
"""A scenario's name: part of its run's folder name and Zenoh key namespace (protocol.keys.RUN_ID_PATTERN,
64 characters with the time stamp and a random suffix), so no separator, space or leading dot."""


class Scenario(_Section):
    schema_: Literal["corral.scenario/1"] = Field(alias="schema")
    name: str
    """1-40 of A-Z a-z 0-9 _ . -, starting with a letter or digit (NAME_PATTERN)."""
    seed: Annotated[int, Field(ge=0)]
    team: Team
    graphs: Graphs
    leaders: Leaders
    followers: Followers
    disturbance: Disturbance
    sensing: Sensing
    cyber: Cyber
    physical: Physical
    numerics: Numerics
    run: Run
    validation: Validation = Validation()
    controller: Controller = Controller()
    vehicles: Vehicles | None = None
    """Real-time flight's vehicle links and limits (protocol/vehicles.py, docs/flight.md); lockstep runs ignore it."""
    faults: list[Fault] = []
    """Faults the MAVLink vehicle simulator injects (protocol/vehicles.py, docs/flight.md); others ignore them."""
    derived: list[str] = []
    """The fields the validator filled in (generated graphs, M from the formation, defaults derived from
    the graph): written out with the scenario so it reads back equal, and derived again when read."""

    @model_validator(mode="before")
    @classmethod
    def _resolve(cls, data):
        """Fill in what generators and graph quantities give (the names go to ``derived``)."""
        if not isinstance(data, dict):
            return data
        data = copy.deepcopy(data)
        again = data.pop("derived", [])
        if not isinstance(again, list) or not all(isinstance(k, str) and k in _DERIVABLE for k in again):
            raise ValueError(f"derived: a list of {', '.join(_DERIVABLE)} (the fields the validator fills in)")
        for dotted in again:
            _pop(data, dotted)
        filled = []
        team, graphs, leaders = (data.get(k) for k in ("team", "graphs", "leaders"))
        if isinstance(team, dict) and isinstance(leaders, dict) and "leaders" not in team:
            m = _formation_size(leaders)
            if m is not None:
                team["leaders"] = m
                filled.append("team.leaders")
        n = team.get("followers") if isinstance(team, dict) else None
        m = team.get("leaders") if isinstance(team, dict) else None
        if isinstance(graphs, dict) and isinstance(n, int) and n >= 1:
            for spec_key, list_key, make in (("follower_graph", "follower_neighbors", _make_follower_graph),
                                             ("leader_graph", "observed_leaders", _make_leader_graph)):
                spec = graphs.get(spec_key)
                if spec is None:
                    continue
                if list_key in graphs:
                    raise ValueError(f"graphs.{list_key}: give either graphs.{spec_key} or the explicit lists, not both")
                rows = make(spec, n, m)
                if rows is not None:
                    graphs[list_key] = [[j + 1 for j in row] for row in rows]
                    filled.append(f"graphs.{list_key}")
        cyber = data.get("cyber")
        if isinstance(cyber, dict) and not {"rho_inf", "k", "rho0_offset"} <= cyber.keys():
            filled += _derive_cyber(data, cyber, filled)
        data["derived"] = filled
        return data

    @model_validator(mode="after")
    def _check(self) -> "Scenario":
        n, m = self.team.followers, self.team.leaders
        if not NAME_PATTERN.match(self.name):
            raise ValueError(f"name: {self.name[:50]!r}{'...' if len(self.name) > 50 else ''} must be 1-40 of "
                             "A-Z a-z 0-9 _ . - starting with a letter or digit (it names the run's folder and keys)")
        nb = self.graphs.follower_neighbors
        if len(nb) != n:
            raise ValueError(f"graphs.follower_neighbors: has {len(nb)} rows, team.followers is {n}")
        for i, row in enumerate(nb, start=1):
            for j in row:
                if not 1 <= j <= n:
                    raise ValueError(f"graphs.follower_neighbors[{i}]: follower {j} is not in 1..{n}")
                if j == i:
                    raise ValueError(f"graphs.follower_neighbors[{i}]: a follower cannot neighbour itself")
                if i not in nb[j - 1]:
                    raise ValueError(
                        f"graphs.follower_neighbors: G^f must be undirected, {j} is a neighbour of {i} but not {i} of {j}"
                    )
            if len(set(row)) != len(row):
                raise ValueError(f"graphs.follower_neighbors[{i}]: repeated neighbour")
        if n > 1 and graph_diameter(self.neighbors) is None:
            raise ValueError("graphs.follower_neighbors: G^f is not connected (Assumption 1)")
        init = self.followers.initial_positions_m
        if init is not None:
            if len(init) != n:
                raise ValueError(f"followers.initial_positions_m: has {len(init)} rows, team.followers is {n}")
            for a in range(n):
                for b in range(a + 1, n):
                    gap = math.dist(init[a], init[b])
                    if gap <= 2 * self.team.radius_m + self.followers.start_clearance_m:
                        raise ValueError(
                            f"followers.initial_positions_m: followers {a + 1} and {b + 1} overlap at t = 0 "
                            f"(centre distance {gap:.3f} m <= 2R + clearance)"
                        )
        ol = self.graphs.observed_leaders
        if len(ol) != n:
            raise ValueError(f"graphs.observed_leaders: has {len(ol)} rows, team.followers is {n}")
        for i, row in enumerate(ol, start=1):
            if not row:
                raise ValueError(f"graphs.observed_leaders[{i}]: follower {i} observes no leader (Assumption 2)")
            for j in row:
                if not 1 <= j <= m:
                    raise ValueError(f"graphs.observed_leaders[{i}]: leader {j} is not in 1..{m}")
            if len(set(row)) != len(row):
                raise ValueError(f"graphs.observed_leaders[{i}]: repeated leader")
        try:
            self._check_formation()
        except ArithmeticError as err:  # a size so large or small the packing checks overflow: refused, named
            raise ValueError(f"leaders: the formation's size is out of float range for its checks ({err})") from None
        gap = 2 * self.team.radius_m + self.followers.start_clearance_m
        if n > 1 and init is None and gap >= 2 * math.sqrt(3) * self.followers.start_box_m:
            raise ValueError(
                f"followers.start_clearance_m: two followers cannot start {gap:g} m apart in a box of diagonal "
                f"{2 * math.sqrt(3) * self.followers.start_box_m:.3g} m (followers.start_box_m)")
        rate = self.run.control_rate_hz
        if (self.controller.kind == "proposed" and rate <= self.min_control_rate_hz
                and "control_rate_below_minimum" not in self.validation.accept):
            raise ValueError(
                f"run.control_rate_hz: {rate:g} Hz cannot hold the funnels; the sampled loop needs more than "
                f"{self.min_control_rate_hz:.4g} Hz = max(k_d / (2 rho_d_inf), sqrt(3) d_max / rho_v_inf) "
                "(docs/discretization.md, 'The slowest control rate'; list 'control_rate_below_minimum' in "
                "validation.accept to run it anyway)")
        try:
            ratio = self.sampled_consensus_ratio
        except ArithmeticError as err:
            raise ValueError(f"cyber.rho_inf: {self.cyber.rho_inf:g} puts the sampled consensus model out of "
                             f"float range ({err})") from None
        if (self.controller.kind == "proposed" and ratio >= self.numerics.funnel_ratio_max
                and "sampled_consensus_gap" not in self.validation.accept):
            rho, k = self.derived_consensus_floor()
            raise ValueError(
                f"cyber.rho_inf: on this G^f the sampled eq. (2) holds an edge at {ratio:.3g} rho_inf in steady state "
                f"(the node drift h k_r = {self.dt * self.cyber.k_r:.3g} against edges that close at most "
                f"1/(2 max degree) of a gap per step): a consensus breach every step; rho_inf = {rho:.3g} m with "
                f"k = {k:.3g} holds it at {CONSENSUS_RATIO_TARGET:g} (leave cyber.rho_inf and cyber.k out to derive "
                "them; docs/discretization.md, 'Beyond the paper's graph'; list 'sampled_consensus_gap' in "
                "validation.accept to run it anyway)")
        if self.controller.kind == "proposed" and "estimate_overrun" not in self.validation.accept:
            follower, speed = self.estimate_overrun
            if speed >= self.repulsion_capture_speed_mps:
                raise ValueError(
                    f"graphs.follower_graph: the sampled eq. (2) moves follower {follower + 1}'s estimate at up to "
                    f"{speed:.3g} m/s past its velocity funnel, and eq. (7) feeds that speed forward; at "
                    f"{self.run.control_rate_hz:g} Hz eq. (8) stops a follower only below sqrt(2 eta R / h) = "
                    f"{self.repulsion_capture_speed_mps:.3g} m/s (edges at a node of degree {max_degree(self.neighbors)} close "
                    f"1/{2 * max_degree(self.neighbors)} of their gap per step, so its neighbours' estimates are dragged "
                    "for many steps; docs/discretization.md, 'Beyond the paper's graph'; list 'estimate_overrun' in "
                    "validation.accept to run it anyway)")
        if self.cyber.k_r <= self.cyber.lambda_ and "theorem1_kr_gt_lambda" not in self.validation.accept:
            raise ValueError(
                f"cyber.k_r: Theorem 1 needs k_r > lambda, got k_r = {self.cyber.k_r} <= lambda = {self.cyber.lambda_}"
                " (list 'theorem1_kr_gt_lambda' in validation.accept to run it anyway)"
            )
        if self.sensing.detection_radius_m <= 2 * self.team.radius_m:
            raise ValueError(
                f"sensing.detection_radius_m: d_r must exceed 2R = {2 * self.team.radius_m}, got {self.sensing.detection_radius_m}"
            )
        for name in ("amplitude_mps2", "frequency_radps", "phase_rad"):
            lo, hi = getattr(self.disturbance, name)
            if lo > hi:
                raise ValueError(f"disturbance.{name}: lower bound {lo} exceeds upper bound {hi}")
        if self.numerics.recovery_ratio >= self.numerics.funnel_ratio_max:
            raise ValueError("numerics.recovery_ratio: must be below numerics.funnel_ratio_max")
        steps = self.run.duration_s * self.run.control_rate_hz
        if not math.isfinite(steps):
            raise ValueError(f"run.duration_s: {self.run.duration_s:g} s at {self.run.control_rate_hz:g} Hz "
                             "is more control steps than a float holds")
        if steps < 1.0 - 1e-6:
            raise ValueError(f"run.duration_s: {self.run.duration_s:g} s is shorter than one control period "
                             f"(run.control_rate_hz {self.run.control_rate_hz:g})")
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ValueError("run.duration_s: must be a whole number of control periods")
        if self.run.record_rate_hz > self.run.control_rate_hz:
            raise ValueError("run.record_rate_hz: cannot exceed run.control_rate_hz")
        if self.sensing.leader_velocity == "differentiator" and self.sensing.leader_filter.kind != "tracking_differentiator":
            raise ValueError("sensing.leader_velocity: 'differentiator' needs sensing.leader_filter.kind = 'tracking_differentiator'")
        if self.sensing.leader_filter.kind == "complementary" and self.sensing.leader_velocity != "measured":
            raise ValueError("sensing.leader_filter.kind: 'complementary' needs sensing.leader_velocity = 'measured'")
        return self

    def _check_formation(self) -> None:
        """leaders.*: the fields each formation takes, M, and the hull's size against the team."""
        lc, m = self.leaders, self.team.leaders
        kind = lc.formation
        for name, kinds in (("edge_m", ("regular_tetrahedron", "cube", "octahedron")), ("count", ("random",)),
                            ("coordinates_m", ("explicit",)),
                            ("inradius_m", ("regular_tetrahedron", "cube", "octahedron", "random"))):
            if getattr(lc, name) is not None and kind not in kinds:
                raise ValueError(f"leaders.{name}: a {kind} formation does not take it (only {', '.join(kinds)})")
        if lc.edge_m is not None and lc.inradius_m is not None:
            raise ValueError("leaders.inradius_m: give either leaders.edge_m or leaders.inradius_m, not both")
        if kind == "random" and lc.count is None:
            raise ValueError("leaders.count: a random formation needs its number of leaders")
        if kind == "explicit" and lc.coordinates_m is None:
            raise ValueError("leaders.coordinates_m: an explicit formation needs the leaders' coordinates")
        size = _formation_size(lc.model_dump())
        if size != m:
            raise ValueError(f"team.leaders: a {kind} formation has {size} leaders, not {m}")
        try:
            faces = self.hull_faces
        except ValueError as err:
            named = str(err).startswith(("leaders.", "team."))
            raise ValueError(str(err) if named else f"leaders.{'coordinates_m' if kind == 'explicit' else 'formation'}: {err}") from None
        two_r = 2 * self.team.radius_m
        inradius = self.hull_inradius_m
        if inradius <= two_r:
            field = next(f for f in ("edge_m", "inradius_m", "coordinates_m", "formation") if getattr(lc, f) is not None)
            raise ValueError(
                f"leaders.{field}: the hull's inradius {inradius:.3g} m{f' (edge {lc.edge_m:g} m)' if lc.edge_m else ''} "
                f"must exceed 2R = {two_r:g} m, to hold a follower a body's width inside every face (leaders closer "
                "than 2R would touch)")
        depth = formations.depth(self.consensus_offset_m, faces)
        if depth <= 0.0:
            raise ValueError(f"graphs.observed_leaders: the consensus point (Theorem 1: the mean of the followers' "
                             f"leader averages) lies {-depth:.3g} m outside the hull: no follower can be contained")
        fit = self.team_fit_bound
        if self.team.followers > fit:
            raise ValueError(
                f"team.followers: {self.team.followers} bodies of radius R = {self.team.radius_m:g} m cannot have their "
                f"centres inside this hull (circumradius {self.hull_circumradius_m:.3g} m): at most {fit} fit "
                "(Kepler's density pi/sqrt 18 in a ball of radius circumradius + R)")

    # ---- what the sampled loop needs from the graph ------------------------
    def sampled_consensus_of(self, offsets: np.ndarray, stiffness: float | None = None) -> np.ndarray:
        """p_i^d - mean of the leader averages in the sampled steady state for leaders at ``offsets`` about
        the formation centre, (N, 3) [m] (protocol.graphs.sampled_consensus); ``stiffness`` h k / rho_inf^2
        defaults to the scenario's."""
        z = np.array([offsets[s].mean(axis=0) for s in self.leader_sets])
        cy = self.cyber
        stiffness = self.dt * cy.k / cy.rho_inf ** 2 if stiffness is None else stiffness
        return sampled_consensus(self.neighbors, z, self.dt * cy.k_r, stiffness)

    def edge_gap_m(self, p: np.ndarray) -> float:
        """Largest |p_a - p_b| per axis over the edges of G^f [m]."""
        return max((float(np.abs(p[a] - p[b]).max()) for a, b in self.edges), default=0.0)

    @property
    def steady_consensus(self) -> np.ndarray:
        """sampled_consensus_of(leader_offsets), (N, 3) [m]."""
        return self.sampled_consensus_of(self.leader_offsets)

    @property
    def sampled_consensus_ratio(self) -> float:
        """The steady state's largest edge gap over rho_inf: at funnel_ratio_max or past it every step
        breaches. Exact for stiff edges (h k / rho_inf^2 >> 1, Table 1's is 40), an upper bound for soft ones
        (the barrier pulls harder than the linearised edge)."""
        return self.edge_gap_m(self.steady_consensus) / self.cyber.rho_inf

    @property
    def sampled_estimate_error_m(self) -> float:
        """max_i ||p_i^d - mean of the leader averages|| in the sampled steady state [m] (Theorem 1's error)."""
        return float(np.linalg.norm(self.steady_consensus, axis=1).max())

    @property
    def estimate_overrun(self) -> tuple[int, float]:
        """(follower, speed [m/s]): the fastest estimate a follower's velocity funnel cannot hold, in the
        linearised sampled consensus transient (protocol.graphs.sampled_consensus_speeds, targets fixed).

        rho_i^v(0) is taken as gain |p_dot_i^d(0)| + offset (e_v(0) of a follower at rest with its distance
        term left out); where a later estimate speed exceeds rho_i^v(t), the velocity funnel is breached and
        the follower tracks p_dot^d from then on: its speed is the largest estimate speed after that. An
        edge closes at most 1/(2 m) of its gap per step, so 10 (max degree + 1) steps cover the transient.
        """
        z = np.array([self.leader_offsets[s].mean(axis=0) for s in self.leader_sets])
        cy, ph, h = self.cyber, self.physical, self.dt
        steps = 10 * (max_degree(self.neighbors) + 1)
        v = sampled_consensus_speeds(self.neighbors, z, h=h, k=cy.k, hk_r=h * cy.k_r, rho_inf=cy.rho_inf,
                                     lam=cy.lambda_, gain=cy.rho0_gain, offset=cy.rho0_offset, steps=steps)
        decay = np.exp(-ph.lambda_v * h * np.arange(steps))[:, None]
        rho_v = (ph.rho_v0_gain * v[0] + ph.rho_v0_offset - ph.rho_v_inf) * decay + ph.rho_v_inf
        over = v > rho_v
        tracked = [float(v[int(np.argmax(over[:, i])):, i].max()) if over[:, i].any() else 0.0
                   for i in range(v.shape[1])]
        i = int(np.argmax(tracked))
        return i, tracked[i]

    @property
    def repulsion_capture_speed_mps(self) -> float:
        """sqrt(2 eta R / h) [m/s]: the fastest approach eq. (8) stops at this control rate. Near contact
        eta v_col ~ eta 2R / gap, which matches an approach speed V at the gap eta 2R / V; a follower that
        moves more than that gap in one period, V h > eta 2R / V, reaches contact before the repulsion
        can match its speed (star-20: followers at 47 m/s, 1 kHz, R = 0.2 m, collided with leaders)."""
        return math.sqrt(2.0 * self.physical.eta * self.team.radius_m / self.dt)

    @property
    def leader_disagreement_m(self) -> float:
        """max over follower pairs and axes of |z_i - z_j| (z_i the mean of the leaders i observes) [m]:
        how far apart the estimates start (p_i^d(0) = z_i). A derived rho0_offset: an edge whose ends start
        close would otherwise start with a funnel of 0.1 m and must still carry the transient of a hub
        that moves that far (star-10: consensus breaches at 0.1, none at this; docs/discretization.md)."""
        z = np.array([self.leader_offsets[s].mean(axis=0) for s in self.leader_sets])
        return float(np.abs(z[:, None, :] - z[None, :, :]).max())

    def derived_consensus_floor(self) -> tuple[float, float]:
        """(rho_inf [m], k) that hold the steady-state edge gap at CONSENSUS_RATIO_TARGET of rho_inf with
        Table 1's edge stiffness h k / rho_inf^2: rho_inf = max(Table 1's, gap / target), k = Table 1's k
        (rho_inf / Table 1's rho_inf)^2. At a fixed stiffness the gap does not depend on rho_inf. Every edge
        within rho_inf / 2 per axis puts every estimate within Diam rho_inf / 2 per axis of every other, so
        of their mean: Theorem 1's bound sqrt(3)/2 rho_inf Diam (docs/discretization.md)."""
        p = self.sampled_consensus_of(self.leader_offsets, self.dt * PAPER_K / PAPER_RHO_INF ** 2)
        rho = max(PAPER_RHO_INF, self.edge_gap_m(p) / CONSENSUS_RATIO_TARGET)
        return rho, PAPER_K * (rho / PAPER_RHO_INF) ** 2

    @property
    def warnings(self) -> list[str]:
        """What the derived quantities say this scenario will likely not hold, each naming its field."""
        out = []
        if self.controller.kind == "proposed" and self.sampled_estimate_error_m > self.theorem1_bound_m > 0:
            out.append(f"cyber.rho_inf: the sampled steady state puts an estimate {self.sampled_estimate_error_m:.3g} m "
                       f"from the target, past Theorem 1's bound {self.theorem1_bound_m:.3g} m")
        need = formations.cluster_radius(self.team.followers, self.sensing.detection_radius_m)
        spread = self.sampled_estimate_error_m
        if self.consensus_depth_m < need + spread:
            out.append(f"leaders: the consensus point lies {self.consensus_depth_m:.3g} m inside the hull; "
                       f"{self.team.followers} followers held d_r = {self.sensing.detection_radius_m:g} m apart reach "
                       f"{need:.3g} m from their estimates (the packing rule), which spread {spread:.3g} m: some may "
                       "stay outside")
        return out

    # ---- the formation, derived -------------------------------------------
    @property
    def leader_offsets(self) -> np.ndarray:
        """Leader j's position minus the formation centre, (M, 3) [m; world] (protocol/formations.py)."""
        lc = self.leaders
        if lc.formation == "explicit":
            c = np.array(lc.coordinates_m, dtype=np.float64)
            return c - c.mean(axis=0)
        if lc.formation == "regular_tetrahedron" and lc.edge_m is not None:
            return formations.tetrahedron_offsets(lc.edge_m)  # as it always was: the digests depend on it
        unit = formations.unit_offsets(lc.formation, count=lc.count or 0, seed=lc.seed, roundness=lc.roundness)
        if lc.edge_m is not None:
            return unit * (lc.edge_m / formations.edge_per_inradius(lc.formation))
        return unit * (lc.inradius_m if lc.inradius_m is not None else self.packed_inradius_m(unit))

    def packed_inradius_m(self, unit: np.ndarray) -> float:
        """The packing rule's size [m] for a formation of shape ``unit`` (inradius 1): every estimate
        p_i^d (the consensus point, give or take the sampled steady state's spread, which grows with the
        formation) must lie at least cluster_radius(N, d_r) + R inside every face, and the hull's inradius
        must be at least 3R (2R keeps leaders off the followers at the faces, R more for motion)."""
        r = self.team.radius_m
        need = max(formations.cluster_radius(self.team.followers, self.sensing.detection_radius_m) + r, 3.0 * r)
        depth = formations.depth(self.leader_weights @ unit, formations.halfspaces(unit))
        spread = float(np.linalg.norm(self.sampled_consensus_of(unit), axis=1).max())
        if depth <= spread:
            raise ValueError(f"leaders.formation: the sampled estimates spread {spread:.3g} x the formation's inradius "
                             f"round a consensus point only {depth:.3g} x it deep: no size holds them inside")
        return need / (depth - spread)

    @property
    def leader_weights(self) -> np.ndarray:
        """w_j = (1/N) sum_i [j in N_i^l] / |N_i^l|: the consensus point is sum_j w_j p_j^l (Theorem 1)."""
        w = np.zeros(self.team.leaders)
        for s in self.leader_sets:
            w[s] += 1.0 / (len(s) * self.team.followers)
        return w

    @property
    def hull_faces(self) -> np.ndarray:
        """The hull's faces about the formation centre, (F, 4): n . x + c < 0 inside (formations.halfspaces)."""
        return formations.halfspaces(self.leader_offsets)

    @property
    def hull_inradius_m(self) -> float:
        """Depth of the formation centre in its hull [m]: the inradius of a regular solid."""
        return formations.depth(np.zeros(3), self.hull_faces)

    @property
    def hull_circumradius_m(self) -> float:
        """Largest distance of a leader from the formation centre [m]."""
        return float(np.linalg.norm(self.leader_offsets, axis=1).max())

    @property
    def consensus_offset_m(self) -> np.ndarray:
        """Where Theorem 1's consensus point sits relative to the formation centre, (3,) [m]."""
        return self.leader_weights @ self.leader_offsets

    @property
    def consensus_depth_m(self) -> float:
        """Distance of the consensus point to the nearest face of the hull [m]."""
        return formations.depth(self.consensus_offset_m, self.hull_faces)

    @property
    def team_fit_bound(self) -> int:
        """The most bodies of radius R whose centres the hull can hold: pi/sqrt(18) ((rho + R)/R)^3 (rho the
        circumradius): a necessary bound (refused past it), far above what eq. (8)'s spacing allows."""
        r = self.team.radius_m
        return int(math.pi / math.sqrt(18.0) * ((self.hull_circumradius_m + r) / r) ** 3)

    # ---- derived, 0-based -------------------------------------------------
    @property
    def neighbors(self) -> list[list[int]]:
        """N_i^f, 0-based."""
        return [sorted(j - 1 for j in row) for row in self.graphs.follower_neighbors]

    @property
    def leader_sets(self) -> list[list[int]]:
        """N_i^l, 0-based."""
        return [sorted(j - 1 for j in row) for row in self.graphs.observed_leaders]

    @property
    def edges(self) -> list[tuple[int, int]]:
        """Distinct edges (i, j), i < j, 0-based, in a fixed order."""
        return sorted({(min(i, j), max(i, j)) for i, row in enumerate(self.neighbors) for j in row})

    @property
    def dt(self) -> float:
        return 1.0 / self.run.control_rate_hz

    @property
    def steps(self) -> int:
        return int(round(self.run.duration_s * self.run.control_rate_hz))

    @property
    def diameter(self) -> int:
        d = graph_diameter(self.neighbors)
        return 0 if d is None else d

    @property
    def min_control_rate_hz(self) -> float:
        """Below this the sampled eqs. (7)-(10) cannot hold their funnels (docs/discretization.md,
        "The slowest control rate") [Hz]: eq. (7) held over a step maps the distance error near the
        funnel floor as e+ = (1 - h k_d / rho_d_inf) e, convergent only for h k_d / rho_d_inf < 2; and
        the end-of-hold eq. (10) leaves the disturbance unpredicted, up to h sqrt(3) d_max per step,
        which must stay below the velocity funnel's floor rho_v_inf."""
        ph = self.physical
        d_max = math.sqrt(3) * self.disturbance.amplitude_mps2[1]
        return max(ph.k_d / (2 * ph.rho_d_inf), d_max / ph.rho_v_inf)

    @property
    def theorem1_bound_m(self) -> float:
        """sqrt(3)/2 rho_inf Diam(G^f), Theorem 1."""
        return math.sqrt(3) / 2 * self.cyber.rho_inf * self.diameter

    def replace(self, **changes) -> "Scenario":
        """A copy with dotted-path changes, validated again: replace(**{"run.duration_s": 5.0})."""
        data = self.model_dump(by_alias=True)
        for dotted, value in changes.items():
            node = data
            *parents, leaf = dotted.split(".")
            for p in parents:
                if p not in node:
                    raise ScenarioError(f"{dotted}: no such field")
                node = node[p]
            if leaf not in node:
                raise ScenarioError(f"{dotted}: no such field")
            node[leaf] = value
        # a field set here is the caller's, no longer derived (the rest is derived again)
        data["derived"] = [k for k in data["derived"] if k not in changes]
        return parse_scenario(data)


_DERIVABLE = ("team.leaders", "graphs.follower_neighbors", "graphs.observed_leaders", "cyber.rho_inf", "cyber.k",
              "cyber.rho0_offset")
"""What the validator may fill in (Scenario.derived)."""

RANDOM_DEGREE = 3
"""graphs.follower_graph.degree of a random_connected G^f that gives none."""
PAPER_RHO_INF = 0.01
"""Table 1's rho_inf [m]: a derived rho_inf is never below it."""
PAPER_K = 4.0
"""Table 1's k: a derived k keeps Table 1's edge stiffness k / rho_inf^2."""
PAPER_RHO0_OFFSET = 0.1
"""Table 1's offset of rho_ij(0) = 1.5 |e_ij(0)| + 0.1 [m]: a derived offset is never below it."""
CONSENSUS_RATIO_TARGET = 0.5
"""The derived rho_inf holds the sampled steady-state edge gap at this fraction of it: the 1/2 that turns
edge funnels into Theorem 1's bound (Scenario.derived_consensus_floor; paper-tuned sits at 0.82)."""


def _derive_cyber(data: dict, cyber: dict, filled: list[str]) -> list[str]:
    """What is left out of cyber.rho_inf, k, rho0_offset, from the graph: validate once with Table 1's
    stiffness k / rho_inf^2 (the formation's size depends on it, not on rho_inf), then take
    Scenario.derived_consensus_floor for rho_inf (and k), Table 1's stiffness for a k left out beside a
    given rho_inf, Scenario.leader_disagreement_m for rho0_offset. Returns the names filled in."""
    rho = cyber.get("rho_inf")
    stiff_k = PAPER_K * (rho / PAPER_RHO_INF) ** 2 if isinstance(rho, float) and rho > 0 else PAPER_K
    trial = copy.deepcopy(data)
    trial["derived"] = list(filled)
    trial["cyber"] = {**cyber, "rho_inf": cyber.get("rho_inf", PAPER_RHO_INF),
                      "k": cyber.get("k", stiff_k if "rho_inf" in cyber else PAPER_K),
                      "rho0_offset": cyber.get("rho0_offset", PAPER_RHO0_OFFSET)}
    trial.setdefault("validation", {})
    trial["validation"] = {**trial["validation"], "accept": list(trial["validation"].get("accept", []))
                           + ["sampled_consensus_gap"]} if isinstance(trial["validation"], dict) else trial["validation"]
    try:
        sc = Scenario.model_validate(trial)
    except ValidationError as err:
        raise ValueError(_format(err)) from None
    mine = []
    if "rho_inf" not in cyber:
        cyber["rho_inf"], k = sc.derived_consensus_floor()
        mine.append("cyber.rho_inf")
    else:
        k = trial["cyber"]["k"]
    if "k" not in cyber:
        cyber["k"] = k
        mine.append("cyber.k")
    if "rho0_offset" not in cyber:
        cyber["rho0_offset"] = max(PAPER_RHO0_OFFSET, sc.leader_disagreement_m)
        mine.append("cyber.rho0_offset")
    return mine


def _pop(data: dict, dotted: str) -> None:
    *parents, leaf = dotted.split(".")
    for p in parents:
        data = data.get(p) if isinstance(data, dict) else None
    if isinstance(data, dict):
        data.pop(leaf, None)


def _formation_size(leaders: dict) -> int | None:
    """M for a raw leaders table, None when it cannot tell (the model's validation reports why)."""
    kind = leaders.get("formation")
    if kind in ("regular_tetrahedron", "cube", "octahedron"):
        return {"regular_tetrahedron": 4, "cube": 8, "octahedron": 6}[kind]
    if kind == "random" and isinstance(leaders.get("count"), int):
        return leaders["count"]
    if kind == "explicit" and isinstance(leaders.get("coordinates_m"), list):
        return len(leaders["coordinates_m"])
    return None


def _spec(model, spec, where: str):
    try:
        return model.model_validate(spec)
    except ValidationError as err:
        raise ValueError(f"{where}.{_format(err)}") from None


def _make_follower_graph(spec, n: int, m) -> list[list[int]]:
    g = _spec(FollowerGraph, spec, "graphs.follower_graph")
    if g.degree is not None and g.kind != "random_connected":
        raise ValueError("graphs.follower_graph.degree: only random_connected takes one")
    return follower_graph(g.kind, n, degree=RANDOM_DEGREE if g.degree is None else g.degree, seed=g.seed)


def _make_leader_graph(spec, n: int, m) -> list[list[int]] | None:
    g = _spec(LeaderGraph, spec, "graphs.leader_graph")
    if not isinstance(m, int) or m < 1:
        return None
    if (g.count is None) != (g.kind == "all"):
        raise ValueError("graphs.leader_graph.count: round_robin and random need it, all takes none")
    if g.count is not None and g.count > m:
        raise ValueError(f"graphs.leader_graph.count: {g.count} exceeds the formation's {m} leaders")
    return leader_graph(g.kind, n, m, count=g.count, seed=g.seed)


_REMOVED = {"numerics.consensus_substeps": "no longer a setting: one consensus exchange per control step "
                                            "(raise run.control_rate_hz for more)"}


def _format(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"] if x != "__root__")
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = _REMOVED.get(loc, "unknown key")
        lines.append(f"{loc}: {msg}" if loc and not msg.startswith(loc) else msg)
    return "; ".join(lines)


def parse_scenario(data: dict) -> Scenario:
    """Validate a scenario given as plain data (as read from TOML)."""
    if not isinstance(data, dict):
        raise ScenarioError("scenario: expected a table")
    data = dict(data)
    # TOML has arrays only; strict mode wants tuples for the [lo, hi] ranges.
    dist = data.get("disturbance")
    if isinstance(dist, dict):
        data["disturbance"] = {k: tuple(v) if isinstance(v, list) else v for k, v in dist.items()}
    for section, key in (("followers", "initial_positions_m"), ("leaders", "coordinates_m")):
        table = data.get(section)
        if isinstance(table, dict) and isinstance(table.get(key), list):
            data[section] = {**table, key: [tuple(r) if isinstance(r, list) else r for r in table[key]]}
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(_format(err)) from None


def bundled_scenarios() -> dict[str, Path]:
    return {p.stem: p for p in sorted(_SCENARIO_DIR.glob("*.toml"))}


def load_scenario(path_or_name: str | Path, *, duration_s: float | None = None) -> Scenario:
    """Load a scenario from a TOML path, or by bundled name (``paper``, ``paper-tuned``).

    ``duration_s`` (the command lines' ``--duration``) overrides ``run.duration_s``, validated again.
    """
    p = Path(path_or_name)
    if not p.exists():
        bundled = bundled_scenarios()
        if str(path_or_name) in bundled:
            p = bundled[str(path_or_name)]
        else:
            raise ScenarioError(
                f"scenario: {path_or_name!r} is neither a file nor a bundled scenario ({', '.join(bundled)})"
            )
    if p.is_dir():
        raise ScenarioError(f"scenario {p}: is a folder, not a TOML file")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise ScenarioError(f"scenario {p}: not UTF-8 text (a binary file?): byte {err.start}") from None
    except OSError as err:
        raise ScenarioError(f"scenario {p}: cannot read it: {err.strerror}") from None
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"scenario {p}: not valid TOML: {err}") from None
    sc = parse_scenario(data)
    return sc if duration_s is None else sc.replace(**{"run.duration_s": duration_s})
